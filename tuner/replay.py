"""Open-loop replay of a recorded run (spec section 13): the recorded commands drive the compiled
truth plant (sections 3, 4, 12) from the section-3 initial state, and return the angle [deg]
and the load pressure [MPa] at every sample, with exact forward sensitivities.

The plant is the one definition in `models.plant` (valve command, RK4 interval, loads, initial
state); this module only wraps it into an open-loop sample step, without a controller:

    step(x[nx], col = (t_k [s], u_k [m^3/s]), p[np]) -> (x_{k+1}, y_k = (phi_k [deg], PL_k [MPa]))

`x` is the plant state (`PlantStructure.n_states`: 4, or 5 with a second-order spool), then the
lagged pressure `pf_{k-1}` [MPa] when the key's `pressure_lag` is on (spec section 14: the
replayed pressure goes through the transducer's lag before it is compared); `p` is the plant
vector, then the lag `tp` [s] (`replay_parameters`). The encoder latency, like the delay, is a
shift: the replayed angle of sample `max(k - n, 0)` is compared with row k (`evaluate`).

compiled as a chunk of `CHUNK` samples (`mapaccum`) that is called along the run, so one compiled
library serves runs of any length. The sensitivity chunk carries `S = dx/dtheta` (4 x nd) along
with the state (`S_{k+1} = F_x S_k + F_p P`, CasADi forward mode through the same step) for the
`nd` directions `P = dp/dtheta` (np x nd) and returns `dy_k/dtheta` with `y_k`: the exact
Jacobian of the replayed signals with respect to any parameter that the plant vector `p` depends
on. The control delay is a shift of the command sequence (the command of row k drives the
interval starting at sample k + n; zeros before), so it is searched, not differentiated.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from models.plant import (
    PlantStructure,
    cover_position,
    initial_state,
    load_at,
    plant_parameters,
    rk4_interval,
    stage_times,
    unpack,
    valve_input,
)
from models.scenario import Scenario
from models.sensors import pressure_lag
from tuner.compile import (
    CFLAGS,
    DERIVATIVE_OPT,
    KeyLocks,
    NativeFunction,
    compile_library,
    in_background,
)

CHUNK = 500  # samples per compiled call
THREADS = 2  # runs replayed in parallel (the compiled code runs without the GIL)
OUTPUTS = ("phi_deg", "load_pressure_mpa")


@dataclass(frozen=True)
class ReplayKey:
    """What the compiled replay depends on: the plant structure, grid, RK4 steps, directions."""

    plant: PlantStructure  # with delay_samples = 0: the delay is a shift of the commands
    sample_time_s: float
    substeps: int
    n_params: int  # length of the replay vector p (`replay_parameters`)
    n_dir: int  # sensitivity directions (columns of P); 0: no sensitivity functions
    pressure_lag: bool = False  # the pressure transducer's lag (spec section 14) is replayed

    @property
    def n_states(self) -> int:
        return self.plant.n_states + int(self.pressure_lag)


def replay_structure(sc: Scenario) -> tuple[PlantStructure, bool]:
    """(plant structure without the delay, pressure lag on) of a scenario's replay."""
    return dataclasses.replace(PlantStructure.of(sc), delay_samples=0), sc.sensors.pressure_lag_s > 0


def replay_parameters(sc: Scenario) -> list[float]:
    """The replay vector: `models.plant.plant_parameters`, then the pressure lag `tp` [s] if on."""
    return plant_parameters(sc) + ([sc.sensors.pressure_lag_s] if sc.sensors.pressure_lag_s > 0 else [])


def _step(key: ReplayKey, x: ca.SX, col: ca.SX, p: ca.SX) -> tuple[ca.SX, ca.SX]:
    """One open-loop sample: the command `u_k` through the valve model, RK4 over one sample; the
    pressure through the transducer lag when it is on."""
    plant_p = ca.vertsplit(p)[: key.plant.n_parameters]
    P, _ = unpack(plant_p)
    t, u = col[0], col[1]
    ts = key.sample_time_s
    i = valve_input(key.plant, plant_p, u)  # clip to [-1, 1], then the dead band
    f_stage = [load_at(key.plant, plant_p, tm, 0, 0, part="time") for tm in stage_times(t, ts, key.substeps)]
    xs = ca.vertsplit(x)
    npx = key.plant.n_states
    x_next = rk4_interval(key.plant, plant_p, xs[:npx], i, ts, key.substeps, f_stage, t)
    pl_mpa = xs[2] / 1e6
    if key.pressure_lag:
        pl_mpa = pressure_lag(xs[npx], pl_mpa, p[key.plant.n_parameters], ts)
        x_next = [*x_next, pl_mpa]
    xc = cover_position(key.plant, plant_p, xs[0], xs[1], f_stage[0])  # the encoder reads the cover
    y = ca.vertcat(xc / P["r"] * (180 / ca.pi), pl_mpa)
    return ca.vertcat(*x_next), y


