"""Alembic environment: target_metadata is the catalog's models; batch mode for SQLite.

The connection comes from `config.attributes["connection"]` (how catalog/db.py runs
migrations), else a URL from `config.attributes["url"]`, `sqlalchemy.url`, or UMAT_AL_DB.
Online migrations take `lock_migrations` first: two processes never migrate at once.
"""

from __future__ import annotations

from logging.config import fileConfig

from alembic import context

from catalog.db import lock_migrations, make_engine, resolve_url
from catalog.models import Base, UtcDateTime

config = context.config
if config.config_file_name is not None and config.attributes.get("configure_logger", True):
    fileConfig(config.config_file_name, disable_existing_loggers=False)



def _render_item(kind: str, obj, autogen_context):
    """Write UtcDateTime as the plain type it stores, so revisions never import catalog.models."""
    if kind == "type" and isinstance(obj, UtcDateTime):
        return "sa.DateTime(timezone=True)"
    return False


OPTIONS = dict(target_metadata=Base.metadata, render_as_batch=True, compare_type=True,
               render_item=_render_item)


def _url() -> str:
    return (config.attributes.get("url") or config.get_main_option("sqlalchemy.url")
            or resolve_url(None))


def run_migrations_offline() -> None:
    """Emit SQL to stdout (`alembic upgrade head --sql`)."""
    context.configure(url=_url(), literal_binds=True, dialect_opts={"paramstyle": "named"}, **OPTIONS)
    with context.begin_transaction():
        context.run_migrations()


def _run(connection, **extra) -> None:
    context.configure(connection=connection, **OPTIONS, **extra)
    with context.begin_transaction():
        lock_migrations(connection)
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    engine = make_engine(_url(), immediate=True)
    try:
        with engine.connect() as connection:
            # immediate makes SQLite DDL transactional: one transaction for the whole upgrade
            _run(connection, transactional_ddl=True)
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
