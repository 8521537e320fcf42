"""`tuner serve`: uvicorn running the app, plus N job-worker processes on the same database.

Startup: resolve the database URL once (flag > `TUNER_DATABASE_URL` > the SQLite default), run
the migrations, start the workers (`python -m api._worker`, restarted if one dies), serve.
Shutdown (Ctrl-C or SIGTERM): uvicorn stops accepting and finishes open requests, then every
worker is sent SIGTERM and drains (stops claiming, stops its running job and requeues it unless
it finishes first, see `jobs.worker`); a worker still running after `TUNER_DRAIN_TIMEOUT_S` is
killed (its job's lease expires and another worker retries it). A second Ctrl-C skips the wait.
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from types import FrameType

import uvicorn

from api.app import create_app
from api.settings import Settings

log = logging.getLogger("api.server")


class WorkerPool:
    """Embedded worker processes, supervised: a worker that exits while serving is restarted."""

    def __init__(self, count: int, database_url: str, log_level: str) -> None:
        self.count = count
        self.env = {**os.environ, "TUNER_DATABASE_URL": database_url, "TUNER_LOG_LEVEL": log_level}
        self.log_level = log_level
        self.procs: list[subprocess.Popen[bytes]] = []
        self._stopping = threading.Event()
        self._force = threading.Event()
        self._lock = threading.Lock()
        self._monitor: threading.Thread | None = None

    def _spawn(self) -> subprocess.Popen[bytes]:
        # same process group: a terminal's Ctrl-C reaches the workers too, but they ignore
        # SIGINT and drain on the SIGTERM `stop` sends, one orderly shutdown path
        return subprocess.Popen([sys.executable, "-m", "api._worker"], env=self.env)

    def start(self) -> None:
        with self._lock:
            self.procs = [self._spawn() for _ in range(self.count)]
        if self.count:
            log.info("started %d job worker(s): pids %s", self.count, [p.pid for p in self.procs])
            self._monitor = threading.Thread(target=self._supervise, name="workers", daemon=True)
            self._monitor.start()

    def _supervise(self) -> None:
        while not self._stopping.wait(1.0):
            with self._lock:
                for i, proc in enumerate(self.procs):
                    code = proc.poll()
                    if code is not None and not self._stopping.is_set():
                        log.warning("job worker pid %d exited (%s); restarting", proc.pid, code)
                        self.procs[i] = self._spawn()

    def force(self) -> None:
        self._force.set()

    def stop(self, timeout: float) -> None:
        self._stopping.set()
        if self._monitor is not None:
            self._monitor.join(timeout=5.0)
        with self._lock:
            procs = list(self.procs)
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        if procs:
            log.info("draining %d job worker(s) (up to %.0f s)", len(procs), timeout)
        deadline = time.monotonic() + timeout
        for proc in procs:
            while proc.poll() is None and time.monotonic() < deadline and not self._force.is_set():
                time.sleep(0.1)
            if proc.poll() is None:
                log.warning("job worker pid %d did not drain in time; killing it", proc.pid)
                proc.kill()
            proc.wait()


def resolve_database_url(flag: str | None, settings: Settings) -> str:
    from jobs.settings import JobSettings, normalize_url

    if flag:
        return normalize_url(flag)
    if settings.database_url:
        return normalize_url(settings.database_url)
    return JobSettings().resolved_database_url()


def serve(
    settings: Settings,
    *,
    host: str = "127.0.0.1",
    port: int = 8000,
    workers: int = 1,
    database_url: str | None = None,
    log_level: str = "info",
) -> int:
    """Run until SIGINT/SIGTERM; returns the exit code."""
    from jobs.connect import open_store

    logging.basicConfig(
        level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    if workers:
        from pydantic import ValidationError

        from api._worker import WorkerProcessSettings

        try:  # checked here, once: a worker refusing it would be restarted over and over
            WorkerProcessSettings()
        except ValidationError as exc:
            err = exc.errors()[0]
            name = "TUNER_" + "_".join(str(p) for p in err["loc"]).upper()
            print(f"tuner: error: {name}: {err['msg']} (got {err.get('input')!r})", file=sys.stderr)
            return 2
    url = resolve_database_url(database_url, settings)
    settings = settings.model_copy(update={"database_url": url})
    store = open_store(url)  # migrations run here, once, before any worker starts
    if workers:
        from jobs.worker import prepare_optuna_storage

        try:  # before several workers race to create Optuna's tables
            prepare_optuna_storage(url)
        except Exception as exc:  # the runner creates them itself if need be
            log.warning("could not prepare Optuna's tables: %s", exc)
    pool = WorkerPool(workers, url, log_level)
    signals_seen: list[int] = []

    def after_uvicorn(signum: int, frame: FrameType | None) -> None:
        # uvicorn re-raises the signal that stopped it once it is done; we are still draining.
        # A second signal while draining stops waiting for the workers.
        signals_seen.append(signum)
        if len(signals_seen) > 1:
            pool.force()

    previous = {s: signal.signal(s, after_uvicorn) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    try:
        app = create_app(settings, store=store)
        server = uvicorn.Server(
            # asyncio's loop by default, not uvloop: a saturated uvloop serves some keep-alive
            # connections over and over while others wait for seconds (at 100 connections p99
            # ~50x p50, even for a bare ASGI app burning 0.5 ms a request); asyncio's loop serves
            # them in turn (p99 ~1.2x p50) at ~25 % less peak throughput. See docs/service.md.
            uvicorn.Config(
                app,
                host=host,
                port=port,
                log_level=log_level,
                lifespan="on",
                loop=settings.http_loop,
            )  # fmt: skip
        )
        pool.start()
        # the ~120k objects of the imports (CasADi, NumPy, pydantic, FastAPI) move to the permanent
        # generation: a full collection no longer walks them (it took 50-120 ms here under load,
        # stalling every open request), and gen-1 pauses drop from ~5 ms to ~1 ms
        gc.collect()
        gc.freeze()
        try:
            server.run()
        except SystemExit as exc:  # uvicorn exits this way when it cannot bind
            code = exc.code if isinstance(exc.code, int) else 1
        if not server.started and code == 0:
            code = 1
    finally:
        try:
            pool.stop(settings.drain_timeout_s)
        finally:
            store.close()
            for s, handler in previous.items():
                signal.signal(s, handler)
    log.info("stopped")
    return code
