"""The worker: leases jobs from a `JobStore` and runs them with a runner.

A runner is ``runner(spec, ctx) -> result`` where `ctx` implements `tuner.service.JobContext`.
Jobs of one queue have kinds (`Job.kind`): a tuning job goes to `runner` (default
`tuner.service:run_job`), a calibration job to ``runners["calibration"]`` (default
`jobs.calibration:run_calibration_job`) and a campaign round to ``runners["campaign-round"]``
(default `jobs.campaign:run_round_job`); both find the job's inputs (recorded runs) in
``ctx.inputs``. A job of a kind with no runner fails, naming the kind.
The runner runs in its own thread while the calling thread supervises it:

- every `heartbeat_s` it renews the lease and pushes the latest ``ctx.progress(...)``;
- a lost lease, a cancel request or a drain makes ``ctx.should_stop()`` true; the runner should
  then raise `tuner.service.JobStopped`. A runner that does not stop within `cancel_grace_s`
  (cancel) or `drain_grace_s` (drain) is abandoned: the job is marked cancelled / requeued anyway
  and whatever the runner returns later is discarded (every write is fenced by the lease token);
- the outcome is written fenced by the lease token: result -> succeeded; JobStopped -> cancelled
  (cancel requested) or requeued (drain); an exception with ``retry_job = True`` (the Dask
  scheduler lost mid-job, `tuner.executor.ExecutorLost`) -> requeued, so another attempt runs
  it (one that cannot reach the scheduler at its start fails, naming the address); any other
  exception -> failed with its message.

With ``dask_address`` the runner gets it as ``ctx.dask_address`` and runs the job's simulations
on that Dask cluster (the supervisor's heartbeats go on in this thread meanwhile).

So a cancel shows in the store within ``heartbeat_s + cancel_grace_s`` (3 s by default), and
progress in the store is at most ``heartbeat_s`` (+ a write) old.

`Worker.run_forever` turns SIGTERM/SIGINT into a drain (stop claiming, stop the running job,
requeue it unless it finishes first); a second signal requeues at once. `run_workers` runs N
such worker processes (the ``worker`` CLI command).
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from types import FrameType
from typing import TYPE_CHECKING, Any
from uuid import uuid4

from jobs.errors import StoreUnavailable
from jobs.store import (
    CALIBRATION_KIND,
    CAMPAIGN_ROUND_KIND,
    DEFAULT_KIND,
    Job,
    JobStore,
    study_name,
)
from models.errors import InvalidInput

if TYPE_CHECKING:
    from tuner.service import JobContext

log = logging.getLogger(__name__)

Runner = Callable[[dict[str, Any], "JobContext"], dict[str, Any]]
DEFAULT_RUNNER = "tuner.service:run_job"
CALIBRATION_RUNNER = "jobs.calibration:run_calibration_job"
CAMPAIGN_ROUND_RUNNER = "jobs.campaign:run_round_job"
_TICK_S = 0.05  # how often the supervisor looks at its flags


def load_runner(path: str) -> Runner:
    """Import ``package.module:function`` (or ``package.module.function``)."""
    module_name, sep, attr = path.partition(":")
    if not sep:
        module_name, _, attr = path.rpartition(".")
    if not module_name or not attr:
        raise InvalidInput("runner", f"{path!r} is not 'module:function'")
    try:
        fn = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as e:
        raise InvalidInput("runner", f"cannot import {path!r}: {e}") from None
    if not callable(fn):
        raise InvalidInput("runner", f"{path!r} is not callable")
    return fn


def _is_job_stopped(exc: BaseException) -> bool:
    from tuner.service import JobStopped  # lazy: the tuner may be heavy to import

    return isinstance(exc, JobStopped)


def jsonable(obj: Any, *, strict: bool = False) -> Any:
    """A JSON-ready copy: NaN/inf -> None, numpy scalars and arrays -> Python, tuples -> lists.

    Anything else that JSON cannot hold raises TypeError if `strict`, else becomes ``str(obj)``.
    """
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): jsonable(v, strict=strict) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v, strict=strict) for v in obj]
    if hasattr(obj, "tolist") and callable(obj.tolist):  # numpy scalars and arrays
        return jsonable(obj.tolist(), strict=strict)
    if strict:
        raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")
    return str(obj)


class RunContext:
    """The `tuner.service.JobContext` handed to a runner (plus job_id, attempt, worker_id)."""

    def __init__(
        self,
        job: Job,
        worker_id: str,
        optuna_storage: str | None,
        dask_address: str | None = None,
        inputs: dict[str, Any] | None = None,
    ) -> None:
        self.kind = job.kind
        self.inputs: dict[str, Any] = inputs or {}
        """The job's inputs (`JobStore.inputs`: a calibration's CSV texts by run name)."""
        self.optuna_storage = optuna_storage
        self.dask_address = dask_address
        self.study_name = study_name(job.id)
        self.job_id = job.id
        self.attempt = job.attempts
        self.worker_id = worker_id
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._progress: dict[str, Any] | None = None

    def progress(self, simulations: int, best_objective: float | None, **extra: Any) -> None:
        """Record the latest progress; the supervisor stores it with the next heartbeat."""
        doc = jsonable({"simulations": simulations, "best_objective": best_objective, **extra})
        with self._lock:
            self._progress = doc

    def should_stop(self) -> bool:
        """True once the job is cancelled, the worker drains, or the lease was lost."""
        return self._stop.is_set()

    def _request_stop(self) -> None:
        self._stop.set()

    def _take_progress(self) -> dict[str, Any] | None:
        with self._lock:
            doc, self._progress = self._progress, None
        return doc

    def _put_back(self, doc: dict[str, Any] | None) -> None:
        with self._lock:
            if self._progress is None:
                self._progress = doc


@dataclass
class _Outcome:
    result: Any = None
    error: BaseException | None = None


class Worker:
    """Claims and runs jobs one at a time. See the module docstring for the protocol."""

    def __init__(
        self,
        store: JobStore,
        runner: Runner | None = None,
        *,
        worker_id: str | None = None,
        lease_s: float = 30.0,
        heartbeat_s: float = 1.0,
        poll_s: float = 0.5,
        optuna_storage: str | None = None,  # default: the store's database
        cancel_grace_s: float = 2.0,
        drain_grace_s: float = 5.0,
        dask_address: str | None = None,
        runners: Mapping[str, Runner | str] | None = None,
    ) -> None:
        for name, value in (("lease_s", lease_s), ("heartbeat_s", heartbeat_s), ("poll_s", poll_s)):
            if not (math.isfinite(value) and value > 0):
                raise InvalidInput(name, "must be a positive number of seconds")
        if heartbeat_s >= lease_s:
            raise InvalidInput("heartbeat_s", f"must be shorter than the lease ({lease_s} s)")
        self.store = store
        self.runner: Runner = runner if runner is not None else load_runner(DEFAULT_RUNNER)
        self._runners: dict[str, Runner | str] = {
            CALIBRATION_KIND: CALIBRATION_RUNNER, CAMPAIGN_ROUND_KIND: CAMPAIGN_ROUND_RUNNER
        }
        self._runners.update(runners or {})
        self.worker_id = worker_id or f"{socket.gethostname()}:{os.getpid()}:{uuid4().hex[:6]}"
        self.lease_s = float(lease_s)
        self.heartbeat_s = float(heartbeat_s)
        self.poll_s = float(poll_s)
        if optuna_storage is None:  # the store's own database, if it tells us its URL
            optuna_storage = getattr(store, "optuna_storage_url", getattr(store, "url", None))
        self.optuna_storage = optuna_storage
        self.dask_address = dask_address
        self.cancel_grace_s = cancel_grace_s
        self.drain_grace_s = drain_grace_s
        self._stopping = threading.Event()
        self._draining = threading.Event()
        self._signals = 0  # written by signal handlers: plain attribute writes only, no locks

    # -- control ------------------------------------------------------------------------------

    def stop(self, drain: bool = True) -> None:
        """Stop claiming. drain=True: also stop the running job and requeue it (unless it
        finishes first); drain=False: let the running job finish normally."""
        self._stopping.set()
        if drain:
            self._draining.set()

    @property
    def stopping(self) -> bool:
        return self._stopping.is_set() or self._signals > 0

    def _is_draining(self) -> bool:
        return self._draining.is_set() or self._signals > 0

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self._signals += 1

    # -- loops --------------------------------------------------------------------------------

    def run_forever(
        self, *, handle_signals: Sequence[signal.Signals] = (signal.SIGTERM, signal.SIGINT)
    ) -> None:
        """Claim and run jobs until `stop()` or a signal in `handle_signals` (main thread only)."""
        with self._signal_handlers(handle_signals):
            backoff = self.poll_s
            while not self.stopping:
                try:
                    ran = self.run_once()
                    backoff = self.poll_s
                except StoreUnavailable as e:
                    log.warning("worker %s: %s; retrying in %.1f s", self.worker_id, e, backoff)
                    ran = False
                    backoff = min(backoff * 2, 30.0)
                except Exception:
                    log.exception("worker %s: unexpected error", self.worker_id)
                    ran = False
                    backoff = min(backoff * 2, 30.0)
                if not ran:
                    self._sleep(backoff)
        log.info("worker %s stopped", self.worker_id)

    def run_once(self) -> bool:
        """Claim one job and run it to its end; False if there was none (or we are stopping)."""
        if self.stopping:
            return False
        job = self.store.claim(self.worker_id, self.lease_s)
        if job is None:
            return False
        log.info("worker %s: job %s attempt %d", self.worker_id, job.id, job.attempts)
        if self._is_draining():
            self._write("requeue", self.store.requeue, job.id, _token(job))
            return True
        self._supervise(job)
        return True

    def _sleep(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while not self.stopping and (left := deadline - time.monotonic()) > 0:
            self._stopping.wait(min(left, _TICK_S * 2))

    @contextlib.contextmanager
    def _signal_handlers(self, signals: Sequence[signal.Signals]) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        old = {s: signal.signal(s, self._on_signal) for s in signals}
        try:
            yield
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    # -- one job --------------------------------------------------------------------------------

    def runner_for(self, kind: str) -> Runner | None:
        """The runner of jobs of `kind` (imported on first use), or None if there is none."""
        if kind == DEFAULT_KIND:
            return self.runner
        found = self._runners.get(kind)
        if isinstance(found, str):
            found = self._runners[kind] = load_runner(found)
        return found

    def _supervise(self, job: Job) -> None:
        token = _token(job)
        runner = self.runner_for(job.kind)
        if runner is None:
            log.error("job %s: no runner for jobs of kind %r", job.id, job.kind)
            self._write(
                "fail", self.store.fail, job.id, token, f"no runner for jobs of kind {job.kind!r}"
            )
            return
        inputs = self.store.inputs(job.id) if job.kind != DEFAULT_KIND else None
        ctx = RunContext(job, self.worker_id, self.optuna_storage, self.dask_address, inputs)
        outcome = _Outcome()
        done = threading.Event()

        def target() -> None:
            try:
                outcome.result = runner(dict(job.spec), ctx)
            except BaseException as e:  # noqa: BLE001 - reported as the job's outcome
                outcome.error = e
            finally:
                done.set()

        thread = threading.Thread(target=target, name=f"job-{job.id[:8]}", daemon=True)
        thread.start()

        reason: str | None = None  # why we asked the runner to stop: cancel, drain, lost
        deadline: float | None = None  # when to stop waiting for the runner
        last_ok = now = time.monotonic()
        next_beat = now + self.heartbeat_s
        while not done.wait(_TICK_S):
            now = time.monotonic()
            if reason is None and self._is_draining():
                reason, deadline = "drain", now + self.drain_grace_s
                ctx._request_stop()
            if self._signals > 1 and deadline is not None:
                deadline = min(deadline, now)  # a second signal: don't wait for the runner
            if now >= next_beat:
                next_beat = now + self.heartbeat_s
                ok, cancel = self._beat(job, token, ctx)
                if ok is None and now - last_ok < self.lease_s:
                    pass  # the store is unreachable; retry at the next beat
                elif not ok:
                    reason = "lost"
                    ctx._request_stop()
                    break
                else:
                    last_ok = now
                    if cancel and reason != "cancel":
                        until = now + self.cancel_grace_s
                        reason, deadline = "cancel", min(deadline or until, until)
                        ctx._request_stop()
            if deadline is not None and now >= deadline:
                break

        if reason == "lost":
            log.warning("job %s: lease lost; the runner's outcome is discarded", job.id)
        elif not done.is_set():
            assert reason in ("cancel", "drain")
            log.warning("job %s: runner did not stop within its grace period (%s)", job.id, reason)
            self._finish_stopped(job, token, reason)
        else:
            self._finish(job, token, ctx, reason, outcome)
        if not done.is_set():
            self._wait_abandoned(job, done)

    def _beat(self, job: Job, token: str, ctx: RunContext) -> tuple[bool | None, bool]:
        """One heartbeat: (lease_ok or None if the store failed, cancel_requested)."""
        progress = ctx._take_progress()
        try:
            hb = self.store.heartbeat(job.id, token, self.lease_s, progress)
        except StoreUnavailable as e:
            log.warning("job %s: heartbeat failed: %s", job.id, e)
            ctx._put_back(progress)
            return None, False
        except InvalidInput as e:  # progress the store refused; drop it, keep the lease
            log.warning("job %s: progress dropped: %s", job.id, e)
            return self._beat(job, token, ctx)
        return hb.lease_ok, hb.cancel_requested

    def _finish_stopped(self, job: Job, token: str, reason: str) -> None:
        if reason == "cancel":
            self._write("mark_cancelled", self.store.mark_cancelled, job.id, token)
        else:
            self._write("requeue", self.store.requeue, job.id, token)

    def _finish(
        self, job: Job, token: str, ctx: RunContext, reason: str | None, outcome: _Outcome
    ) -> None:
        err = outcome.error
        if err is None:
            try:
                result = jsonable(outcome.result, strict=True)
                if not isinstance(result, dict):
                    raise TypeError(
                        f"the runner returned {type(outcome.result).__name__}, not a dict"
                    )
            except TypeError as e:
                self._write("fail", self.store.fail, job.id, token, f"invalid result: {e}")
                return
            if ctx._progress is not None:
                ok, _ = self._beat(job, token, ctx)  # the final progress
                if ok is False:
                    log.warning("job %s: lease lost before the result was written", job.id)
                    return
            self._write("complete", self.store.complete, job.id, token, result)
        elif _is_job_stopped(err) and reason in ("cancel", "drain"):
            self._finish_stopped(job, token, reason)
        elif reason == "cancel":
            log.info("job %s: runner raised %r while cancelling", job.id, err)
            self._write("mark_cancelled", self.store.mark_cancelled, job.id, token)
        elif getattr(err, "retry_job", False):
            log.warning("job %s: attempt %d failed (%s); requeued", job.id, job.attempts, err)
            self._write("requeue", self.store.requeue, job.id, token)
        else:
            if not _is_job_stopped(err):
                log.error("job %s failed", job.id, exc_info=err)
            message = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
            self._write("fail", self.store.fail, job.id, token, message)

    def _write(self, what: str, fn: Callable[..., bool], job_id: str, *args: Any) -> bool:
        """A fenced terminal write, retried while the store is unreachable (up to half a lease;
        after that the lease expires and the job is rescued, so it is not lost)."""
        delay, deadline = 0.1, time.monotonic() + self.lease_s / 2
        while True:
            try:
                ok = fn(job_id, *args)
            except StoreUnavailable as e:
                if time.monotonic() + delay > deadline:
                    log.error("job %s: %s failed, leaving it to lease expiry: %s", job_id, what, e)
                    return False
                time.sleep(delay)
                delay = min(delay * 2, 2.0)
                continue
            if ok:
                log.info("job %s: %s", job_id, what)
            else:
                log.warning("job %s: %s refused: the lease was lost", job_id, what)
            return ok

    def _wait_abandoned(self, job: Job, done: threading.Event) -> None:
        """Wait for a runner we no longer hold a lease for (unless the worker is stopping)."""
        while not done.wait(_TICK_S * 2):
            if self.stopping:
                log.warning("job %s: leaving its runner thread behind", job.id)
                return


def _token(job: Job) -> str:
    assert job.lease_token is not None, "a claimed job has a lease token"
    return job.lease_token


# -- processes ------------------------------------------------------------------------------------


def prepare_optuna_storage(url: str | None, *, attempts: int = 5) -> None:
    """Create Optuna's tables before several processes race to (if Optuna is installed)."""
    if not url or url in ("sqlite://", "sqlite:///:memory:"):
        return
    try:
        import optuna
    except ImportError:
        return
    for i in range(attempts):
        try:
            storage = optuna.storages.RDBStorage(url)
            storage.engine.dispose()
            return
        except Exception as e:  # concurrent creation by another process: retry
            if i == attempts - 1:
                raise
            log.info("preparing Optuna's storage failed (%s); retrying", e)
            time.sleep(0.2 * (i + 1))


