"""End to end: `tuner serve` as a subprocess on a free loopback port (SQLite in tmp_path, one
embedded worker), driven over real HTTP: submit, follow the SSE stream to `done`, fetch the gain
set and its plot; SIGTERM drains and exits 0. Also `tuner demo`."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from api.client import parse_sse
from jobs.connect import open_store
from tests.api.conftest import EXAMPLES, free_port

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

SMALL_JOB = {
    "name": "e2e",
    "scenarios": ["paper-ideal"],
    "budget": {"max_simulations": 40, "max_wall_s": 60},
}
LONG_JOB = {"name": "e2e-long", "scenarios": ["paper-30m"], "budget": {"max_wall_s": 3000}}


def tuner_command() -> list[str]:
    script = Path(sys.executable).with_name("tuner")
    if script.exists():
        return [str(script)]
    found = shutil.which("tuner")
    return [found] if found else [sys.executable, "-m", "tuner.cli"]


KEEP = {"TUNER_CACHE_DIR", "TUNER_NO_COMPILE", "TUNER_MARCH"}  # the session's compiled models (tests/conftest.py)


def clean_env(tmp_path: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("TUNER_") or k in KEEP}
    env["XDG_DATA_HOME"] = str(tmp_path / "xdg")  # never the user's default database
    env["MPLCONFIGDIR"] = str(tmp_path / "mpl")
    return env


class Served:
    """`tuner serve` on a free loopback port with SQLite in `tmp_path`: `url`, `http` (an httpx
    client), `logs()`; `env` adds settings to the server's clean environment."""

    def __init__(
        self, tmp_path: Path, workers: int = 1, env: dict[str, str] | None = None,
        log_level: str = "info",
    ) -> None:  # fmt: skip
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.db_url = f"sqlite:///{tmp_path / 'e2e.db'}"
        self.log = (tmp_path / "serve.log").open("wb")
        cmd = tuner_command() + [
            "serve", "--host", "127.0.0.1", "--port", str(self.port), "--workers", str(workers),
            "--database-url", self.db_url, "--log-level", log_level,
        ]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, env=clean_env(tmp_path) | (env or {}), stdout=self.log, stderr=self.log
        )
        self.http = httpx.Client(base_url=self.url, timeout=30.0)
        self.log_path = tmp_path / "serve.log"

    def wait_ready(self, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.logs()
            try:
                if self.http.get("/readyz").status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise AssertionError(f"server not ready\n{self.logs()}")

    def logs(self) -> str:
        self.log.flush()
        return self.log_path.read_text(errors="replace")[-5000:]

    def terminate(self, timeout: float = 90.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"serve did not stop on SIGTERM\n{self.logs()}") from None

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.http.close()
        self.log.close()


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    s = Served(tmp_path)
    try:
        s.wait_ready()
        yield s
    finally:
        s.close()


def test_serve_submit_follow_result(served: Served, tmp_path: Path):
    r = served.http.post("/v1/jobs", json=SMALL_JOB, headers={"Idempotency-Key": "e2e-1"})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    assert r.headers["location"] == f"/v1/jobs/{job_id}"

    events = []
    with served.http.stream(
        "GET", f"/v1/jobs/{job_id}/events", timeout=httpx.Timeout(30.0, read=120.0)
    ) as stream:
        assert stream.status_code == 200
        for event in parse_sse(stream.iter_lines()):
            events.append(event)
            if event.event == "done":
                break
    assert events and events[-1].event == "done", served.logs()
    final = events[-1].data
    assert final["state"] == "succeeded", (final, served.logs())
    progress = [e.data for e in events if e.event == "progress"]
    assert any(p["state"] == "running" for p in progress)
    assert max(p["progress"]["simulations"] for p in progress) > 0

    gainset = served.http.get(f"/v1/jobs/{job_id}/result").json()
    assert gainset["schema"] == "gainset/v1"
    assert gainset["controller"] == "absmc"
    assert set(gainset["gains"]) >= {"k1", "k2", "k3", "c1", "c2", "tau2", "tau3", "tau4", "b"}
    assert "paper-ideal" in gainset["metrics"]
    assert {"q_minors", "q_min_eig", "admissible"} <= set(gainset["certificate"])

    png = served.http.get(f"/v1/jobs/{job_id}/plot.png")
    assert png.status_code == 200 and png.content.startswith(b"\x89PNG")

    # `tuner simulate` on the fetched gain set reproduces its metrics
    path = tmp_path / "gainset.json"
    path.write_text(json.dumps(gainset))
    check = subprocess.run(
        tuner_command() + ["simulate", "--scenario", "paper-ideal", "--gains", str(path), "--json"],
        env=clean_env(tmp_path), capture_output=True, text=True, timeout=600,
    )
    assert check.returncode == 0, check.stderr
    assert json.loads(check.stdout)["metrics"] == pytest.approx(gainset["metrics"]["paper-ideal"], rel=1e-12)
    # replaying the submission returns the same job
    replay = served.http.post("/v1/jobs", json=SMALL_JOB, headers={"Idempotency-Key": "e2e-1"})
    assert replay.status_code == 200 and replay.json()["id"] == job_id
    metrics = served.http.get("/metrics").text
    assert 'tuner_jobs{state="succeeded"} 1.0' in metrics

    assert served.terminate() == 0, served.logs()


def test_sigterm_drains_the_workers(served: Served):
    job_id = served.http.post("/v1/jobs", json=LONG_JOB).json()["id"]
    deadline = time.monotonic() + 120
    while served.http.get(f"/v1/jobs/{job_id}").json()["state"] != "running":
        assert time.monotonic() < deadline, served.logs()
        time.sleep(0.2)
    started = time.monotonic()
    assert served.terminate() == 0, served.logs()
    assert time.monotonic() - started < 60
    store = open_store(served.db_url)
    try:
        job = store.get(job_id)
    finally:
        store.close()
    # the worker stopped the running job and gave it back to the queue for the next start
    assert job.state.value == "queued", (job, served.logs())
    assert job.lease_owner is None


def test_demo(tmp_path: Path):
    spec = EXAMPLES / "quick.yaml"
    assert spec.exists(), "examples/quick.yaml is the demo's job"
    proc = subprocess.run(
        tuner_command() + ["demo"],
        cwd=EXAMPLES.parent,
        env=clean_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=850,
    )
    assert proc.returncode == 0, proc.stderr[-5000:]
    gainset = json.loads(proc.stdout[proc.stdout.index("{\n") :])
    assert gainset["schema"] == "gainset/v1"
    assert "demo: server stopped (exit 0)" in proc.stderr
    assert "running" in proc.stdout  # the progress lines
