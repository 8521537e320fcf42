"""Model-based sliding-mode baselines on the third-order design model (paper's SMC, SMC+DOB).

Sliding surface on the position error and its model-estimated derivatives:

    e1 = x1 - x1d,  e1' = x2 - x1d',  a = th1 x3 - th2 x2 + Dh,  e1'' = a - x1d''
    s  = c1 e1 + c2 e1' + e1''

Imposing `s' = -k s - eta sat(s/phi_b)` on the design model (with `Dh' ~ 0`) gives

    u = (-k s - eta sat(s/phi_b) - c1 e1' - c2 e1'' + th2 a + x1d''') / (th1 th5)
        + (th3 x2 + th4 x3) / th5

`smc`: no observer (`Dh = 0`). `smc_dob`: `Dh = z + b x2` from the disturbance observer of the
ABSMC (same exact ZOH update, with the nominal `th2`), started rest-consistent.
Units: c1 [1/s^2], c2 [1/s], k [1/s], eta [m/s^3], phi_b [m/s^2], b [1/s].
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from models.controllers.base import (
    ControllerLaw,
    Gains,
    Measurement,
    Reference,
    Theta,
    observer_start,
    observer_update,
    sat,
)


def _law(g: Gains, th: Theta, m: Measurement, r: Reference, dh: Any) -> tuple[Any, Any]:
    e1 = m.x1 - r.x1d
    e1_dot = m.x2 - r.d1
    a = th.th1 * m.x3 - th.th2 * m.x2 + dh
    e1_ddot = a - r.d2
    s = g["c1"] * e1 + g["c2"] * e1_dot + e1_ddot
    v = -g["k"] * s - g["eta"] * sat(s / g["phi_b"]) - g["c1"] * e1_dot - g["c2"] * e1_ddot
    u = (v + th.th2 * a + r.d3) / (th.th1 * th.th5) + (th.th3 * m.x2 + th.th4 * m.x3) / th.th5
    return u, s


def _smc_step(
    g: Gains, th: Theta, m: Measurement, r: Reference, state: Sequence[Any], ts: float
) -> tuple[Any, list[Any], dict[str, Any]]:
    u, s = _law(g, th, m, r, 0)
    return u, list(state), {"s": s}


def _dob_init(g: Gains, th: Theta, m: Measurement) -> list[Any]:
    return [observer_start(g["b"], th.th1, th.th2, m.x2, m.x3)]


def _dob_step(
    g: Gains, th: Theta, m: Measurement, r: Reference, state: Sequence[Any], ts: float
) -> tuple[Any, list[Any], dict[str, Any]]:
    (z,) = state
    dh = z + g["b"] * m.x2
    u, s = _law(g, th, m, r, dh)
    z_next = observer_update(g["b"], z, g["b"] * m.x2 + th.th1 * m.x3 - th.th2 * m.x2, ts)
    return u, [z_next], {"s": s, "Dh": dh}


SMC = ControllerLaw(
    name="smc",
    gains=("c1", "c2", "k"),
    optional={"eta": 0.0, "phi_b": 1.0},
    state_names=("unused",),
    diagnostics=("s",),
    init=lambda g, th, m: [0],
    step=_smc_step,
    description=__doc__ or "",
)

SMC_DOB = ControllerLaw(
    name="smc_dob",
    gains=("c1", "c2", "k", "b"),
    optional={"eta": 0.0, "phi_b": 1.0},
    state_names=("z",),
    diagnostics=("s", "Dh"),
    init=_dob_init,
    step=_dob_step,
    description=__doc__ or "",
)
