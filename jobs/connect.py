"""The job store's one constructor: `open_store(url)` opens the SQL backend (`jobs.sqlstore`,
SQLite or PostgreSQL) behind the `jobs.store.JobStore` interface and migrates it to head."""

from __future__ import annotations

from collections.abc import Callable
from datetime import datetime

from jobs.settings import load_settings, normalize_url
from jobs.sqlstore import SqlJobStore
from jobs.store import JobStore

Clock = Callable[[], datetime]


def open_store(
    url: str | None = None, *, migrate: bool = True, clock: Clock | None = None
) -> JobStore:
    """Open the job store at `url` (a SQLAlchemy URL; None -> `TUNER_DATABASE_URL`, else the
    default SQLite file, see `jobs.settings`) and bring its schema to head.

    Supported: ``sqlite:///path`` (WAL, busy timeout), ``sqlite://`` (in-memory, one process; for
    tests) and ``postgresql://`` / ``postgresql+psycopg://``. `clock` (tz-aware UTC) is for tests.
    Raises `StoreUnavailable` if the database cannot be reached.
    """
    resolved = normalize_url(url) if url is not None else load_settings().resolved_database_url()
    store = SqlJobStore(resolved, clock=clock)
    if migrate:
        try:
            store.migrate()
        except BaseException:
            store.close()
            raise
    return store
