"""The ABSMC closed loop as a straightforward per-sample NumPy simulation (a benchmark comparator).

Written from `shared/spec/PROBLEM.md` (sections 1-9, 11) and `docs/simulation.md` only, in the
style of a first NumPy simulation: the plant state is an array ``x = [xp, vp, PL, xv]``, its
derivative ``f(t, x, i)`` is built from NumPy operations, RK4 is array arithmetic, and the
controller (ABSMC with disturbance observer, spec section 7) and the sensors (section 6) are
evaluated once per sample.  ``integrator="solve_ivp"`` integrates each sample interval with
``scipy.integrate.solve_ivp`` (RK45) on the same ``f`` instead.

    simulate_numpy(scenario, gains, substeps=2, integrator="rk4") -> {"t", "phi_deg",
        "phi_d_deg", "u", "xp", "PL_pa", "metrics"}
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

G_DEFAULT = 9.81  # m/s^2, spec section 4

Deriv = Callable[[float, np.ndarray, float], np.ndarray]
LoadFn = Callable[[float, float, float], float]


# ---------------------------------------------------------------------------------------------
# Model pieces
# ---------------------------------------------------------------------------------------------


def design_thetas(nominal: dict[str, Any]) -> np.ndarray:
    """th1..th5 of the design model (spec section 2), nominal parameters, pressure in MPa."""
    ap = nominal["piston_area_m2"]
    bp = nominal["viscous_damping_n_s_per_m"]
    be = nominal["bulk_modulus_pa"]
    vt = nominal["total_volume_m3"]
    m = nominal["mass_kg"]
    ctp = nominal["leakage_m3_per_s_pa"]
    return np.array(
        [ap / m * 1e6, bp / m, 4 * be * ap / vt / 1e6, 4 * be * ctp / vt, 4 * be / vt / 1e6]
    )


def quintic(t: np.ndarray, ref: dict[str, Any]) -> tuple[np.ndarray, ...]:
    """Minimum-jerk angle reference [deg] and its first three derivatives on the grid ``t``."""
    a, b, big_t = ref["start_deg"], ref["target_deg"], ref["move_time_s"]
    d = b - a
    s = np.clip(t / big_t, 0.0, 1.0)
    moving = t < big_t
    phi = a + d * (10 * s**3 - 15 * s**4 + 6 * s**5)
    dphi = np.where(moving, d / big_t * (30 * s**2 - 60 * s**3 + 30 * s**4), 0.0)
    ddphi = np.where(moving, d / big_t**2 * (60 * s - 180 * s**2 + 120 * s**3), 0.0)
    dddphi = np.where(moving, d / big_t**3 * (60 - 360 * s + 360 * s**2), 0.0)
    return phi, dphi, ddphi, dddphi


def load_term(term: dict[str, Any], r: float) -> LoadFn:
    """One typed load term (spec section 4) as a function of (t, phi, phi') -> force [N]."""
    kind = term["kind"]
    if kind == "gravity":
        mgl = term["net_mass_kg"] * term.get("gravity_m_per_s2", G_DEFAULT) * term["cg_distance_m"]

        def gravity(t: float, phi: float, dphi: float) -> float:
            return mgl * np.cos(phi) / r

        return gravity
    if kind == "drag":
        kd = term["coefficient_n_m_s2"]

        def drag(t: float, phi: float, dphi: float) -> float:
            return kd * dphi * np.abs(dphi) / r

        return drag
    if kind == "decaying":
        f0, tau = term["force_n"], term["time_constant_s"]

        def decaying(t: float, phi: float, dphi: float) -> float:
            return f0 * np.exp(-t / tau)

        return decaying
    if kind == "sine":
        amp, freq, phase = term["amplitude_n"], term["frequency_hz"], term["phase_rad"]

        def sine(t: float, phi: float, dphi: float) -> float:
            return amp * np.sin(2 * np.pi * freq * t + phase)

        return sine
    if kind == "constant":
        fc = term["force_n"]

        def constant(t: float, phi: float, dphi: float) -> float:
            return fc

        return constant
    if kind == "step":
        fs, t0 = term["force_n"], term["time_s"]

        def step(t: float, phi: float, dphi: float) -> float:
            return fs if t >= t0 else 0.0

        return step
    raise ValueError(f"load: unknown kind {kind!r}")


def make_load(terms: list[dict[str, Any]], r: float) -> LoadFn:
    """F_L(t, phi, phi') [N] on the piston (> 0 opposes opening), the sum of the typed terms."""
    parts = [load_term(term, r) for term in terms]

    def load(t: float, phi: float, dphi: float) -> float:
        return sum(part(t, phi, dphi) for part in parts)

    return load


def make_plant(scenario: dict[str, Any]) -> tuple[Deriv, LoadFn, float]:
    """The truth-plant derivative f(t, x, i) (spec section 3, pure SI), the load and tv."""
    nom, tf = scenario["nominal"], scenario["truth_factors"]
    valve = scenario["valve"]
    r = scenario["kinematics"]["lever_arm_m"]
    ap = nom["piston_area_m2"]
    vt = nom["total_volume_m3"]
    ps = nom["supply_pressure_pa"]
    bp = nom["viscous_damping_n_s_per_m"] * tf["viscous_damping"]
    be = nom["bulk_modulus_pa"] * tf["bulk_modulus"]
    ctp = nom["leakage_m3_per_s_pa"] * tf["leakage"]
    m = nom["mass_kg"] * tf["mass"]
    qr = valve["rated_flow_m3_per_s"]
    tv = valve["time_constant_s"]
    nonlinear = valve["pressure_flow_nonlinearity"]
    load = make_load(scenario["load"], r)
    kp = 4 * be / vt

    def f(t: float, x: np.ndarray, i: float) -> np.ndarray:
        xp, vp, pl, xv = x
        if tv == 0:
            xv = i
        if nonlinear:
            ql = qr * xv * np.sqrt(np.maximum(ps - np.sign(xv) * pl, 0.0) / ps)
        else:
            ql = qr * xv
        fl = load(t, xp / r, vp / r)
        dxv = (i - xv) / tv if tv > 0 else 0.0
        return np.array([vp, (ap * pl - bp * vp - fl) / m, kp * (ql - ap * vp - ctp * pl), dxv])

    return f, load, tv


def rk4_interval(
    f: Deriv, t: float, x: np.ndarray, i: float, dt: float, substeps: int
) -> np.ndarray:
    """Integrate x over [t, t + dt] with ``substeps`` classical RK4 steps, i held."""
    h = dt / substeps
    for j in range(substeps):
        tj = t + j * h
        k1 = f(tj, x, i)
        k2 = f(tj + h / 2, x + h / 2 * k1, i)
        k3 = f(tj + h / 2, x + h / 2 * k2, i)
        k4 = f(tj + h, x + h * k3, i)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


IVP_RTOL = 1e-6
IVP_ATOL = np.array([1e-9, 1e-8, 1.0, 1e-8])  # xp [m], vp [m/s], PL [Pa], xv [-]


def ivp_interval(f: Deriv, t: float, x: np.ndarray, i: float, dt: float) -> np.ndarray:
    """Integrate x over [t, t + dt] with scipy's RK45, i held."""
    sol = solve_ivp(f, (t, t + dt), x, method="RK45", rtol=IVP_RTOL, atol=IVP_ATOL, args=(i,))
    return sol.y[:, -1]


def round_half_away(x: float) -> float:
    return np.sign(x) * np.floor(np.abs(x) + 0.5)


def time_in_window(t: np.ndarray, phi: np.ndarray, low: float, high: float) -> float | None:
    """Smallest t_k after which phi stays in [low, high] to the end (None if phi_N is outside)."""
    outside = np.flatnonzero((phi < low) | (phi > high))
    if outside.size == 0:
        return float(t[0])
    if outside[-1] == len(phi) - 1:
        return None
    return float(t[outside[-1] + 1])


# ---------------------------------------------------------------------------------------------
# Closed loop
# ---------------------------------------------------------------------------------------------


def simulate_numpy(
    scenario: dict[str, Any],
    gains: dict[str, float],
    substeps: int = 2,
    integrator: str = "rk4",
) -> dict[str, Any]:
    """Simulate the ABSMC closed loop on ``scenario`` (spec section 11 document) with ``gains``."""
    if integrator not in ("rk4", "solve_ivp"):
        raise ValueError(f"integrator: expected 'rk4' or 'solve_ivp', got {integrator!r}")
    ts = scenario["sample_time_s"]
    n = round(scenario["duration_s"] / ts)
    t = np.arange(n + 1) * ts
    r = scenario["kinematics"]["lever_arm_m"]
    ap = scenario["nominal"]["piston_area_m2"]
    qr = scenario["valve"]["rated_flow_m3_per_s"]
    sens = scenario["sensors"]
    lim = scenario["limits"]
    f, load, tv = make_plant(scenario)

    # Reference on the whole grid, in metres of piston travel.
    ref = quintic(t, scenario["reference"])
    phi_d_deg = ref[0]
    x1d, dx1d, ddx1d, dddx1d = (r * np.deg2rad(a) for a in ref)

    # Sensors.
    q = sens["encoder_resolution_deg"]
    noise = sens["pressure_noise_mpa"] * np.random.default_rng(sens["noise_seed"]).standard_normal(
        n + 1
    )
    fc = sens["velocity_filter_hz"]
    a_f = ts / (ts + 1 / (2 * np.pi * fc)) if fc > 0 else 0.0

    # Controller.
    k1, k2, k3 = gains["k1"], gains["k2"], gains["k3"]
    c1, c2, b = gains["c1"], gains["c2"], gains["b"]
    tau = np.array([gains["tau2"], gains["tau3"], gains["tau4"]])
    eta, phi_b = gains.get("eta", 0.0), gains.get("phi_b", 1.0)
    th = design_thetas(scenario["nominal"])
    th1, th5 = th[0], th[4]
    h_nom = th[1:4]
    h_lo, h_hi = 0.2 * h_nom, 5.0 * h_nom
    h = h_nom.copy()
    ez = np.exp(-b * ts)

    x = np.array([0.0, 0.0, load(0.0, 0.0, 0.0) / ap, 0.0])
    xs = np.full((n + 1, 4), np.nan)
    u = np.full(n + 1, np.nan)
    envelope = 10 * r * np.pi
    diverged = False
    x1m_prev = 0.0
    v = 0.0
    z = 0.0

    for k in range(n + 1):
        xs[k] = x
        if not np.all(np.isfinite(x)) or abs(x[0]) > envelope:
            diverged = True
            break
        xp, vp, pl, _ = x

        # Measurements (spec section 6, docs/simulation.md).
        phi_deg = np.rad2deg(xp / r)
        x1 = r * np.deg2rad(round_half_away(phi_deg / q) * q) if q > 0 else xp
        x3 = pl / 1e6 + noise[k]
        if fc > 0:
            v_raw = (x1 - x1m_prev) / ts if k > 0 else 0.0
            v = v + a_f * (v_raw - v)
            x2 = v
        else:
            x2 = vp
        x1m_prev = x1

        h2, h3, h4 = h
        if k == 0:
            z = -th1 * x3 + h2 * x2 - b * x2
        dh = z + b * x2

        # ABSMC (spec section 7).
        e1 = x1 - x1d[k]
        x2d = -k1 * e1 + dx1d[k]
        e2 = x2 - x2d
        a2 = th1 * x3 - h2 * x2 + dh
        dx2d = ddx1d[k] - k1 * (x2 - dx1d[k])
        x3d = (-e1 - k2 * e2 + h2 * x2 + dx2d - dh) / th1
        e3 = x3 - x3d
        s = c1 * e1 + c2 * e2 + e3
        hdot = -tau * np.array([x2 * (e2 + (c2 + (k1 + k2 - h2) / th1) * s), x2 * s, x3 * s])
        de1 = x2 - dx1d[k]
        de2 = a2 - dx2d
        ddx2d = dddx1d[k] - k1 * (a2 - ddx1d[k])
        dx3d = (-de1 - k2 * de2 + hdot[0] * x2 + h2 * a2 + ddx2d) / th1
        uk = (-k3 * s - c1 * de1 - c2 * de2 + h3 * x2 + h4 * x3 + dx3d) / th5
        if eta > 0:
            uk -= eta * np.clip(s / phi_b, -1.0, 1.0) / th5
        u[k] = uk

        # Controller state update (observer by its exact ZOH solution, adaptation by Euler).
        w = b * x2 + th1 * x3 - h2 * x2
        z = ez * z - (1 - ez) * w
        h = np.clip(h + ts * hdot, h_lo, h_hi)

        if k == n:
            break
        # Plant over [t_k, t_k + Ts] with the valve command held.
        i = np.clip(uk / qr, -1.0, 1.0)
        if tv == 0:
            x[3] = i
        if integrator == "rk4":
            x = rk4_interval(f, t[k], x, i, ts, substeps)
        else:
            x = ivp_interval(f, t[k], x, i, ts)

    phi = np.rad2deg(xs[:, 0] / r)
    err = phi - phi_d_deg
    metrics: dict[str, Any] = {"diverged": diverged}
    if diverged:
        metrics.update(
            rmse_deg=None,
            rmse_pct=None,
            max_deg=None,
            final_err_deg=None,
            max_abs_err_deg=None,
            t_in_place_s=None,
            time_err_pct=None,
            u_tv=None,
            sat_frac=None,
        )
    else:
        low, high = lim["in_place_low_deg"], lim["in_place_high_deg"]
        rmse = float(np.sqrt(np.mean(err**2)))
        t_in = time_in_window(t, phi, low, high)
        t_ref = time_in_window(t, phi_d_deg, low, high)
        move_t = scenario["reference"]["move_time_s"]
        metrics.update(
            rmse_deg=rmse,
            rmse_pct=100 * rmse / scenario["reference"]["target_deg"],
            max_deg=float(np.max(phi)),
            final_err_deg=float(phi[-1] - scenario["reference"]["target_deg"]),
            max_abs_err_deg=float(np.max(np.abs(err))),
            t_in_place_s=t_in,
            time_err_pct=None
            if t_in is None or t_ref is None
            else 100 * abs(t_in - t_ref) / move_t,
            u_tv=float(np.sum(np.abs(np.diff(u)))),
            sat_frac=float(np.mean(np.abs(u) >= qr)),
        )
    return {
        "t": t,
        "phi_deg": phi,
        "phi_d_deg": phi_d_deg,
        "u": u,
        "xp": xs[:, 0],
        "PL_pa": xs[:, 2],
        "metrics": metrics,
    }
