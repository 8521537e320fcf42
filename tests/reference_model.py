"""Independent plain-NumPy reference model of the closed-loop barrel-cover simulation.

This module is the independent reference used by the acceptance tests and the benchmarks to
check the product's CasADi rollout.  It is written only from the engineering specification
(``shared/spec/PROBLEM.md``, sections 1-9, 11 and 12) and the implementation conventions in
``docs/simulation.md``; it deliberately imports nothing from the product.

What it covers:

* the truth plant of spec section 3 (piston position and velocity, load pressure in Pa,
  normalised spool position), integrated in pure SI units between controller samples by
  fixed-step RK4 (or, for a benchmark, by ``scipy.integrate.solve_ivp``);
* the summed load terms of spec section 4 and the quintic reference of section 5;
* the sensors of section 6 (quantised encoder, noisy pressure in MPa, low-pass filtered
  backward-difference velocity);
* the ABSMC controller with disturbance observer of section 7 (pressure in MPa), with the
  optional boundary-layer term ``-eta*sat(s/phi_b)/th5`` (``eta = 0`` by default);
* the metrics of section 9;
* the rig effects of section 12: seal friction in the piston's force balance, the smooth valve
  dead band after the clip, and the control delay (a queue of spool commands, zeros first);
* the servo and sensor dynamics of section 14: a second-order spool (``natural_frequency_hz``,
  ``damping_ratio``), the pressure transducer's discrete lag and the encoder latency (a queue of
  quantised readings, the first one repeated);
* for tests and benchmarks only, effects the product does NOT model (``unmodelled``, see
  ``UNMODELLED_KEYS`` and ``_RigPlant``): supply-pressure sag with the flow drawn, oil-viscosity
  drift over a run, flow gain and friction that differ by direction, linkage play between the
  piston and the cover.  Absent (the default), every result is bit for bit what it was.

It is written plainly on purpose: one Python loop over the samples, scalar ``math`` inside
it, NumPy only for the recorded arrays and the metrics.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

G_ACCEL = 9.81  # m/s^2, spec section 4


# ---------------------------------------------------------------------------------------------
# Presets (spec section 11)
# ---------------------------------------------------------------------------------------------


def _paper_30m() -> dict[str, Any]:
    """The ``paper-30m`` scenario document, exactly as in the spec's JSON example."""
    return {
        "name": "paper-30m",
        "duration_s": 8.0,
        "sample_time_s": 0.001,
        "reference": {"kind": "quintic", "start_deg": 0, "target_deg": 95, "move_time_s": 6},
        "limits": {"max_angle_deg": 95.2, "in_place_low_deg": 94.8, "in_place_high_deg": 95.2},
        "nominal": {
            "piston_area_m2": 1.88e-3,
            "viscous_damping_n_s_per_m": 7261,
            "bulk_modulus_pa": 1.37e9,
            "total_volume_m3": 3.8e-4,
            "mass_kg": 350,
            "leakage_m3_per_s_pa": 9.2e-13,
            "supply_pressure_pa": 2e7,
        },
        "truth_factors": {"viscous_damping": 1.3, "bulk_modulus": 0.8, "leakage": 2.0, "mass": 1.0},
        "valve": {
            "rated_flow_m3_per_s": 6.667e-4,
            "time_constant_s": 0.005,
            "pressure_flow_nonlinearity": True,
        },
        "kinematics": {"lever_arm_m": 0.3},
        "load": [
            {"kind": "gravity", "net_mass_kg": 304.3, "cg_distance_m": 0.5},
            {"kind": "drag", "coefficient_n_m_s2": 200},
            {"kind": "decaying", "force_n": 8000, "time_constant_s": 0.3},
            {"kind": "sine", "amplitude_n": 1500, "frequency_hz": 0.5, "phase_rad": 0},
        ],
        "sensors": {
            "encoder_resolution_deg": 0.0027,
            "pressure_noise_mpa": 0.01,
            "velocity_filter_hz": 100,
            "noise_seed": 0,
        },
    }


def _paper_50m() -> dict[str, Any]:
    """``paper-30m`` with the larger seal break-out impact and current (spec section 4)."""
    sc = _paper_30m()
    sc["name"] = "paper-50m"
    for term in sc["load"]:
        if term["kind"] == "decaying":
            term["force_n"] = 13300
        elif term["kind"] == "sine":
            term["amplitude_n"] = 2000
    return sc


def _paper_ideal() -> dict[str, Any]:
    """Truth = nominal, ideal valve (rated flow unchanged), ideal sensors, paper-30m loads."""
    sc = _paper_30m()
    sc["name"] = "paper-ideal"
    sc["truth_factors"] = {"viscous_damping": 1.0, "bulk_modulus": 1.0, "leakage": 1.0, "mass": 1.0}
    sc["valve"]["time_constant_s"] = 0
    sc["valve"]["pressure_flow_nonlinearity"] = False
    sc["sensors"]["encoder_resolution_deg"] = 0
    sc["sensors"]["pressure_noise_mpa"] = 0
    sc["sensors"]["velocity_filter_hz"] = 0
    return sc


