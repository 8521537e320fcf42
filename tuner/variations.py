"""Seeded Monte-Carlo variations of a scenario: plant truth, valve, loads and sensors."""

from __future__ import annotations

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
        out.append(scenario_from_document(doc, prefix=f"{label}.{i}"))
    return out
