"""Accurate by default: the RK4 substeps at which a run's reported metrics have converged.

Every number a user reads (a simulation, a gain set's metrics and validation, a campaign's
predictions) must be within 0.5 % of the converged rmse. The step count that achieves it
depends on the scenario and on the gains (friction, a dead band and tuned optima below the
encoder step make it larger), so it is found per run: simulate at `n` and `2n` substeps
(`n` = `start`, 2 by default) and double until n, 2n and 4n agree in a row (`agree`: rmse
within `RMSE_TOLERANCE` relative, the largest angle within `MAX_DEG_TOLERANCE`); the finest
run's metrics are reported with its substeps. RK4's error falls ~16x per doubling, so agreement
within 0.25 % puts the finest within ~0.02 % of the limit wherever the error is in its
asymptotic range; where it is not (a quantiser count flipping, stick-slip), the doubling goes
on, and a run that never settles says so (`converged` false) instead of passing as accurate.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

RMSE_TOLERANCE = 2.5e-3  # relative change of rmse_deg between n and 2n substeps accepted
MAX_DEG_TOLERANCE = 5e-3  # [deg] change of max_deg accepted (the quantiser moves it by up to ~3e-3 at random)
MAX_SUBSTEPS = 32  # doubling stops here (the result says it did not converge)

Metrics = Mapping[str, Any]
EvaluateFn = Callable[[int, Sequence[int]], Sequence[Metrics]]
"""`evaluate(substeps, indices)`: the metrics of the runs `indices` at `substeps`."""


def agree(coarse: Metrics, fine: Metrics) -> bool:
    """Whether two runs of the same gains at n and 2n substeps agree (both diverged counts)."""
    if coarse.get("diverged") or fine.get("diverged"):
        return bool(coarse.get("diverged")) and bool(fine.get("diverged"))
    a, b = coarse.get("rmse_deg"), fine.get("rmse_deg")
    ma, mb = coarse.get("max_deg"), fine.get("max_deg")
    if a is None or b is None or ma is None or mb is None:
        return a is None and b is None
    if not (math.isfinite(a) and math.isfinite(b)):
        return False
    return abs(a - b) <= RMSE_TOLERANCE * abs(b) and abs(ma - mb) <= MAX_DEG_TOLERANCE


def converged(evaluate: EvaluateFn, n_runs: int, start: int = 2) -> list[tuple[dict[str, Any], int, bool]]:
    """Per run: (metrics at the substeps chosen, those substeps, converged) by doubling from
    `start` until three successive counts n, 2n, 4n agree pairwise in a row (at most
    `MAX_SUBSTEPS`); the finest run's metrics are returned. One agreeing pair is not enough:
    where the quantiser and stiction make the trajectory chaotic, two counts can agree by chance
    and the next one jump by 1 %. Runs that converged stop; the others go on together, so a batch
    costs one pass per doubling for the runs still open."""
    out: list[tuple[dict[str, Any], int, bool] | None] = [None] * n_runs
    n = max(1, start)
    open_runs = list(range(n_runs))
    prev = dict(zip(open_runs, evaluate(n, open_runs), strict=True))
    streak = dict.fromkeys(open_runs, 0)  # successive agreeing pairs so far
    while open_runs and 2 * n <= MAX_SUBSTEPS:
        cur = dict(zip(open_runs, evaluate(2 * n, open_runs), strict=True))
        still = []
        for i in open_runs:
            streak[i] = streak[i] + 1 if agree(prev[i], cur[i]) else 0
            if streak[i] >= 2:
                out[i] = (dict(cur[i]), 2 * n, True)
            else:
                still.append(i)
        open_runs, prev, n = still, cur, 2 * n
    for i in open_runs:
        out[i] = (dict(prev[i]), n, False)
    return [o for o in out if o is not None]
