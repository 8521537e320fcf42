"""Tracking metrics (spec section 9).

`summary_update` is the one definition: CasADi expressions that fold each sample into running
accumulators, compiled into the rollout loop, so a rollout returns a few numbers per gain set and
needs no trajectories; `summary_finish` turns the accumulators into the `SUMMARY` vector.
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


# Running accumulators of the summary, updated once per sample inside the compiled loop (so a
# rollout needs no trajectories for its metrics): sample count, sum of squared errors [deg^2],
# max angle [deg] and its time [s], last angle [deg], max |error| [deg], sum |u_k - u_k-1|, previous u, count of
# saturated samples, 1 + last index outside the in-place window, max |xp| [m], checksum.
ACCUMULATORS = ("k", "sse", "max_phi", "t_max_phi", "last_phi", "max_abs_err", "sum_abs_du", "u_prev", "n_sat", "last_out",
                "max_abs_xp", "checksum")


def summary_start() -> list[float]:
    """The accumulators before the first sample."""
    return [0.0, 0.0, -math.inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]


def summary_update(acc: Any, t: Any, phi: Any, phi_d: Any, u: Any, xp: Any, qr: Any, low: Any, high: Any) -> list[Any]:
    """One sample at time t [s] of angle [deg], reference [deg], flow demand u [m^3/s] and piston position
    [m] folded into the accumulators (a list in `ACCUMULATORS` order); `qr` the rated flow,
    `[low, high]` the in-place window [deg]. CasADi operations: compiled into the loop."""
    k, sse, max_phi, t_max_phi, _, max_abs_err, sum_abs_du, u_prev, n_sat, last_out, max_abs_xp, checksum = acc
    err = phi - phi_d
    inside = (phi >= low) * (phi <= high)
    return [
        k + 1,
        sse + err * err,
        ca.fmax(max_phi, phi),
        ca.if_else(phi > max_phi, t, t_max_phi),
        phi,
        ca.fmax(max_abs_err, ca.fabs(err)),
        sum_abs_du + ca.if_else(k > 0, ca.fabs(u - u_prev), 0),
        u,
        n_sat + (ca.fabs(u) >= qr),
        ca.if_else(inside, last_out, k + 1),
        ca.fmax(max_abs_xp, ca.fabs(xp)),
        checksum + phi + u + xp,
    ]


def summary_finish(acc: Any) -> Any:
    """Accumulators after the last sample -> the `SUMMARY` column (`last_out` is 1 + the last
    sample index outside the window, 0 if none; `checksum` is non-finite if any sample was)."""
    k, sse, max_phi, _, last_phi, max_abs_err, sum_abs_du, _, n_sat, last_out, max_abs_xp, checksum = acc
    return ca.vertcat(ca.sqrt(sse / k), max_phi, last_phi, max_abs_err, sum_abs_du, n_sat / k, last_out,
                      max_abs_xp, checksum)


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