def _rig_30m() -> dict[str, Any]:
    """``paper-30m`` plus seal friction, a 2 % dead band and a 1-sample delay (spec section 12)."""
    sc = _paper_30m()
    sc["name"] = "rig-30m"
    sc["friction"] = {
        "coulomb_n": 400,
        "static_n": 600,
        "stribeck_velocity_m_per_s": 0.005,
        "smoothing_velocity_m_per_s": 5e-4,
    }
    sc["valve"]["deadband_fraction"] = 0.02
    sc["valve"]["deadband_smoothing_fraction"] = 0.002
    sc["control_delay_samples"] = 1
    return sc


PRESETS: dict[str, dict] = {
    "paper-30m": _paper_30m(),
    "paper-50m": _paper_50m(),
    "paper-ideal": _paper_ideal(),
    "rig-30m": _rig_30m(),
}

# Paper gain sets (spec section 7), pressure in MPa, position in m, flow in m^3/s.
PAPER_SIM_GAINS: dict[str, float] = dict(
    k1=400, k2=250, k3=200, c1=120, c2=100, b=800, tau2=0, tau3=0, tau4=0
)
PAPER_EXP_GAINS: dict[str, float] = dict(
    k1=240, k2=150, k3=60, c1=40, c2=80, b=500, tau2=0, tau3=0, tau4=0
)


# ---------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------


def design_thetas(nominal: dict[str, Any]) -> tuple[float, float, float, float, float]:
    """th1..th5 of the design model (spec section 2) from the NOMINAL parameters, MPa units."""
    ap = float(nominal["piston_area_m2"])
    bp = float(nominal["viscous_damping_n_s_per_m"])
    be = float(nominal["bulk_modulus_pa"])
    vt = float(nominal["total_volume_m3"])
    m = float(nominal["mass_kg"])
    ctp = float(nominal["leakage_m3_per_s_pa"])
    th1 = ap / m * 1e6
    th2 = bp / m
    th3 = 4.0 * be * ap / vt / 1e6
    th4 = 4.0 * be * ctp / vt
    th5 = 4.0 * be / vt / 1e6
    return th1, th2, th3, th4, th5


def quintic_reference(t: float, ref: dict[str, Any]) -> tuple[float, float, float, float]:
    """Reference angle [deg] and its first three time derivatives [deg/s^n] (spec section 5).

    Minimum-jerk rise ``start + (target-start)*(10 s^3 - 15 s^4 + 6 s^5)``, ``s = t/T``
    clipped to [0, 1]; for ``t >= T`` the angle holds at the target and all derivatives are 0.
    """
    if ref.get("kind", "quintic") != "quintic":
        raise ValueError(f"reference.kind: unsupported kind {ref.get('kind')!r}")
    start = float(ref["start_deg"])
    delta = float(ref["target_deg"]) - start
    big_t = float(ref["move_time_s"])
    if t >= big_t:
        return start + delta, 0.0, 0.0, 0.0
    s = max(t / big_t, 0.0)
    phi = start + delta * (10.0 * s**3 - 15.0 * s**4 + 6.0 * s**5)
    dphi = delta / big_t * (30.0 * s**2 - 60.0 * s**3 + 30.0 * s**4)
    ddphi = delta / big_t**2 * (60.0 * s - 180.0 * s**2 + 120.0 * s**3)
    dddphi = delta / big_t**3 * (60.0 - 360.0 * s + 360.0 * s**2)
    return phi, dphi, ddphi, dddphi


def load_force(t: float, phi: float, dphi: float, terms: list[dict[str, Any]], r: float) -> float:
    """Total load force on the piston [N], F_L > 0 opposes opening (spec section 4).

    ``phi`` [rad] and ``dphi`` [rad/s] are the lever angle and angular rate.
    """
    total = 0.0
    for term in terms:
        kind = term["kind"]
        if kind == "gravity":
            total += term["net_mass_kg"] * G_ACCEL * term["cg_distance_m"] * math.cos(phi) / r
        elif kind == "drag":
            total += term["coefficient_n_m_s2"] * dphi * abs(dphi) / r
        elif kind == "decaying":
            total += term["force_n"] * math.exp(-t / term["time_constant_s"])
        elif kind == "sine":
            total += term["amplitude_n"] * math.sin(
                2.0 * math.pi * term["frequency_hz"] * t + term["phase_rad"]
            )
        elif kind == "constant":
            total += term["force_n"]
        elif kind == "step":
            if t >= term["time_s"]:
                total += term["force_n"]
        else:
            raise ValueError(f"load.kind: unknown load kind {kind!r}")
    return float(total)


def _round_half_away(x: float) -> float:
    """Round half away from zero (docs/simulation.md)."""
    return math.copysign(math.floor(abs(x) + 0.5), x)


def _softplus(x: float) -> float:
    """log(1 + exp(x)), evaluated without overflow."""
    if x > 0.0:
        return x + math.log1p(math.exp(-x))
    return math.log1p(math.exp(x))


def valve_deadband(i_cmd: float, d: float, delta: float) -> float:
    """Smooth dead band of spec section 12 on the clipped command; ``d = 0``: none."""
    if d <= 0.0:
        return i_cmd
    return delta * (_softplus((i_cmd - d) / delta) - _softplus((-i_cmd - d) / delta))


