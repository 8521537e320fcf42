"""The evaluation seam: every simulation of a job (search, validation, calibration) is asked of
one `Executor`, which runs it on local threads (`LocalExecutor`, the default) or on a Dask
cluster (`DaskExecutor`, `distributed.Client`, tasks submitted with `pure=False`).

    block = ScenarioBlock(preps)                 # scenarios: compiled model + numeric inputs
    out = ex.run(kernel, block, G, cost=1.0)     # out[b][s]: the kernel's arrays for candidate b
                                                 # (column b of G[ng x B]) on scenario s
    S = ex.summaries(block, G)                   # [n_scenarios, len(SUMMARY), B]
    J = ex.jacobians(block, G)                   # J[b][s] = (signals[3], J[3 x ng])
    ex.info()                                    # {"kind", "address", "workers", "tasks", ...}
    ex.close()                                   # (or use it as a context manager)

A *kernel* is a module-level function named `"module:function"` (imported by name on a worker):

    kernel(model: CompiledModel, inputs: Inputs, G[ng x b], threads: int) -> list of b tuples of arrays

It must compute every (candidate, scenario) pair on its own, independent of which other pairs
share its call: then the result does not depend on the tile plan. `SUMMARY_KERNEL` and
`JACOBIAN_KERNEL` are defined here; a calibration defines its own (a replay with trajectories,
the Jacobian of other outputs) in its own module and calls `ex.run("tuner.calibrate:replay", ...)`
with `cost` = its price in rollouts per pair (a rollout = 1, a gradient = `GRADIENT_COST`).

SIMD lanes: with `tuner.lanes` on (the default on AVX2 CPUs; `TUNER_SIMD=0` off), a call of
`SUMMARY_KERNEL` runs all its (candidate, scenario) pairs in vector lanes, four rollouts per
instruction stream, across candidates and across the scenarios of one model structure
(`summary_lanes`: locally on the executor's threads, in a Dask tile on the worker's one). A
lane's result is its own, whichever pairs share its vector. Other kernels run as written.

Determinism: the driver keeps every random stream; executors return results in (candidate,
scenario) order and the caller reduces them in that order, so gains and metrics are
bit-identical for local threads, any number of Dask workers, any tile size and any completion
order (the same compiled code: on one CPU family and with the same versions).

Work shape (Dask): a call is cut into tiles of candidates x scenarios of about `tile_s` of work
(from the measured cost of a rollout), at least one per worker; the scenario data are scattered
once per block (`broadcast=True`) and referenced by the tiles. A call whose whole work is below
`min_remote_s` runs in-process (a plan that would not gain); `info()` counts both kinds.

Compiled code on workers: ctypes handles do not pickle, so a tile carries the `ModelKey` and the
id of the generated C (`code_id`: its hash); a worker builds the model once per process
(`tuner.rollout.compiled`: the library from its disk cache, or compiled once) and refuses to run
when its code differs from the driver's (other versions of casadi/barrel-tuner or compiler flags).

Failures: a worker lost mid-job -> its tiles rerun on others (Dask reschedules them; `retries`
more for errors raised in a task); an unreachable scheduler at start -> `InvalidInput(field,
"cannot reach the Dask scheduler at ADDRESS ...")`; the scheduler lost mid-call ->
`ExecutorLost` (`retry_job = True`: the job queue requeues the job).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, Self
from uuid import uuid4

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from models.errors import InvalidInput, TunerError
from tuner.lanes import LaneModel, lane_summaries, simd_enabled
from tuner.rollout import BATCH_THREADS, CompiledModel, Inputs, compiled
from tuner.steps import ModelKey

# A gradient evaluation (forward loop + adjoint) counts as this many simulations in the budget
# and in a tile's work (bench/rollout.py measures the ratio; this is its upper bound, so the
# count is conservative).
GRADIENT_COST = 5

if TYPE_CHECKING:
    from tuner.simulate import Prepared

Array = NDArray[np.float64]
Kernel = Callable[[CompiledModel, Inputs, Array, int], list[tuple[Array, ...]]]
SUMMARY_KERNEL = "tuner.executor:summary_kernel"
JACOBIAN_KERNEL = "tuner.executor:jacobian_kernel"
DEFAULT_TILE_S = 1.0  # target work per Dask task [s]
DEFAULT_MIN_REMOTE_S = 0.05  # calls with less work than this stay in-process [s]
CONNECT_TIMEOUT_S = 10.0
RESCATTER_ATTEMPTS = 3


class _DataLost(Exception):
    """Internal: a tile was cancelled while the scheduler is up (its scattered input was lost)."""


class ExecutorLost(TunerError):
    """The cluster went away mid-job (scheduler lost): the job attempt fails; queue it again."""

    retry_job = True


def summary_kernel(model: CompiledModel, inputs: Inputs, G: Array, threads: int) -> list[tuple[Array, ...]]:
    """`summary` (`models.metrics.SUMMARY`) of every gain column of `G`."""
    S = model.summaries(G, inputs, threads=threads)
    return [(np.ascontiguousarray(S[:, j]),) for j in range(G.shape[1])]


def jacobian_kernel(model: CompiledModel, inputs: Inputs, G: Array, threads: int) -> list[tuple[Array, ...]]:
    """(signals [3], J [3 x ng]) of every gain column of `G` (`CompiledModel.jacobian_of`)."""
    return [model.jacobian_of(np.ascontiguousarray(G[:, j]), inputs) for j in range(G.shape[1])]


def code_id(model: CompiledModel) -> str:
    """Id of a model's generated code: the compiled library's name (`name-<hash of the C and
    flags>`), `+` the SIMD lane library's when lanes are on (`tuner.lanes`: their vector math
    differs from the scalar code's in the last bits), or `casadi-vm` when it runs on CasADi's
    virtual machine."""
    if model.library is None:
        return "casadi-vm"
    lanes = model.lanes()
    return model.library.stem + (f"+{lanes.library.stem}" if lanes is not None else "")


def summary_lanes(
    models: Sequence[CompiledModel], inputs: Sequence[Inputs], G: Array, threads: int
) -> list[list[tuple[Array, ...]]]:
    """`SUMMARY_KERNEL` over every (candidate, scenario) pair -> out[s][b], the pairs in SIMD
    lanes (`tuner.lanes`) across candidates and scenarios: the scenarios of one model structure
    share lanes (a single candidate over many scenarios fills them too); a scenario whose model
    has no lanes runs its candidates through the scalar kernel. Each pair's result is its own
    lane's (independent of which pairs share its vector), so it does not depend on the plan."""
    B, n = G.shape[1], len(models)
    out: list[list[tuple[Array, ...]]] = [[] for _ in range(n)]
    structures: dict[int, list[int]] = {}
    lms: dict[int, LaneModel] = {}
    for s, m in enumerate(models):
        lm = m.lanes()
        if lm is None:
            out[s] = summary_kernel(m, inputs[s], G, threads)
        else:
            lms[s] = lm
            structures.setdefault(id(lm), []).append(s)
    order = [(s, b) for group in structures.values() for s in group for b in range(B)]
    if order:
        S = lane_summaries([(lms[s], G[:, b], inputs[s]) for s, b in order], threads)
        for s in {s for s, _ in order}:
            out[s] = [()] * B
        for row, (s, b) in enumerate(order):
            out[s][b] = (S[row],)
    return out


