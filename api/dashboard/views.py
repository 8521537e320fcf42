"""What the dashboard's templates show, computed from jobs and gain sets: list rows, the
per-scenario constraint marks, the certificate, the validation histogram, and the decimated
trajectories of a result (simulated once per job and kept, since a result never changes).

The constraint marks come from `tuner.objective.scenario_violations` (the one definition the
search uses); the trajectories from `tuner.simulate` on the scenario documents the gain set's
provenance carries, at the job's `substeps`.
"""

from __future__ import annotations

import json
import math
import shlex
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from api.services import json_safe
from jobs.store import Job, JobState

MAX_POINTS = 900  # per trajectory series after decimation (a page stays ~40 KB)
LPM_PER_M3S = 6e4  # m^3/s -> L/min
ACTIVE_STATES = frozenset({JobState.QUEUED, JobState.RUNNING})


# ---------------------------------------------------------------- formatting


def fmt(value: Any, digits: int = 4) -> str:
    """A number for a table cell: `digits` significant digits, '-' for missing."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "-"
        return f"{value:.{digits}g}"
    return str(value)


def fmt_duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    s = max(0.0, seconds)
    if s < 60:
        return f"{s:.1f} s"
    m, s = divmod(int(round(s)), 60)
    if m < 60:
        return f"{m} min {s:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min"


def fmt_time(value: datetime | None) -> str:
    return "-" if value is None else value.astimezone(UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


# ---------------------------------------------------------------- the job list


@dataclass(frozen=True)
class JobRow:
    """One row of the job list (and the header of a job's page)."""

    id: str
    name: str
    state: str
    active: bool
    cancel_requested: bool
    best_rmse_deg: float | None
    simulations: int
    budget_simulations: int | None
    created: str
    wall: str
    phase: str | None
    error: str | None

    @property
    def fraction(self) -> float:
        if not self.budget_simulations:
            return 1.0 if not self.active else 0.0
        return min(1.0, self.simulations / self.budget_simulations)


def budget_simulations(job: Job) -> int | None:
    progress = job.progress or {}
    value = progress.get("budget_simulations")
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    budget = (job.spec or {}).get("budget") if isinstance(job.spec, dict) else None
    value = budget.get("max_simulations") if isinstance(budget, dict) else None
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def wall_s(job: Job, now: datetime | None = None) -> float | None:
    """Seconds of the current (or last) attempt: to the finish, or to now while running."""
    if job.started_at is None:
        return None
    end = job.finished_at or (now or datetime.now(UTC))
    return (end - job.started_at).total_seconds()


def job_row(job: Job, now: datetime | None = None) -> JobRow:
    progress = job.progress or {}
    best = progress.get("best_objective")
    sims = progress.get("simulations")
    name = (job.spec or {}).get("name") if isinstance(job.spec, dict) else None
    state = JobState(job.state)
    if state is JobState.SUCCEEDED and isinstance(job.result, dict):
        objective = job.result.get("objective") or {}
        best = objective.get("value_rmse_deg", best)
        sims = (job.result.get("search") or {}).get("simulations", sims)
    phase = progress.get("phase")
    return JobRow(
        id=str(job.id),
        name=name if isinstance(name, str) else "(unnamed)",
        state=state.value,
        active=state in ACTIVE_STATES,
        cancel_requested=bool(job.cancel_requested),
        best_rmse_deg=float(best)
        if isinstance(best, int | float) and math.isfinite(best)
        else None,
        simulations=int(sims) if isinstance(sims, int | float) else 0,
        budget_simulations=budget_simulations(job),
        created=fmt_time(job.created_at),
        wall=fmt_duration(wall_s(job, now)),
        phase=phase if isinstance(phase, str) else None,
        error=job.error if isinstance(job.error, str) else None,
    )


# ---------------------------------------------------------------- a result


@dataclass(frozen=True)
class Check:
    """One constraint mark: its label, the bound it is held to, the amount (<= 0 met)."""

    name: str
    label: str
    amount: float

    @property
    def ok(self) -> bool:
        return self.amount <= 0


@dataclass(frozen=True)
class ScenarioRow:
    name: str
    metrics: dict[str, Any]
    final_deg: float | None
    checks: list[Check]

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)


@dataclass(frozen=True)
class Bar:
    label: str
    value: float
    fraction: float  # of the largest bar, 0..1


@dataclass(frozen=True)
class Validation:
    n: int
    met_fraction: float | None
    rmse_mean: float | None
    rmse_worst: float | None
    failing: list[str]
    histogram: list[Bar]
    rmse_range: tuple[float, float] | None  # [deg], the histogram's span