def _sign(x: float) -> float:
    if x > 0.0:
        return 1.0
    return -1.0 if x < 0.0 else 0.0


class _Plant:
    """Truth plant of spec section 3 in pure SI units (pressure in Pa)."""

    def __init__(self, scenario: dict[str, Any]) -> None:
        nom = scenario["nominal"]
        tf = scenario["truth_factors"]
        valve = scenario["valve"]
        self.ap = float(nom["piston_area_m2"])
        self.vt = float(nom["total_volume_m3"])
        self.ps = float(nom["supply_pressure_pa"])
        self.bp = float(nom["viscous_damping_n_s_per_m"]) * float(tf["viscous_damping"])
        self.be = float(nom["bulk_modulus_pa"]) * float(tf["bulk_modulus"])
        self.ctp = float(nom["leakage_m3_per_s_pa"]) * float(tf["leakage"])
        self.m = float(nom["mass_kg"]) * float(tf["mass"])
        self.qr = float(valve["rated_flow_m3_per_s"])
        self.tv = float(valve["time_constant_s"])
        self.nonlinear = bool(valve["pressure_flow_nonlinearity"])
        self.r = float(scenario["kinematics"]["lever_arm_m"])
        self.loads = list(scenario["load"])
        self.kc = 4.0 * self.be / self.vt  # PL' = kc*(Q_L - Ap vp - Ctp PL)
        fr = scenario.get("friction") or {}
        self.fc = float(fr.get("coulomb_n", 0.0))
        self.fs = float(fr.get("static_n", 0.0))
        self.vs = float(fr.get("stribeck_velocity_m_per_s", 0.005))
        self.eps = float(fr.get("smoothing_velocity_m_per_s", 5e-4))
        self.deadband = float(valve.get("deadband_fraction", 0.0))
        self.deadband_smoothing = float(valve.get("deadband_smoothing_fraction", 0.002))
        self.delay = int(scenario.get("control_delay_samples", 0))
        fn = valve.get("natural_frequency_hz")
        self.wn = 2.0 * math.pi * float(fn) if fn is not None else 0.0  # 0: no second-order spool
        self.zeta = float(valve.get("damping_ratio", 0.7))
        self.n_states = 5 if self.wn > 0.0 else 4
        self.n_extra = 0  # states after the core ones (the unmodelled supply-sag state)

    def cover(self, t: float, xp: float, vp: float) -> float:
        """Cover position at the piston [m] (what the encoder and the metrics read): the piston's."""
        return xp

    def friction(self, vp: float) -> float:
        """Seal friction [N] (spec section 12): Stribeck curve times tanh(vp/eps)."""
        if self.fc == 0.0 and self.fs == 0.0:
            return 0.0
        level = self.fc + (self.fs - self.fc) * math.exp(-((vp / self.vs) ** 2))
        return level * math.tanh(vp / self.eps)

    def flow(self, xv: float, pl: float) -> float:
        """Load flow Q_L [m^3/s] for spool position ``xv`` and load pressure ``pl`` [Pa]."""
        if self.nonlinear:
            return self.qr * xv * math.sqrt(max(self.ps - _sign(xv) * pl, 0.0) / self.ps)
        return self.qr * xv

    def deriv(self, t: float, x: tuple[float, ...], i_cmd: float) -> tuple[float, ...]:
        """Time derivative of (xp, vp, PL, xv[, xv']); dxv = 0 when tv = 0 (xv = i held)."""
        xp, vp, pl, xv = x[0], x[1], x[2], x[3]
        f_load = load_force(t, xp / self.r, vp / self.r, self.loads, self.r)
        dxp = vp
        dvp = (self.ap * pl - self.bp * vp - f_load - self.friction(vp)) / self.m
        dpl = self.kc * (self.flow(xv, pl) - self.ap * vp - self.ctp * pl)
        if self.wn > 0.0:  # spec section 14: xv'' = wn^2 (i - xv) - 2 zeta wn xv'
            xvd = x[4]
            return dxp, dvp, dpl, xvd, self.wn**2 * (i_cmd - xv) - 2.0 * self.zeta * self.wn * xvd
        dxv = (i_cmd - xv) / self.tv if self.tv > 0.0 else 0.0
        return dxp, dvp, dpl, dxv


# ---------------------------------------------------------------------------------------------
# Effects the product does not model (tests and benchmarks only)
# ---------------------------------------------------------------------------------------------