def load_kernel(name: str) -> Kernel:
    module, _, attr = name.partition(":")
    fn = getattr(importlib.import_module(module), attr)
    assert callable(fn), name
    return fn  # type: ignore[no-any-return,unused-ignore]


class ScenarioBlock:
    """The scenarios of one evaluation set (e.g. a job's tuning scenarios), built once: their
    compiled models, inputs and code ids. `id` identifies it for the executors' caches."""

    def __init__(self, preps: Sequence[Prepared]) -> None:
        self.models = [p.model for p in preps]
        self.inputs = [p.inputs for p in preps]
        self.codes = [code_id(m) for m in self.models]
        self.id = uuid4().hex

    def __len__(self) -> int:
        return len(self.models)


class Executor:
    """See the module docstring: `run` is the seam; `summaries` and `jacobians` are its two
    kernels of the search."""

    kind = "local"

    def run(self, kernel: str, block: ScenarioBlock, G: Array, cost: float = 1.0) -> list[list[tuple[Array, ...]]]:
        raise NotImplementedError

    def summaries(self, block: ScenarioBlock, G: Array) -> Array:
        """[n_scenarios, len(SUMMARY), B] summaries of every gain column of `G` on every scenario."""
        out = self.run(SUMMARY_KERNEL, block, G, 1.0)
        return np.stack([np.column_stack([out[b][s][0] for b in range(G.shape[1])]) for s in range(len(block))])

    def jacobians(self, block: ScenarioBlock, G: Array) -> list[list[tuple[Array, Array]]]:
        """J[b][s] = (signals [3], J [3 x ng]) of gain column b on scenario s."""
        out = self.run(JACOBIAN_KERNEL, block, G, float(GRADIENT_COST))
        return [[(r[0], r[1]) for r in row] for row in out]

    def info(self) -> dict[str, Any]:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LocalExecutor(Executor):
    """Today's path: each scenario's candidates on `threads` threads (the compiled code runs
    without the GIL); a kernel of one candidate (a gradient) spreads the scenarios instead."""

    kind = "local"

    def __init__(self, threads: int = BATCH_THREADS) -> None:
        self.threads = max(1, threads)
        self._pool: ThreadPoolExecutor | None = None
        self.calls = 0

    def run(self, kernel: str, block: ScenarioBlock, G: Array, cost: float = 1.0) -> list[list[tuple[Array, ...]]]:
        fn = load_kernel(kernel)
        self.calls += 1
        B, n = G.shape[1], len(block)
        if kernel == SUMMARY_KERNEL and simd_enabled():  # (candidate, scenario) pairs in SIMD lanes
            per_sc = summary_lanes(block.models, block.inputs, G, self.threads)
        elif self.threads <= B or n == 1 or self.threads == 1:
            per_sc = [fn(block.models[s], block.inputs[s], G, self.threads) for s in range(n)]
        else:  # few candidates, several scenarios: the scenarios in parallel
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="executor")
            per_sc = list(self._pool.map(lambda s: fn(block.models[s], block.inputs[s], G, 1), range(n)))
        return [[per_sc[s][b] for s in range(n)] for b in range(B)]

    def info(self) -> dict[str, Any]:
        return {"kind": "local", "address": None, "workers": 1, "threads": self.threads, "tasks": 0}

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None