def _functions(key: ReplayKey) -> list[ca.Function]:
    """`init(p) -> x0`, `chunk(x0, cols[2 x CHUNK], p) -> (x_end, Y[2 x CHUNK])` and, with
    directions, `init_s(p, P) -> [x0; vec S0]`, `chunk_s(xs0, cols, p, P) -> (xs_end, Y[2+2nd x CHUNK])`
    (rows: phi, PL, then dphi/dtheta for each direction, then dPL/dtheta)."""
    nx = key.n_states
    x, col, p = ca.SX.sym("x", nx), ca.SX.sym("col", 2), ca.SX.sym("p", key.n_params)
    x_next, y = _step(key, x, col, p)
    step = ca.Function("rstep", [x, col, p], [x_next, y])
    x0_plant = initial_state(key.plant, ca.vertsplit(p)[: key.plant.n_parameters])
    x0 = ca.vertcat(*x0_plant, *([x0_plant[2] / 1e6] if key.pressure_lag else []))  # pf_{-1} = PL_0
    init = ca.Function("replay_init", [p], [ca.densify(x0)], ["p"], ["x0"])
    fns = [init, _chunked("replay_chunk", step, [nx, key.n_params])]
    nd = key.n_dir
    if nd:
        S, Pm = ca.SX.sym("S", nx, nd), ca.SX.sym("P", key.n_params, nd)
        wrt, seed = ca.vertcat(x, p), ca.vertcat(S, Pm)
        # Forward mode of the same expressions: S_{k+1} = F_x S + F_p P, dy_k = y_x S + y_p P.
        dxn, dy = ca.jtimes(x_next, wrt, seed), ca.jtimes(y, wrt, seed)
        out = ca.cse(ca.densify(ca.vertcat(x_next, ca.vec(dxn), y, ca.vec(dy.T))))
        nxs = nx * (1 + nd)
        xs = ca.vertcat(x, ca.vec(S))
        step_s = ca.Function("rstep_s", [xs, col, p, Pm], [out[:nxs], out[nxs:]])
        dx0 = ca.jtimes(x0, p, Pm)
        init_s = ca.Function("replay_init_s", [p, Pm], [ca.densify(ca.vertcat(x0, ca.vec(dx0)))], ["p", "P"], ["xs0"])
        fns += [init_s, _chunked("replay_chunk_s", step_s, [nxs, key.n_params, (key.n_params, nd)])]
    return fns


def _chunked(name: str, step: ca.Function, sizes: Sequence[int | tuple[int, int]]) -> ca.Function:
    """`CHUNK` samples of `step(x, col, *data)`: `(x0, cols[2 x CHUNK], *data) -> (x_end, Y)`."""
    acc = step.mapaccum(f"{name}_acc", CHUNK)
    x0 = ca.MX.sym("x0", sizes[0] if isinstance(sizes[0], int) else sizes[0][0])
    cols = ca.MX.sym("cols", 2, CHUNK)
    data = [ca.MX.sym(f"d{j}", *(s if isinstance(s, tuple) else (s, 1))) for j, s in enumerate(sizes[1:])]
    X, Y = acc(x0, cols, *data)
    return ca.Function(name, [x0, cols, *data], [X[:, CHUNK - 1], Y], ["x0", "cols", *[f"d{j}" for j in range(len(data))]],
                       ["x_end", "Y"])


