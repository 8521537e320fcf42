"""Load terms on the piston (spec section 4): `F_L > 0` opposes opening; terms are summed.

Each kind is a pure function of time `t` [s], angle `phi` [rad], angular rate `dphi` [rad/s],
lever arm `r` [m], its own parameters and a factor `scale` (1: newtons), written with CasADi
operations so that the same expression serves simulation and gradients, as
`(scale x amplitude of the parameters) x profile(t, phi, dphi)`: the plant asks for the force per
unit mass, and the factor joins the parameter-only amplitude (computed once per rollout) instead
of adding a multiplication to the step's serial chain. Scenario terms are data (`models.scenario.Load`);
`load_parameters` flattens them to the numeric vector that feeds the symbolic parameters.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import casadi as ca

from models.scenario import Load

LoadFn = Callable[[Any, Any, Any, Any, Sequence[Any], Any], Any]


def _gravity(t: Any, phi: Any, dphi: Any, r: Any, p: Sequence[Any], scale: Any) -> Any:
    mass, cg, g = p
    return (scale * mass * g * cg / r) * ca.cos(phi)


def _drag(t: Any, phi: Any, dphi: Any, r: Any, p: Sequence[Any], scale: Any) -> Any:
    (k,) = p
    return (scale * k / r) * (dphi * ca.fabs(dphi))


def _decaying(t: Any, phi: Any, dphi: Any, r: Any, p: Sequence[Any], scale: Any) -> Any:
    f0, tc = p
    return (scale * f0) * ca.exp(-t / tc)


def _sine(t: Any, phi: Any, dphi: Any, r: Any, p: Sequence[Any], scale: Any) -> Any:
    amp, freq, phase = p
    return (scale * amp) * ca.sin(2 * ca.pi * freq * t + phase)


def _constant(t: Any, phi: Any, dphi: Any, r: Any, p: Sequence[Any], scale: Any) -> Any:
    (f,) = p
    return scale * f


def _step(t: Any, phi: Any, dphi: Any, r: Any, p: Sequence[Any], scale: Any) -> Any:
    f, t0 = p
    return ca.if_else(t >= t0, scale * f, 0)


# kind -> (force function, parameter field names in order)
LOAD_KINDS: dict[str, tuple[LoadFn, tuple[str, ...]]] = {
    "gravity": (_gravity, ("net_mass_kg", "cg_distance_m", "gravity_m_per_s2")),
    "drag": (_drag, ("coefficient_n_m_s2",)),
    "decaying": (_decaying, ("force_n", "time_constant_s")),
    "sine": (_sine, ("amplitude_n", "frequency_hz", "phase_rad")),
    "constant": (_constant, ("force_n",)),
    "step": (_step, ("force_n", "time_s")),
}


# Kinds whose force depends on the motion (the others are functions of time alone, which the
# rollout evaluates once per RK4 stage time outside the compiled loop).
STATE_DEPENDENT = frozenset({"gravity", "drag"})


def load_kinds(loads: Sequence[Load]) -> tuple[str, ...]:
    """The structure of a load list (what the compiled model depends on)."""
    return tuple(term.kind for term in loads)


def load_parameters(loads: Sequence[Load]) -> list[float]:
    """The numeric parameters of a load list, in `LOAD_KINDS` field order."""
    out: list[float] = []
    for term in loads:
        out += [float(getattr(term, f)) for f in LOAD_KINDS[term.kind][1]]
    return out


def load_terms(
    kinds: Sequence[str], p: Sequence[Any], t: Any, phi: Any, dphi: Any, r: Any, part: str = "all", scale: Any = 1
) -> list[Any]:
    """The load terms `kinds` with flat parameters `p`, each in newtons times `scale`: all of
    them, or only the `"time"` (functions of t alone) or `"state"` (functions of phi, phi') ones."""
    terms: list[Any] = []
    i = 0
    for kind in kinds:
        fn, fields = LOAD_KINDS[kind]
        if part == "all" or (part == "state") == (kind in STATE_DEPENDENT):
            terms.append(fn(t, phi, dphi, r, p[i : i + len(fields)], scale))
        i += len(fields)
    return terms


def load_force(
    kinds: Sequence[str], p: Sequence[Any], t: Any, phi: Any, dphi: Any, r: Any, part: str = "all"
) -> Any:
    """Load force [N] of the terms `kinds` (see `load_terms`), their sum."""
    total: Any = 0
    for term in load_terms(kinds, p, t, phi, dphi, r, part):
        total = total + term
    return total