# -- the worker side ---------------------------------------------------------------------------

_WORKER_LOCK = threading.Lock()
_WORKER_MODELS: dict[tuple[ModelKey, str], CompiledModel] = {}
_WORKER_STATS = {"models_loaded": 0, "tiles": 0}


class _Payload:
    """One scenario as scattered to the workers: its model key, the driver's code id and the
    inputs without their CasADi matrices (rebuilt once on the worker from the numpy arrays,
    which the `Inputs` carry in the same order: p, cols, lim)."""

    def __init__(self, key: ModelKey, code: str, inputs: Inputs) -> None:
        self.key, self.code = key, code
        self.state = {f.name: getattr(inputs, f.name) for f in dataclasses.fields(inputs)}
        self.dm_fields = [k for k, v in self.state.items() if isinstance(v, ca.DM)]
        for k in self.dm_fields:
            self.state[k] = None
        self._inputs: Inputs | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {"key": self.key, "code": self.code, "state": self.state, "dm_fields": self.dm_fields}

    def __setstate__(self, d: dict[str, Any]) -> None:
        self.__dict__.update(d)
        self._inputs = None

    def inputs(self) -> Inputs:
        if self._inputs is None:
            state = dict(self.state)
            arrays = state["arrays"]
            for k, a in zip(self.dm_fields, arrays, strict=False):
                state[k] = ca.DM(a)
            self._inputs = Inputs(**state)
        return self._inputs


def worker_model(key: ModelKey, code: str) -> CompiledModel:
    """The compiled model of `key` in this worker process, built once; refuses other code."""
    with _WORKER_LOCK:
        model = _WORKER_MODELS.get((key, code))
        if model is None:
            model = compiled(key)
            mine = code_id(model)
            if mine != code:
                raise RuntimeError(
                    f"this worker generates model code {mine}, the driver {code}: "
                    "install the same barrel-tuner, casadi and compiler flags (TUNER_MARCH) on every machine"
                )
            _WORKER_MODELS[(key, code)] = model
            _WORKER_STATS["models_loaded"] += 1
        return model


def worker_stats() -> dict[str, int]:
    """This process's counts (for tests: `client.run(worker_stats)`)."""
    return {"pid": os.getpid(), **_WORKER_STATS}


