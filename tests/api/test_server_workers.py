"""`tuner serve`'s embedded job workers run at a lower CPU priority than the HTTP server
(`TUNER_WORKER_NICE`, default 10), so a running tuning job does not slow status requests on a
machine the two share; a bad value is refused before anything starts."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import psutil
import pytest

from tests.api.test_e2e import Served, clean_env, tuner_command

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]


def _worker_children(pid: int, count: int, timeout: float = 60.0) -> list[psutil.Process]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        kids = [
            p for p in psutil.Process(pid).children()
            if "api._worker" in " ".join(p.cmdline())
        ]  # fmt: skip
        if len(kids) == count:
            return kids
        time.sleep(0.1)
    raise AssertionError(f"no {count} worker processes under pid {pid}")


@pytest.mark.parametrize(("setting", "added"), [(None, 10), ("3", 3)])
def test_embedded_workers_run_niced(tmp_path: Path, setting: str | None, added: int) -> None:
    env = {} if setting is None else {"TUNER_WORKER_NICE": setting}
    served = Served(tmp_path, workers=2, env=env)
    try:
        served.wait_ready()
        server_nice = psutil.Process(served.proc.pid).nice()
        expected = min(19, server_nice + added)
        deadline = time.monotonic() + 30
        kids = _worker_children(served.proc.pid, 2)
        while time.monotonic() < deadline and any(p.nice() != expected for p in kids):
            time.sleep(0.1)  # a worker process sets it as it starts
        assert [p.nice() for p in kids] == [expected, expected], served.logs()
        assert served.http.get("/healthz").status_code == 200
    finally:
        assert served.terminate() == 0, served.logs()
        served.close()


@pytest.mark.parametrize(("value", "message"), [
    ("40", "TUNER_WORKER_NICE: Input should be less than or equal to 19 (got '40')"),
    ("x", "TUNER_WORKER_NICE: Input should be a valid integer"),
])  # fmt: skip
def test_a_bad_worker_nice_is_refused_before_serving(
    tmp_path: Path, value: str, message: str
) -> None:
    env = clean_env(tmp_path) | {"TUNER_WORKER_NICE": value}
    cmd = tuner_command() + [
        "serve", "--port", "0", "--database-url", f"sqlite:///{tmp_path / 'x.db'}",
    ]  # fmt: skip
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "x.db").exists()  # refused before the store was opened
