"""Sensors and sampling (spec section 6; conventions in docs/simulation.md).

At each controller sample: the quantised angle (encoder), the load pressure in MPa plus seeded
Gaussian noise, and the velocity as a first-order low-pass of the backward difference of the
measured position (or the true velocity when the filter is off).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from models.scenario import Scenario

SENSOR_FIELDS = ("q_deg", "a_filter")


@dataclass(frozen=True)
class SensorStructure:
    quantised: bool  # encoder_resolution_deg > 0
    filtered: bool  # velocity_filter_hz > 0: velocity from the filtered difference

    @classmethod
    def of(cls, sc: Scenario) -> SensorStructure:
        return cls(sc.sensors.encoder_resolution_deg > 0, sc.sensors.velocity_filter_hz > 0)


def sensor_parameters(sc: Scenario) -> list[float]:
    """`(q_deg, a)`: the encoder step [deg] and the filter coefficient `Ts/(Ts + 1/(2 pi fc))`."""
    ts, fc = sc.sample_time_s, sc.sensors.velocity_filter_hz
    a = ts / (ts + 1.0 / (2 * math.pi * fc)) if fc > 0 else 1.0
    return [sc.sensors.encoder_resolution_deg, a]


def pressure_noise_mpa(sc: Scenario) -> NDArray[np.float64]:
    """The seeded noise sequence, one value per sample k = 0..N [MPa]."""
    rng = np.random.default_rng(sc.sensors.noise_seed)
    return sc.sensors.pressure_noise_mpa * rng.standard_normal(sc.n_samples + 1)


def quantise_position(st: SensorStructure, q_deg: Any, r: Any, xp: Any) -> Any:
    """Encoder reading as piston position [m]: `r * round(phi_deg/q) * q` (rad)."""
    if not st.quantised:
        return xp
    ratio = xp / r * (180 / ca.pi) / q_deg
    counts = ca.sign(ratio) * ca.floor(ca.fabs(ratio) + 0.5)
    return r * counts * q_deg * (ca.pi / 180)


def measure(
    st: SensorStructure,
    s: tuple[Any, Any],
    r: Any,
    ts: float,
    xp: Any,
    vp: Any,
    pl_pa: Any,
    noise_mpa: Any,
    x1m_prev: Any,
    v_prev: Any,
) -> tuple[Any, Any, Any]:
    """Measured `(x1 [m], x2 [m/s], x3 [MPa])`; `x1m_prev`, `v_prev` are the previous sample's."""
    q_deg, a = s
    x1 = quantise_position(st, q_deg, r, xp)
    x2 = v_prev + a * ((x1 - x1m_prev) / ts - v_prev) if st.filtered else vp
    return x1, x2, pl_pa / 1e6 + noise_mpa