def run_tile(kernel: str, payloads: list[_Payload], G: Array) -> tuple[list[list[tuple[Array, ...]]], float]:
    """One task: the kernel on every scenario of the tile -> (out[s][b], seconds of kernel work)."""
    fn = load_kernel(kernel)
    busy = 0.0
    out: list[list[tuple[Array, ...]]] = []
    if kernel == SUMMARY_KERNEL and simd_enabled():  # the tile's pairs in SIMD lanes
        models = [worker_model(pl.key, pl.code) for pl in payloads]
        scenarios = [pl.inputs() for pl in payloads]
        t0 = time.perf_counter()
        out = summary_lanes(models, scenarios, G, 1)
        busy = time.perf_counter() - t0
        payloads = []
    for pl in payloads:
        model = worker_model(pl.key, pl.code)
        inputs = pl.inputs()
        t0 = time.perf_counter()
        out.append(fn(model, inputs, G, 1))
        busy += time.perf_counter() - t0
    with _WORKER_LOCK:
        _WORKER_STATS["tiles"] += 1
    return out, busy


# -- the driver side -----------------------------------------------------------------------------


def tile_plan(B: int, n: int, unit_s: float, tile_s: float, workers: int) -> list[tuple[range, range]]:
    """Tiles (candidates, scenarios) covering B x n pairs of `unit_s` each: about `tile_s` of work
    per tile, a multiple of the worker count (while there are pairs: no worker idles in the last
    round)."""
    work = B * n * unit_s
    rounds = max(1, math.ceil(math.ceil(work / tile_s) / max(workers, 1)))  # whole rounds: no idle tail
    n_tiles = min(B * n, rounds * max(workers, 1))
    n_sc = min(n, n_tiles)
    n_cand = min(B, math.ceil(n_tiles / n_sc))
    cands = [r for r in _chunks(B, n_cand)]
    scs = [r for r in _chunks(n, n_sc)]
    return [(c, s) for s in scs for c in cands]


def _chunks(n: int, parts: int) -> Iterator[range]:
    base, extra = divmod(n, parts)
    start = 0
    for i in range(parts):
        size = base + (i < extra)
        yield range(start, start + size)
        start += size


