"""Seeded Monte-Carlo variations of a scenario: plant truth, valve, loads, sensors and (when
asked for) the rig effects of spec section 12."""

from __future__ import annotations

from typing import Any

import numpy as np

from models.scenario import Scenario, scenario_from_document
from tuner.jobspec import MonteCarlo, resolve_scenario


def draw_scenarios(mc: MonteCarlo, label: str) -> list[Scenario]:
    """`mc.draws` scenarios around `mc.base`, named `{label}-{i}`; same spec and seed -> same draws."""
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
