"""Fixtures of the job-queue tests: one store per backend.

Backends: ``sqlite`` (a temp file), ``postgres`` (a uniquely named database on the local server,
created once per test session and dropped after it; the ``jobs`` table is emptied before each
test) and, for the store contract only, ``memory`` (``sqlite://``).

The PostgreSQL server is ``TUNER_TEST_PG_DSN`` (default ``host=127.0.0.1 port=5432
user=postgres dbname=test``). If it is unreachable the postgres tests are skipped, except under
CI (``CI`` set), where they fail.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest

from jobs.connect import open_store
from jobs.sqlstore import SqlJobStore
from jobs.store import Job, JobState

ROOT = Path(__file__).resolve().parents[2]
PG_DSN = os.environ.get("TUNER_TEST_PG_DSN", "host=127.0.0.1 port=5432 user=postgres dbname=test")


class FakeClock:
    """Real UTC time plus an offset that tests can push forward."""

    def __init__(self) -> None:
        self.offset = timedelta(0)

    def __call__(self) -> datetime:
        return datetime.now(UTC) + self.offset

    def advance(self, seconds: float) -> None:
        self.offset += timedelta(seconds=seconds)


def _pg_params() -> dict[str, str]:
    return dict(part.split("=", 1) for part in PG_DSN.split())


@contextmanager
def new_pg_database() -> Iterator[str]:
    """Create a uniquely named, empty PostgreSQL database; yield its URL; drop it after."""
    import psycopg

    try:
        admin = psycopg.connect(PG_DSN, autocommit=True, connect_timeout=5)
    except psycopg.OperationalError as e:
        if os.environ.get("CI"):
            pytest.fail(f"PostgreSQL unreachable at {PG_DSN!r}: {e}")
        pytest.skip(f"PostgreSQL unreachable at {PG_DSN!r}: {e}")
    name = f"jobs_test_{uuid.uuid4().hex[:12]}"
    admin.execute(f'CREATE DATABASE "{name}"')
    p = _pg_params()
    auth = p.get("user", "postgres") + (f":{p['password']}" if "password" in p else "")
    url = f"postgresql+psycopg://{auth}@{p.get('host', '127.0.0.1')}:{p.get('port', '5432')}/{name}"
    try:
        yield url
    finally:
        admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.close()


@pytest.fixture(scope="session")
def pg_url() -> Iterator[str]:
    """URL of a PostgreSQL database of this test session, migrated (dropped afterwards)."""
    with new_pg_database() as url:
        open_store(url).close()
        yield url


def _empty_pg(url: str) -> None:
    s = SqlJobStore(url)
    try:
        with s.engine.begin() as conn:
            conn.exec_driver_sql("TRUNCATE jobs, campaigns, campaign_runs, campaign_rounds RESTART IDENTITY")
    finally:
        s.close()


BACKENDS = [
    "sqlite",
    pytest.param("postgres", marks=pytest.mark.postgres),
]


def backend_url(kind: str, request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A migrated, empty job database of backend `kind` (sqlite, postgres or memory)."""
    if kind == "memory":
        return "sqlite://"
    if kind == "sqlite":
        url = f"sqlite:///{tmp_path / 'jobs.db'}"
        open_store(url).close()
        return url
    url = str(request.getfixturevalue("pg_url"))
    _empty_pg(url)
    return url


@pytest.fixture(params=BACKENDS)
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A migrated, empty job database that processes can share: SQLite file or PostgreSQL."""
    return backend_url(request.param, request, tmp_path)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def store(db_url: str, clock: FakeClock) -> Iterator[SqlJobStore]:
    s = open_store(db_url, clock=clock)
    assert isinstance(s, SqlJobStore)
    yield s
    s.close()


def sqlite_at_revision(path: Path, revision: str, *statements: str) -> str:
    """A SQLite database migrated up to Alembic `revision` only, then `statements` run on it
    (rows as an older release wrote them); returns its URL, for `open_store` to migrate on."""
    import sqlalchemy as sa
    from alembic import command
    from alembic.config import Config

    url = f"sqlite:///{path}"
    engine = sa.create_engine(url)
    cfg = Config()
    cfg.set_main_option("script_location", "jobs:migrations")
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, revision)
        for sql in statements:
            conn.exec_driver_sql(sql)
    engine.dispose()
    return url


def wait_for(
    predicate: Callable[[], Any], timeout: float = 10.0, interval: float = 0.05, what: str = ""
) -> Any:
    """Poll `predicate` until it returns something truthy; fail after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what or predicate}")
        time.sleep(interval)


def wait_state(store: SqlJobStore, job_id: str, *states: JobState, timeout: float = 10.0) -> Job:
    def check() -> Job | None:
        job = store.get(job_id)
        return job if job.state in states else None

    return wait_for(check, timeout, what=f"job {job_id} in {[str(s) for s in states]}")


class WorkerProcs:
    """Worker processes started with ``python -m jobs.cli worker`` (output in log files)."""

    def __init__(self, url: str, log_dir: Path) -> None:
        self.url = url
        self.log_dir = log_dir
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(
        self, *args: str, runner: str = "tests.jobs.runners:record_runner"
    ) -> subprocess.Popen[bytes]:
        log = open(self.log_dir / f"worker-{len(self.procs)}.log", "wb")  # noqa: SIM115
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        env.pop("TUNER_DATABASE_URL", None)
        cmd = [sys.executable, "-m", "jobs.cli", "worker", "--database-url", self.url]
        cmd += ["--runner", runner, *args]
        p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        log.close()
        self.procs.append(p)
        return p

    def logs(self) -> str:
        return "\n".join(
            f"--- {f.name}\n{f.read_text(errors='replace')[-3000:]}"
            for f in sorted(self.log_dir.glob("worker-*.log"))
        )

    def stop_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            p.wait()


@pytest.fixture
def worker_procs(db_url: str, tmp_path: Path) -> Iterator[WorkerProcs]:
    procs = WorkerProcs(db_url, tmp_path)
    yield procs
    procs.stop_all()


@pytest.fixture(autouse=True)
def _print_worker_logs_on_failure(request: pytest.FixtureRequest) -> Iterator[None]:
    yield
    rep = getattr(request.node, "rep_call", None)
    procs = request.node.funcargs.get("worker_procs") if hasattr(request.node, "funcargs") else None
    if rep is not None and rep.failed and procs is not None:
        print(procs.logs())


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Any:
    rep = yield
    if rep.when == "call":
        item.rep_call = rep  # type: ignore[attr-defined]
    return rep