class DaskExecutor(Executor):
    """Tiles on a Dask cluster (see the module docstring)."""

    kind = "dask"

    def __init__(
        self,
        address: str,
        *,
        field: str = "--dask",
        tile_s: float = DEFAULT_TILE_S,
        min_remote_s: float = DEFAULT_MIN_REMOTE_S,
        retries: int = 2,
        timeout_s: float = CONNECT_TIMEOUT_S,
        local: LocalExecutor | None = None,
    ) -> None:
        from distributed import Client

        self.address = address
        self.tile_s, self.min_remote_s, self.retries = tile_s, min_remote_s, retries
        self.local = local or LocalExecutor()
        try:
            self.client = Client(address, timeout=timeout_s, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise InvalidInput(field, f"cannot reach the Dask scheduler at {address}: {_why(exc)}") from None
        try:
            self.client.wait_for_workers(1, timeout=timeout_s)
        except (OSError, TimeoutError) as exc:
            self.client.close()
            raise InvalidInput(field, f"no Dask worker joined the scheduler at {address} within {timeout_s:g} s") from exc
        self.workers = len(self.client.scheduler_info(n_workers=-1)["workers"])
        self.restrict: list[str] | None = None  # worker addresses the tiles may run on (None: any)
        self._scattered: dict[str, list[Any]] = {}
        self._unit_s: float | None = None  # measured seconds per unit of cost (one rollout)
        self.tasks = 0
        self.busy_s = 0.0  # kernel seconds the tiles reported
        self.remote_wall_s = 0.0  # wall seconds of the remote calls (scatter, tiles, gather)
        self.rescatters = 0
        self.remote_calls = 0
        self.local_calls = 0

    def run(self, kernel: str, block: ScenarioBlock, G: Array, cost: float = 1.0) -> list[list[tuple[Array, ...]]]:
        B, n = G.shape[1], len(block)
        units = B * n * cost
        if self._unit_s is None or units * self._unit_s < self.min_remote_s:
            t0 = time.perf_counter()
            here = self.local.run(kernel, block, G, cost)
            if self._unit_s is None:  # calibrate the cost model on the first call
                self._unit_s = (time.perf_counter() - t0) * min(self.local.threads, B * n) / units
            self.local_calls += 1
            return here
        plan = tile_plan(B, n, self._unit_s * cost, self.tile_s, self.workers)
        self.remote_calls += 1
        t_call = time.perf_counter()
        for attempt in range(RESCATTER_ATTEMPTS):
            futures = self._scatter(block)
            tasks = [
                self.client.submit(
                    run_tile, kernel, [futures[s] for s in sc], np.ascontiguousarray(G[:, cand.start : cand.stop]),
                    pure=False, retries=self.retries, workers=self.restrict,
                )
                for cand, sc in plan
            ]
            self.tasks += len(tasks)
            try:
                results = self._gather(tasks)
                break
            except _DataLost:
                # the only copy of some scattered data went with a worker (Dask's memory manager
                # may drop broadcast replicas): scatter the block again and rerun the call
                self._scattered.pop(block.id, None)
                self.rescatters += 1
                if attempt == RESCATTER_ATTEMPTS - 1:
                    raise ExecutorLost(f"the Dask cluster at {self.address} keeps losing the scenario data") from None
        out: list[list[Any]] = [[None] * n for _ in range(B)]
        busy = 0.0
        for (cand, sc), (res, secs) in zip(plan, results, strict=True):
            busy += secs
            for si, s in enumerate(sc):
                for ci, b in enumerate(cand):
                    out[b][s] = res[si][ci]
        self._unit_s = 0.5 * self._unit_s + 0.5 * busy / units
        self.busy_s += busy
        self.remote_wall_s += time.perf_counter() - t_call
        return out

    def _scatter(self, block: ScenarioBlock) -> list[Any]:
        futures = self._scattered.get(block.id)
        if futures is None:
            payloads = [_Payload(m.key, c, i) for m, c, i in zip(block.models, block.codes, block.inputs, strict=True)]
            from distributed import CancelledError

            try:
                futures = self.client.scatter(payloads, broadcast=True, hash=False)
            except (OSError, TimeoutError, CancelledError) as exc:
                raise ExecutorLost(f"lost the Dask scheduler at {self.address}: {_why(exc)}") from None
            self._scattered[block.id] = futures
        return futures

    def _gather(self, tasks: list[Any]) -> list[Any]:
        from distributed import CancelledError
        from distributed import TimeoutError as DaskTimeout

        try:
            return list(self.client.gather(tasks))
        except (OSError, CancelledError, DaskTimeout, TimeoutError) as exc:
            if self.client.status == "running" and not isinstance(exc, OSError | DaskTimeout | TimeoutError):
                for t in tasks:
                    t.cancel()
                raise _DataLost() from None
            raise ExecutorLost(f"lost the Dask scheduler at {self.address}: {_why(exc)}") from None

    def info(self) -> dict[str, Any]:
        doc: dict[str, Any] = {
            "kind": "dask", "address": self.address, "workers": self.workers, "tasks": self.tasks,
            "remote_calls": self.remote_calls, "local_calls": self.local_calls, "tile_s": self.tile_s,
            "rescatters": self.rescatters,
        }
        if self.tasks == 0:
            doc["note"] = f"every call ran in-process: none had {self.min_remote_s:g} s of work to spread"
        return doc

    def close(self) -> None:
        for futures in self._scattered.values():
            for f in futures:
                f.release()
        self._scattered.clear()
        self.local.close()
        quiet = logging.getLogger("distributed.client")
        level = quiet.level
        quiet.setLevel(logging.CRITICAL)  # a lost scheduler: its reconnect attempts are no news
        try:
            with contextlib.suppress(Exception):
                self.client.close(timeout=5)
        finally:
            quiet.setLevel(level)


def _why(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


@contextmanager
def open_executor(address: str | None, *, field: str = "--dask", **options: Any) -> Iterator[Executor]:
    """`DaskExecutor(address)` when an address is given, else a `LocalExecutor`; closed at the end.
    `$TUNER_DASK_CONNECT_TIMEOUT_S` (default 10) bounds the wait for the scheduler and a worker."""
    if address and "timeout_s" not in options and (t := os.environ.get("TUNER_DASK_CONNECT_TIMEOUT_S")):
        try:
            options["timeout_s"] = float(t)
        except ValueError:
            raise InvalidInput("TUNER_DASK_CONNECT_TIMEOUT_S", f"not a number: {t!r}") from None
    ex: Executor = DaskExecutor(address, field=field, **options) if address else LocalExecutor()
    try:
        yield ex
    finally:
        ex.close()
