"""`umat-al serve`: the catalog as web pages and a JSON API (pipelines.serve), for a lab to run
beside its cron jobs.  FastAPI and uvicorn are imported inside the command (the `serve` extra), so
`umat-al --help` loads neither."""

from __future__ import annotations

import logging
from typing import Annotated, Optional

import typer

from umat_al.cli import app
from umat_al.cli._common import DbOption, StoreOption, user_errors
from umat_al.errors import UmatError

log = logging.getLogger("umat_al.cli")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000


@app.command()
@user_errors
def serve(
    host: Annotated[str, typer.Option("--host", help="Address to listen on (default: this machine only; "
                                      "0.0.0.0 for every interface).")] = DEFAULT_HOST,
    port: Annotated[int, typer.Option("--port", min=0, max=65535, help="Port to listen on.")] = DEFAULT_PORT,
    token: Annotated[Optional[str], typer.Option(
        "--token", envvar="UMAT_AL_SERVE_TOKEN", show_default=False,
        help="Allow writes (POST /api/materials/CODE/skip) to requests with `Authorization: Bearer TOKEN`; "
             "without one the server is read-only. Prefer the environment variable: a command line is "
             "visible to every user of the machine.")] = None,
    db: DbOption = None,
    store: StoreOption = None,
) -> None:
    """Serve the catalog read-mostly: campaigns, rounds, worklists, materials, round reports, and the
    JSON API under /api/ (the commands' --json; schema at /api/openapi.json).

    Example: umat-al serve --db lab.db --port 8000
    """
    from pipelines import api

    if token is not None and not token.strip():
        raise UmatError("--token is empty (or UMAT_AL_SERVE_TOKEN is set to nothing); give a real token, "
                        "or none for a read-only server")
    lab = api.open(db, store)  # a catalog that cannot be opened: its one line and exit code, before serving
    try:
        try:
            import uvicorn

            from pipelines.serve import create_app
        except ImportError as e:
            raise UmatError(f"umat-al serve needs FastAPI and uvicorn ({e.name} is not installed): "
                            "pip install -e '.[serve]'") from None
        web = create_app(lab, token=token)
        from catalog.db import shown

        writes = "writes with the token" if token else "read-only"
        _log_through_the_cli()
        log.info("serving %s at http://%s:%d/ (%s); Ctrl-C stops it", shown(lab.catalog.url), host, port, writes)
        uvicorn.run(web, host=host, port=port, log_config=None)
    finally:
        lab.close()


def _log_through_the_cli() -> None:
    """Send uvicorn's lines (its start and stop, one line per request, errors) through the CLI's
    log handlers, so that -q, -v and --log-file mean for them what they mean for every command."""
    ours, web = logging.getLogger("umat_al"), logging.getLogger("uvicorn")
    web.handlers = list(ours.handlers)
    web.setLevel(ours.level)
    web.propagate = False