# Each key of ``simulate_reference``'s ``unmodelled`` dict switches one effect on:
#
# ``supply_sag: {gain: k, time_constant_s: T}`` -- the supply pressure sags with the flow drawn:
#   T = 0: Ps_eff = Ps*(1 - k*|Q0|/Qr), Q0 the flow at the nominal Ps;
#   T > 0: a sag state, T*dP' = k*Ps*|Q_L|/Qr - dP, Ps_eff = Ps - dP (dP(0) = 0).
#   Q_L = Qr*xv*sqrt(max(Ps_eff - sign(xv)*PL, 0)/Ps) (rated at the nominal Ps).  No effect when
#   the pressure-flow nonlinearity is off (the flow does not see the supply then).
# ``viscosity_drift: {damping_rate_per_s: a, leakage_rate_per_s: c, form: "linear"|"exp"}`` --
#   the oil warms over the run: Bp*(t) = Bp*·f_a(t), Ctp*(t) = Ctp*·f_c(t) with
#   f(t) = 1 + rate*t ("linear", the default; must stay > 0 over the run) or exp(rate*t).
# ``flow_gain_asymmetry: {opening_factor: fo, closing_factor: fc}`` -- Qr+ = fo*Qr for xv > 0,
#   Qr- = fc*Qr for xv < 0 (the controller still divides by the nominal Qr).
# ``friction_asymmetry: {opening_factor: fo, closing_factor: fc}`` -- the seal friction of spec
#   section 12 scaled by fo while opening (vp > 0) and fc while closing, blended by the same
#   tanh(vp/eps): F_f*(fo + fc)/2 + F_f*(fo - fc)/2*tanh(vp/eps).  Needs the scenario's friction.
# ``linkage_play: {gap_deg: g, smoothing_force_n: Fs}`` -- play between piston and cover
#   (quasi-static: the cover is massless in the gap, the load holds it on one side): the cover
#   sits at xc = xp - (r*g/2)*tanh(F_L/Fs) [m at the piston], F_L the load force (spec section 4)
#   evaluated at the piston's angle and rate.  The encoder and the metrics read the cover angle
#   xc/r; the load keeps acting on the piston.  (The ideal-velocity sensor, fc = 0, still reads
#   the piston's velocity.)
UNMODELLED_KEYS: dict[str, tuple[str, ...]] = {
    "supply_sag": ("gain", "time_constant_s"),
    "viscosity_drift": ("damping_rate_per_s", "leakage_rate_per_s", "form"),
    "flow_gain_asymmetry": ("opening_factor", "closing_factor"),
    "friction_asymmetry": ("opening_factor", "closing_factor"),
    "linkage_play": ("gap_deg", "smoothing_force_n"),
}


