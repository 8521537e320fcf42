"""Sensors and sampling (spec sections 6 and 14; conventions in docs/simulation.md).

At each controller sample: the quantised angle (encoder), read `encoder_latency_samples` samples
late, the load pressure in MPa through the transducer's first-order lag plus seeded Gaussian
noise, and the velocity as a first-order low-pass of the backward difference of the measured
position (or the true velocity when the filter is off).

Sensor state carried from sample to sample (`SensorStructure.n_states`, after the closed loop's
`x1m_prev, v_prev`): the lagged pressure `pf_{k-1}` [MPa] (lag on), then the last `n` quantised
positions [m], oldest first (latency n > 0).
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
LAG_FIELDS = ("tp",)  # the pressure transducer's lag [s], after SENSOR_FIELDS when the lag is on


@dataclass(frozen=True)
class SensorStructure:
    quantised: bool  # encoder_resolution_deg > 0
    filtered: bool  # velocity_filter_hz > 0: velocity from the filtered difference
    pressure_lag: bool = False  # pressure_lag_s > 0 (spec section 14)
    latency_samples: int = 0  # encoder_latency_samples (spec section 14)

    @classmethod
    def of(cls, sc: Scenario) -> SensorStructure:
        s = sc.sensors
        return cls(s.encoder_resolution_deg > 0, s.velocity_filter_hz > 0, s.pressure_lag_s > 0, s.encoder_latency_samples)

    @property
    def n_parameters(self) -> int:
        """Length of `sensor_parameters`."""
        return len(SENSOR_FIELDS) + len(LAG_FIELDS) * self.pressure_lag

    @property
    def n_states(self) -> int:
        """Sensor states beyond `x1m_prev, v_prev`: the lagged pressure, the latency register."""
        return int(self.pressure_lag) + self.latency_samples


def sensor_parameters(sc: Scenario) -> list[float]:
    """`(q_deg, a[, tp])`: the encoder step [deg], the velocity filter coefficient
    `Ts/(Ts + 1/(2 pi fc))` and, lag on, the pressure lag `tp` [s]."""
    ts, fc = sc.sample_time_s, sc.sensors.velocity_filter_hz
    a = ts / (ts + 1.0 / (2 * math.pi * fc)) if fc > 0 else 1.0
    out = [sc.sensors.encoder_resolution_deg, a]
    if SensorStructure.of(sc).pressure_lag:
        out.append(sc.sensors.pressure_lag_s)
    return out


def pressure_lag(pf_prev: Any, pl_mpa: Any, tp: Any, ts: float) -> Any:
    """One sample of the transducer lag (spec section 14): `pf_prev + a (PL - pf_prev)`,
    `a = Ts/(Ts + tp)` [MPa]."""
    return pf_prev + (ts / (ts + tp)) * (pl_mpa - pf_prev)


def latency_shift(register: list[Any], x1q: Any) -> tuple[Any, list[Any]]:
    """The encoder latency as a shift register (oldest first): the reading of this sample and
    the register after this sample's quantised position is pushed (no latency: `x1q` itself)."""
    if not register:
        return x1q, []
    return register[0], [*register[1:], x1q]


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
    s: tuple[Any, ...],
    r: Any,
    ts: float,
    xp: Any,
    vp: Any,
    pl_pa: Any,
    noise_mpa: Any,
    x1m_prev: Any,
    v_prev: Any,
    sensor_state: list[Any] | None = None,
) -> tuple[Any, Any, Any, list[Any]]:
    """Measured `(x1 [m], x2 [m/s], x3 [MPa])` and the next sensor state; `x1m_prev`, `v_prev`
    are the previous sample's readings, `sensor_state` as in the module docstring."""
    q_deg, a = s[0], s[1]
    state = list(sensor_state or [])
    x1q = quantise_position(st, q_deg, r, xp)
    nxt: list[Any] = []
    pl_mpa = pl_pa / 1e6
    if st.pressure_lag:
        pl_mpa = pressure_lag(state[0], pl_mpa, s[2], ts)
        nxt.append(pl_mpa)
        state = state[1:]
    x1, register = latency_shift(state, x1q)
    x2 = v_prev + a * ((x1 - x1m_prev) / ts - v_prev) if st.filtered else vp
    return x1, x2, pl_mpa + noise_mpa, nxt + register


def initial_sensor_state(st: SensorStructure, s: tuple[Any, ...], r: Any, xp0: Any, pl0_pa: Any) -> list[Any]:
    """The sensor state before sample 0: `pf_{-1} = PL_0` (so `pf_0 = PL_0`) and the latency
    register full of the initial quantised position (sample `max(k - n, 0)` for k < n)."""
    out: list[Any] = [pl0_pa / 1e6] if st.pressure_lag else []
    return out + [quantise_position(st, s[0], r, xp0)] * st.latency_samples