@dataclass(frozen=True)
class WorkerOptions:
    """What `run_workers` and the CLI pass to each worker process."""

    database_url: str
    runner: str = DEFAULT_RUNNER
    lease_s: float = 30.0
    heartbeat_s: float = 1.0
    poll_s: float = 0.5
    once: bool = False
    dask_address: str | None = None
    calibration_runner: str = CALIBRATION_RUNNER

    def child_argv(self) -> list[str]:
        argv = [sys.executable, "-m", "jobs.cli", "worker", "--child", "--runner", self.runner]
        argv += ["--calibration-runner", self.calibration_runner]
        argv += [
            "--lease-seconds",
            repr(self.lease_s),
            "--heartbeat-seconds",
            repr(self.heartbeat_s),
        ]
        argv += ["--poll-seconds", repr(self.poll_s)]
        if self.dask_address:
            argv += ["--dask", self.dask_address]
        return argv + (["--once"] if self.once else [])


def run_worker_process(
    opts: WorkerOptions,
    *,
    handle_signals: Sequence[signal.Signals] = (signal.SIGTERM, signal.SIGINT),
    watch_parent: bool = False,
) -> int:
    """Run one worker in this process until drained (or one job, with ``once``); exit code.
    With `watch_parent`, also drain when the parent process goes away."""
    from jobs.connect import open_store

    parent = os.getppid()
    store = open_store(opts.database_url)
    try:
        worker = Worker(
            store,
            load_runner(opts.runner),
            lease_s=opts.lease_s,
            heartbeat_s=opts.heartbeat_s,
            poll_s=opts.poll_s,
            dask_address=opts.dask_address,
            runners={CALIBRATION_KIND: opts.calibration_runner},
        )
        if watch_parent:

            def watch() -> None:
                while not worker.stopping:
                    if os.getppid() != parent:
                        log.warning("worker %s: parent process gone; draining", worker.worker_id)
                        worker.stop(drain=True)
                    time.sleep(0.5)

            threading.Thread(target=watch, name="parent-watch", daemon=True).start()
        if opts.once:
            with worker._signal_handlers(handle_signals):
                worker.run_once()
        else:
            worker.run_forever(handle_signals=handle_signals)
    finally:
        store.close()
    return 0


