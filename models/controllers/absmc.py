"""Adaptive backstepping sliding-mode controller with disturbance observer (spec section 7).

Errors and virtual controls on the measured `x1, x2, x3` with estimates `h2, h3, h4` of
`th2..th4` and observer output `Dh = z + b x2`:

    e1 = x1 - x1d                      x2d  = -k1 e1 + x1d'
    e2 = x2 - x2d                      a2   = th1 x3 - h2 x2 + Dh
    x2d' = x1d'' - k1 (x2 - x1d')      x3d  = (-e1 - k2 e2 + h2 x2 + x2d' - Dh) / th1
    e3 = x3 - x3d                      s    = c1 e1 + c2 e2 + e3
    h2' = -tau2 x2 (e2 + (c2 + (k1 + k2 - h2)/th1) s)    h3' = -tau3 x2 s    h4' = -tau4 x3 s
    e1' = x2 - x1d'   e2'^ = a2 - x2d'   x2d''^ = x1d''' - k1 (a2 - x1d'')
    x3d'^ = (-e1' - k2 e2'^ + h2' x2 + h2 a2 + x2d''^) / th1
    u = (-k3 s - c1 e1' - c2 e2'^ + h3 x2 + h4 x3 + x3d'^ - eta sat(s/phi_b)) / th5

Per sample: `z` by its exact ZOH solution with `w = b x2 + th1 x3 - h2 x2`; `h` by forward
Euler, projected into `[0.2, 5] x` nominal. Initial `h` nominal, `z0 = -th1 x3 + h2 x2 - b x2`.
Units: x1 m, x2 m/s, x3 MPa, u m^3/s.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca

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

PROJECTION = (0.2, 5.0)


def _init(g: Gains, th: Theta, m: Measurement) -> list[Any]:
    return [observer_start(g["b"], th.th1, th.th2, m.x2, m.x3), th.th2, th.th3, th.th4]


def _step(
    g: Gains, th: Theta, m: Measurement, r: Reference, state: Sequence[Any], ts: float
) -> tuple[Any, list[Any], dict[str, Any]]:
    z, h2, h3, h4 = state
    k1, k2, k3, c1, c2, b = (g[n] for n in ("k1", "k2", "k3", "c1", "c2", "b"))
    x1, x2, x3 = m.x1, m.x2, m.x3
    th1, th5 = th.th1, th.th5

    dh = z + b * x2
    e1 = x1 - r.x1d
    x2d = -k1 * e1 + r.d1
    e2 = x2 - x2d
    a2 = th1 * x3 - h2 * x2 + dh
    x2d_dot = r.d2 - k1 * (x2 - r.d1)
    x3d = (-e1 - k2 * e2 + h2 * x2 + x2d_dot - dh) / th1
    e3 = x3 - x3d
    s = c1 * e1 + c2 * e2 + e3

    h2_dot = -g["tau2"] * x2 * (e2 + (c2 + (k1 + k2 - h2) / th1) * s)
    h3_dot = -g["tau3"] * x2 * s
    h4_dot = -g["tau4"] * x3 * s

    e1_dot = x2 - r.d1
    e2_dot = a2 - x2d_dot
    x2d_ddot = r.d3 - k1 * (a2 - r.d2)
    x3d_dot = (-e1_dot - k2 * e2_dot + h2_dot * x2 + h2 * a2 + x2d_ddot) / th1
    u = (-k3 * s - c1 * e1_dot - c2 * e2_dot + h3 * x2 + h4 * x3 + x3d_dot) / th5
    u = u - g["eta"] * sat(s / g["phi_b"]) / th5

    lo, hi = PROJECTION
    z_next = observer_update(b, z, b * x2 + th1 * x3 - h2 * x2, ts)
    h_next = [
        ca.fmin(ca.fmax(h + ts * hd, lo * nom), hi * nom)
        for h, hd, nom in ((h2, h2_dot, th.th2), (h3, h3_dot, th.th3), (h4, h4_dot, th.th4))
    ]
    return u, [z_next, *h_next], {"s": s, "Dh": dh, "h2": h2, "h3": h3, "h4": h4}


ABSMC = ControllerLaw(
    name="absmc",
    gains=("k1", "k2", "k3", "c1", "c2", "tau2", "tau3", "tau4", "b"),
    optional={"eta": 0.0, "phi_b": 1.0},
    state_names=("z", "h2", "h3", "h4"),
    diagnostics=("s", "Dh", "h2", "h3", "h4"),
    init=_init,
    step=_step,
    description=__doc__ or "",
)