def _checked_unmodelled(unmodelled: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The effects with unknown keys refused, naming them (ValueError)."""
    out: dict[str, dict[str, Any]] = {}
    for key, value in unmodelled.items():
        if key not in UNMODELLED_KEYS:
            raise ValueError(f"unmodelled.{key}: unknown effect (known: {', '.join(UNMODELLED_KEYS)})")
        if value is None:
            continue
        if not isinstance(value, dict):
            raise ValueError(f"unmodelled.{key}: expected a dict")
        for field in value:
            if field not in UNMODELLED_KEYS[key]:
                raise ValueError(f"unmodelled.{key}.{field}: unknown field")
        out[key] = value
    return out


def _modelled_effects(scenario: dict[str, Any], unmodelled: dict[str, Any]) -> dict[str, Any]:
    """``unmodelled`` plus the supply and direction effects the product models as scenario fields
    (docs/model.md): ``valve.opening_flow_factor`` / ``closing_flow_factor`` (a missing one is 1),
    ``valve.supply_sag_fraction`` (the static sag, time constant 0) and
    ``truth_factors.viscous_damping_rate_per_s`` / ``leakage_rate_per_s`` (linear drift) and
    ``kinematics.linkage_play_deg`` / ``linkage_play_smoothing_force_n`` (linkage play), written
    as the same effects of ``UNMODELLED_KEYS``; an effect given both ways is refused."""
    valve, tf = scenario.get("valve", {}), scenario.get("truth_factors", {})
    fields: dict[str, Any] = {}
    fo, fc = valve.get("opening_flow_factor"), valve.get("closing_flow_factor")
    if fo is not None or fc is not None:
        fields["flow_gain_asymmetry"] = {"opening_factor": 1.0 if fo is None else float(fo),
                                         "closing_factor": 1.0 if fc is None else float(fc)}
    if valve.get("supply_sag_fraction") is not None:
        fields["supply_sag"] = {"gain": float(valve["supply_sag_fraction"]), "time_constant_s": 0.0}
    rb, rc = tf.get("viscous_damping_rate_per_s"), tf.get("leakage_rate_per_s")
    if rb is not None or rc is not None:
        fields["viscosity_drift"] = {"damping_rate_per_s": float(rb or 0.0), "leakage_rate_per_s": float(rc or 0.0)}
    kin = scenario.get("kinematics", {})
    if kin.get("linkage_play_deg") is not None:
        fields["linkage_play"] = {"gap_deg": float(kin["linkage_play_deg"]),
                                  "smoothing_force_n": float(kin.get("linkage_play_smoothing_force_n", 100.0))}
    both = sorted(set(fields) & {k for k, v in unmodelled.items() if v})
    if both:
        raise ValueError(f"unmodelled.{both[0]}: also given by the scenario's fields")
    return {**{k: v for k, v in unmodelled.items() if v}, **fields}


class _RigPlant(_Plant):
    """The truth plant plus the unmodelled effects (``UNMODELLED_KEYS``); only used when some
    effect is given, so the plain plant's arithmetic is untouched."""

    def __init__(self, scenario: dict[str, Any], unmodelled: dict[str, Any]) -> None:
        super().__init__(scenario)
        eff = _checked_unmodelled(unmodelled)
        duration = float(scenario["duration_s"])

        sag = eff.get("supply_sag", {})
        self.sag_gain = float(sag.get("gain", 0.0))
        self.sag_tau = float(sag.get("time_constant_s", 0.0))
        if self.sag_gain < 0.0 or self.sag_tau < 0.0:
            raise ValueError("unmodelled.supply_sag: gain and time_constant_s must be >= 0")
        self.n_extra = 1 if (self.sag_gain > 0.0 and self.sag_tau > 0.0) else 0

        drift = eff.get("viscosity_drift", {})
        self.drift_form = str(drift.get("form", "linear"))
        if self.drift_form not in ("linear", "exp"):
            raise ValueError("unmodelled.viscosity_drift.form: expected 'linear' or 'exp'")
        self.bp_rate = float(drift.get("damping_rate_per_s", 0.0))
        self.ctp_rate = float(drift.get("leakage_rate_per_s", 0.0))
        for name, rate in (("damping_rate_per_s", self.bp_rate), ("leakage_rate_per_s", self.ctp_rate)):
            if self.drift_form == "linear" and not 1.0 + rate * duration > 0.0:
                raise ValueError(f"unmodelled.viscosity_drift.{name}: the factor 1 + rate*t reaches 0 in the run")

        flow = eff.get("flow_gain_asymmetry", {})
        self.q_open = float(flow.get("opening_factor", 1.0))
        self.q_close = float(flow.get("closing_factor", 1.0))
        fric = eff.get("friction_asymmetry", {})
        self.f_open = float(fric.get("opening_factor", 1.0))
        self.f_close = float(fric.get("closing_factor", 1.0))
        if min(self.q_open, self.q_close, self.f_open, self.f_close) < 0.0:
            raise ValueError("unmodelled: asymmetry factors must be >= 0")

        play = eff.get("linkage_play", {})
        self.half_gap = 0.5 * self.r * math.radians(float(play.get("gap_deg", 0.0)))
        self.play_force = float(play.get("smoothing_force_n", 100.0))
        if self.half_gap < 0.0 or not self.play_force > 0.0:
            raise ValueError("unmodelled.linkage_play: gap_deg must be >= 0, smoothing_force_n > 0")

    def _drift(self, rate: float, t: float) -> float:
        if rate == 0.0:
            return 1.0
        return 1.0 + rate * t if self.drift_form == "linear" else math.exp(rate * t)

    def cover(self, t: float, xp: float, vp: float) -> float:
        if self.half_gap == 0.0:
            return xp
        f_load = load_force(t, xp / self.r, vp / self.r, self.loads, self.r)
        return xp - self.half_gap * math.tanh(f_load / self.play_force)

    def friction(self, vp: float) -> float:
        f = super().friction(vp)
        if self.f_open == 1.0 and self.f_close == 1.0:
            return f
        blend = math.tanh(vp / self.eps)
        return f * (0.5 * (self.f_open + self.f_close) + 0.5 * (self.f_open - self.f_close) * blend)

    def _flow_at(self, xv: float, pl: float, ps_eff: float) -> float:
        qr = self.qr * (self.q_open if xv > 0.0 else self.q_close)
        if self.nonlinear:
            return qr * xv * math.sqrt(max(ps_eff - _sign(xv) * pl, 0.0) / self.ps)
        return qr * xv

    def supply(self, xv: float, pl: float, extra: tuple[float, ...]) -> float:
        """Effective supply pressure [Pa]."""
        if self.sag_gain == 0.0:
            return self.ps
        if self.n_extra:
            return self.ps - extra[0]
        q0 = self._flow_at(xv, pl, self.ps)
        return max(self.ps * (1.0 - self.sag_gain * abs(q0) / self.qr), 0.0)

    def deriv(self, t: float, x: tuple[float, ...], i_cmd: float) -> tuple[float, ...]:
        xp, vp, pl, xv = x[0], x[1], x[2], x[3]
        core = x[: self.n_states]
        extra = tuple(x[self.n_states :])
        f_load = load_force(t, xp / self.r, vp / self.r, self.loads, self.r)
        bp = self.bp * self._drift(self.bp_rate, t)
        ctp = self.ctp * self._drift(self.ctp_rate, t)
        q = self._flow_at(xv, pl, self.supply(xv, pl, extra))
        dxp = vp
        dvp = (self.ap * pl - bp * vp - f_load - self.friction(vp)) / self.m
        dpl = self.kc * (q - self.ap * vp - ctp * pl)
        if self.wn > 0.0:
            xvd = core[4]
            out: tuple[float, ...] = (dxp, dvp, dpl, xvd, self.wn**2 * (i_cmd - xv) - 2.0 * self.zeta * self.wn * xvd)
        else:
            out = (dxp, dvp, dpl, (i_cmd - xv) / self.tv if self.tv > 0.0 else 0.0)
        if self.n_extra:
            out = out + ((self.sag_gain * self.ps * abs(q) / self.qr - extra[0]) / self.sag_tau,)
        return out


# ---------------------------------------------------------------------------------------------
# Simulation
# ---------------------------------------------------------------------------------------------


def _finite_or_none(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _time_in_window(t: np.ndarray, phi: np.ndarray, low: float, high: float) -> float | None:
    """Smallest t_k such that phi_j is in [low, high] for every j >= k; None if phi_N is out."""
    inside = (phi >= low) & (phi <= high)  # NaN compares False -> outside
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    k = 0 if outside.size == 0 else int(outside[-1]) + 1
    return float(t[k])


def simulate_reference(
    scenario: dict,
    gains: dict[str, float],
    substeps: int = 4,
    integrator: str = "rk4",
    unmodelled: dict | None = None,
) -> dict:
    """Simulate the ABSMC closed loop on ``scenario`` with ``gains``.

    Returns {"t": ndarray (N+1,), "phi_deg": (N+1,) true angle, "phi_d_deg": (N+1,),
    "u": (N+1,) flow demand, "xp": (N+1,), "PL_pa": (N+1,),
    "metrics": {rmse_deg, rmse_pct, max_deg, final_err_deg, max_abs_err_deg, t_in_place_s,
    time_err_pct, u_tv, sat_frac, diverged}}   (spec section 9; None where undefined)

    integrator="rk4": fixed-step RK4 with ``substeps`` steps per sample interval.
    integrator="solve_ivp": scipy.integrate.solve_ivp (RK45, rtol=1e-6, per-state atol) over
    each sample interval with u held (slow; a benchmark).  The valve state xv is in the ODE
    when tv > 0; when tv == 0, xv = i algebraically.

    ``unmodelled``: effects the product does not model, each an optional key (``UNMODELLED_KEYS``;
    None or {} = off, results bit for bit as without the argument); then the result also holds
    ``"cover_m"``, the cover position at the piston (``phi_deg`` is the cover's angle) and
    ``"supply_pa"``, the effective supply pressure at the samples.

    Once the state leaves the envelope (|xp| > 10*r*pi) or goes non-finite the integration
    stops, the remaining samples are NaN, ``diverged`` is True and the non-finite metrics are
    None.  Divergence never raises.
    """
    if integrator not in ("rk4", "solve_ivp"):
        raise ValueError(f"integrator: expected 'rk4' or 'solve_ivp', got {integrator!r}")
    if substeps < 1:
        raise ValueError("substeps: must be >= 1")

    # --- scenario ------------------------------------------------------------------------
    ts = float(scenario["sample_time_s"])
    n = int(round(float(scenario["duration_s"]) / ts))
    ref = scenario["reference"]
    limits = scenario["limits"]
    sensors = scenario["sensors"]
    effects = _modelled_effects(scenario, unmodelled or {})
    plant = _RigPlant(scenario, effects) if effects else _Plant(scenario)
    r = plant.r
    qr = plant.qr
    envelope = 10.0 * r * math.pi

    q_deg = float(sensors["encoder_resolution_deg"])
    tp = float(sensors.get("pressure_lag_s", 0.0))
    a_lag = ts / (ts + tp)
    latency = int(sensors.get("encoder_latency_samples", 0))
    fc = float(sensors["velocity_filter_hz"])
    a_filt = ts / (ts + 1.0 / (2.0 * math.pi * fc)) if fc > 0.0 else 0.0
    noise = np.random.default_rng(sensors["noise_seed"]).standard_normal(n + 1) * float(
        sensors["pressure_noise_mpa"]
    )

    # --- controller constants ------------------------------------------------------------
    th1, th2, th3, th4, th5 = design_thetas(scenario["nominal"])
    k1 = float(gains["k1"])
    k2 = float(gains["k2"])
    k3 = float(gains["k3"])
    c1 = float(gains["c1"])
    c2 = float(gains["c2"])
    b = float(gains["b"])
    tau2 = float(gains.get("tau2", 0.0))
    tau3 = float(gains.get("tau3", 0.0))
    tau4 = float(gains.get("tau4", 0.0))
    eta = float(gains.get("eta", 0.0))
    phi_b = float(gains.get("phi_b", 1.0))
    ebt = math.exp(-b * ts)
    h_lo = (0.2 * th2, 0.2 * th3, 0.2 * th4)
    h_hi = (5.0 * th2, 5.0 * th3, 5.0 * th4)

    # --- recorded arrays -----------------------------------------------------------------
    t_arr = np.arange(n + 1, dtype=float) * ts
    phi_deg = np.full(n + 1, np.nan)
    phi_d_deg = np.full(n + 1, np.nan)
    u_arr = np.full(n + 1, np.nan)
    xp_arr = np.full(n + 1, np.nan)
    pl_arr = np.full(n + 1, np.nan)
    angle_meas = np.full(n + 1, np.nan)  # what the controller read [deg] and [MPa]
    pressure_meas = np.full(n + 1, np.nan)
    cover_arr = np.full(n + 1, np.nan) if unmodelled else None
    supply_arr = np.full(n + 1, np.nan) if unmodelled else None

    # --- initial state -------------------------------------------------------------------
    xp = 0.0
    vp = 0.0
    xv = 0.0
    xvd = 0.0  # spool velocity (second-order spool only)
    pl = load_force(0.0, 0.0, 0.0, plant.loads, r) / plant.ap
    pf = pl / 1e6  # lagged pressure reading [MPa], pf_0 = PL_0
    readings: list[float] = []  # quantised angles, for the encoder latency
    h2, h3, h4 = th2, th3, th4
    z = 0.0  # set from the first measurement below
    x1m_prev = 0.0
    v_filt = 0.0
    diverged = False
    # Control delay: the spool command computed at sample k drives interval k + delay; the
    # first `delay` intervals are driven by 0.
    pending = [0.0] * plant.delay
    extra: tuple[float, ...] = (0.0,) * plant.n_extra  # unmodelled states (supply sag), 0 at rest

    deg = 180.0 / math.pi
    rad = math.pi / 180.0

    for k in range(n + 1):
        t = k * ts
        phi_d, dphi_d, ddphi_d, dddphi_d = quintic_reference(t, ref)
        phi_d_deg[k] = phi_d
        xc = plant.cover(t, xp, vp)  # the piston's position unless the linkage has play
        phi_deg[k] = xc / r * deg
        xp_arr[k] = xp
        pl_arr[k] = pl
        if cover_arr is not None and supply_arr is not None:
            cover_arr[k] = xc
            supply_arr[k] = plant.supply(xv, pl, extra)

        # ---- measurement (docs/simulation.md) ----
        x1m = xc  # ideal encoder
        if q_deg > 0.0:
            x1m = r * (_round_half_away((xc / r * deg) / q_deg) * q_deg) * rad
        readings.append(x1m)
        x1m = readings[max(k - latency, 0)]  # spec section 14: read `latency` samples late
        pf = pf + a_lag * (pl / 1e6 - pf)
        x3m = pf + float(noise[k])
        angle_meas[k] = x1m / r * deg
        pressure_meas[k] = x3m
        if fc > 0.0:
            v_raw = 0.0 if k == 0 else (x1m - x1m_prev) / ts
            v_filt = v_filt + a_filt * (v_raw - v_filt)
            x2m = v_filt
        else:
            x2m = vp
        x1m_prev = x1m
        if k == 0:
            z = -th1 * x3m + h2 * x2m - b * x2m  # rest-consistent observer start

        # ---- ABSMC control law (spec section 7) ----
        x1, x2, x3 = x1m, x2m, x3m
        x1d = r * phi_d * rad
        dx1d = r * dphi_d * rad
        ddx1d = r * ddphi_d * rad
        dddx1d = r * dddphi_d * rad

        dh = z + b * x2
        e1 = x1 - x1d
        x2d = -k1 * e1 + dx1d
        e2 = x2 - x2d
        a2 = th1 * x3 - h2 * x2 + dh
        dx2d = ddx1d - k1 * (x2 - dx1d)
        x3d = (-e1 - k2 * e2 + h2 * x2 + dx2d - dh) / th1
        e3 = x3 - x3d
        s = c1 * e1 + c2 * e2 + e3
        dh2 = -tau2 * x2 * (e2 + (c2 + (k1 + k2 - h2) / th1) * s)
        dh3 = -tau3 * x2 * s
        dh4 = -tau4 * x3 * s
        de1 = x2 - dx1d
        de2 = a2 - dx2d
        ddx2d = dddx1d - k1 * (a2 - ddx1d)
        dx3d = (-de1 - k2 * de2 + dh2 * x2 + h2 * a2 + ddx2d) / th1
        u = (-k3 * s - c1 * de1 - c2 * de2 + h3 * x2 + h4 * x3 + dx3d) / th5
        if eta != 0.0:
            u += -eta * max(-1.0, min(1.0, s / phi_b)) / th5
        u_arr[k] = u

        if k == n:
            break
        if not math.isfinite(u):
            diverged = True
            break

        # ---- controller state update (uses sample-k values) ----
        w = b * x2 + th1 * x3 - h2 * x2
        z = ebt * z - (1.0 - ebt) * w
        h2 = min(max(h2 + ts * dh2, h_lo[0]), h_hi[0])
        h3 = min(max(h3 + ts * dh3, h_lo[1]), h_hi[1])
        h4 = min(max(h4 + ts * dh4, h_lo[2]), h_hi[2])

        # ---- plant over [t_k, t_k + Ts] with the (delayed) command held ----
        i_cmd = max(-1.0, min(1.0, u / qr))
        i_cmd = valve_deadband(i_cmd, plant.deadband, plant.deadband_smoothing)
        pending.append(i_cmd)
        i_cmd = pending.pop(0)
        if plant.tv <= 0.0 and plant.wn == 0.0:
            xv = i_cmd
        x_now = (xp, vp, pl, xv, xvd)[: plant.n_states] + extra
        try:
            if integrator == "rk4":
                state = _rk4_interval(plant, t, ts, substeps, x_now, i_cmd, envelope)
            else:
                state = _ivp_interval(plant, t, ts, x_now, i_cmd)
        except (OverflowError, ValueError, ZeroDivisionError, FloatingPointError):
            state = None
        if state is None or not _sane(state, envelope):
            diverged = True
            break
        xp, vp, pl, xv = state[:4]
        if plant.n_states == 5:
            xvd = state[4]
        extra = tuple(state[plant.n_states :])

    # --- metrics (spec section 9, docs/simulation.md) -------------------------------------
    err = phi_deg - phi_d_deg
    target = float(ref["target_deg"])
    span = abs(target - float(ref["start_deg"]))
    low = float(limits["in_place_low_deg"])
    high = float(limits["in_place_high_deg"])
    with np.errstate(invalid="ignore", over="ignore"):
        rmse = float(np.sqrt(np.mean(err**2)))
        t_in = _time_in_window(t_arr, phi_deg, low, high)
        t_ref = _time_in_window(t_arr, phi_d_deg, low, high)
        if t_in is not None and t_ref is not None:
            time_err = 100.0 * abs(t_in - t_ref) / float(ref["move_time_s"])
        else:
            time_err = None
        u_tv = float(np.sum(np.abs(np.diff(u_arr))))
        sat = float(np.mean(np.abs(u_arr) >= qr)) if np.all(np.isfinite(u_arr)) else math.nan
        metrics = {
            "rmse_deg": _finite_or_none(rmse),
            "rmse_pct": _finite_or_none(100.0 * rmse / span) if span > 0 else None,
            "max_deg": _finite_or_none(np.max(phi_deg)),
            "final_err_deg": _finite_or_none(phi_deg[-1] - target),
            "max_abs_err_deg": _finite_or_none(np.max(np.abs(err))),
            "t_in_place_s": t_in,
            "time_err_pct": time_err,
            "u_tv": _finite_or_none(u_tv),
            "sat_frac": _finite_or_none(sat),
            "diverged": bool(diverged),
        }
    result = {
        "t": t_arr,
        "phi_deg": phi_deg,
        "phi_d_deg": phi_d_deg,
        "u": u_arr,
        "xp": xp_arr,
        "PL_pa": pl_arr,
        "angle_meas_deg": angle_meas,
        "pressure_meas_mpa": pressure_meas,
        "metrics": metrics,
    }
    if cover_arr is not None:
        result["cover_m"] = cover_arr
        result["supply_pa"] = supply_arr
    return result


def _sane(state: tuple[float, ...], envelope: float) -> bool:
    """True while every state is finite and the piston is inside the envelope."""
    return all(math.isfinite(x) for x in state) and abs(state[0]) <= envelope


def _rk4_interval(
    plant: _Plant,
    t0: float,
    ts: float,
    substeps: int,
    state: tuple[float, ...],
    i_cmd: float,
    envelope: float,
) -> tuple[float, ...] | None:
    """Classic fixed-step RK4 over one sample interval; None as soon as the state is insane."""
    h = ts / substeps
    x = tuple(state)
    f = plant.deriv
    for j in range(substeps):
        t = t0 + j * h
        a1 = f(t, x, i_cmd)
        a2 = f(t + 0.5 * h, tuple(xi + 0.5 * h * d for xi, d in zip(x, a1, strict=True)), i_cmd)
        a3 = f(t + 0.5 * h, tuple(xi + 0.5 * h * d for xi, d in zip(x, a2, strict=True)), i_cmd)
        a4 = f(t + h, tuple(xi + h * d for xi, d in zip(x, a3, strict=True)), i_cmd)
        x = tuple(xi + h / 6.0 * (d1 + 2.0 * d2 + 2.0 * d3 + d4) for xi, d1, d2, d3, d4 in zip(x, a1, a2, a3, a4, strict=True))
        if not _sane(x, envelope):
            return None
    return x


# Absolute tolerances for solve_ivp, per state: xp [m], vp [m/s], PL [Pa], xv [-].
# (The encoder quantum is r*0.0027 deg ~ 1.4e-5 m; PL is of order 1e6..1e7 Pa.)
_IVP_RTOL = 1e-6
_IVP_ATOL = (1e-9, 1e-8, 1e-2, 1e-9)


def _ivp_interval(
    plant: _Plant,
    t0: float,
    ts: float,
    state: tuple[float, ...],
    i_cmd: float,
) -> tuple[float, ...] | None:
    """One sample interval by scipy's RK45 with u held; None if the solver fails."""
    if plant.tv > 0.0 or plant.wn > 0.0 or plant.n_extra > 0:
        def rhs(t: float, y: np.ndarray) -> list[float]:
            return list(plant.deriv(float(t), tuple(float(v) for v in y), i_cmd))

        atol = list(_IVP_ATOL) + [1e-6] * (plant.n_states - 4) + [1e-2] * plant.n_extra
        sol = solve_ivp(rhs, (t0, t0 + ts), list(state), method="RK45", rtol=_IVP_RTOL, atol=atol)
        if not sol.success:
            return None
        return tuple(float(v) for v in sol.y[:, -1])

    def rhs3(t: float, y: np.ndarray) -> list[float]:
        xp_, vp_, pl_ = (float(v) for v in y)
        return list(plant.deriv(float(t), (xp_, vp_, pl_, i_cmd), i_cmd)[:3])

    xp, vp, pl = state[:3]
    sol = solve_ivp(
        rhs3, (t0, t0 + ts), [xp, vp, pl], method="RK45", rtol=_IVP_RTOL, atol=list(_IVP_ATOL[:3])
    )
    if not sol.success:
        return None
    y = sol.y[:, -1]
    return float(y[0]), float(y[1]), float(y[2]), i_cmd