@dataclass
class ResultView:
    """Everything the finished job's page shows except the trajectories."""

    controller: str
    gains: dict[str, float]
    certificate: dict[str, Any]
    feasible: bool | None
    objective_rmse_deg: float | None
    aggregation: str
    constraints: dict[str, Any]
    scenarios: list[ScenarioRow]
    validation: Validation | None
    importances: list[Bar]
    history: list[list[float]]
    search: dict[str, Any]
    integration: dict[str, Any]
    scenario_names: list[str]
    simulate_commands: list[str]


CHECK_LABELS = {
    "max_angle": "max angle <= {limit} deg",
    "final_angle": "final angle in [{low}, {high}] deg",
    "u_tv": "u_tv <= {u_tv_max}",
    "sat_frac": "sat_frac <= {sat_frac_max}",
    "t_in_place": "in place by {t_in_place_max_s} s",
    "diverged": "no divergence",
}


def scenario_entries(gainset: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The tuning scenario documents of the provenance (name and document), in order."""
    out = []
    for i, entry in enumerate((gainset.get("provenance") or {}).get("scenarios") or []):
        if isinstance(entry, Mapping):
            doc = entry.get("document")
            name = entry.get("name") or (doc or {}).get("name") or f"scenario-{i}"
            out.append({"name": str(name), "document": doc})
        else:
            out.append({"name": str(entry), "document": None})
    return out


def _scenario(entry: Mapping[str, Any]) -> Any:
    from models.scenario import preset, scenario_from_document

    doc = entry.get("document")
    if isinstance(doc, Mapping):
        return scenario_from_document(dict(doc))
    return preset(str(entry["name"]))


def _constraints(gainset: Mapping[str, Any]) -> Any:
    from tuner.jobspec import Constraints

    given = ((gainset.get("objective") or {}).get("constraints")) or {}
    return Constraints.model_validate({k: v for k, v in given.items() if v is not None})


def scenario_rows(gainset: Mapping[str, Any]) -> list[ScenarioRow]:
    """Per tuning scenario: the metrics and a mark per hard and user constraint."""
    from tuner.objective import scenario_violations

    constraints = _constraints(gainset)
    docs = {e["name"]: e for e in scenario_entries(gainset)}
    rows = []
    for name, metrics in (gainset.get("metrics") or {}).items():
        if not isinstance(metrics, Mapping):
            continue
        m = dict(metrics)
        entry = docs.get(name) or {"name": name, "document": None}
        try:
            sc = _scenario(entry)
        except Exception:  # a scenario this version cannot rebuild: metrics without marks
            rows.append(ScenarioRow(name, m, None, []))
            continue
        complete = {"diverged": False, **m}
        complete_ok = all(
            complete.get(k) is not None for k in ("max_deg", "final_err_deg", "u_tv", "sat_frac")
        )
        if not complete_ok and not complete["diverged"]:
            rows.append(ScenarioRow(name, m, None, []))
            continue
        amounts = scenario_violations(sc, complete, constraints)
        lim = sc.limits
        words = {
            "limit": fmt(lim.max_angle_deg - constraints.angle_margin_deg, 6),
            "low": fmt(lim.in_place_low_deg, 6),
            "high": fmt(lim.in_place_high_deg, 6),
            **{k: fmt(v, 4) for k, v in constraints.model_dump().items()},
        }
        checks = [
            Check(k, CHECK_LABELS.get(k, k).format(**words), float(v)) for k, v in amounts.items()
        ]
        final = None if complete["diverged"] else m["final_err_deg"] + sc.reference.target_deg
        rows.append(ScenarioRow(name, m, final, checks))
    return rows


def histogram(values: Sequence[float], bins: int = 10) -> list[Bar]:
    """Counts of `values` in `bins` equal-width bins (labelled by their range)."""
    vals = [v for v in values if math.isfinite(v)]
    if not vals:
        return []
    lo, hi = min(vals), max(vals)
    if hi <= lo:
        return [Bar(f"{fmt(lo)}", float(len(vals)), 1.0)]
    width = (hi - lo) / bins
    counts = [0] * bins
    for v in vals:
        counts[min(bins - 1, int((v - lo) / width))] += 1
    top = max(counts)
    return [
        Bar(f"{fmt(lo + i * width, 3)} to {fmt(lo + (i + 1) * width, 3)}", float(c), c / top)
        for i, c in enumerate(counts)
    ]


def validation_view(gainset: Mapping[str, Any]) -> Validation | None:
    v = gainset.get("validation")
    if not isinstance(v, Mapping):
        return None
    per = v.get("scenarios") or {}
    rmse = [
        float(m["rmse_deg"])
        for m in per.values()
        if isinstance(m, Mapping) and isinstance(m.get("rmse_deg"), int | float)
    ]
    failing = [
        str(n)
        for n, m in per.items()
        if not (isinstance(m, Mapping) and m.get("hard_constraints_met"))
    ]
    return Validation(
        n=int(v.get("n") or len(per)),
        met_fraction=v.get("hard_constraints_met_fraction"),
        rmse_mean=v.get("rmse_deg_mean"),
        rmse_worst=v.get("rmse_deg_worst"),
        failing=failing,
        histogram=histogram(rmse),
        rmse_range=(min(rmse), max(rmse)) if rmse else None,
    )


def importance_bars(gainset: Mapping[str, Any]) -> list[Bar]:
    imp = gainset.get("importances") or {}
    items = sorted(
        ((str(k), float(v)) for k, v in imp.items() if isinstance(v, int | float)),
        key=lambda kv: -kv[1],
    )
    top = max((v for _, v in items), default=0.0)
    return [Bar(k, v, v / top if top > 0 else 0.0) for k, v in items]


def substeps_of(gainset: Mapping[str, Any]) -> int:
    """The RK4 substeps the gain set's metrics were computed at (the integration check records
    them; else the spec's; else the default)."""
    from tuner.rollout import DEFAULT_SUBSTEPS

    used = (gainset.get("integration") or {}).get("substeps")
    if not isinstance(used, int):
        used = ((gainset.get("provenance") or {}).get("spec") or {}).get("substeps")
    return used if isinstance(used, int) and used > 0 else DEFAULT_SUBSTEPS


def scenario_substeps(gainset: Mapping[str, Any], name: str) -> int | None:
    """The substeps to re-simulate one tuning scenario at: None (chosen again, as they were) when
    its metrics were computed at converged substeps (they name them), else `substeps_of`."""
    m = (gainset.get("metrics") or {}).get(name)
    if isinstance(m, Mapping) and isinstance(m.get("substeps"), int):
        return None
    return substeps_of(gainset)


def simulate_commands(gainset: Mapping[str, Any], gains_file: str) -> list[str]:
    """The `tuner simulate` command line that re-checks the gain set, per tuning scenario
    (inline scenario documents are downloaded next to the gain set under `<name>.json`)."""
    controller = str(gainset.get("controller", "absmc"))
    from models.scenario import PRESET_NAMES

    out = []
    for entry in scenario_entries(gainset):
        name = entry["name"]
        scenario = (
            name if name in PRESET_NAMES and not _differs_from_preset(entry) else (f"{name}.json")
        )
        substeps = scenario_substeps(gainset, name)
        fixed = [] if substeps is None else ["--substeps", str(substeps)]
        out.append(
            shlex.join(
                ["tuner", "simulate", "--scenario", scenario, "--controller", controller, "--gains", gains_file, *fixed]
            )
        )
    return out


def _differs_from_preset(entry: Mapping[str, Any]) -> bool:
    doc = entry.get("document")
    if not isinstance(doc, Mapping):
        return False
    from models.scenario import preset

    try:
        return bool(preset(str(entry["name"])).document() != scenario_document(entry))
    except Exception:
        return True


def scenario_document(entry: Mapping[str, Any]) -> dict[str, Any]:
    doc: dict[str, Any] = _scenario(entry).document()
    return doc


def result_view(job: Job) -> ResultView:
    """The view of a succeeded job's gain set."""
    g: dict[str, Any] = json_safe(dict(job.result or {}))
    objective = g.get("objective") or {}
    agg = objective.get("aggregation") or {}
    agg_text = str(agg.get("kind", "mean"))
    if agg_text == "cvar":
        agg_text += f" (alpha {agg.get('alpha')})"
    history = [
        [float(h["simulations"]), float(h["best_objective"])]
        for h in g.get("history") or []
        if isinstance(h, Mapping)
        and isinstance(h.get("simulations"), int | float)
        and isinstance(h.get("best_objective"), int | float)
    ]
    return ResultView(
        controller=str(g.get("controller", "absmc")),
        gains={str(k): float(v) for k, v in (g.get("gains") or {}).items() if v is not None},
        certificate=dict(g.get("certificate") or {}),
        feasible=objective.get("feasible"),
        objective_rmse_deg=objective.get("value_rmse_deg"),
        aggregation=agg_text,
        constraints={k: v for k, v in (objective.get("constraints") or {}).items() if v},
        scenarios=scenario_rows(g),
        validation=validation_view(g),
        importances=importance_bars(g),
        history=history,
        search=dict(g.get("search") or {}),
        integration=dict(g.get("integration") or {}),
        scenario_names=[e["name"] for e in scenario_entries(g)],
        simulate_commands=simulate_commands(g, gainset_filename(job)),
    )


def gainset_filename(job: Job) -> str:
    name = (job.spec or {}).get("name") if isinstance(job.spec, dict) else None
    safe = "".join(c if c.isalnum() or c in "-_." else "-" for c in str(name or "job"))
    return f"{safe}-{str(job.id)[:8]}.json"


# ---------------------------------------------------------------- trajectories


def _round(values: Any, digits: int) -> list[float | None]:
    out: list[float | None] = []
    for v in values:
        f = float(v)
        out.append(float(f"{f:.{digits}g}") if math.isfinite(f) else None)
    return out


def trajectory(gainset: Mapping[str, Any], index: int = 0) -> dict[str, Any]:
    """The gain set simulated on its `index`-th tuning scenario, decimated to <= MAX_POINTS:
    time [s], angle and reference [deg], tracking error [deg], flow demand u [L/min], and the
    limits to draw (max angle, in-place band, valve rated flow [L/min])."""
    from tuner import simulate

    entries = scenario_entries(gainset)
    if not entries:
        entries = [{"name": "paper-30m", "document": None}]
    if not 0 <= index < len(entries):
        raise IndexError(index)
    entry = entries[index]
    substeps = scenario_substeps(gainset, entry["name"])
    sc = _scenario(entry)
    r = simulate(sc, dict(gainset["gains"]), str(gainset.get("controller", "absmc")), substeps)
    step = max(1, math.ceil(len(r.t) / MAX_POINTS))
    sl = slice(None, None, step)
    err = r.phi_deg - r.phi_d_deg
    margin = float(
        ((gainset.get("objective") or {}).get("constraints") or {}).get("angle_margin_deg") or 0.0
    )
    lim = sc.limits
    return {
        "scenario": entry["name"],
        "index": index,
        "t": _round(r.t[sl], 7),
        "phi": _round(r.phi_deg[sl], 9),
        "ref": _round(r.phi_d_deg[sl], 9),
        "err": _round(err[sl], 5),
        "u": _round(r.u[sl] * LPM_PER_M3S, 5),
        "limits": {
            "max_angle_deg": lim.max_angle_deg,
            "margin_deg": margin,
            "in_place_low_deg": lim.in_place_low_deg,
            "in_place_high_deg": lim.in_place_high_deg,
            "rated_flow_lpm": sc.valve.rated_flow_m3_per_s * LPM_PER_M3S,
        },
        "rmse_deg": json_safe(r.metrics.get("rmse_deg")),
    }


def script_json(value: Any) -> str:
    """JSON safe to embed in a `<script type="application/json">` element (no `<`, `>`, `&`)."""
    text = json.dumps(json_safe(value), separators=(",", ":"))
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def trajectory_json(gainset: Mapping[str, Any] | None, index: int = 0) -> str:
    return script_json(trajectory(gainset or {}, index))


COMPARE_METRICS = ("rmse_deg", "max_deg", "final_err_deg", "max_abs_err_deg", "t_in_place_s",
                   "time_err_pct", "u_tv", "sat_frac")  # fmt: skip


def overlay(runs: Sequence[tuple[str, Mapping[str, Any]]]) -> dict[str, Any]:
    """Trajectories of several results on the first one's time grid (linear interpolation;
    null past a run's end): {labels, t, phi: [[...] per run], err, u, ref, limits}."""
    import numpy as np

    if not runs:
        return {"labels": [], "t": [], "phi": [], "err": [], "u": [], "ref": [], "limits": {}}
    first = runs[0][1]
    t = np.asarray(first["t"], dtype=float)

    def on_grid(run: Mapping[str, Any], key: str) -> list[float | None]:
        x = np.asarray(run["t"], dtype=float)
        y = np.asarray([np.nan if v is None else v for v in run[key]], dtype=float)
        out = np.interp(t, x, y, left=np.nan, right=np.nan)
        return [None if not math.isfinite(v) else float(f"{v:.9g}") for v in out]

    return {
        "labels": [label for label, _ in runs],
        "scenarios": [run["scenario"] for _, run in runs],
        "t": first["t"],
        "ref": first["ref"],
        "phi": [on_grid(run, "phi") for _, run in runs],
        "err": [on_grid(run, "err") for _, run in runs],
        "u": [on_grid(run, "u") for _, run in runs],
        "limits": first["limits"],
    }


class Memo:
    """Values computed from finished jobs, by key (a job's id and version are in every key, so
    an entry never goes stale); LRU of `size`. A key is computed once even when requests for it
    arrive together (one lock per key)."""

    def __init__(self, size: int = 128) -> None:
        self._size = size
        self._items: OrderedDict[tuple[Any, ...], Any] = OrderedDict()
        self._lock = threading.Lock()
        self._key_locks: dict[tuple[Any, ...], threading.Lock] = {}

    def get(self, key: tuple[Any, ...], compute: Callable[[], Any]) -> Any:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            key_lock = self._key_locks.setdefault(key, threading.Lock())
        with key_lock:
            with self._lock:
                if key in self._items:
                    return self._items[key]
            value = compute()
            with self._lock:
                self._items[key] = value
                self._key_locks.pop(key, None)
                while len(self._items) > self._size:
                    self._items.popitem(last=False)
            return value
