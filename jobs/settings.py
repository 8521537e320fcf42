"""Settings of the job queue, from the environment (prefix ``TUNER_``).

- ``TUNER_DATABASE_URL``: SQLAlchemy URL of the job database (also used for Optuna's storage).
  Default: the SQLite file ``$XDG_DATA_HOME/barrel-tuner/jobs.db``
  (``~/.local/share/barrel-tuner/jobs.db`` when ``XDG_DATA_HOME`` is unset); its folder is
  created on first use. ``postgresql://`` and ``postgres://`` URLs are read as
  ``postgresql+psycopg://`` (psycopg 3 is the driver we ship).
- ``TUNER_LEASE_SECONDS`` (30), ``TUNER_HEARTBEAT_SECONDS`` (1), ``TUNER_POLL_SECONDS`` (0.5),
  ``TUNER_WORKER_CONCURRENCY`` (1): worker defaults, overridden by the CLI flags.
- ``TUNER_DASK_ADDRESS``: a Dask scheduler (``tcp://HOST:PORT``) whose workers run the
  simulations of every job a worker (or the service's embedded workers) leases; unset: local.
"""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from models.errors import InvalidInput

APP_DIR_NAME = "barrel-tuner"
SQLITE_FILE_NAME = "jobs.db"


def default_sqlite_path() -> Path:
    """``$XDG_DATA_HOME/barrel-tuner/jobs.db``, or ``~/.local/share/barrel-tuner/jobs.db``."""
    base = os.environ.get("XDG_DATA_HOME") or ""
    root = Path(base) if base and Path(base).is_absolute() else Path.home() / ".local" / "share"
    return root / APP_DIR_NAME / SQLITE_FILE_NAME


def normalize_url(url: str) -> str:
    """Pick psycopg 3 for PostgreSQL URLs that name no driver; leave other URLs as they are."""
    url = url.strip()
    for prefix in ("postgres://", "postgresql://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix) :]
    return url


class JobSettings(BaseSettings):
    """Job-queue settings; unknown ``TUNER_*`` variables (other layers' settings) are ignored."""

    model_config = SettingsConfigDict(env_prefix="TUNER_", extra="ignore")

    database_url: str | None = None
    lease_seconds: float = Field(default=30.0, gt=0)
    heartbeat_seconds: float = Field(default=1.0, gt=0)
    poll_seconds: float = Field(default=0.5, gt=0)
    worker_concurrency: int = Field(default=1, ge=1)
    dask_address: str | None = None

    def resolved_database_url(self) -> str:
        """The configured URL (normalised), or the default SQLite file's URL."""
        if self.database_url:
            return normalize_url(self.database_url)
        return f"sqlite:///{default_sqlite_path()}"


def load_settings() -> JobSettings:
    """`JobSettings` from the environment; a bad value raises `InvalidInput` naming the variable."""
    try:
        return JobSettings()
    except ValidationError as e:
        err = e.errors()[0]
        name = "TUNER_" + str(err["loc"][0]).upper() if err["loc"] else "TUNER_*"
        raise InvalidInput(name, err["msg"]) from None
