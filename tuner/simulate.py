"""The notebook API: simulate one gain set, differentiate it, or evaluate many at once.

    >>> import tuner
    >>> r = tuner.simulate("paper-30m", tuner.PAPER_EXPERIMENT_GAINS)
    >>> r.metrics["rmse_deg"]
    >>> tuner.gradient("paper-ideal", tuner.PAPER_EXPERIMENT_GAINS).jacobian["rmse_deg"]["k1"]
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
from tuner.gains import gain_vector, law, parse_gains
from tuner.rollout import DEFAULT_SUBSTEPS, SIGNALS, CompiledModel, Inputs, compiled, model_key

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


_PREPARED: dict[tuple[str, str, int], Prepared] = {}
_PREPARED_MAX = 64


def prepare(scenario: ScenarioLike, controller: str = "absmc", substeps: int = DEFAULT_SUBSTEPS) -> Prepared:
    """Validate, build (once) and cache everything one scenario x controller needs."""
    law(controller)
    sc = load_scenario(scenario if not isinstance(scenario, Mapping) else dict(scenario))
    cache_key = (json.dumps(sc.document(), sort_keys=True), controller, substeps)
    if (hit := _PREPARED.get(cache_key)) is not None:
        return hit
    if len(_PREPARED) >= _PREPARED_MAX:
        _PREPARED.pop(next(iter(_PREPARED)))
    key = model_key(sc, controller, substeps)
    prep = Prepared(sc, controller, compiled(key), Inputs.of(sc, key))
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
    substeps: int = DEFAULT_SUBSTEPS,
) -> SimulationResult:
    """Simulate one gain set on one scenario (preset name, file, document or `Scenario`)."""
    prep = prepare(scenario, controller, substeps)
    g = parse_gains(controller, gains)
    summary, Y = prep.model.rollout_of(gain_vector(controller, g), prep.inputs)
    rows = dict(zip(prep.model.key.outputs, Y, strict=True))
    signals = {"t_s": prep.inputs.t_s, "phi_d_deg": prep.inputs.phi_d_deg, **rows}
    return SimulationResult(prep.scenario, controller, g, prep.metrics(summary), _certificate(prep, g), signals)


def simulate_many(
    scenario: ScenarioLike,
    gain_sets: Sequence[Mapping[str, Any]],
    controller: str = "absmc",
    substeps: int = DEFAULT_SUBSTEPS,
) -> list[dict[str, Any]]:
    """Metrics of many gain sets on one scenario (no trajectories), evaluated on 2 cores."""
    prep = prepare(scenario, controller, substeps)
    parsed = [parse_gains(controller, g, field=f"gains.{i}") for i, g in enumerate(gain_sets)]
    if not parsed:
        return []
    G = np.column_stack([gain_vector(controller, g) for g in parsed])
    S = prep.model.summaries(G, prep.inputs)
    return [prep.metrics(S[:, i]) for i in range(len(parsed))]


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