class Replayer:
    """The compiled replay of one `ReplayKey` (native code when a C compiler exists)."""

    def __init__(self, key: ReplayKey) -> None:
        self.key = key
        fns = _functions(key)
        lib = compile_library("replay", fns, opt=DERIVATIVE_OPT if key.n_dir else CFLAGS[0])
        self._fns: dict[str, Callable[..., list[NDArray[np.float64]]]] = {}
        for f in fns:
            if lib is None:
                self._fns[f.name()] = functools.partial(_vm_call, f)
            else:
                self._fns[f.name()] = NativeFunction(lib, f)

    def _run(self, first: Callable[[], NDArray[np.float64]], chunk: str, cmd: NDArray[np.float64],
             data: Sequence[NDArray[np.float64]]) -> NDArray[np.float64]:
        n = len(cmd)
        m = -(-n // CHUNK)
        t = np.arange(m * CHUNK) * self.key.sample_time_s
        u = np.concatenate([cmd, np.full(m * CHUNK - n, cmd[-1])])
        cols = np.vstack([t, u])
        x = first()
        f = self._fns[chunk]
        parts = []
        for c in range(m):
            x, Y = f(x, cols[:, c * CHUNK : (c + 1) * CHUNK], *data)
            parts.append(Y)
        return np.hstack(parts)[:, :n]

    def replay(self, p: NDArray[np.float64], cmd: NDArray[np.float64]) -> NDArray[np.float64]:
        """Y (2, n): angle [deg] and load pressure [MPa] at the n samples of the command sequence."""
        return self._run(lambda: self._fns["replay_init"](p)[0], "replay_chunk", cmd, [p])

    def sensitivities(
        self, p: NDArray[np.float64], P: NDArray[np.float64], cmd: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(Y (2, n), dY (2, nd, n)): the signals and their derivatives along `P` (np x nd)."""
        nd = self.key.n_dir
        if P.shape != (self.key.n_params, nd):
            raise ValueError(f"P must be {self.key.n_params} x {nd}")
        out = self._run(lambda: self._fns["replay_init_s"](p, P)[0], "replay_chunk_s", cmd, [p, P])
        return out[:2], out[2:].reshape(2, nd, -1)


def _vm_call(f: ca.Function, *args: NDArray[np.float64]) -> list[NDArray[np.float64]]:
    return [np.array(v) for v in f.call([ca.DM(a) for a in args])]


@functools.lru_cache(maxsize=16)
def _compiled(key: ReplayKey) -> Replayer:
    return Replayer(key)


def replayer(key: ReplayKey) -> Replayer:
    """The compiled replay of a structure (built once per process, compiled once per machine;
    threads asking for one key wait for one build, other keys build beside it)."""
    with _BUILDING(key):
        return _compiled(key)


_BUILDING = KeyLocks()


def prefetch_replayer(key: ReplayKey) -> Future[Replayer]:
    """`replayer(key)` on a background thread: a replay needed later (a calibration's polish at
    more substeps) compiles while the caller works; only a load when it is cached."""
    return in_background("replay-prefetch", replayer, key)


def prefetch_replayers(keys: Callable[[], Sequence[ReplayKey]], threads: int = THREADS) -> Future[None]:
    """The replays of `keys()` built on background threads, `threads` at a time (the C compiler
    runs outside the GIL): fits that come one after another (a structure choice's candidates)
    find their code compiled, or wait for the build already under way (`replayer`'s per-key
    lock) instead of compiling one after another. `keys` is called on the background thread too
    (working them out parses runs). Only loads what is cached."""

    def build() -> None:
        todo = list(dict.fromkeys(keys()))
        with ThreadPoolExecutor(max(1, min(threads, len(todo))), thread_name_prefix="replay-build") as inner:
            list(inner.map(replayer, todo))

    return in_background("replay-prefetch", build)


def delayed(cmd: NDArray[np.float64], delay_samples: int) -> NDArray[np.float64]:
    """The valve command per interval under a control delay of n samples (spec section 12): the
    command of row k drives the interval starting at sample k + n; 0 over the first n."""
    if delay_samples <= 0:
        return cmd
    return np.concatenate([np.zeros(delay_samples), cmd[:-delay_samples]])


def late(x: NDArray[np.float64], latency_samples: int) -> NDArray[np.float64]:
    """A signal read `n` samples late along its last axis: sample `max(k - n, 0)` at k (spec
    section 14's encoder latency)."""
    if latency_samples <= 0:
        return x
    idx = np.maximum(np.arange(x.shape[-1]) - latency_samples, 0)
    return x[..., idx]


@dataclass(frozen=True)
class ReplayTask:
    """One replay to evaluate: replay vector, directions (None: signals only), commands, delay,
    encoder latency."""

    key: ReplayKey
    p: NDArray[np.float64]
    P: NDArray[np.float64] | None
    command_m3_per_s: NDArray[np.float64]
    delay_samples: int
    latency_samples: int = 0


def evaluate(task: ReplayTask) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """(Y, dY or None) of one task: the one place a replay is evaluated (a seam for executors)."""
    r = replayer(task.key)
    cmd = delayed(task.command_m3_per_s, task.delay_samples)
    n = task.latency_samples
    if task.P is None:
        Y = r.replay(task.p, cmd)
        if n:
            Y = np.vstack([late(Y[0], n), Y[1]])
        return Y, None
    Y, dY = r.sensitivities(task.p, task.P, cmd)
    if n:
        Y = np.vstack([late(Y[0], n), Y[1]])
        dY = np.stack([late(dY[0], n), dY[1]])
    return Y, dY


_POOL = ThreadPoolExecutor(THREADS, thread_name_prefix="replay")


def evaluate_many(tasks: Sequence[ReplayTask]) -> list[tuple[NDArray[np.float64], NDArray[np.float64] | None]]:
    """`evaluate` of every task, on `THREADS` threads (results in task order)."""
    if len(tasks) == 1:
        return [evaluate(tasks[0])]
    return list(_POOL.map(evaluate, tasks))
