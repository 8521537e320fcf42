"""A step from gains that ran safely on the rig toward newly tuned ones (a trust region around
proven gains, `tuner.campaign.keep_proven`).

When a round's newly tuned gains cannot be called safe on the model, the round need not fall back
to the last round's gains whole: part of the way toward the new gains, the model's error is
closer to what the run logged with the proven gains measured, and its spread over the
calibration's draws is closer to theirs. `blend` gives the gains a fraction `alpha` of the way
on the straight line between them, and `step_toward` judges each fraction of `STEP_FRACTIONS`
in turn, largest first, with the same judgement as any gain set, keeping the first that is safe
and predicted to track better than the proven gains.

Why a straight line in the gains, not in their logarithms: on spool55-latency-sag-drift round 1
(2026-12-24; proven gains at 0.287 deg on the rig, the tuned ones not safe on the model) the
adaptation rate `tau3` fell from 9.4e5 to 6.9 and `tau2` from 160 to 19. A tenth of the way in
the logarithms already broke the rig (95.27 deg; the model refused it too), while a quarter of
the way on the straight line, which keeps the adaptation fast, was safe on the model and held on
the rig at 0.201 deg (1.09x the rig's stored optimum). Of the fractions judged there (0.05 to
0.75 on both lines) the model's verdict matched the rig's in all but one (the straight line's
0.5: refused on the model, held on the rig). `tuner.campaign.keep_proven` takes no step after
the rig refuted a model-error corner: on another round 1 of that rig, which refuted two, a step
0.05 passed every scenario left and broke the limit on the rig (95.224 deg; docs/campaign.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

STEP_FRACTIONS = (0.5, 0.25, 0.1, 0.05)  # of the way from the proven gains to the new ones, tried in turn


def blend(old: Mapping[str, float], new: Mapping[str, float], alpha: float) -> dict[str, float]:
    """The gains `alpha` (0: `old`, 1: `new`) of the way from `old` to `new` on the straight line
    between them, per gain. A gain in only one of them keeps its value."""
    return {name: ((1 - alpha) * float(old[name]) + alpha * float(new[name])) if name in old and name in new
            else float(old.get(name, new.get(name, 0.0))) for name in {**old, **new}}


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
