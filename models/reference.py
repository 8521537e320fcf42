"""Reference trajectories (spec section 5): pure NumPy, evaluated on the sample grid."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from models.scenario import QuinticReference


def quintic_deg(ref: QuinticReference, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angle and its first three time derivatives, shape (4, len(t)), in deg, deg/s, deg/s^2, deg/s^3.

    `phi_d = start + (target - start) (10 s^3 - 15 s^4 + 6 s^5)`, `s = t/T` clipped to [0, 1];
    all derivatives are zero after `T`.
    """
    T = ref.move_time_s
    s = np.clip(np.asarray(t_s, dtype=float) / T, 0.0, 1.0)
    inside = (t_s >= 0) & (t_s <= T)
    amp = ref.target_deg - ref.start_deg
    p = ref.start_deg + amp * (10 * s**3 - 15 * s**4 + 6 * s**5)
    d1 = amp * (30 * s**2 - 60 * s**3 + 30 * s**4) / T
    d2 = amp * (60 * s - 180 * s**2 + 120 * s**3) / T**2
    d3 = amp * (60 - 360 * s + 360 * s**2) / T**3
    return np.vstack([p, d1 * inside, d2 * inside, d3 * inside])


def entry_time_s(
    t_s: NDArray[np.float64], angle_deg: NDArray[np.float64], low_deg: float, high_deg: float
) -> float | None:
    """Earliest sample time after which `angle` stays in [low, high] to the end (None: never)."""
    inside = (angle_deg >= low_deg) & (angle_deg <= high_deg)
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    first = 0 if outside.size == 0 else int(outside[-1]) + 1
    return float(t_s[first])
