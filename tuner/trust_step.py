"""A step from gains that ran safely on the rig toward newly tuned ones (a trust region around
proven gains, `tuner.campaign.keep_proven`).

When a round's newly tuned gains cannot be called safe on the model, the round need not fall back
to the last round's gains whole: part of the way toward the new gains, the model's error is
closer to what the run logged with the proven gains measured, and its spread over the
calibration's draws is closer to theirs. `blend` gives the gains a fraction `alpha` of the way
(geometric where both are positive: the gains span decades; arithmetic where one is 0, e.g. a
switching term or an adaptation rate that is off), and `step_toward` judges each fraction of
`STEP_FRACTIONS` in turn, largest first, with the same judgement as any gain set, keeping the
first that is safe and predicted to track better than the proven gains.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

STEP_FRACTIONS = (0.5, 0.25)  # of the way from the proven gains to the new ones, tried in turn


def blend(old: Mapping[str, float], new: Mapping[str, float], alpha: float) -> dict[str, float]:
    """The gains `alpha` (0: `old`, 1: `new`) of the way from `old` to `new`, per gain: geometric
    when both are positive, arithmetic otherwise. A gain in only one of them keeps its value."""
    out: dict[str, float] = {}
    for name in {**old, **new}:
        if name not in new or name not in old:
            out[name] = float(old.get(name, new.get(name, 0.0)))
            continue
        a, b = float(old[name]), float(new[name])
        out[name] = (math.exp((1 - alpha) * math.log(a) + alpha * math.log(b)) if a > 0 and b > 0
                     else (1 - alpha) * a + alpha * b)
    return out


Judged = tuple[dict[str, Any], bool, str, dict[str, Any], float]  # gain set, safe, why, predicted, objective


def step_toward(old: Mapping[str, float], new: Mapping[str, float], judge: Callable[[dict[str, float]], Judged],
                beat: float, fractions: tuple[float, ...] = STEP_FRACTIONS,
                say: Callable[[str], None] = lambda _m: None) -> tuple[Judged | None, float | None, list[dict[str, Any]]]:
    """The first of `blend(old, new, f)` for f in `fractions` that `judge` calls safe with an
    objective below `beat` (the proven gains'): (its judgement, f, every step tried) or (None,
    None, steps). Each step tried: fraction, gains, safe, why, objective [deg]."""
    tried: list[dict[str, Any]] = []
    for f in fractions:
        gains = blend(old, new, f)
        judged = judge(gains)
        _, safe, why, _, objective = judged
        tried.append({"fraction": f, "gains": gains, "safe": safe, "reason": why,
                      "objective_deg": objective if math.isfinite(objective) else None})
        say(f"a step {f:g} of the way toward the tuned gains: "
            + (f"safe, predicted {objective:.4g} deg against {beat:.4g}" if safe else f"not safe ({why})"))
        if safe and objective < beat:
            return judged, f, tried
    return None, None, tried
