"""Seeded Monte-Carlo variations of a scenario: plant truth, valve, loads, sensors and (when
asked for) the rig effects of spec section 12."""

from __future__ import annotations

from typing import Any

import numpy as np

from models.errors import InvalidInput
from models.scenario import Scenario, scenario_from_document
from tuner.jobspec import MonteCarlo, resolve_calibration, resolve_scenario

MAX_REDRAWS = 100


def draw_scenarios(mc: MonteCarlo, label: str) -> list[Scenario]:
    """`mc.draws` scenarios around `mc.base`, named `{label}-{i}`; same spec and seed -> same draws."""
    if mc.from_calibration is not None:
        return draw_from_calibration(mc, label)
    base = resolve_scenario(mc.base, f"{label}.base").document()
    rng = np.random.default_rng(mc.seed)
    out = []
    for i in range(mc.draws):
        doc = {**base, "name": f"{label}-{i}"}
        doc["truth_factors"] = {
            k: float(rng.uniform(mc.truth_factors.low, mc.truth_factors.high)) for k in base["truth_factors"]
        }
        doc["valve"] = {**base["valve"], "time_constant_s": float(rng.uniform(mc.valve_time_constant_s.low, mc.valve_time_constant_s.high))}
        loads = []
        for term in base["load"]:
            term = dict(term)
            scale = float(rng.uniform(mc.load_scale.low, mc.load_scale.high))
            for amp in ("force_n", "amplitude_n", "coefficient_n_m_s2"):
                if amp in term:
                    term[amp] = term[amp] * scale
            loads.append(term)
        doc["load"] = loads
        doc["sensors"] = {
            **base["sensors"],
            "encoder_resolution_deg": float(rng.uniform(mc.encoder_resolution_deg.low, mc.encoder_resolution_deg.high)),
            "pressure_noise_mpa": float(rng.uniform(mc.pressure_noise_mpa.low, mc.pressure_noise_mpa.high)),
            "noise_seed": int(rng.integers(0, 2**31 - 1)),
        }
        _draw_rig_effects(mc, base, doc, rng)
        out.append(scenario_from_document(doc, prefix=f"{label}.{i}"))
    return out


def _draw_rig_effects(mc: MonteCarlo, base: dict[str, Any], doc: dict[str, Any], rng: np.random.Generator) -> None:
    """Draw the rig effects the block names into `doc` (after every other draw of this scenario, so
    blocks without them draw exactly what they did before)."""
    if mc.friction_scale is not None:
        scale = float(rng.uniform(mc.friction_scale.low, mc.friction_scale.high))
        fr = dict(base["friction"])
        fr["coulomb_n"], fr["static_n"] = fr["coulomb_n"] * scale, fr["static_n"] * scale
        doc["friction"] = fr
    if mc.deadband_fraction is not None:
        doc["valve"]["deadband_fraction"] = float(rng.uniform(mc.deadband_fraction.low, mc.deadband_fraction.high))
    if (delays := mc.delays()) is not None:
        doc["control_delay_samples"] = int(delays[int(rng.integers(0, len(delays)))])


def draw_from_calibration(mc: MonteCarlo, label: str) -> list[Scenario]:
    """`mc.draws` scenarios around a calibration's fitted scenario: every fitted parameter drawn
    uniformly (and independently) from its 95 % interval, clipped to its fit bounds; an integer
    (the delay, whose interval is one value) kept; a fresh sensor noise seed per draw."""
    from tuner.calibrate import set_paths

    assert mc.from_calibration is not None
    cal = resolve_calibration(mc.from_calibration, f"{label}.from_calibration")
    base = scenario_from_document(cal["scenario"], prefix=f"{label}.from_calibration.scenario").model_dump(mode="json")
    rng = np.random.default_rng(mc.seed)
    out = []
    fitted = [(path, p) for path, p in sorted(cal["parameters"].items())
              if not (isinstance(p.get("estimate"), int) and not isinstance(p.get("estimate"), bool))]
    for i in range(mc.draws):
        for _ in range(MAX_REDRAWS):  # a draw breaking a scenario rule (e.g. Fs >= Fc) is redrawn
            values = []
            for path, p in fitted:  # searched integers (the delay) keep the fitted value
                lo, hi = (float(v) for v in p["ci95"])
                bounds = p.get("bounds") or [lo, hi]
                values.append((path, float(np.clip(rng.uniform(lo, hi), bounds[0], bounds[1]))))
            doc = set_paths(base, values)  # a derived path (friction.static_excess_n) after its fields
            doc = {**doc, "name": f"{label}-{i}", "sensors": {**doc["sensors"], "noise_seed": int(rng.integers(0, 2**31 - 1))}}
            try:
                out.append(scenario_from_document(doc, prefix=f"{label}.{i}"))
                break
            except InvalidInput:
                continue
        else:
            raise InvalidInput(f"{label}.from_calibration", f"no valid scenario in {MAX_REDRAWS} draws from the intervals")
    return out
