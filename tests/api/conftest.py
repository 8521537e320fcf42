"""Fixtures of the API tests: the real app on a real SQLite job store in tmp_path."""

from __future__ import annotations

import socket
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from api import create_app
from api.settings import Settings
from jobs.connect import open_store
from jobs.store import Job, JobStore

with warnings.catch_warnings():  # starlette's TestClient prefers httpx2; httpx works
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = REPO / "examples"

PAPER_EXPERIMENT_GAINS = {
    "k1": 240.0, "k2": 150.0, "k3": 60.0, "c1": 40.0, "c2": 80.0,
    "tau2": 0.0, "tau3": 0.0, "tau4": 0.0, "b": 500.0,
}  # fmt: skip


def make_settings(**overrides: Any) -> Settings:
    """Settings independent of the environment the tests run in."""
    base: dict[str, Any] = {
        "database_url": None,
        "api_keys": [],
        "max_request_bytes": 1_048_576,
        "sse_poll_s": 0.05,
        "workers": 0,
    }
    base.update(overrides)
    return Settings(**base)


def gainset_doc(**overrides: Any) -> dict[str, Any]:
    """A gain-set document as the tuner writes it (spec section 11)."""
    doc: dict[str, Any] = {
        "schema": "gainset/v1",
        "controller": "absmc",
        "gains": dict(PAPER_EXPERIMENT_GAINS),
        "units": {"position": "m", "pressure": "MPa", "flow": "m^3/s"},
        "certificate": {
            "q_minors": [96240.0, 1.4e7, 1.3e9],
            "q_min_eig": 0.42,
            "admissible": True,
        },
        "metrics": {
            "paper-30m": {
                "rmse_deg": 0.025, "rmse_pct": 0.026, "max_deg": 95.01, "final_err_deg": 0.001,
                "max_abs_err_deg": 0.06, "t_in_place_s": 5.6, "time_err_pct": 0.5,
                "u_tv": 0.001, "sat_frac": 0.0, "diverged": False,
            }
        },
        "provenance": {"scenarios": ["paper-30m"], "seed": 0, "software": {"barrel-tuner": "0.1.0"}},
    }  # fmt: skip
    doc.update(overrides)
    return doc


@pytest.fixture
def store(tmp_path: Path) -> Iterator[JobStore]:
    s = open_store(f"sqlite:///{tmp_path / 'jobs.db'}")
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def settings() -> Settings:
    return make_settings()


@pytest.fixture
def client(store: JobStore, settings: Settings) -> Iterator[TestClient]:
    app = create_app(settings, store=store)
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def seed_job(store: JobStore, spec: dict[str, Any] | None = None) -> Job:
    """A queued job put straight into the store (for tests not about submission)."""
    job, _ = store.submit(spec or {"seeded": True})
    return job


def run_to_success(store: JobStore, job: Job, result: dict[str, Any] | None = None) -> Job:
    """Act as a worker: claim `job` (the oldest queued), report progress, complete it."""
    claimed = store.claim("test-worker", 30.0)
    assert claimed is not None and claimed.id == job.id
    assert claimed.lease_token is not None
    store.heartbeat(
        claimed.id, claimed.lease_token, 30.0, {"simulations": 10, "best_objective": 0.03}
    )
    assert store.complete(claimed.id, claimed.lease_token, result or gainset_doc())
    return store.get(job.id)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class LiveServer:
    """The app under uvicorn in a background thread on a free loopback port."""

    def __init__(self, app: Any) -> None:
        import uvicorn

        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(
            uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning")
        )
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *_: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=20)


@pytest.fixture
def live(store: JobStore, settings: Settings) -> Iterator[LiveServer]:
    with LiveServer(create_app(settings, store=store)) as server:
        yield server
