"""The truth plant (spec sections 3 and 12) and its fixed-step RK4 integration, pure SI units.

State `x = (xp [m], vp [m/s], PL [Pa], xv [-])`, then `xv' [1/s]` with a second-order spool
(spec section 14). All functions are pure in explicit parameters
and written with CasADi operations (they are evaluated symbolically, then compiled).

The valve path of one sample, shared by the closed loop (`tuner.steps`) and an open-loop replay
of recorded commands: `i = valve_input(st, p, u)` (clip to [-1, 1], then the dead band),
`drive, register = delay_shift(register, i)` (the control delay), then
`rk4_interval(st, p, x, drive, ...)` (spool lag, friction and loads inside `derivative`).
The rig effects (`friction`, `deadband`, `delay_samples`, `second_order`) are structure: off, the graph is
exactly the one without them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca

from models.controllers.base import sat
from models.loads import LOAD_KINDS, load_force, load_kinds, load_parameters, load_terms
from models.scenario import Scenario

# Numeric parameters of the truth plant, in vector order (true = nominal x truth factor).
PLANT_FIELDS = ("Ap", "Bp", "be", "Vt", "m", "Ctp", "Ps", "Qr", "tv", "r")
# Rig-effect parameters (spec section 12), appended after the load parameters when the effect is
# on: seal friction `Fc, Fs [N], vs, eps [m/s]`; valve dead band `d, delta` (fractions of Qr).
FRICTION_FIELDS = ("Fc", "Fs", "vs", "eps")
DEADBAND_FIELDS = ("d", "delta")
# Second-order spool (spec section 14): natural frequency [Hz] and damping ratio, after the rest.
SPOOL_FIELDS = ("fn", "zeta")
# Supply and direction effects (docs/model.md), after the spool: the opening and closing flow
# factors; the supply sag fraction; the damping and leakage drift rates [1/s].
FLOW_FIELDS = ("fo", "fc")
SAG_FIELDS = ("ks",)
DRIFT_FIELDS = ("rb", "rc")
# Linkage play (docs/model.md): the gap [deg of cover angle] and the load that crosses it [N].
PLAY_FIELDS = ("gap", "Fp")
# Floor of the normalised pressure drop under the square root: keeps its derivative finite.
SQRT_FLOOR = 1e-12


@dataclass(frozen=True)
class PlantStructure:
    """What the compiled plant graph depends on (everything else is a numeric parameter)."""

    load_kinds: tuple[str, ...]
    valve_dynamic: bool  # tv > 0: the spool is a state; else xv = i
    pressure_flow_nonlinearity: bool
    friction: bool = False  # seal friction (coulomb_n or static_n > 0)
    deadband: bool = False  # valve dead band (deadband_fraction > 0)
    delay_samples: int = 0  # control delay: the length of the command's shift register
    second_order: bool = False  # second-order spool (natural_frequency_hz given): xv' is a state
    flow_factors: bool = False  # direction-dependent flow gain (either flow factor given)
    supply_sag: bool = False  # the supply sags with the flow (supply_sag_fraction given)
    drift: bool = False  # damping and leakage drift over the run (either rate given)
    linkage_play: bool = False  # play between piston and cover (linkage_play_deg given)

    @classmethod
    def of(cls, sc: Scenario) -> PlantStructure:
        second = sc.valve.second_order
        return cls(
            load_kinds(sc.load), second or sc.valve.time_constant_s > 0, sc.valve.pressure_flow_nonlinearity,
            sc.friction.active, sc.valve.deadband_fraction > 0, sc.control_delay_samples, second,
            sc.valve.flow_factors, sc.valve.supply_sag_fraction is not None, sc.truth_factors.drifts,
            sc.kinematics.play,
        )

    @property
    def rig_fields(self) -> tuple[str, ...]:
        """The names of the rig-effect parameters after the loads, in vector order."""
        return (FRICTION_FIELDS * self.friction + DEADBAND_FIELDS * self.deadband + SPOOL_FIELDS * self.second_order
                + FLOW_FIELDS * self.flow_factors + SAG_FIELDS * self.supply_sag + DRIFT_FIELDS * self.drift
                + PLAY_FIELDS * self.linkage_play)

    @property
    def n_parameters(self) -> int:
        """Length of the plant parameter vector (`plant_parameters`)."""
        n_load = sum(len(LOAD_KINDS[k][1]) for k in self.load_kinds)
        return len(PLANT_FIELDS) + n_load + len(self.rig_fields)

    @property
    def n_states(self) -> int:
        """Length of the plant state: `(xp, vp, PL, xv)`, then `xv'` [1/s] for a second-order spool."""
        return 4 + self.second_order


def plant_parameters(sc: Scenario) -> list[float]:
    """`PLANT_FIELDS` values, the load parameters, then `FRICTION_FIELDS` (friction on),
    `DEADBAND_FIELDS` (dead band on), `SPOOL_FIELDS` (second-order spool), then the supply and
    direction effects and the linkage play (`PlantStructure.rig_fields`)."""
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
    out = [float(values[k]) for k in PLANT_FIELDS] + load_parameters(sc.load)
    st = PlantStructure.of(sc)
    if st.friction:
        fr = sc.friction
        out += [fr.coulomb_n, fr.static_n, fr.stribeck_velocity_m_per_s, fr.smoothing_velocity_m_per_s]
    if st.deadband:
        out += [sc.valve.deadband_fraction, sc.valve.deadband_smoothing_fraction]
    if st.second_order:
        out += [float(sc.valve.natural_frequency_hz or 0.0), sc.valve.damping_ratio]
    v, tf = sc.valve, sc.truth_factors
    if st.flow_factors:
        out += [1.0 if v.opening_flow_factor is None else v.opening_flow_factor,
                1.0 if v.closing_flow_factor is None else v.closing_flow_factor]
    if st.supply_sag:
        out += [float(v.supply_sag_fraction or 0.0)]
    if st.drift:
        out += [tf.viscous_damping_rate_per_s or 0.0, tf.leakage_rate_per_s or 0.0]
    if st.linkage_play:
        out += [float(sc.kinematics.linkage_play_deg or 0.0), sc.kinematics.linkage_play_smoothing_force_n]
    return [float(v) for v in out]


def unpack(p: Sequence[Any]) -> tuple[dict[str, Any], Sequence[Any]]:
    """Split a plant parameter vector into named plant values and the load parameters."""
    named = dict(zip(PLANT_FIELDS, p[: len(PLANT_FIELDS)], strict=True))
    return named, p[len(PLANT_FIELDS) :]


def rig_values(st: PlantStructure, p: Sequence[Any]) -> dict[str, Any]:
    """The rig-effect parameters present in a plant parameter vector, by `FRICTION_FIELDS` /
    `DEADBAND_FIELDS` / `SPOOL_FIELDS` / `FLOW_FIELDS` / `SAG_FIELDS` / `DRIFT_FIELDS` /
    `PLAY_FIELDS` name."""
    names = st.rig_fields
    tail = list(p[st.n_parameters - len(names) : st.n_parameters])
    return dict(zip(names, tail, strict=True))


def friction_force(vp: Any, fc: Any, fs: Any, vs: Any, eps: Any, scale: Any = 1) -> Any:
    """Seal friction times `scale` (1: newtons) at piston velocity `vp` [m/s] (spec section 12):
    `(Fc + (Fs - Fc) exp(-(vp/vs)^2)) tanh(vp/eps)`, Stribeck peak `Fs` smoothed over `eps`."""
    return (scale * fc + (scale * (fs - fc)) * ca.exp(-((vp / vs) ** 2))) * ca.tanh(vp / eps)


def softplus(x: Any) -> Any:
    """`log(1 + exp(x))`, written as `max(x, 0) + log1p(exp(-|x|))` (no overflow for large x)."""
    return positive_part(x) + ca.log1p(ca.exp(-ca.fabs(x)))


def deadband(i: Any, d: Any, delta: Any) -> Any:
    """Smooth dead band of half-width `d` on a command `i` in [-1, 1], smoothed over `delta`
    (spec section 12): `delta (softplus((i - d)/delta) - softplus((-i - d)/delta))`."""
    return delta * (softplus((i - d) / delta) - softplus((-i - d) / delta))


def valve_input(st: PlantStructure, p: Sequence[Any], u: Any) -> Any:
    """The spool input for a flow demand `u` [m^3/s]: `i = clip(u/Qr, -1, 1)`, then the dead band."""
    P, _ = unpack(p)
    i = sat(u / P["Qr"])
    if st.deadband:
        rig = rig_values(st, p)
        i = deadband(i, rig["d"], rig["delta"])
    return i


def delay_shift(register: Sequence[Any], i: Any) -> tuple[Any, list[Any]]:
    """The control delay as a shift register of `len(register)` samples (oldest first, zeros at
    the start): returns the command that drives the plant over this interval (`i` itself without
    delay) and the register after `i` is pushed."""
    if not register:
        return i, []
    return register[0], [*register[1:], i]


def load_at(st: PlantStructure, p: Sequence[Any], t: Any, xp: Any, vp: Any, part: str = "all") -> Any:
    """`F_L` [N] at time t for piston position/velocity (or only its time/state part)."""
    P, pl = unpack(p)
    return load_force(st.load_kinds, pl, t, xp / P["r"], vp / P["r"], P["r"], part)


def cover_position(st: PlantStructure, p: Sequence[Any], xp: Any, vp: Any, f_time: Any) -> Any:
    """The cover's position [m at the piston] for the piston at `xp` [m], `vp` [m/s], `f_time` [N]
    the time-only part of `F_L` now: `xp` itself, or with linkage play (docs/model.md)
    `xp - (r g/2) tanh(F_L/Fp)`, the load holding the cover on one side of the gap."""
    if not st.linkage_play:
        return xp
    P, _ = unpack(p)
    rig = rig_values(st, p)
    f_load = f_time + load_at(st, p, 0, xp, vp, part="state")
    return xp - ((P["r"] * ca.pi / 360) * rig["gap"]) * ca.tanh(f_load / rig["Fp"])


def initial_state(st: PlantStructure, p: Sequence[Any]) -> list[Any]:
    """The closed cover at rest, its load carried by the pressure: `PL = F_L(0,0,0)/Ap`."""
    P, _ = unpack(p)
    return [0, 0, load_at(st, p, 0, 0, 0) / P["Ap"], 0] + [0] * st.second_order


def positive_part(x: Any) -> Any:
    """`max(x, 0)`, also 0 for NaN (as C's `fmax`), written as a select so that compiled code
    needs no call to `fmax`."""
    return ca.if_else(x > 0, x, 0)


def derivative(st: PlantStructure, p: Sequence[Any], x: Sequence[Any], i: Any, f_time: Any, t: Any = 0) -> list[Any]:
    """`x'` for spool input `i` in [-1, 1] (after clip, dead band and delay); `f_time` [N] is the
    time-only part of `F_L` now, `t` [s] the time (read only by the drift)."""
    P, pl = unpack(p)
    xp, vp, PL, xv = x[:4]
    spool = xv if st.valve_dynamic else i
    fx = rig_values(st, p) if (st.flow_factors or st.supply_sag or st.drift) else {}
    # Both equations are divided through term by term (m for the piston, Vt/(4 be) for the
    # pressure) so that the step's two serial chains, PL -> sqrt -> PL' and
    # xp -> cos -> vp', have one multiply-add per term after the cos / sqrt.
    k_p = 4 * P["be"] / P["Vt"]
    ctp, bp = P["Ctp"], P["Bp"]
    if st.drift:  # Bp (1 + rb t), Ctp (1 + rc t)
        bp, ctp = bp * (1 + fx["rb"] * t), ctp * (1 + fx["rc"] * t)
    dPL = -(k_p * P["Ap"]) * vp - (k_p * ctp) * PL
    # The opening (spool > 0) or closing flow factor: continuous in the spool (the flow is 0 at 0).
    gain = ca.if_else(spool > 0, fx["fo"], fx["fc"]) * spool if st.flow_factors else spool
    if st.pressure_flow_nonlinearity:
        drop = 1 - (ca.sign(spool) / P["Ps"]) * PL
        if st.supply_sag:  # Ps_eff/Ps = max(1 - k |Q0|/Qr, 0), Q0 the flow at the nominal Ps
            q0 = ca.fabs(gain) * ca.sqrt(positive_part(drop) + SQRT_FLOOR)
            drop = positive_part(1 - fx["ks"] * q0) - (ca.sign(spool) / P["Ps"]) * PL
        dPL = dPL + (k_p * P["Qr"]) * gain * ca.sqrt(positive_part(drop) + SQRT_FLOOR)
    else:
        dPL = dPL + (k_p * P["Qr"]) * gain
    inv_m = 1 / P["m"]
    dvp = (P["Ap"] * inv_m) * PL - (bp * inv_m) * vp - f_time * inv_m
    for term in load_terms(st.load_kinds, pl, 0, xp / P["r"], vp / P["r"], P["r"], "state", inv_m):
        dvp = dvp - term
    if st.friction:
        fr = rig_values(st, p)
        dvp = dvp - friction_force(vp, fr["Fc"], fr["Fs"], fr["vs"], fr["eps"], inv_m)
    if st.second_order:  # xv'' = wn^2 (i - xv) - 2 zeta wn xv'
        sp = rig_values(st, p)
        wn = (2 * ca.pi) * sp["fn"]
        xvd = x[4]
        return [vp, dvp, dPL, xvd, (wn * wn) * (i - xv) - (2 * sp["zeta"] * wn) * xvd]
    dxv = (i - xv) / P["tv"] if st.valve_dynamic else 0
    return [vp, dvp, dPL, dxv]


def stage_times(t0: Any, dt: float, substeps: int) -> list[Any]:
    """The RK4 stage times of one interval: `t0 + m h/2`, m = 0..2*substeps, `h = dt/substeps`."""
    h = dt / substeps
    return [t0 + m * h / 2 for m in range(2 * substeps + 1)]


def rk4_interval(
    st: PlantStructure, p: Sequence[Any], x: Sequence[Any], i: Any, dt: float, substeps: int, f_stage: Sequence[Any],
    t0: Any = 0,
) -> list[Any]:
    """Integrate over one interval of `dt` from time `t0` [s] with `i` held: `substeps` classic
    RK4 steps; `f_stage[m]` is the time-only load at `stage_times(t0, ...)[m]`."""
    h = dt / substeps
    x = list(x)
    if not st.valve_dynamic:
        x[3] = i
    ts = stage_times(t0, dt, substeps) if st.drift else [0] * (2 * substeps + 1)
    for j in range(substeps):
        f0, fh, f1 = f_stage[2 * j], f_stage[2 * j + 1], f_stage[2 * j + 2]
        t_0, t_h, t_1 = ts[2 * j], ts[2 * j + 1], ts[2 * j + 2]
        k1 = derivative(st, p, x, i, f0, t_0)
        k2 = derivative(st, p, [a + h / 2 * b for a, b in zip(x, k1, strict=True)], i, fh, t_h)
        k3 = derivative(st, p, [a + h / 2 * b for a, b in zip(x, k2, strict=True)], i, fh, t_h)
        k4 = derivative(st, p, [a + h * b for a, b in zip(x, k3, strict=True)], i, f1, t_1)
        x = [a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]
    return x
