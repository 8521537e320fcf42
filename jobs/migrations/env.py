"""Alembic environment of the job database.

`jobs.sqlstore.SqlJobStore.migrate` passes an open connection (inside its transaction, holding
the migration lock) in ``config.attributes["connection"]``. From the ``alembic`` command line
(``alembic -c jobs/alembic.ini ...``) the URL is ``sqlalchemy.url`` or else the job settings.
Our version table is ``jobs_alembic_version``: Optuna uses ``alembic_version`` in the same database.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import context

from jobs.schema import VERSION_TABLE, metadata
from jobs.settings import JobSettings, normalize_url

config = context.config


def _url() -> str:
    url = config.get_main_option("sqlalchemy.url")
    return normalize_url(url) if url else JobSettings().resolved_database_url()


def _configure(connection: sa.Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=metadata,
        version_table=VERSION_TABLE,
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_offline() -> None:
    context.configure(
        url=_url(),
        target_metadata=metadata,
        version_table=VERSION_TABLE,
        literal_binds=True,
        render_as_batch=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        return
    engine = sa.create_engine(_url(), poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as conn:
            _configure(conn)
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_offline()
else:
    run_online()
