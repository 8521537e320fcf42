"""Evaluation of candidate gain sets over a scenario set: hard constraints, user constraints,
aggregated objective, and the simulation count (the budget's currency).

A gain set failing the certificate (non-positive gain, Q not positive definite) is rejected
before any simulation. Admissible candidates are simulated in batches through the evaluation
seam (`tuner.executor`: local threads by default, or a Dask cluster); results come back and are
reduced in (candidate, scenario) order, so they do not depend on where they ran.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from models.certificate import certify
from models.design import DesignModel
from models.scenario import Scenario
from tuner.executor import GRADIENT_COST, Executor, LocalExecutor, ScenarioBlock
from tuner.gains import gain_vector, law, parse_gains
from tuner.jobspec import Aggregation, Constraints
from tuner.rollout import DEFAULT_SUBSTEPS, build_models, model_key
from tuner.simulate import Prepared, prepare

INFEASIBLE = 100.0  # penalised objective offset for infeasible (simulated) candidates [deg]
NOT_ADMISSIBLE = 1000.0  # ... and for candidates rejected by the certificate


@dataclass(frozen=True)
class Evaluation:
    gains: dict[str, float]
    admissible: bool
    objective: float | None  # aggregated rmse_deg (None: not simulated or diverged)
    violations: dict[str, float]  # name -> amount (> 0 violated), over all scenarios
    metrics: list[dict[str, Any]] = field(repr=False)

    @property
    def feasible(self) -> bool:
        return self.admissible and self.objective is not None and not any(v > 0 for v in self.violations.values())

    @property
    def violation(self) -> float:
        return float(sum(max(v, 0.0) for v in self.violations.values()))

    @property
    def penalised(self) -> float:
        """Objective for samplers without constraint support (feasible values stay as they are)."""
        if not self.admissible:
            return NOT_ADMISSIBLE + self.violation
        if self.feasible:
            return float(self.objective)  # type: ignore[arg-type]
        return INFEASIBLE + min(self.objective or INFEASIBLE, INFEASIBLE) + 10 * self.violation


def aggregate(values: Sequence[float], agg: Aggregation) -> float:
    if agg.kind == "nominal":
        k = agg.nominal_scenarios
        rest = max(values[k:], default=0.0) / agg.worst_within if agg.worst_within else 0.0
        return float(max(*values[:k], rest))
    v = np.sort(np.asarray(values, dtype=float))[::-1]
    if agg.kind == "mean":
        return float(v.mean())
    if agg.kind == "worst":
        return float(v[0])
    k = max(1, math.ceil(agg.alpha * v.size))
    return float(v[:k].mean())


def scenario_violations(sc: Scenario, m: Mapping[str, Any], c: Constraints) -> dict[str, float]:
    """Amounts by which one run violates the hard and user constraints (<= 0: met)."""
    if m["diverged"]:
        return {"diverged": 1.0}
    lim = sc.limits
    final = m["final_err_deg"] + sc.reference.target_deg
    out = {
        "max_angle": m["max_deg"] - (lim.max_angle_deg - c.angle_margin_deg),
        "final_angle": max(lim.in_place_low_deg - final, final - lim.in_place_high_deg),
    }
    if c.u_tv_max is not None:
        out["u_tv"] = (m["u_tv"] - c.u_tv_max) / c.u_tv_max
    if c.sat_frac_max is not None:
        out["sat_frac"] = m["sat_frac"] - c.sat_frac_max
    if c.t_in_place_max_s is not None:
        t = m["t_in_place_s"]
        out["t_in_place"] = 10.0 if t is None else t - c.t_in_place_max_s
    return out


class Objective:
    """Evaluates gain sets over the tuning scenarios and counts simulations."""

    def __init__(
        self,
        controller: str,
        scenarios: Sequence[Scenario],
        aggregation: Aggregation | None = None,
        constraints: Constraints | None = None,
        substeps: int | None = None,
        executor: Executor | None = None,
    ) -> None:
        self.controller = controller
        self.law = law(controller)
        self.scenarios = list(scenarios)
        self.aggregation = aggregation or Aggregation()
        self.constraints = constraints or Constraints()
        n = substeps or DEFAULT_SUBSTEPS
        build_models(model_key(sc, controller, n) for sc in self.scenarios)  # structures side by side
        self.preps: list[Prepared] = [prepare(sc, controller, n) for sc in scenarios]
        self.th1 = [DesignModel.from_nominal(sc.nominal).th1 for sc in scenarios]
        self.block = ScenarioBlock(self.preps)
        self.executor: Executor = executor or LocalExecutor()
        self.simulations = 0  # rollouts + GRADIENT_COST x gradient evaluations
        self.rollouts = 0
        self.gradients = 0
        self.rejected = 0  # candidates refused by the certificate, never simulated
        self.started = time.monotonic()
        # [deg] per scenario, added to the largest angle before the angle limit is checked: what
        # the search measured the converged run to exceed its own substeps' run by
        # (`tuner.search.Search._substep_gap`); zero unless set.
        self.angle_offsets_deg: list[float] = [0.0] * len(self.scenarios)

    def evaluate(self, candidates: Sequence[Mapping[str, float]]) -> list[Evaluation]:
        parsed = [parse_gains(self.controller, g) for g in candidates]
        certs = [[certify(self.controller, g, th1) for th1 in self.th1] for g in parsed]
        ok = [i for i, c in enumerate(certs) if all(x.admissible for x in c)]
        self.rejected += len(parsed) - len(ok)
        per: dict[int, list[dict[str, Any]]] = {i: [] for i in ok}
        if ok:
            G = np.column_stack([gain_vector(self.controller, parsed[i]) for i in ok])
            S = self.executor.summaries(self.block, G)  # [scenario, summary, candidate]
            for k, prep in enumerate(self.preps):
                for j, i in enumerate(ok):
                    per[i].append(prep.metrics(S[k, :, j]))
            self.rollouts += len(ok) * len(self.preps)
            self.simulations += len(ok) * len(self.preps)
        out = []
        for i, g in enumerate(parsed):
            if i not in per:
                cert = certs[i][0]
                minors = cert.q_minors or (0.0,)
                amount = 1.0 + (max(0.0, -min(minors)) if cert.gains_positive else 1.0)
                out.append(Evaluation(g, False, None, {"certificate": amount}, []))
                continue
            out.append(self.score(g, per[i]))
        return out

    def rescore(self, e: Evaluation) -> Evaluation:
        """`e` judged again from its metrics (no simulation): after `angle_offsets_deg` changed."""
        return self.score(e.gains, e.metrics) if e.admissible and e.metrics else e

    def score(self, g: dict[str, float], metrics: list[dict[str, Any]],
              angle_offsets_deg: Sequence[float] | None = None) -> Evaluation:
        """The evaluation of gains `g` from their metrics per scenario (no simulation), with
        `angle_offsets_deg` (default: the objective's own) added to each largest angle."""
        viol: dict[str, float] = {}
        offsets = self.angle_offsets_deg if angle_offsets_deg is None else angle_offsets_deg
        for sc, m, off in zip(self.scenarios, metrics, offsets, strict=True):
            for k, v in scenario_violations(sc, m, self.constraints).items():
                if k == "max_angle":
                    v += off
                viol[k] = max(viol.get(k, -math.inf), v)
        rmse = [m["rmse_deg"] for m in metrics]
        obj = None if any(r is None for r in rmse) else aggregate(rmse, self.aggregation)
        return Evaluation(g, True, obj, viol, metrics)

    def jacobians(self, gains: Mapping[str, float]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per scenario: (signals [rmse, max, final], J [3 x n_gains]) of one gain set."""
        return self.jacobians_many([gains])[0]

    def jacobians_many(self, candidates: Sequence[Mapping[str, float]]) -> list[list[tuple[np.ndarray, np.ndarray]]]:
        """`jacobians` of several gain sets in one call of the executor: out[candidate][scenario]."""
        G = np.column_stack([gain_vector(self.controller, parse_gains(self.controller, g)) for g in candidates])
        out = self.executor.jacobians(self.block, G)
        self.gradients += len(self.preps) * len(candidates)
        self.simulations += GRADIENT_COST * len(self.preps) * len(candidates)
        return out

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self.started
