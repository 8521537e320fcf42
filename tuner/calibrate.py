"""Calibration of scenario parameters from recorded runs (spec section 13): the job spec, the
parameter paths, the weighted least-squares fit with exact Jacobians and the result document.

    run_calibration(spec_doc, {file name: CSV text}) -> calibration/v1 document

Parameters are named by their path in the scenario document (`truth_factors.bulk_modulus`,
`load[2].force_n`, `friction.coulomb_n`, ...). The plant vector `p` (`models.plant.plant_parameters`)
is affine in every scenario field (values, or a nominal times its factor), so
`p(theta) = p_ref + B (theta - theta_ref)` holds exactly; `B` is measured once from the models'
own map and the affinity is checked (a field that multiplies another fitted one is refused).
The integers `control_delay_samples` and `sensors.encoder_latency_samples` are searched over their
ranges (shifts of the commands and of the replayed angle). `valve.natural_frequency_hz` fitted on a
base without it turns the spool second order (so do the flow factors, the supply sag and the drift
rates of docs/model.md: `OPTIONAL_STARTS`); `sensors.pressure_lag_s` replays the transducer lag.

Fit: `scipy.optimize.least_squares` (trust-region reflective inside the bounds) on the residuals
`(replayed - measured) / noise` of every fitted run, angle [deg] and load pressure [MPa], with the
exact Jacobian of `tuner.replay`, in coordinates scaled to [0, 1] per bound (log for `log: true`),
from `starts` starting points: the base's values and seeded random points inside the bounds,
each delay in range. Every (delay, start) pair gets a short screening fit; the best (at most
`POLISH`, within `POLISH_RATIO` of the best screen) are run side by side over growing prefixes of
the runs, a finalist over `STAGE_RATIO` x the best cost of a stage not carried to the next, and
the survivors to convergence; of those, the (delay, latency) pair that cost least on the most
prefixes is kept (`stage_wins`), the whole runs' cost breaking ties. Same spec and seed -> same result.

Uncertainty: `cov = s^2 (J^T J)^-1` at the optimum with `s^2 = sum(r^2) / (m - n)` (the
Gauss-Newton covariance scaled by the residual variance); see docs/calibration.md for what that
assumes.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import json
import math
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from models.errors import InvalidInput, TunerError
from models.scenario import (
    MAX_DELAY_SAMPLES,
    PRESET_NAMES,
    Scenario,
    first_error,
    load_scenario,
    read_document,
    scenario_from_document,
)
from tuner.recordings import Recording, parse_recording
from tuner.replay import (
    ReplayKey,
    ReplayTask,
    evaluate_many,
    prefetch_replayer,
    prefetch_replayers,
    replay_parameters,
    replay_structure,
)

SCHEMA = "calibration/v1"
DELAY_PATH = "control_delay_samples"
LATENCY_PATH = "sensors.encoder_latency_samples"
INTEGER_PATHS = (DELAY_PATH, LATENCY_PATH)  # searched over their range, not differentiated
SPOOL_PATH = "valve.natural_frequency_hz"  # absent (null) in a base: fitting it adds the spool's 2nd order
# A derived path: the static friction's excess over the Coulomb force, `Fs - Fc` [N]. Fitted beside
# `friction.coulomb_n`, a box on the two keeps `Fs >= Fc` while letting `Fs` move either way from the
# base's (a box on `coulomb_n` and `static_n` themselves must keep one below the other's lowest value).
STATIC_EXCESS_PATH = "friction.static_excess_n"
DERIVED_PATHS: dict[str, tuple[str, str]] = {STATIC_EXCESS_PATH: ("friction.static_n", "friction.coulomb_n")}
# Fields absent (null, off) in a base that a fit switches on, and where the fit starts them: at
# their neutral value (the plant as without them), or mid-range (None: the spool frequency).
OPTIONAL_STARTS: dict[str, float | None] = {
    SPOOL_PATH: None,
    "valve.opening_flow_factor": 1.0,
    "valve.closing_flow_factor": 1.0,
    "valve.supply_sag_fraction": 0.0,
    "truth_factors.viscous_damping_rate_per_s": 0.0,
    "truth_factors.leakage_rate_per_s": 0.0,
    "kinematics.linkage_play_deg": 0.0,
}
CORRELATION_WARNING = 0.95
Z95 = 1.959963984540054
DIVERGED = 1e9  # weighted residual of a non-finite replayed sample
SCREEN_NFEV = 10  # function evaluations of each screening fit
SCREEN_S = 0.5  # the screening fits use the first seconds of every run (open-loop drift grows with time)
MIN_SCREEN_SAMPLES = 500
POLISH = 3  # screened (delay, start) pairs run to convergence (at most)
POLISH_RATIO = 10.0  # ... if their screened cost is within this factor of the best
STAGE_RATIO = 2.0  # ... and carried to the next continuation stage while within this factor of the best there

ProgressFn = Callable[..., None]
StopFn = Callable[[], bool]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ParameterBound(Strict):
    """Bounds of one fitted parameter; `log: true` scales the search logarithmically (low > 0)."""

    low: float
    high: float
    log: bool = False

    @model_validator(mode="after")
    def _ordered(self) -> ParameterBound:
        if not self.low < self.high:
            raise ValueError("low: must be below high")
        if self.log and self.low <= 0:
            raise ValueError("low: must be positive with log: true")
        return self


class Noise(Strict):
    """Noise levels that weight the residuals: angle [deg], load pressure [MPa] (null: the
    pressure is not fitted, only reported)."""

    angle_deg: Annotated[float, Field(gt=0)] = 0.0027
    load_pressure_mpa: Annotated[float, Field(gt=0)] | None = 0.01


class CalibrationSpec(Strict):
    """A calibration job (JSON or YAML); run files by absolute path or relative to the spec."""

    name: str = "calibrated"
    base: str | dict[str, Any] = "paper-30m"
    runs: list[str] = Field(min_length=1)
    holdout: list[str] = Field(default_factory=list)
    parameters: dict[str, ParameterBound] = Field(min_length=1)
    noise: Noise = Noise()
    seed: Annotated[int, Field(ge=0)] = 0
    starts: Annotated[int, Field(ge=1, le=32)] = 4
    max_evaluations: Annotated[int, Field(ge=10, le=5000)] = 200
    # RK4 steps per sample of the replays; None: chosen (`replay_substeps`)
    substeps: Annotated[int, Field(ge=1, le=16)] | None = None
    # Fit over growing prefixes of the runs (open-loop drift grows with time, and with it the local
    # minima); false: the whole runs at once, for a base whose values are a fit already.
    continuation: bool = True
    # With `substeps` null: fit at these RK4 substeps (at most the chosen ones), then polish at the
    # substeps the replays need at the solution, with at most `polish_evaluations` evaluations
    # (null: `max_evaluations`). For a start that is a fit already: most of the way is cheap.
    fit_substeps: Annotated[int, Field(ge=1, le=16)] | None = None
    polish_evaluations: Annotated[int, Field(ge=1, le=5000)] | None = None
    # Costs to beat per continuation stage (0.5 sum of squared weighted residuals on that stage's
    # prefixes): after a stage but the last where every finalist's cost is over its entry, the fit
    # stops there (`search.raced_out_at_stage`). A structure race hands another structure's stage
    # costs on the same runs, times a ratio (`tuner.structure.RACE_DROP` squared).
    race_costs: list[Annotated[float, Field(gt=0)]] | None = None

    @model_validator(mode="after")
    def _distinct_runs(self) -> CalibrationSpec:
        seen: set[str] = set()
        for where, names in (("runs", self.runs), ("holdout", self.holdout)):
            for i, n in enumerate(names):
                if n in seen:
                    raise ValueError(f"{where}.{i}: run {n!r} is named twice")
                seen.add(n)
        return self


# -- paths ------------------------------------------------------------------------------------

_TOKEN = re.compile(r"([A-Za-z_]\w*)|\[(\d+)\]|\.(\d+)(?=\.|\[|$)|\.([A-Za-z_]\w*)")


def parse_path(path: str) -> list[str | int]:
    """`load[2].force_n` (or `load.2.force_n`) -> `["load", 2, "force_n"]`."""
    out: list[str | int] = []
    pos = 0
    for m in _TOKEN.finditer(path):
        if m.start() != pos or (pos == 0 and m.group(1) is None):
            break
        name = m.group(1) or m.group(4)
        out.append(name if name is not None else int(m.group(2) or m.group(3)))
        pos = m.end()
    if pos != len(path) or not out:
        raise InvalidInput(f"parameters.{path}", "not a path into the scenario (e.g. truth_factors.bulk_modulus, load[2].force_n)")
    return out


def get_path(doc: Any, path: str) -> Any:
    """The value at `path` in a scenario document (a `DERIVED_PATHS` one: the field's excess over
    the other); `InvalidInput` naming the field if absent."""
    if path in DERIVED_PATHS:
        field, over = DERIVED_PATHS[path]
        return float(get_path(doc, field)) - float(get_path(doc, over))
    node = doc
    for i, key in enumerate(parse_path(path)):
        where = ".".join(str(k) for k in parse_path(path)[: i + 1])
        if isinstance(key, int):
            if not isinstance(node, list) or key >= len(node):
                raise InvalidInput(f"parameters.{path}", f"no such field in the scenario ({where})")
        elif not isinstance(node, dict) or key not in node:
            raise InvalidInput(f"parameters.{path}", f"no such field in the scenario ({where})")
        node = node[key]
    return node


def set_path(doc: Any, path: str, value: Any) -> Any:
    """A deep copy of `doc` with `value` at `path` (which must exist; a `DERIVED_PATHS` one sets
    its field to the other's present value plus `value`: set the other first, `set_paths`)."""
    if path in DERIVED_PATHS:
        field, over = DERIVED_PATHS[path]
        return set_path(doc, field, float(get_path(doc, over)) + float(value))
    get_path(doc, path)
    out = json.loads(json.dumps(doc))
    keys = parse_path(path)
    node = out
    for key in keys[:-1]:
        node = node[key]
    node[keys[-1]] = value
    return out


def set_paths(doc: Any, values: Sequence[tuple[str, Any]]) -> Any:
    """A deep copy of `doc` with every (path, value) set, the `DERIVED_PATHS` ones last (after the
    fields they are measured from)."""
    for path, value in sorted(values, key=lambda pv: pv[0] in DERIVED_PATHS):
        doc = set_path(doc, path, value)
    return doc


def numeric_target(doc: Any, path: str) -> float | int:
    """The number at `path`; `InvalidInput` if it is not a number (a switch, a name, a block)."""
    v = get_path(doc, path)
    if isinstance(v, bool) or not isinstance(v, int | float):
        kind = "a switch" if isinstance(v, bool) else type(v).__name__
        raise InvalidInput(f"parameters.{path}", f"not a numeric field (it is {kind})")
    return v


# -- the prepared problem ---------------------------------------------------------------------

@dataclass(frozen=True)
class Param:
    path: str
    low: float
    high: float
    log: bool
    initial: float

    def theta(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """Physical value of scaled coordinates z in [0, 1]."""
        if self.log:
            return np.exp(math.log(self.low) + z * (math.log(self.high) - math.log(self.low)))
        return self.low + z * (self.high - self.low)

    def z(self, theta: float) -> float:
        if self.log:
            return (math.log(theta) - math.log(self.low)) / (math.log(self.high) - math.log(self.low))
        return (theta - self.low) / (self.high - self.low)

    def dtheta_dz(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.log:
            return theta * (math.log(self.high) - math.log(self.low))
        return np.full_like(theta, self.high - self.low)


@dataclass(frozen=True)
class Problem:
    """The validated job: base document, fitted parameters, the affine plant map, the runs."""

    spec: CalibrationSpec
    base_doc: dict[str, Any]  # the full model dump of the base scenario (every field present)
    base: Scenario
    params: tuple[Param, ...]
    delays: tuple[int, ...]
    latencies: tuple[int, ...]
    key: ReplayKey
    p_ref: NDArray[np.float64]
    theta_ref: NDArray[np.float64]
    B: NDArray[np.float64]  # (np, n_params): dp/dtheta
    runs: tuple[Recording, ...]
    holdout: tuple[Recording, ...]

    def p_of(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.p_ref + self.B @ (theta - self.theta_ref)

    @property
    def shifts(self) -> list[tuple[int, int]]:
        """Every (delay, latency) pair searched."""
        return [(d, n) for d in self.delays for n in self.latencies]

    def document(self, theta: Sequence[float] | NDArray[np.float64], delay: int, latency: int = 0) -> dict[str, Any]:
        """The scenario document with the fitted values (validated)."""
        doc = _with(self.base_doc, self.params, theta)
        if DELAY_PATH in self.spec.parameters:
            doc = set_path(doc, DELAY_PATH, int(delay))
        if LATENCY_PATH in self.spec.parameters:
            doc = set_path(doc, LATENCY_PATH, int(latency))
        doc["name"] = self.spec.name
        try:
            sc = Scenario.model_validate(doc)
        except ValidationError as exc:
            raise TunerError(f"the fitted values violate the scenario's rules: {first_error(exc)}") from None
        return sc.document()


def _resolve_base(base: str | dict[str, Any], base_dir: Path | None) -> Scenario:
    if isinstance(base, dict):
        return scenario_from_document(base, prefix="base")
    if base in PRESET_NAMES:
        return load_scenario(base)
    if base_dir is None:
        raise InvalidInput("base", f"unknown preset {base!r}: name a preset ({', '.join(PRESET_NAMES)}) or give the scenario inline")
    path = Path(base) if Path(base).is_absolute() else base_dir / base
    if not path.exists():
        raise InvalidInput("base", f"neither a preset ({', '.join(PRESET_NAMES)}) nor a file: {base}")
    doc = read_document(path)
    if isinstance(doc, dict) and doc.get("schema") == SCHEMA:  # a calibration result as the base
        doc = doc.get("scenario")
    return scenario_from_document(doc, prefix="base")


def _validated(doc: dict[str, Any], where: str) -> Scenario | InvalidInput:
    try:
        return Scenario.model_validate(doc)
    except ValidationError as exc:
        err = first_error(exc)
        return InvalidInput(where, f"gives an invalid scenario: {err}")


def parse_spec(doc: Any) -> CalibrationSpec:
    if not isinstance(doc, dict):
        raise InvalidInput("spec", "must be a JSON/YAML object")
    try:
        return CalibrationSpec.model_validate(doc)
    except ValidationError as exc:
        # `parameters` keys are paths with dots; they stay whole ("parameters.load[2].force_n.low").
        raise first_error(exc) from None


def prepare_problem(
    spec: CalibrationSpec, run_texts: Mapping[str, str], base_dir: Path | None = None
) -> Problem:
    """Validate everything before fitting: base, parameter paths and bounds, every run file."""
    base = _resolve_base(spec.base, base_dir)
    doc = base.model_dump(mode="json")
    params: list[Param] = []
    ranges: dict[str, tuple[int, ...]] = {
        DELAY_PATH: (base.control_delay_samples,), LATENCY_PATH: (base.sensors.encoder_latency_samples,)}
    for path, b in spec.parameters.items():
        field = f"parameters.{path}"
        if path in DERIVED_PATHS and DERIVED_PATHS[path][0] in spec.parameters:
            raise InvalidInput(field, f"is {DERIVED_PATHS[path][0]} measured from {DERIVED_PATHS[path][1]}: "
                                      "fit one of the two")
        if path in OPTIONAL_STARTS and get_path(doc, path) is None:
            # Off in the base: fitting it switches it on, from its neutral value or mid-range.
            start = OPTIONAL_STARTS[path]
            value: float | int = (start if start is not None
                                  else math.sqrt(b.low * b.high) if b.log else 0.5 * (b.low + b.high))
        else:
            value = numeric_target(doc, path)
        if path in INTEGER_PATHS or isinstance(value, int):
            if path not in INTEGER_PATHS:
                raise InvalidInput(field, "an integer field that a replay does not depend on")
            if b.low != int(b.low) or b.high != int(b.high):
                raise InvalidInput(f"{field}.low", "must be whole numbers (an integer field)")
            if b.low < 0 or b.high > MAX_DELAY_SAMPLES:
                raise InvalidInput(f"{field}.high", f"must lie within 0..{MAX_DELAY_SAMPLES}")
            ranges[path] = tuple(range(int(b.low), int(b.high) + 1))
            continue
        init = min(max(float(value), b.low), b.high)
        params.append(Param(path, b.low, b.high, b.log, init))
    if not params:
        raise InvalidInput("parameters", "name at least one continuous parameter")
    key, p_ref, theta_ref, B = _affine_map(spec, doc, params, base)
    runs = tuple(_recording(run_texts, n, f"runs.{i}", base.sample_time_s) for i, n in enumerate(spec.runs))
    holdout = tuple(_recording(run_texts, n, f"holdout.{i}", base.sample_time_s) for i, n in enumerate(spec.holdout))
    if spec.substeps is None:
        n = replay_substeps(key, p_ref, [*runs, *holdout], ranges[DELAY_PATH][0], ranges[LATENCY_PATH][0], base,
                            spec.noise)
        key = dataclasses.replace(key, substeps=n)
    # Runs without the pressure column are fitted on the angle alone.
    return Problem(spec, doc, base, tuple(params), ranges[DELAY_PATH], ranges[LATENCY_PATH], key, p_ref, theta_ref, B,
                   runs, holdout)


REPLAY_TOLERANCE = 0.25  # of the noise floor: the RMS change of a replay between n and 2n substeps accepted
MAX_REPLAY_SUBSTEPS = 16


def replay_substeps(key: ReplayKey, p: NDArray[np.float64], runs: Sequence[Recording], delay: int, latency: int,
                    base: Scenario, noise: Noise) -> int:
    """The RK4 substeps of a calibration's replays: doubled from 2 until replaying every run at n
    and at 2n differs by at most `REPLAY_TOLERANCE` of the noise floor in RMS, angle and pressure
    (at the reference point of the fit, every fitted effect on). An open-loop replay integrates its
    error over the run: with a stiff second-order spool and stick-slip, 2 substeps can be off by
    several encoder counts, which a fit would otherwise absorb into wrong parameters."""
    from tuner.adequacy import floors

    af, pf = floors(base.sensors.encoder_resolution_deg, base.sensors.pressure_noise_mpa, noise.angle_deg,
                    noise.load_pressure_mpa)

    def replays(n: int) -> list[NDArray[np.float64]]:
        k = dataclasses.replace(key, substeps=n, n_dir=0)
        return [Y for Y, _ in evaluate_many([ReplayTask(k, p, None, r.command_m3_per_s, delay, latency) for r in runs])]

    n, prev = 2, replays(2)
    while n < MAX_REPLAY_SUBSTEPS:
        cur = replays(2 * n)
        da = max(float(np.sqrt(np.mean((a[0] - b[0]) ** 2))) for a, b in zip(prev, cur, strict=True))
        dp = max(float(np.sqrt(np.mean((a[1] - b[1]) ** 2))) for a, b in zip(prev, cur, strict=True))
        if not (np.isfinite(da) and np.isfinite(dp)):
            return max(n, 4)  # the reference point diverges open loop: no evidence; a safe middle
        if da <= REPLAY_TOLERANCE * af and (pf <= 0 or dp <= REPLAY_TOLERANCE * pf):
            return n
        n, prev = 2 * n, cur
    return n


def _recording(texts: Mapping[str, str], name: str, field: str, ts: float) -> Recording:
    if name not in texts:
        raise InvalidInput(field, f"no such run: {name}")
    return parse_recording(texts[name], name, ts)


def _with(doc: dict[str, Any], params: Sequence[Param], theta: Sequence[float] | NDArray[np.float64]) -> dict[str, Any]:
    return set_paths(doc, [(prm.path, float(v)) for prm, v in zip(params, theta, strict=True)])


def _affine_map(
    spec: CalibrationSpec, doc: dict[str, Any], params: list[Param], base: Scenario
) -> tuple[ReplayKey, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The replay structure (every effect a fitted parameter can switch on, on) and the exact
    affine map `p = p_ref + B (theta - theta_ref)` from the models' own `plant_parameters`."""
    lows = np.array([p.low for p in params])
    highs = np.array([p.high for p in params])
    inits = np.array([p.initial for p in params])
    points: list[tuple[str, NDArray[np.float64]]] = [("initial", inits), ("high", highs), ("low", lows)]
    scen: dict[str, Scenario] = {}
    for label, theta in points:
        sc = _validated(_with(doc, params, theta), "parameters")
        if isinstance(sc, InvalidInput):
            raise InvalidInput(f"parameters ({label} values)", sc.message)
        scen[label] = sc
    structs = [replay_structure(s) for s in scen.values()]
    if len({s.valve_dynamic for s, _ in structs}) > 1:
        raise InvalidInput("parameters.valve.time_constant_s.low", "must be above 0 (0 removes the spool state)")
    st0 = structs[0][0]
    structure = (dataclasses.replace(st0, friction=any(s.friction for s, _ in structs),
                                     deadband=any(s.deadband for s, _ in structs)), any(lag for _, lag in structs))
    candidates = [*points, ("mid", 0.5 * (lows + highs))]

    def vector(theta: NDArray[np.float64]) -> NDArray[np.float64] | None:
        sc = _validated(_with(doc, params, theta), "")
        if isinstance(sc, InvalidInput) or replay_structure(sc) != structure:
            return None
        return np.array(replay_parameters(sc))

    ref = next(((t, v) for _, t in candidates if (v := vector(t)) is not None), None)
    if ref is None:
        raise InvalidInput("parameters", "no valid scenario within the bounds has every fitted effect on")
    theta_ref, p_ref = ref
    n = len(params)
    B = np.zeros((len(p_ref), n))
    steps = np.zeros(n)
    for j, prm in enumerate(params):
        field = f"parameters.{prm.path}"
        h = 1e-2 * (prm.high - prm.low)
        for s in (h, -h):
            e = np.zeros(n)
            e[j] = s
            v1, v2 = vector(theta_ref + e), vector(theta_ref + 2 * e)
            if v1 is not None and v2 is not None:
                break
        else:
            raise InvalidInput(field, "cannot be varied around the reference point (the scenario becomes invalid)")
        col = (v1 - p_ref) / s
        scale = np.abs(p_ref) + np.abs(col * s)
        if np.any(np.abs(v2 - p_ref - 2 * s * col) > 1e-9 * scale + 1e-300):
            raise InvalidInput(field, "enters the plant nonlinearly; only fields the plant uses linearly can be fitted")
        if not np.any(col):
            raise InvalidInput(field, "does not enter the plant: a replay does not depend on it")
        B[:, j], steps[j] = col, s
    for i in range(n):
        for j in range(i + 1, n):
            if not np.any((B[:, i] != 0) & (B[:, j] != 0)):
                continue
            e = np.zeros(n)
            e[i], e[j] = steps[i], steps[j]
            v = vector(theta_ref + e)
            pred = p_ref + B @ e
            if v is None or np.any(np.abs(v - pred) > 1e-9 * (np.abs(p_ref) + np.abs(pred)) + 1e-300):
                raise InvalidInput(
                    f"parameters.{params[j].path}",
                    f"multiplies parameters.{params[i].path} in the plant (only their product is seen): fit one of them",
                )
    key = ReplayKey(structure[0], base.sample_time_s, spec.substeps or 2, len(p_ref), n, structure[1])
    return key, p_ref, theta_ref, B


# -- residuals --------------------------------------------------------------------------------

@dataclass
class Counter:
    replays: int = 0
    jacobians: int = 0


class Residuals:
    """Weighted residuals of a set of runs as functions of scaled coordinates z, one delay."""

    def __init__(self, prob: Problem, runs: Sequence[Recording], shift: tuple[int, int], counter: Counter,
                 check: Callable[[], None] = lambda: None) -> None:
        self.prob, self.runs, self.counter, self.check = prob, runs, counter, check
        self.delay, self.latency = shift
        noise = prob.spec.noise
        self.sig_a = noise.angle_deg
        self.sig_p = noise.load_pressure_mpa

    def _theta(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.array([p.theta(np.array(zj)) for p, zj in zip(self.prob.params, z, strict=True)], dtype=float)

    def _tasks(self, theta: NDArray[np.float64], P: NDArray[np.float64] | None) -> list[ReplayTask]:
        p = self.prob.p_of(theta)
        return [ReplayTask(self.prob.key, p, P, r.command_m3_per_s, self.delay, self.latency) for r in self.runs]

    def _stack(self, Ys: Sequence[NDArray[np.float64]]) -> NDArray[np.float64]:
        parts = []
        for r, Y in zip(self.runs, Ys, strict=True):
            parts.append((Y[0] - r.angle_deg) / self.sig_a)
            if self.sig_p is not None and r.load_pressure_mpa is not None:
                parts.append((Y[1] - r.load_pressure_mpa) / self.sig_p)
        out = np.concatenate(parts)
        # A replay that diverges (far from the data, e.g. at a random start) gets a huge finite
        # residual: the step that led there is rejected by the trust region.
        return np.nan_to_num(out, nan=DIVERGED, posinf=DIVERGED, neginf=-DIVERGED)

    def residual(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        self.check()
        out = evaluate_many(self._tasks(self._theta(z), None))
        self.counter.replays += len(self.runs)
        return self._stack([Y for Y, _ in out])

    def jacobian_theta(self, theta: NDArray[np.float64], scale: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(r, dr/dtheta * scale) at theta: the exact Jacobian, columns scaled by `scale`."""
        self.check()
        P = self.prob.B * scale
        out = evaluate_many(self._tasks(theta, P))
        self.counter.jacobians += len(self.runs)
        r = self._stack([Y for Y, _ in out])
        rows = []
        for run, (_, dY) in zip(self.runs, out, strict=True):
            assert dY is not None
            rows.append(dY[0].T / self.sig_a)
            if self.sig_p is not None and run.load_pressure_mpa is not None:
                rows.append(dY[1].T / self.sig_p)
        return r, np.nan_to_num(np.vstack(rows), nan=0.0, posinf=0.0, neginf=0.0)

    def jacobian(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        theta = self._theta(z)
        scale = np.array([p.dtheta_dz(np.array(t)) for p, t in zip(self.prob.params, theta, strict=True)], dtype=float)
        return self.jacobian_theta(theta, scale)[1]


class Stopped(TunerError):
    """The calibration was asked to stop (cancelled)."""


# -- fit --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FitResult:
    theta: NDArray[np.float64]
    delay: int
    cost: float  # 0.5 sum r^2
    shift_costs: dict[tuple[int, int], float]  # (delay, latency) -> best cost found with it
    counter: Counter
    wall_s: float
    iterations: int
    latency: int = 0
    # (delay, latency) -> the best screening cost (every pair on the same run prefixes and
    # evaluations, so comparable with each other; `shift_costs` mixes in whole-run costs)
    screen_costs: dict[tuple[int, int], float] = dataclasses.field(default_factory=dict)
    # (delay, latency) -> its cost on each continuation stage it was fitted on (the finalists of
    # the screening; a pair dropped at a stage has fewer entries), and the stages' run lengths
    # [samples]: whether longer data told a pair the screen could not from the chosen one
    stage_costs: dict[tuple[int, int], list[float]] = dataclasses.field(default_factory=dict)
    stage_samples: list[int] = dataclasses.field(default_factory=list)
    raced_out_at_stage: int | None = None  # the stage after which the fit stopped (`race_costs`)

    def best_stage_costs(self) -> list[float]:
        """The best cost on each continuation stage, over the finalists fitted on it."""
        out: list[float] = []
        for costs in self.stage_costs.values():
            for i, c in enumerate(costs):
                if i < len(out):
                    out[i] = min(out[i], c)
                else:
                    out.append(c)
        return out

    def costs_of(self, which: int) -> dict[int, float]:
        """The best cost per delay (`which` 0) or per encoder latency (1)."""
        out: dict[int, float] = {}
        for shift, c in self.shift_costs.items():
            out[shift[which]] = min(out.get(shift[which], math.inf), c)
        return dict(sorted(out.items()))


def fit(
    prob: Problem,
    *,
    jac: str = "exact",
    progress: ProgressFn | None = None,
    should_stop: StopFn | None = None,
) -> FitResult:
    """The multi-start, delay-searched least-squares fit (`jac="2-point"`: scipy's finite
    differences instead of the exact Jacobian, for comparison)."""
    import scipy.optimize  # noqa: F401  (loads scipy's BLAS before its threads are limited)
    from threadpoolctl import threadpool_limits

    # One BLAS thread: the SVD of the tall J (m x n) is ms single-threaded, but OpenBLAS threads
    # competing with the replay threads for the cores make it slower than the replays.
    with threadpool_limits(1, user_api="blas"):
        return _fit(prob, jac, progress, should_stop)


def _fit(prob: Problem, jac: str, progress: ProgressFn | None, should_stop: StopFn | None) -> FitResult:
    from scipy.optimize import least_squares

    t0 = time.monotonic()
    counter = Counter()
    spec = prob.spec
    rng = np.random.default_rng(spec.seed)
    z_init = np.array([p.z(p.initial) for p in prob.params])
    starts = [np.clip(z_init, 0.0, 1.0)] + [rng.uniform(0.05, 0.95, len(prob.params)) for _ in range(spec.starts - 1)]
    best = [math.inf]
    stop = should_stop or (lambda: False)
    last = [0.0]

    def check() -> None:
        if stop():
            raise Stopped("calibration stopped")
        if progress is not None and time.monotonic() - last[0] >= 0.5:
            last[0] = time.monotonic()
            progress(counter.replays + counter.jacobians, None if not math.isfinite(best[0]) else best[0], phase=phase[0])

    phase = ["screening"]

    def solve(res: Residuals, z0: NDArray[np.float64], max_nfev: int) -> Any:
        jac_arg: Any = res.jacobian if jac == "exact" else "2-point"
        sol = least_squares(res.residual, z0, jac=jac_arg, bounds=(0.0, 1.0), method="trf", x_scale=1.0,
                            tr_solver="exact", ftol=1e-12, xtol=1e-10, gtol=1e-10, max_nfev=max_nfev, diff_step=1e-6)
        best[0] = min(best[0], math.sqrt(2 * sol.cost / max(sol.fun.size - len(z0), 1)))
        return sol

    screened: list[tuple[float, tuple[int, int], int, NDArray[np.float64]]] = []
    shift_costs: dict[tuple[int, int], float] = {}
    n_screen = max(MIN_SCREEN_SAMPLES, round(SCREEN_S / prob.base.sample_time_s) + 1)
    prefix = [_prefix(r, n_screen) for r in prob.runs]
    for d in prob.shifts:
        res = Residuals(prob, prefix, d, counter, check)
        for k, z0 in enumerate(starts):
            phase[0] = f"screening {_shift_label(prob, d)} start {k + 1}/{len(starts)}"
            sol = solve(res, z0, SCREEN_NFEV)
            screened.append((float(sol.cost), d, k, sol.x))
            shift_costs[d] = min(shift_costs.get(d, math.inf), float(sol.cost))
    screen_costs = dict(shift_costs)
    screened.sort(key=lambda s: (s[0], s[1], s[2]))
    final: tuple[float, tuple[int, int], NDArray[np.float64], int] | None = None
    polished: set[tuple[int, int]] = set()
    # Run to convergence the best screened fits, and others only if they came close.
    finalists = [s for s in screened[:POLISH] if s[0] <= POLISH_RATIO * screened[0][0]]
    longest = max(len(r.t_s) for r in prob.runs)
    stages = [n_screen * 2**i for i in range(1, 32) if n_screen * 2**i < longest] + [longest]
    if not spec.continuation:
        stages = [longest]
    # Continuation over growing prefixes of the runs (the open-loop drift, and with it the number
    # of local minima, grows with the replayed time), the finalists side by side: after each
    # stage but the last, a finalist whose cost on that prefix is over `STAGE_RATIO` x the best
    # one's is not carried on (successive halving: a wrong delay is plain on a few seconds).
    alive: list[tuple[tuple[int, int], int, NDArray[np.float64]]] = [(d, k, z) for _c, d, k, z in finalists]
    stage_costs: dict[tuple[int, int], list[float]] = {}
    raced_out: int | None = None
    for si, n in enumerate(stages):
        staged = []
        for d, k, z in alive:
            phase[0] = f"fitting {_shift_label(prob, d)} start {k + 1} on {n} samples"
            res = Residuals(prob, [_prefix(r, n) for r in prob.runs], d, counter, check)
            sol = solve(res, z, spec.max_evaluations)
            staged.append((float(sol.cost), d, k, sol))
        for c, d, _k, _sol in staged:
            per_stage = stage_costs.setdefault(d, [])
            if len(per_stage) > si:
                per_stage[si] = min(per_stage[si], c)
            else:
                per_stage.append(c)
        if si < len(stages) - 1:
            race = spec.race_costs
            if race is not None and si < len(race) and all(c > race[si] for c, *_ in staged):
                raced_out = si  # another structure fits these prefixes that much better: no further
                break
            lead = min(c for c, *_ in staged)
            staged = [s for s in staged if s[0] <= STAGE_RATIO * lead]
        alive = [(d, k, sol.x) for _c, d, k, sol in staged]
    whole: dict[tuple[int, int], float] = {}
    for cost_d, d, _k, _sol in staged:
        whole[d] = min(whole.get(d, math.inf), cost_d)
    kept = kept_pair(whole, stage_costs)
    for cost_d, d, _k, sol in staged:
        shift_costs[d] = cost_d if d not in polished else min(shift_costs[d], cost_d)
        polished.add(d)
        if d == kept and (final is None or cost_d < final[0]):
            final = (cost_d, d, sol.x, int(sol.nfev))
    assert final is not None
    cost, d, z, nfev = final
    theta = np.array([p.theta(np.array(zj)) for p, zj in zip(prob.params, z, strict=True)], dtype=float)
    if progress is not None:
        progress(counter.replays + counter.jacobians, best[0], phase="done")
    return FitResult(theta, d[0], cost, shift_costs, counter, time.monotonic() - t0, nfev, d[1], screen_costs,
                     stage_costs, stages, raced_out)


def stage_wins(stage_costs: Mapping[tuple[int, int], Sequence[float]],
               reached: set[tuple[int, int]]) -> dict[tuple[int, int], int]:
    """Per (delay, latency) pair that reached the whole runs (`reached`): on how many of the
    continuation's prefixes it cost least of the pairs fitted there. The fit keeps the pair
    with the most, the whole runs' cost breaking ties. The integers show in the transients,
    where the command jumps; an open-loop replay's misfit grows over the run with what the model
    lacks (on spool80-sag-drift the per-sample cost grew tenfold from the first second to the
    whole 8 s), and the whole run's cost then rewards a pair that absorbs that drift: there the
    rig's 2 samples of delay cost least on the first 1, 2 and 4 s, 3 samples on the whole 8 s,
    and the model with 3 made the gains tuned on the rig chatter (`u_tv` 1.4 against 0.03 on
    the rig; with 2: 0.0414 deg against the rig's 0.0427). On a model that explains the runs the
    prefixes agree."""
    wins = dict.fromkeys(reached, 0)
    for i in range(max((len(v) for v in stage_costs.values()), default=0)):
        there = {d: v[i] for d, v in stage_costs.items() if len(v) > i}
        lead = min(there, key=lambda d: (there[d], d))
        if lead in wins:
            wins[lead] += 1
    return wins


def kept_pair(whole: Mapping[tuple[int, int], float],
              stage_costs: Mapping[tuple[int, int], Sequence[float]]) -> tuple[int, int]:
    """The (delay, latency) pair a fit keeps, of those fitted on the whole runs (`whole`: pair ->
    its cost there): the most `stage_wins` among those within `STAGE_RATIO` of the lowest
    whole-run cost (a pair that fits the prefixes but misses the whole runs by more is not
    kept), then the lowest whole-run cost."""
    low = min(whole.values())
    wins = stage_wins(stage_costs, {d for d, c in whole.items() if c <= STAGE_RATIO * low})
    return min(whole, key=lambda d: (-wins.get(d, -1), whole[d], d))


def _shift_label(prob: Problem, shift: tuple[int, int]) -> str:
    label = f"delay {shift[0]}"
    return label + (f" latency {shift[1]}" if len(prob.latencies) > 1 else "")


def _prefix(run: Recording, n: int) -> Recording:
    """The first n samples of a run (the whole run if it is shorter)."""
    if len(run.t_s) <= n:
        return run
    p = run.load_pressure_mpa
    return dataclasses.replace(run, t_s=run.t_s[:n], command_m3_per_s=run.command_m3_per_s[:n],
                               angle_deg=run.angle_deg[:n], load_pressure_mpa=None if p is None else p[:n])


# -- report -----------------------------------------------------------------------------------

def run_metrics(prob: Problem, runs: Sequence[Recording], theta: NDArray[np.float64], delay: int,
                latency: int = 0) -> dict[str, Any]:
    """Per run: angle and pressure RMSE of the replay with theta, delay, encoder latency."""
    p = prob.p_of(theta)
    out = evaluate_many([ReplayTask(prob.key, p, None, r.command_m3_per_s, delay, latency) for r in runs])
    return {r.name: signal_rmse(r, Y) for r, (Y, _) in zip(runs, out, strict=True)}


def residuals_of(prob: Problem, runs: Sequence[Recording], theta: NDArray[np.float64], delay: int,
                 latency: int = 0) -> dict[str, dict[str, NDArray[np.float64] | None]]:
    """Per run: the replay's residuals (replayed - measured), angle [deg] and pressure [MPa]."""
    p = prob.p_of(theta)
    out = evaluate_many([ReplayTask(prob.key, p, None, r.command_m3_per_s, delay, latency) for r in runs])
    return {r.name: {"angle": Y[0] - r.angle_deg,
                     "pressure": None if r.load_pressure_mpa is None else Y[1] - r.load_pressure_mpa}
            for r, (Y, _) in zip(runs, out, strict=True)}


def signal_rmse(run: Recording, Y: NDArray[np.float64]) -> dict[str, Any]:
    pr = None
    if run.load_pressure_mpa is not None:
        pr = float(np.sqrt(np.mean((Y[1] - run.load_pressure_mpa) ** 2)))
    return {"angle_rmse_deg": float(np.sqrt(np.mean((Y[0] - run.angle_deg) ** 2))), "load_pressure_rmse_mpa": pr,
            "samples": len(run.t_s)}


def uncertainty(prob: Problem, theta: NDArray[np.float64], delay: int,
                latency: int = 0) -> tuple[NDArray[np.float64], float, int]:
    """(covariance of theta, s^2, degrees of freedom) from the exact Jacobian at the optimum."""
    res = Residuals(prob, prob.runs, (delay, latency), Counter())
    r, J = res.jacobian_theta(theta, np.ones(len(theta)))
    m, n = J.shape
    dof = max(m - n, 1)
    s2 = float(r @ r) / dof
    # Columns scaled to unit norm first: the parameters' units differ by 10 decades.
    d = np.linalg.norm(J, axis=0)
    d[d == 0] = 1.0
    Jn = J / d
    cov = s2 * np.linalg.pinv(Jn.T @ Jn) / np.outer(d, d)
    return cov, s2, dof


def build_result(prob: Problem, fr: FitResult, wall_s: float) -> dict[str, Any]:
    import casadi
    import scipy

    from tuner.adequacy import assess, floors
    from tuner.compile import code_flavour

    cov_white, s2, dof = uncertainty(prob, fr.theta, fr.delay, fr.latency)
    res = residuals_of(prob, [*prob.runs, *prob.holdout], fr.theta, fr.delay, fr.latency)
    sens = prob.base.sensors
    adequacy = assess(res, *floors(sens.encoder_resolution_deg, sens.pressure_noise_mpa, prob.spec.noise.angle_deg,
                                   prob.spec.noise.load_pressure_mpa), held_out=[r.name for r in prob.holdout])
    # Correlated residuals carry fewer independent samples than the Gauss-Newton covariance
    # assumes: scale it by the correlation time of every signal the model does not explain.
    inflation = max([1.0] + [adequacy["interval_scale"][k] for k in ("angle", "pressure")
                             if any(r.get(k, {}).get("verdict", "adequate") != "adequate"
                                    for n, r in adequacy["runs"].items() if not r["held_out"])])
    adequacy["interval_inflation"] = inflation
    cov = cov_white * inflation
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    se_white = np.sqrt(np.maximum(np.diag(cov_white), 0.0))
    names = [p.path for p in prob.params]
    parameters: dict[str, Any] = {}
    for prm, est, s, sw in zip(prob.params, fr.theta, se, se_white, strict=True):
        at_bound = bool(min(est - prm.low, prm.high - est) <= 1e-6 * (prm.high - prm.low))
        parameters[prm.path] = {"estimate": float(est), "std_error": float(s), "ci95": _interval(prm, est, s),
                                "ci95_white": _interval(prm, est, sw), "initial": prm.initial,
                                "bounds": [prm.low, prm.high], "at_bound": at_bound}
    for path, est, initial, values, which in (
        (DELAY_PATH, fr.delay, prob.base.control_delay_samples, prob.delays, 0),
        (LATENCY_PATH, fr.latency, prob.base.sensors.encoder_latency_samples, prob.latencies, 1),
    ):
        if path in prob.spec.parameters:
            parameters[path] = {
                "estimate": est, "std_error": None, "ci95": [est, est], "initial": initial,
                "bounds": [min(values), max(values)], "searched": {str(v): c for v, c in fr.costs_of(which).items()},
            }
            if which == 0 and fr.screen_costs:  # per (delay, latency) pair, "d,n" -> screening cost
                parameters[path]["screened"] = {f"{a},{b}": c for (a, b), c in sorted(fr.screen_costs.items())}
            if which == 0 and fr.stage_costs:  # the screening's finalists: "d,n" -> cost per stage
                parameters[path]["continued"] = {
                    "stage_samples": list(fr.stage_samples),
                    "costs": {f"{a},{b}": c for (a, b), c in sorted(fr.stage_costs.items())}}
    d = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = cov / np.outer(d, d)
    warnings = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(corr[i, j]) > CORRELATION_WARNING:
                warnings.append(f"{names[i]} and {names[j]} are correlated ({corr[i, j]:+.3f}): the data can hardly tell them apart")
    for name, v in parameters.items():
        if v.get("at_bound"):
            warnings.append(f"{name} ended at a bound: widen its bounds (its interval is not meaningful)")
    if adequacy["verdict"] != "adequate":
        bad = [f"{n} ({r['verdict']})" for n, r in adequacy["runs"].items() if r["verdict"] != "adequate"]
        warnings.append(f"the model does not explain every run down to the sensors' noise: {', '.join(bad)}; "
                        f"intervals widened {math.sqrt(inflation):.3g}x for the residuals' correlation")
    scenario = prob.document(fr.theta, fr.delay, fr.latency)
    fit_m = run_metrics(prob, prob.runs, fr.theta, fr.delay, fr.latency)
    hold_m = run_metrics(prob, prob.holdout, fr.theta, fr.delay, fr.latency) if prob.holdout else {}
    base_doc = prob.base.document()
    return {
        "schema": SCHEMA,
        "scenario": scenario,
        "parameters": parameters,
        "correlation": {"names": names, "matrix": [[float(v) for v in row] for row in corr]},
        "fit": fit_m,
        "holdout": hold_m,
        "warnings": warnings,
        "adequacy": adequacy,
        "statistics": {"cost": fr.cost, "residual_variance": s2, "degrees_of_freedom": dof,
                       "weighted_rms": math.sqrt(s2)},
        "search": {"replays": fr.counter.replays, "jacobians": fr.counter.jacobians, "starts": prob.spec.starts,
                   "delays": list(prob.delays), "latencies": list(prob.latencies), "substeps": prob.key.substeps,
                   "final_evaluations": fr.iterations, "fit_wall_s": round(fr.wall_s, 3),
                   "stage_samples": list(fr.stage_samples), "stage_costs": fr.best_stage_costs(),
                   "raced_out_at_stage": fr.raced_out_at_stage},
        "provenance": {
            "spec": prob.spec.model_dump(mode="json"),
            "base": {"name": prob.base.name, "sha256": _sha(base_doc), "document": base_doc},
            "runs": {r.name: {"sha256": r.sha256, "rows": len(r.t_s), "fitted": r in prob.runs}
                     for r in (*prob.runs, *prob.holdout)},
            "seed": prob.spec.seed,
            "software": {"casadi": casadi.CasadiMeta.version(), "scipy": scipy.__version__, "numpy": np.__version__,
                         "model_code": code_flavour()},
            "wall_s": round(wall_s, 3),
            "created_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        },
    }


def _interval(prm: Param, est: float, s: float) -> list[float]:
    """The 95 % interval of an estimate with standard error s (log parameters: multiplicative,
    at most a factor e^50 either way: a parameter the runs do not see, such as the smoothing
    force of a linkage play fitted to no gap, has an error of many times its value)."""
    if prm.log and est > 0:
        w = min(Z95 * s / est, 50.0) if math.isfinite(s) else 50.0
        return [float(est * math.exp(-w)), float(est * math.exp(w))]
    return [float(est - Z95 * s), float(est + Z95 * s)]


def _sha(doc: Any) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def run_calibration(
    spec_doc: dict[str, Any],
    runs: dict[str, str],
    *,
    progress: ProgressFn | None = None,
    should_stop: StopFn | None = None,
    base_dir: Path | None = None,
) -> dict[str, Any]:
    """One calibration job end to end (the entry point of the CLI and of a queue worker):
    `runs` maps every file name of `spec_doc`'s `runs` and `holdout` to its CSV text.
    `progress(evaluations, best_weighted_rms, phase=...)` at most every 0.5 s; `should_stop()`
    true raises `Stopped`. A string `base` must be a preset unless `base_dir` allows files.
    Raises `InvalidInput` naming the field, file, row or column before any fitting."""
    t0 = time.monotonic()
    spec = parse_spec(spec_doc)
    prob = prepare_problem(spec, runs, base_dir)
    if (coarse := _coarser_fit(spec, prob)) is not None:
        # the polish's replay, at the substeps the start point needs (usually the end's too), compiles
        # while the fit runs: with a cold cache 20-26 s of gcc on one core (spool55's final fits)
        prefetch_replayer(prob.key)
        prob = dataclasses.replace(prob, key=dataclasses.replace(prob.key, substeps=coarse))
    fr = fit(prob, progress=progress, should_stop=should_stop)
    if spec.substeps is None:  # the substeps chosen at the fit's start point, checked at its end
        n = replay_substeps(prob.key, prob.p_of(fr.theta), [*prob.runs, *prob.holdout], fr.delay, fr.latency,
                            prob.base, spec.noise)
        if n > prob.key.substeps:
            prob = dataclasses.replace(prob, key=dataclasses.replace(prob.key, substeps=n))
            fr = polish(prob, fr, should_stop, spec.polish_evaluations)
    return build_result(prob, fr, time.monotonic() - t0)


def _coarser_fit(spec: CalibrationSpec, prob: Problem) -> int | None:
    """The substeps the fit runs at when fewer than its replays need (`fit_substeps`, then
    polished at the replays' own); None when it fits at those."""
    if spec.substeps is None and spec.fit_substeps is not None and spec.fit_substeps < prob.key.substeps:
        return spec.fit_substeps
    return None


def fit_replay_key(spec_doc: dict[str, Any], runs: Mapping[str, str], base_dir: Path | None = None) -> ReplayKey:
    """The compiled replay that `run_calibration(spec_doc, runs)` fits with first (its
    `fit_substeps` when it fits coarser); raises `InvalidInput` as `run_calibration` does."""
    spec = parse_spec(spec_doc)
    prob = prepare_problem(spec, runs, base_dir)
    coarse = _coarser_fit(spec, prob)
    return prob.key if coarse is None else dataclasses.replace(prob.key, substeps=coarse)


def prefetch_fits(spec_docs: Sequence[dict[str, Any]], runs: Mapping[str, str]) -> None:
    """The replays that calibrations of `spec_docs` (on `runs`) will fit with compile in the
    background, two at a time (`tuner.replay.prefetch_replayers`): a structure choice runs its
    candidates' fits one after another, and with a cold compile cache each compiled its own
    replay first (9-18 s of gcc each on this 2-core machine). A spec that is invalid is left
    for its own calibration to refuse."""

    def keys() -> list[ReplayKey]:
        out = []
        for doc in spec_docs:
            try:
                out.append(fit_replay_key(doc, runs))
            except InvalidInput:
                continue
        return out

    prefetch_replayers(keys)


def polish(prob: Problem, fr: FitResult, should_stop: StopFn | None = None,
           max_evaluations: int | None = None) -> FitResult:
    """The fit run on to convergence again from its solution (its delay and latency kept), e.g.
    after the replays' substeps were raised; at most `max_evaluations` (None: the spec's)."""
    from scipy.optimize import least_squares
    from threadpoolctl import threadpool_limits

    t0 = time.monotonic()
    stop = should_stop or (lambda: False)

    def check() -> None:
        if stop():
            raise Stopped("calibration stopped")

    res = Residuals(prob, prob.runs, (fr.delay, fr.latency), fr.counter, check)
    z0 = np.clip([p.z(float(t)) for p, t in zip(prob.params, fr.theta, strict=True)], 0.0, 1.0)
    with threadpool_limits(1, user_api="blas"):
        sol = least_squares(res.residual, z0, jac=res.jacobian, bounds=(0.0, 1.0), method="trf", tr_solver="exact",
                            ftol=1e-12, xtol=1e-10, gtol=1e-10, max_nfev=max_evaluations or prob.spec.max_evaluations)
    theta = np.array([p.theta(np.array(zj)) for p, zj in zip(prob.params, sol.x, strict=True)], dtype=float)
    costs = dict(fr.shift_costs) | {(fr.delay, fr.latency): float(sol.cost)}
    return dataclasses.replace(fr, theta=theta, cost=float(sol.cost), shift_costs=costs,
                               wall_s=fr.wall_s + time.monotonic() - t0, iterations=fr.iterations + int(sol.nfev))


def read_spec_file(path: str | Path) -> tuple[dict[str, Any], dict[str, str], Path]:
    """(spec document, {run name: CSV text}, spec folder) of a spec file: run files by absolute
    path or relative to the spec's folder; a missing file names its field."""
    p = Path(path)
    if not p.exists():
        raise InvalidInput(str(p), "spec file not found")
    doc = read_document(p)
    spec = parse_spec(doc)
    texts: dict[str, str] = {}
    for where, names in (("runs", spec.runs), ("holdout", spec.holdout)):
        for i, n in enumerate(names):
            f = Path(n) if Path(n).is_absolute() else p.parent / n
            try:
                texts[n] = f.read_text()
            except OSError as exc:
                raise InvalidInput(f"{where}.{i}", f"cannot read run file {n}: {exc.strerror}") from None
            except UnicodeDecodeError:
                raise InvalidInput(f"{where}.{i}", f"{n} is not a text (CSV) file") from None
    return doc, texts, p.parent


# -- replay of a scenario, plots ---------------------------------------------------------------

def load_any_scenario(source: str, field: str) -> Scenario:
    """A preset, a scenario file, or a calibration result's fitted scenario."""
    try:
        return load_scenario(source)
    except InvalidInput:
        raise
    except Exception as exc:  # NotFound
        raise InvalidInput(field, str(exc)) from None


@dataclass(frozen=True)
class ReplayOutcome:
    Y: NDArray[np.float64]  # (2, n): angle [deg], load pressure [MPa]
    metrics: dict[str, Any]


def replay_key(sc: Scenario, substeps: int = 2, n_dir: int = 0) -> ReplayKey:
    """The replay structure of a scenario (its delay is a shift of the commands)."""
    st, lag = replay_structure(sc)
    return ReplayKey(st, sc.sample_time_s, substeps, len(replay_parameters(sc)), n_dir, lag)


def replay_recording(sc: Scenario, run: Recording, substeps: int | None = None) -> ReplayOutcome:
    """The scenario's truth plant driven by the run's commands (with the scenario's delay), seen
    through its sensors' lag and latency; at `substeps`, or (None) at those `replay_substeps`
    chooses for this run (`metrics["substeps"]` says which)."""
    from tuner.replay import evaluate

    p = np.array(replay_parameters(sc))
    delay, latency = sc.control_delay_samples, sc.sensors.encoder_latency_samples
    if substeps is None:
        substeps = replay_substeps(replay_key(sc, 2), p, [run], delay, latency, sc, Noise())
    task = ReplayTask(replay_key(sc, substeps), p, None, run.command_m3_per_s, delay, latency)
    Y, _ = evaluate(task)
    m = signal_rmse(run, Y)
    m["angle_max_abs_deg"] = float(np.max(np.abs(Y[0] - run.angle_deg)))
    m["load_pressure_max_abs_mpa"] = (None if run.load_pressure_mpa is None
                                      else float(np.max(np.abs(Y[1] - run.load_pressure_mpa))))
    m["substeps"] = substeps
    return ReplayOutcome(Y, m)


def fit_png(items: Sequence[tuple[str, Recording, NDArray[np.float64]]], title: str = "") -> bytes:
    """PNG: per run a row of measured vs replayed angle, pressure, and the residuals."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(items)
    fig, axes = plt.subplots(n, 3, figsize=(14, 3.2 * n), squeeze=False)
    for row, (label, run, Y) in zip(axes, items, strict=True):
        t = run.t_s
        row[0].plot(t, run.angle_deg, "k", lw=1.2, label="measured")
        row[0].plot(t, Y[0], "C1--", lw=1, label="replayed")
        row[0].set_ylabel("angle [deg]")
        row[0].set_title(label, fontsize=9, loc="left")
        if run.load_pressure_mpa is not None:
            row[1].plot(t, run.load_pressure_mpa, "k", lw=0.8, alpha=0.8, label="measured")
        row[1].plot(t, Y[1], "C1--", lw=1, alpha=0.9, label="replayed")
        row[1].set_ylabel("load pressure [MPa]")
        row[2].plot(t, Y[0] - run.angle_deg, "C0", lw=0.6, label="angle residual [deg]")
        row[2].set_ylabel("replayed - measured angle [deg]")
        if run.load_pressure_mpa is not None:
            ax2 = row[2].twinx()
            ax2.plot(t, Y[1] - run.load_pressure_mpa, "C2", lw=0.3, alpha=0.5)
            ax2.set_ylabel("pressure residual [MPa]", color="C2")
        for ax in row:
            ax.grid(alpha=0.3)
            ax.set_xlabel("time [s]")
        row[0].legend(fontsize=8, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def fit_png_of_result(result: Mapping[str, Any], runs: Mapping[str, str]) -> bytes:
    """The fit plot of a calibration result: every fitted and held-out run (CSV texts by name)
    replayed on the fitted scenario."""
    sc = scenario_from_document(result["scenario"], prefix="scenario")
    substeps = int(result.get("search", {}).get("substeps") or result.get("provenance", {}).get("spec", {}).get("substeps")
                   or 2)
    items = []
    for label, part in (("fitted", result.get("fit", {})), ("held out", result.get("holdout", {}))):
        for name in part:
            run = parse_recording(runs[name], name, sc.sample_time_s)
            items.append((f"{label}: {name}", run, replay_recording(sc, run, substeps).Y))
    return fit_png(items, f"calibrated scenario {sc.name}")


# -- from measurement to gains -----------------------------------------------------------------

def load_calibration(ref: str | dict[str, Any], field: str, allow_files: bool = True) -> dict[str, Any]:
    """A calibration result (`calibration/v1`) from a file path or an inline document, checked:
    its fitted scenario is valid and every parameter has an estimate and a 95 % interval."""
    if isinstance(ref, str):
        if not allow_files:
            raise InvalidInput(field, f"the service does not read files: give the calibration result ({SCHEMA}) inline")
        path = Path(ref)
        if not path.exists():
            raise InvalidInput(field, f"calibration result not found: {ref}")
        doc = read_document(path)
    else:
        doc = ref
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise InvalidInput(field, f"not a calibration result (schema {SCHEMA!r})")
    if not isinstance(doc.get("scenario"), dict) or not isinstance(doc.get("parameters"), dict):
        raise InvalidInput(field, "a calibration result needs its scenario and parameters")
    sc = scenario_from_document(doc["scenario"], prefix=f"{field}.scenario")
    full = sc.model_dump(mode="json")
    for path, p in doc["parameters"].items():
        where = f"{field}.parameters.{path}"
        ci = p.get("ci95") if isinstance(p, dict) else None
        if not (isinstance(ci, list) and len(ci) == 2 and all(isinstance(v, int | float) for v in ci) and ci[0] <= ci[1]):
            raise InvalidInput(where, "needs ci95: [low, high]")
        try:
            numeric_target(full, path)
        except InvalidInput as exc:
            raise InvalidInput(where, exc.message) from None
    return doc
