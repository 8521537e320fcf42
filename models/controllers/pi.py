"""PI baseline on the position error, flow output (the paper's conventional controller).

    e = x1d - x1,   u = kp e + ki I + kff (th3/th5) x1d',   I_{k+1} = I_k + Ts e_k

`th3/th5` is the nominal piston area, so `kff = 1` feeds forward the flow that moves the piston
at the reference velocity; the paper's plain PI is `kff = 0` (the default).
Units: kp [m^2/s], ki [m^2/s^2], kff [-].
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from models.controllers.base import ControllerLaw, Gains, Measurement, Reference, Theta


def _step(
    g: Gains, th: Theta, m: Measurement, r: Reference, state: Sequence[Any], ts: float
) -> tuple[Any, list[Any], dict[str, Any]]:
    (integral,) = state
    e = r.x1d - m.x1
    u = g["kp"] * e + g["ki"] * integral + g["kff"] * th.th3 / th.th5 * r.d1
    return u, [integral + ts * e], {"integral": integral}


PI = ControllerLaw(
    name="pi",
    gains=("kp", "ki"),
    optional={"kff": 0.0},
    state_names=("integral",),
    diagnostics=("integral",),
    init=lambda g, th, m: [0],
    step=_step,
    description=__doc__ or "",
)
