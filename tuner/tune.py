"""One tuning job end to end: resolve scenarios, search, validate, write the gain set."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

from models.scenario import Scenario
from tuner.executor import Executor
from tuner.gainset import build_gainset, scenario_hash, unique_names
from tuner.jobspec import Constraints, JobSpec, resolve_scenario
from tuner.objective import Objective, scenario_violations
from tuner.search import ProgressFn, Search, SearchResult, StopFn
from tuner.variations import draw_scenarios


def tuning_scenarios(spec: JobSpec) -> list[Scenario]:
    out = [resolve_scenario(s, f"scenarios.{i}") for i, s in enumerate(spec.scenarios)]
    if spec.variations is not None:
        out += draw_scenarios(spec.variations, "variation")
    return out


def validation_scenarios(spec: JobSpec) -> list[Scenario]:
    v = spec.validation
    out = [resolve_scenario(s, f"validation.scenarios.{i}") for i, s in enumerate(v.scenarios)]
    if v.monte_carlo is not None:
        out += draw_scenarios(v.monte_carlo, "mc")
    return out


def integration_check(
    spec: JobSpec,
    tuning: list[Scenario],
    gains: dict[str, float],
    metrics: list[dict[str, Any]],
    fine_metrics: list[dict[str, Any]] | None = None,
    executor: Executor | None = None,
) -> dict[str, Any]:
    """Re-simulate the result at 4x the RK4 substeps: at tuned optima (rmse below the encoder
    step) the quantiser can amplify integration differences, so the gain set says how far its
    rmse moves (spec section 6: reported metrics must agree within 0.5 %). `fine_metrics`: the
    same runs already made (the search's fine pick simulates its finalists at 4x), reused;
    else the scenarios run as one batch on `executor` (default: this process's threads, the
    scenarios in parallel)."""
    from tuner.rollout import DEFAULT_SUBSTEPS
    from tuner.search import FINE_FACTOR
    from tuner.simulate import simulate_many

    base = spec.substeps or DEFAULT_SUBSTEPS
    if FINE_FACTOR != 4 or fine_metrics is None or len(fine_metrics) != len(tuning):
        check = Objective(spec.controller, tuning, spec.aggregation, spec.constraints, 4 * base, executor)
        fine_metrics = check.evaluate([gains])[0].metrics or None  # [] when the certificate refuses it
    per: dict[str, Any] = {}
    worst = 0.0
    for k, (name, sc, m) in enumerate(zip(unique_names(tuning), tuning, metrics, strict=True)):
        if fine_metrics is not None:
            fine = fine_metrics[k]["rmse_deg"]
        else:
            fine = simulate_many(sc, [gains], spec.controller, substeps=4 * base)[0]["rmse_deg"]
        ref = m.get("rmse_deg") if m else None
        rel = None if ref is None or fine is None or fine == 0 else abs(ref / fine - 1)
        worst = max(worst, rel or 0.0)
        per[name] = {"rmse_deg_fine": fine, "relative_difference": rel}
    return {"substeps": base, "fine_substeps": 4 * base, "worst_relative_difference": worst,
            "within_0_5_pct": worst <= 5e-3, "scenarios": per}


def converged_metrics(spec: JobSpec, scenarios: list[Scenario], gains: dict[str, float]) -> list[dict[str, Any]]:
    """The metrics of the gains on every scenario at the substeps where they converged
    (`tuner.converge`; each dict names its `substeps`): what a gain set reports, while the search
    ran at its own, coarser substeps."""
    from tuner.simulate import simulate_many

    return [simulate_many(sc, [gains], spec.controller)[0] for sc in scenarios]


def run_tuning(
    spec: JobSpec,
    *,
    storage: str | None = None,
    study_name: str | None = None,
    progress: ProgressFn | None = None,
    should_stop: StopFn | None = None,
    on_phase: Callable[[str], None] | None = None,
    executor: Executor | None = None,
) -> dict[str, Any]:
    """Tune, validate on the validation scenarios (never tuned on), return the gain-set document.
    `executor` runs the simulations (`tuner.executor`; default: local threads)."""
    t0 = time.monotonic()
    tuning = tuning_scenarios(spec)
    objective = Objective(spec.controller, tuning, spec.aggregation, spec.constraints, spec.substeps, executor)
    search = Search(spec, objective, storage=storage, study_name=study_name, progress=progress, should_stop=should_stop)
    result = search.run()
    if on_phase:
        on_phase("validation")
    return _document(spec, tuning, objective, result, t0, executor)


def gainset_for(spec: JobSpec, gains: Mapping[str, float], executor: Executor | None = None) -> dict[str, Any]:
    """The gain-set document of given `gains` on the job's scenarios, as `run_tuning` documents
    its best (metrics at converged substeps, validation, integration check, certificate), with no
    search: e.g. to set gains that already ran on a rig beside newly tuned ones."""
    t0 = time.monotonic()
    tuning = tuning_scenarios(spec)
    objective = Objective(spec.controller, tuning, spec.aggregation, spec.constraints, spec.substeps, executor)
    (ev,) = objective.evaluate([dict(gains)])
    result = SearchResult(best=ev, history=[], importances={}, stats={"kept": "given gains, not searched"})
    return _document(spec, tuning, objective, result, t0, executor)


def _document(spec: JobSpec, tuning: list[Scenario], objective: Objective, result: SearchResult, t0: float,
              executor: Executor | None) -> dict[str, Any]:
    """The gain-set document of a search's best."""
    best = result.best
    validation = validation_scenarios(spec)
    val_doc: dict[str, Any] = {}
    if validation:
        vobj = Objective(spec.controller, validation, spec.aggregation, spec.constraints, spec.substeps, executor)
        (vev,) = vobj.evaluate([best.gains])
        names = unique_names(validation)
        ok = []
        per: dict[str, dict[str, Any] | None] = {}
        metrics: list[dict[str, Any] | None] = list(vev.metrics) or [None] * len(validation)
        if vev.metrics and spec.substeps is None:
            metrics = list(converged_metrics(spec, validation, best.gains))
        for n, sc, m in zip(names, validation, metrics, strict=True):
            if m is None:
                per[n] = None
                ok.append(False)
                continue
            viol = scenario_violations(sc, m, Constraints())  # hard constraints only
            hard_ok = all(v <= 0 for v in viol.values())
            ok.append(hard_ok)
            per[n] = m | {"hard_constraints_met": hard_ok}
        rmse = [m["rmse_deg"] for m in per.values() if m and m["rmse_deg"] is not None]
        val_doc = {
            "n": len(validation),
            "hard_constraints_met_fraction": sum(ok) / len(ok),
            "rmse_deg_mean": sum(rmse) / len(rmse) if rmse else None,
            "rmse_deg_worst": max(rmse) if rmse else None,
            "scenarios": per,
            "scenario_sha256": [scenario_hash(sc) for sc in validation],
        }
    tuning_metrics = best.metrics or [{}] * len(tuning)  # [] when even the best was never simulated
    searched_metrics = tuning_metrics
    if best.metrics and spec.substeps is None:  # what the gain set reports: accurate by default
        tuning_metrics = converged_metrics(spec, tuning, best.gains)
    integration = integration_check(spec, tuning, best.gains, searched_metrics, result.fine_metrics)
    extra = {
        "integration": integration,
        "objective": {
            "aggregation": spec.aggregation.model_dump(),
            "value_rmse_deg": best.objective,
            "feasible": best.feasible,
            "violations": best.violations,
            "constraints": spec.constraints.model_dump(),
        },
        "validation": val_doc or None,
        "history": [{"simulations": s, "best_objective": v} for s, v in result.history],
        "importances": result.importances,
        "search": result.stats | {
            "strategy": spec.strategy.model_dump(by_alias=True), "executor": objective.executor.info(),
        },
    }
    provenance = {
        "spec": spec.model_dump(mode="json", by_alias=True),
        "seed": spec.seed,
        "budget": spec.budget.model_dump(),
        "wall_s": round(time.monotonic() - t0, 3),
    }
    return build_gainset(
        controller=spec.controller, gains=best.gains, tuning=tuning, tuning_metrics=tuning_metrics,
        extra=extra, provenance=provenance,
    )
