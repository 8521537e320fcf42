"""The notebook API: simulate one gain set, differentiate it, or evaluate many at once.

    >>> import tuner
    >>> r = tuner.simulate("paper-30m", tuner.PAPER_EXPERIMENT_GAINS)
    >>> r.metrics["rmse_deg"]
    >>> tuner.gradient("paper-ideal", tuner.PAPER_EXPERIMENT_GAINS).jacobian["rmse_deg"]["k1"]

`simulate` and `simulate_many` choose the RK4 substeps per scenario and gains unless told
(`tuner.converge`: doubled from 2 until the metrics agree), and say which they used.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.certificate import Certificate, certify
from models.design import DesignModel
from models.metrics import metrics_from_summary
from models.scenario import Scenario, load_scenario
from tuner.converge import converged
from tuner.gains import gain_vector, law, parse_gains
from tuner.rollout import (
    DEFAULT_SUBSTEPS,
    SIGNALS,
    CompiledModel,
    Inputs,
    compiled,
    for_runs,
    interprets,
    model_key,
)

ScenarioLike = str | Path | Mapping[str, Any] | Scenario


@dataclass(frozen=True)
class Prepared:
    """A scenario with its compiled model and numeric inputs."""

    scenario: Scenario
    controller: str
    model: CompiledModel
    inputs: Inputs

    def args(self, g: Any) -> tuple[Any, ...]:
        i = self.inputs
        return (g, i.p, i.cols, i.lim)

    def metrics(self, summary: NDArray[np.float64]) -> dict[str, Any]:
        return metrics_from_summary(self.scenario, np.asarray(summary).ravel(), self.inputs.t_ref_s)


_PREPARED: dict[tuple[str, str, int, bool], Prepared] = {}
_PREPARED_MAX = 64


def prepare(
    scenario: ScenarioLike, controller: str = "absmc", substeps: int = DEFAULT_SUBSTEPS, runs: int | None = None
) -> Prepared:
    """Validate, build (once) and cache everything one scenario x controller needs. `runs`: how
    many rollouts the caller will make (`tuner.rollout.for_runs` then picks compiled code or the
    virtual machine); None: compiled."""
    law(controller)
    sc = load_scenario(scenario if not isinstance(scenario, Mapping) else dict(scenario))
    key = model_key(sc, controller, substeps)
    vm = interprets(key, runs)
    cache_key = (json.dumps(sc.document(), sort_keys=True), controller, substeps, vm)
    if (hit := _PREPARED.get(cache_key)) is not None:
        return hit
    if len(_PREPARED) >= _PREPARED_MAX:
        _PREPARED.pop(next(iter(_PREPARED)))
    prep = Prepared(sc, controller, for_runs(key, runs or 0) if vm else compiled(key), Inputs.of(sc, key))
    _PREPARED[cache_key] = prep
    return prep


@dataclass(frozen=True)
class SimulationResult:
    """Metrics (spec section 9), certificate and sampled trajectories of one run."""

    scenario: Scenario
    controller: str
    gains: dict[str, float]
    metrics: dict[str, Any]
    certificate: Certificate
    signals: dict[str, str | NDArray[np.float64]] = field(repr=False)
    substeps: int = DEFAULT_SUBSTEPS  # RK4 steps per sample the run was made with
    converged: bool = True  # False: chosen substeps hit `tuner.converge.MAX_SUBSTEPS` undecided

    @property
    def t(self) -> NDArray[np.float64]:
        return self.signals["t_s"]  # type: ignore[return-value]

    @property
    def phi_deg(self) -> NDArray[np.float64]:
        return self.signals["phi_deg"]  # type: ignore[return-value]

    @property
    def phi_d_deg(self) -> NDArray[np.float64]:
        return self.signals["phi_d_deg"]  # type: ignore[return-value]

    @property
    def u(self) -> NDArray[np.float64]:
        return self.signals["u"]  # type: ignore[return-value]

    def to_dict(self, trajectories: bool = False) -> dict[str, Any]:
        out: dict[str, Any] = {
            "scenario": self.scenario.name,
            "controller": self.controller,
            "gains": self.gains,
            "metrics": self.metrics,
            "certificate": self.certificate.document(),
            "substeps": self.substeps,
            "substeps_converged": self.converged,
        }
        if trajectories:
            out["trajectories"] = {k: np.asarray(v).tolist() for k, v in self.signals.items()}
        return out


def _certificate(prep: Prepared, gains: dict[str, float]) -> Certificate:
    return certify(prep.controller, gains, DesignModel.from_nominal(prep.scenario.nominal).th1)


def simulate(
    scenario: ScenarioLike,
    gains: Mapping[str, Any],
    controller: str = "absmc",
    substeps: int | None = None,
) -> SimulationResult:
    """Simulate one gain set on one scenario (preset name, file, document or `Scenario`) at
    `substeps` RK4 steps per sample, or (None) at the substeps where its metrics converged."""
    g = parse_gains(controller, gains)
    ok, runs = True, None
    if substeps is None:
        _, substeps, ok = _converged(scenario, [g], controller)[0]
        runs = 1  # the model the check ran on (the same numbers, bit for bit)
    prep = prepare(scenario, controller, substeps, runs)
    summary, Y = prep.model.rollout_of(gain_vector(controller, g), prep.inputs)
    rows = dict(zip(prep.model.key.outputs, Y, strict=True))
    signals = {"t_s": prep.inputs.t_s, "phi_d_deg": prep.inputs.phi_d_deg, **rows}
    metrics = prep.metrics(summary) | ({"substeps": substeps} if runs is not None else {})
    return SimulationResult(prep.scenario, controller, g, metrics, _certificate(prep, g), signals, substeps, ok)


def simulate_many(
    scenario: ScenarioLike,
    gain_sets: Sequence[Mapping[str, Any]],
    controller: str = "absmc",
    substeps: int | None = None,
) -> list[dict[str, Any]]:
    """Metrics of many gain sets on one scenario (no trajectories), evaluated on 2 cores, at
    `substeps`, or (None) each at the substeps where its metrics converged (then each dict
    also holds `substeps`)."""
    parsed = [parse_gains(controller, g, field=f"gains.{i}") for i, g in enumerate(gain_sets)]
    if not parsed:
        return []
    if substeps is None:
        return [m | {"substeps": n} for m, n, _ in _converged(scenario, parsed, controller)]
    return _metrics_at(scenario, parsed, controller, substeps)


def _metrics_at(scenario: ScenarioLike, parsed: Sequence[dict[str, float]], controller: str,
                substeps: int, runs: int | None = None) -> list[dict[str, Any]]:
    prep = prepare(scenario, controller, substeps, runs)
    G = np.column_stack([gain_vector(controller, g) for g in parsed])
    S = prep.model.summaries(G, prep.inputs)
    return [prep.metrics(S[:, i]) for i in range(len(parsed))]


def _converged(scenario: ScenarioLike, parsed: Sequence[dict[str, float]],
               controller: str) -> list[tuple[dict[str, Any], int, bool]]:
    sc = prepare(scenario, controller, DEFAULT_SUBSTEPS).scenario

    def evaluate(n: int, idx: Sequence[int]) -> list[dict[str, Any]]:
        return _metrics_at(sc, [parsed[i] for i in idx], controller, n, len(idx))

    return converged(evaluate, len(parsed), DEFAULT_SUBSTEPS)


@dataclass(frozen=True)
class GradientResult:
    """`signals` (rmse_deg, max_deg, final_deg) and `jacobian[signal][gain]`."""

    signals: dict[str, float]
    jacobian: dict[str, dict[str, float]]
    matrix: NDArray[np.float64] = field(repr=False)  # shape (3, n_gains), rows SIGNALS


def gradient(
    scenario: ScenarioLike,
    gains: Mapping[str, Any],
    controller: str = "absmc",
    substeps: int = DEFAULT_SUBSTEPS,
) -> GradientResult:
    """Exact derivatives of rmse_deg, max_deg and final angle [deg] with respect to every gain."""
    prep = prepare(scenario, controller, substeps)
    g = parse_gains(controller, gains)
    sig_a, J_a = prep.model.jacobian_of(gain_vector(controller, g), prep.inputs)
    names = law(controller).all_gains
    jac = {s: dict(zip(names, map(float, J_a[i]), strict=True)) for i, s in enumerate(SIGNALS)}
    return GradientResult(dict(zip(SIGNALS, map(float, sig_a), strict=True)), jac, J_a)
