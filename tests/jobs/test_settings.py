"""Settings, URL handling and migrations of the job store."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import sqlalchemy as sa

from jobs.connect import open_store
from jobs.schema import VERSION_TABLE
from jobs.settings import JobSettings, default_sqlite_path, load_settings, normalize_url
from jobs.sqlstore import SqlJobStore
from models.errors import InvalidInput
from tests.jobs.conftest import ROOT, new_pg_database


def test_default_sqlite_path_follows_xdg(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    assert default_sqlite_path() == tmp_path / "data" / "barrel-tuner" / "jobs.db"
    monkeypatch.setenv("XDG_DATA_HOME", "relative/ignored")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_sqlite_path() == tmp_path / "home" / ".local/share/barrel-tuner/jobs.db"
    monkeypatch.delenv("XDG_DATA_HOME")
    assert default_sqlite_path() == tmp_path / "home" / ".local/share/barrel-tuner/jobs.db"


def test_open_store_defaults_to_the_sqlite_file(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.delenv("TUNER_DATABASE_URL", raising=False)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    store = open_store()
    try:
        assert isinstance(store, SqlJobStore)
        assert store.url == f"sqlite:///{tmp_path}/barrel-tuner/jobs.db"
        store.submit({})
    finally:
        store.close()
    assert (tmp_path / "barrel-tuner" / "jobs.db").exists()


def test_database_url_from_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("TUNER_DATABASE_URL", f"sqlite:///{tmp_path}/env.db")
    monkeypatch.setenv("TUNER_SOMETHING_ELSE", "ignored")
    assert JobSettings().resolved_database_url() == f"sqlite:///{tmp_path}/env.db"
    open_store().close()
    assert (tmp_path / "env.db").exists()


def test_bad_setting_names_the_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TUNER_LEASE_SECONDS", "-3")
    with pytest.raises(InvalidInput) as e:
        load_settings()
    assert e.value.field == "TUNER_LEASE_SECONDS"


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("postgresql://u:p@h:5/db", "postgresql+psycopg://u:p@h:5/db"),
        ("postgres://u@h/db", "postgresql+psycopg://u@h/db"),
        ("postgresql+psycopg://u@h/db", "postgresql+psycopg://u@h/db"),
        (" sqlite:///x.db ", "sqlite:///x.db"),
    ],
)
def test_normalize_url(url: str, expected: str) -> None:
    assert normalize_url(url) == expected


def test_unsupported_database() -> None:
    with pytest.raises(InvalidInput) as e:
        open_store("mysql+pymysql://root@127.0.0.1/test")
    assert e.value.field == "database_url"


def test_sqlite_uses_wal_and_our_version_table(tmp_path: Path) -> None:
    store = open_store(f"sqlite:///{tmp_path}/j.db")
    assert isinstance(store, SqlJobStore)
    with store.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar_one() == "wal"
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar_one() == 30000
        tables = set(sa.inspect(conn).get_table_names())
    assert {"jobs", VERSION_TABLE} <= tables
    assert "alembic_version" not in tables  # Optuna's name: left to Optuna
    store.close()


def test_migrations_are_idempotent_and_at_head(db_url: str) -> None:
    from alembic.config import Config
    from alembic.script import ScriptDirectory

    cfg = Config()
    cfg.set_main_option("script_location", "jobs:migrations")
    head = ScriptDirectory.from_config(cfg).get_current_head()
    for _ in range(2):
        store = open_store(db_url)
        assert isinstance(store, SqlJobStore)
        with store.engine.connect() as conn:
            assert conn.exec_driver_sql(f"SELECT version_num FROM {VERSION_TABLE}").all() == [
                (head,)
            ]
        store.close()


def test_schema_matches_the_migrations(db_url: str) -> None:
    """The table in `jobs.schema` and the one the migrations create do not drift apart."""
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from jobs.schema import metadata

    store = open_store(db_url)
    assert isinstance(store, SqlJobStore)
    with store.engine.connect() as conn:
        ctx = MigrationContext.configure(
            conn, opts={"version_table": VERSION_TABLE, "compare_type": True}
        )
        diff = [d for d in compare_metadata(ctx, metadata) if "jobs" in repr(d) or "campaign" in repr(d)]
    store.close()
    assert diff == []


def _open_concurrently(url: str, n: int) -> None:
    code = "import sys; from jobs.connect import open_store; open_store(sys.argv[1]).close()"
    procs = [
        subprocess.Popen([sys.executable, "-c", code, url], cwd=ROOT, stderr=subprocess.PIPE)
        for _ in range(n)
    ]
    errors = [p.communicate()[1].decode() for p in procs]
    assert [p.returncode for p in procs] == [0] * n, errors
    store = open_store(url)
    assert store.counts()["queued"] == 0
    store.close()


def test_concurrent_first_migrations_sqlite(tmp_path: Path) -> None:
    """Several processes opening a new database at once: all succeed, one schema."""
    _open_concurrently(f"sqlite:///{tmp_path}/race.db", 4)


@pytest.mark.postgres
def test_concurrent_first_migrations_postgres() -> None:
    with new_pg_database() as url:
        _open_concurrently(url, 4)


def test_packaged_migration_files_exist() -> None:
    import jobs

    root = Path(jobs.__file__).parent
    for rel in (
        "alembic.ini",
        "migrations/env.py",
        "migrations/script.py.mako",
        "migrations/__init__.py",
        "migrations/versions/__init__.py",
    ):
        assert (root / rel).is_file(), rel
