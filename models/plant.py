"""The truth plant (spec section 3) and its fixed-step RK4 integration, pure SI units.

State `x = (xp [m], vp [m/s], PL [Pa], xv [-])`. All functions are pure in explicit parameters
and written with CasADi operations (they are evaluated symbolically, then compiled).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca

from models.loads import load_force, load_kinds, load_parameters, load_terms
from models.scenario import Scenario

# Numeric parameters of the truth plant, in vector order (true = nominal x truth factor).
PLANT_FIELDS = ("Ap", "Bp", "be", "Vt", "m", "Ctp", "Ps", "Qr", "tv", "r")
# Floor of the normalised pressure drop under the square root: keeps its derivative finite.
SQRT_FLOOR = 1e-12


@dataclass(frozen=True)
class PlantStructure:
    """What the compiled plant graph depends on (everything else is a numeric parameter)."""

    load_kinds: tuple[str, ...]
    valve_dynamic: bool  # tv > 0: the spool is a state; else xv = i
    pressure_flow_nonlinearity: bool

    @classmethod
    def of(cls, sc: Scenario) -> PlantStructure:
        return cls(load_kinds(sc.load), sc.valve.time_constant_s > 0, sc.valve.pressure_flow_nonlinearity)


def plant_parameters(sc: Scenario) -> list[float]:
    """`PLANT_FIELDS` values followed by the load parameters."""
    n, f = sc.nominal, sc.truth_factors
    values = {
        "Ap": n.piston_area_m2,
        "Bp": n.viscous_damping_n_s_per_m * f.viscous_damping,
        "be": n.bulk_modulus_pa * f.bulk_modulus,
        "Vt": n.total_volume_m3,
        "m": n.mass_kg * f.mass,
        "Ctp": n.leakage_m3_per_s_pa * f.leakage,
        "Ps": n.supply_pressure_pa,
        "Qr": sc.valve.rated_flow_m3_per_s,
        "tv": sc.valve.time_constant_s,
        "r": sc.kinematics.lever_arm_m,
    }
    return [float(values[k]) for k in PLANT_FIELDS] + load_parameters(sc.load)


def unpack(p: Sequence[Any]) -> tuple[dict[str, Any], Sequence[Any]]:
    """Split a plant parameter vector into named plant values and the load parameters."""
    named = dict(zip(PLANT_FIELDS, p[: len(PLANT_FIELDS)], strict=True))
    return named, p[len(PLANT_FIELDS) :]


def load_at(st: PlantStructure, p: Sequence[Any], t: Any, xp: Any, vp: Any, part: str = "all") -> Any:
    """`F_L` [N] at time t for piston position/velocity (or only its time/state part)."""
    P, pl = unpack(p)
    return load_force(st.load_kinds, pl, t, xp / P["r"], vp / P["r"], P["r"], part)


def initial_state(st: PlantStructure, p: Sequence[Any]) -> list[Any]:
    """The closed cover at rest, its load carried by the pressure: `PL = F_L(0,0,0)/Ap`."""
    P, _ = unpack(p)
    return [0, 0, load_at(st, p, 0, 0, 0) / P["Ap"], 0]


def positive_part(x: Any) -> Any:
    """`max(x, 0)`, also 0 for NaN (as C's `fmax`), written as a select so that compiled code
    needs no call to `fmax`."""
    return ca.if_else(x > 0, x, 0)


def derivative(st: PlantStructure, p: Sequence[Any], x: Sequence[Any], i: Any, f_time: Any) -> list[Any]:
    """`x'` for valve command `i` in [-1, 1]; `f_time` [N] is the time-only part of `F_L` now."""
    P, pl = unpack(p)
    xp, vp, PL, xv = x
    spool = xv if st.valve_dynamic else i
    # Both equations are divided through term by term (m for the piston, Vt/(4 be) for the
    # pressure) so that the step's two serial chains, PL -> sqrt -> PL' and
    # xp -> cos -> vp', have one multiply-add per term after the cos / sqrt.
    k_p = 4 * P["be"] / P["Vt"]
    dPL = -(k_p * P["Ap"]) * vp - (k_p * P["Ctp"]) * PL
    if st.pressure_flow_nonlinearity:
        drop = positive_part(1 - (ca.sign(spool) / P["Ps"]) * PL)
        dPL = dPL + (k_p * P["Qr"]) * spool * ca.sqrt(drop + SQRT_FLOOR)
    else:
        dPL = dPL + (k_p * P["Qr"]) * spool
    inv_m = 1 / P["m"]
    dvp = (P["Ap"] * inv_m) * PL - (P["Bp"] * inv_m) * vp - f_time * inv_m
    for term in load_terms(st.load_kinds, pl, 0, xp / P["r"], vp / P["r"], P["r"], "state", inv_m):
        dvp = dvp - term
    dxv = (i - xv) / P["tv"] if st.valve_dynamic else 0
    return [vp, dvp, dPL, dxv]


def stage_times(t0: Any, dt: float, substeps: int) -> list[Any]:
    """The RK4 stage times of one interval: `t0 + m h/2`, m = 0..2*substeps, `h = dt/substeps`."""
    h = dt / substeps
    return [t0 + m * h / 2 for m in range(2 * substeps + 1)]


def rk4_interval(
    st: PlantStructure, p: Sequence[Any], x: Sequence[Any], i: Any, dt: float, substeps: int, f_stage: Sequence[Any]
) -> list[Any]:
    """Integrate over one interval of `dt` with `i` held: `substeps` classic RK4 steps;
    `f_stage[m]` is the time-only load at `stage_times(...)[m]`."""
    h = dt / substeps
    x = list(x)
    if not st.valve_dynamic:
        x[3] = i
    for j in range(substeps):
        f0, fh, f1 = f_stage[2 * j], f_stage[2 * j + 1], f_stage[2 * j + 2]
        k1 = derivative(st, p, x, i, f0)
        k2 = derivative(st, p, [a + h / 2 * b for a, b in zip(x, k1, strict=True)], i, fh)
        k3 = derivative(st, p, [a + h / 2 * b for a, b in zip(x, k2, strict=True)], i, fh)
        k4 = derivative(st, p, [a + h * b for a, b in zip(x, k3, strict=True)], i, f1)
        x = [a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]
    return x
