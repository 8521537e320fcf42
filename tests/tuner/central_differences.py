"""Exact gain gradients against central differences, for the tests of the rollout's effects."""

from __future__ import annotations

from typing import Any

import tuner
from tuner.rollout import DEFAULT_SUBSTEPS

TUNED = ("k1", "k2", "k3", "c1", "c2", "tau2", "tau3", "tau4", "b")
SIGNAL_OF = {"rmse_deg": lambda m: m["rmse_deg"], "max_deg": lambda m: m["max_deg"],
             "final_deg": lambda m: m["final_err_deg"] + 95}


def check_gradients(sc: Any, gains: dict[str, float], rel_h: float = 1e-4, rel_tol: float = 1e-4) -> int:
    """Assert that every non-negligible entry of `tuner.gradient` agrees with a central
    difference at `rel_h` (the differences run as one batch at the gradient's own substeps);
    returns how many entries were checked."""
    exact = tuner.gradient(sc, gains)
    steps = {g: rel_h * abs(gains[g]) for g in TUNED}
    sets = [dict(gains, **{g: gains[g] + s * steps[g]}) for g in TUNED for s in (1, -1)]
    runs = tuner.simulate_many(sc, sets, substeps=DEFAULT_SUBSTEPS)
    checked = 0
    for signal, row in exact.jacobian.items():
        scale = max(abs(row[g]) for g in TUNED)
        for j, g in enumerate(TUNED):
            h = steps[g]
            # "~0": next to the other gains, or too small a change for double-precision differences
            if abs(row[g]) < 1e-3 * scale or abs(row[g] * h) < 1e-8 * abs(exact.signals[signal]):
                continue
            fd = (SIGNAL_OF[signal](runs[2 * j]) - SIGNAL_OF[signal](runs[2 * j + 1])) / (2 * h)
            assert abs(fd - row[g]) <= rel_tol * abs(row[g]), (signal, g, row[g], fd)
            checked += 1
    return checked
