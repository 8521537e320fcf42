"""What every controller law sees, and the shape of a law."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca


@dataclass(frozen=True)
class Theta:
    """Design-model parameters `th1..th5` (spec section 2), numeric or symbolic."""

    th1: Any
    th2: Any
    th3: Any
    th4: Any
    th5: Any


@dataclass(frozen=True)
class Measurement:
    """Measured `x1` [m], `x2` [m/s], `x3` [MPa]."""

    x1: Any
    x2: Any
    x3: Any


@dataclass(frozen=True)
class Reference:
    """`x1d` [m] and its first three derivatives."""

    x1d: Any
    d1: Any
    d2: Any
    d3: Any


Gains = dict[str, Any]
# init(g, th, meas0) -> state0;  step(g, th, meas, ref, state, ts) -> (u [m^3/s], state_next, diagnostics)
InitFn = Callable[[Gains, Theta, Measurement], list[Any]]
StepFn = Callable[[Gains, Theta, Measurement, Reference, Sequence[Any], float], tuple[Any, list[Any], dict[str, Any]]]


@dataclass(frozen=True)
class ControllerLaw:
    """A controller: its gain names (tuned ones first), defaults of optional gains, state size,
    and its two pure functions. `diagnostics` names extra signals recorded per sample."""

    name: str
    gains: tuple[str, ...]
    optional: dict[str, float]
    state_names: tuple[str, ...]
    diagnostics: tuple[str, ...]
    init: InitFn
    step: StepFn
    description: str = ""
    units: dict[str, str] = field(default_factory=dict)

    @property
    def all_gains(self) -> tuple[str, ...]:
        return self.gains + tuple(self.optional)


def sat(x: Any) -> Any:
    """Saturation to [-1, 1] (the boundary-layer switching function; the valve command)."""
    return ca.fmin(ca.fmax(x, -1), 1)


def observer_start(b: Any, th1: Any, th2: Any, x2: Any, x3: Any) -> Any:
    """The observer state that makes `Dh = z + b x2` cancel the design model's acceleration at
    rest: `z0 = -th1 x3 + th2 x2 - b x2`."""
    return -th1 * x3 + th2 * x2 - b * x2


def observer_update(b: Any, z: Any, w: Any, ts: float) -> Any:
    """Exact zero-order-hold step of `z' = -b z - b w` over `ts` (stable for every b > 0)."""
    decay = ca.exp(-b * ts)
    return decay * z - (1 - decay) * w
