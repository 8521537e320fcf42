"""Tracking metrics (spec section 9).

`summary_expr` is the one definition: CasADi expressions over the sampled trajectories, compiled
into the rollout so a batch returns a few numbers per gain set, not trajectories.
`metrics_from_summary` turns that vector into the section-9 table.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from models.reference import entry_time_s
from models.scenario import Scenario

METRIC_NAMES = (
    "rmse_deg",
    "rmse_pct",
    "max_deg",
    "final_err_deg",
    "max_abs_err_deg",
    "t_in_place_s",
    "time_err_pct",
    "u_tv",
    "sat_frac",
    "diverged",
)
SUMMARY = ("rmse_deg", "max_deg", "final_deg", "max_abs_err_deg", "u_tv", "sat_frac", "last_out", "max_abs_xp", "checksum")


def summary_expr(phi: Any, phi_d: Any, u: Any, xp: Any, qr: Any, low: Any, high: Any) -> Any:
    """Row vectors (1 x n) of angle [deg], reference [deg], flow demand, piston position ->
    the `SUMMARY` column. `last_out` is 1 + the last sample index outside [low, high] (0: none)."""
    n = phi.numel()
    err = phi - phi_d
    du = u[:, 1:] - u[:, : n - 1]
    inside = (phi >= low) * (phi <= high)
    index1 = ca.DM(np.arange(1, n + 1)).T
    return ca.vertcat(
        ca.sqrt(ca.sumsqr(err) / n),
        ca.mmax(phi),
        phi[n - 1],
        ca.mmax(ca.fabs(err)),
        ca.sum2(ca.fabs(du)),
        ca.sum2(ca.fabs(u) >= qr) / n,
        ca.mmax((1 - inside) * index1),
        ca.mmax(ca.fabs(xp)),
        ca.sum2(phi) + ca.sum2(u) + ca.sum2(xp),
    )


def metrics_from_summary(sc: Scenario, summary: NDArray[np.float64], t_ref_s: float | None) -> dict[str, Any]:
    """The section-9 table from a `SUMMARY` vector. A diverged run (state non-finite or
    `|xp| > 10 r pi`) reports `diverged: true` and nulls elsewhere."""
    s = dict(zip(SUMMARY, map(float, summary), strict=True))
    envelope = 10 * sc.kinematics.lever_arm_m * math.pi
    if not all(math.isfinite(v) for v in s.values()) or s["max_abs_xp"] > envelope:
        return {name: None for name in METRIC_NAMES} | {"diverged": True}
    n = sc.n_samples + 1
    ref = sc.reference
    span = abs(ref.target_deg - ref.start_deg) or 1.0
    last_out = round(s["last_out"])
    t_in = None if last_out >= n else last_out * sc.sample_time_s
    time_err = None if t_in is None or t_ref_s is None else 100 * abs(t_in - t_ref_s) / ref.move_time_s
    return {
        "rmse_deg": s["rmse_deg"],
        "rmse_pct": 100 * s["rmse_deg"] / span,
        "max_deg": s["max_deg"],
        "final_err_deg": s["final_deg"] - ref.target_deg,
        "max_abs_err_deg": s["max_abs_err_deg"],
        "t_in_place_s": t_in,
        "time_err_pct": time_err,
        "u_tv": s["u_tv"],
        "sat_frac": s["sat_frac"],
        "diverged": False,
    }


def reference_entry_s(sc: Scenario, t_s: NDArray[np.float64], phi_d_deg: NDArray[np.float64]) -> float | None:
    """`t_ref`: the reference's own entry time into the in-place window."""
    return entry_time_s(t_s, phi_d_deg, sc.limits.in_place_low_deg, sc.limits.in_place_high_deg)