def run_workers(opts: WorkerOptions, concurrency: int) -> int:
    """Run `concurrency` worker processes (1: in this process). SIGTERM/SIGINT drain them all;
    a second signal makes them requeue at once. A process that dies is restarted (unless
    ``once`` or draining). Returns 0 when every process ended cleanly."""
    if concurrency <= 1:
        return run_worker_process(opts)
    signals = 0

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        nonlocal signals
        signals += 1

    env = {**os.environ, "TUNER_DATABASE_URL": opts.database_url}  # not on the command line
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    slots: list[subprocess.Popen[bytes] | None] = [None] * concurrency
    restart_at: list[float | None] = [None] * concurrency
    forwarded = status = 0
    try:
        slots = [subprocess.Popen(opts.child_argv(), env=env) for _ in range(concurrency)]
        while True:
            if signals > forwarded:
                forwarded = signals
                for p in slots:
                    if p is not None and p.poll() is None:
                        p.send_signal(signal.SIGTERM)
            now = time.monotonic()
            for i, p in enumerate(slots):
                if p is not None:
                    code = p.poll()
                    if code is None:
                        continue
                    slots[i] = None
                    if code != 0 and not signals and not opts.once:
                        log.error("worker process %d exited with %s; restarting", p.pid, code)
                        restart_at[i] = now + 1.0
                    elif code != 0:
                        status = 1
                else:
                    when = restart_at[i]
                    if when is not None and not signals and now >= when:
                        restart_at[i] = None
                        slots[i] = subprocess.Popen(opts.child_argv(), env=env)
            idle = all(p is None for p in slots)
            if idle and (signals or all(r is None for r in restart_at)):
                return status
            time.sleep(0.1)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        for p in slots:
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait()
