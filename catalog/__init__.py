"""The catalog: SQLAlchemy models, sessions, Alembic migrations, the content-addressed store.

No torch and no umat_al imports here (see DESIGN.md, direction of imports).
"""
