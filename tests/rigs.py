"""Rigs the product cannot model, for tests and benchmarks only (issue 17).

A rig is a scenario document (spec sections 3-6, 11, with the section-12 and -14 fields whose
values a calibration has to find) plus ``unmodelled`` effects given to the reference only
(``tests.reference_model.UNMODELLED_KEYS``: supply sag with the flow drawn, viscosity drift over
a run, flow gain and friction that differ by direction, linkage play). The product has since come
to model some of them in a simpler form, which a calibration has to find from the runs
(docs/model.md, "Supply and direction effects": a direction-dependent flow gain, a quasi-static
sag, linear drift); a sag with a time constant, exponential drift, asymmetric friction and play
it does not model. ``unseen-50m-sag-asym`` (static sag, flow asymmetry, linear drift) is inside
the product's family since then; ``unseen-sagdyn-fricasym`` was added outside it. Everything here runs on
the tests' independent reference simulator (``tests.reference_model``); nothing imports the
product, so a rig is the same whatever the product does.

* ``RIGS``: the named rigs. ``kind`` is ``"in-family"`` (the model can describe it exactly),
  ``"outside"`` (the rigs to develop against) or ``"unseen"`` (kept apart for a final check:
  other values and combinations; do not tune the product's defaults on them).
* ``log_run(rig, gains, ...)``: a recorded run of the rig in the spec section-13 format, exactly
  what the controller read and commanded.
* ``judge(rig, gains)``: the section-9 metrics of the true cover angle on the rig at converged
  RK4 substeps, and whether the hard constraints and ``u_tv <= 0.3`` hold.
* ``rig_optimum(name)``: the gains tuned directly on the rig (``python -m bench.rig_optimum``),
  stored under ``tests/rigs/<name>.json``.
"""

from __future__ import annotations

import copy
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tests.reference_model import PAPER_EXP_GAINS, PRESETS, simulate_reference

RIGS_DIR = Path(__file__).with_name("rigs")
CSV_HEADER = ("t_s", "command_m3_per_s", "angle_deg", "load_pressure_mpa")

# The hard constraints (spec section 10) and the valve-wear bound of issue 17's acceptance 4.
MAX_ANGLE_DEG = 95.2
FINAL_LOW_DEG = 94.8
FINAL_HIGH_DEG = 95.2
U_TV_MAX = 0.3

# Converged substeps (spec section 6 asks 0.5 % on the rmse against 4x the steps): double from
# START_SUBSTEPS until the rmse agrees within RMSE_RTOL and the max angle within MAX_ATOL_DEG.
START_SUBSTEPS = 4
MAX_SUBSTEPS = 64
RMSE_RTOL = 0.005
MAX_ATOL_DEG = 0.002


@dataclass(frozen=True)
class Rig:
    name: str
    kind: str  # "in-family" | "outside" | "unseen"
    description: str
    scenario: dict[str, Any] = field(repr=False)
    unmodelled: dict[str, Any] = field(default_factory=dict)

    def document(self) -> dict[str, Any]:
        """A fresh copy of the rig's scenario document."""
        return copy.deepcopy(self.scenario)


# ---------------------------------------------------------------------------------------------
# The rigs
# ---------------------------------------------------------------------------------------------


def _base(name: str, *, loads: str = "paper-30m", coulomb: float = 400.0, static: float = 600.0,
          deadband: float = 0.01, delay: int = 2) -> dict[str, Any]:
    """A rig's scenario: the preset's plant and loads plus seal friction, a dead band and a delay."""
    doc = copy.deepcopy(PRESETS[loads])
    doc["name"] = name
    doc["friction"] = {
        "coulomb_n": coulomb,
        "static_n": static,
        "stribeck_velocity_m_per_s": 0.005,
        "smoothing_velocity_m_per_s": 5e-4,
    }
    doc["valve"]["deadband_fraction"] = deadband
    doc["valve"]["deadband_smoothing_fraction"] = 0.002
    doc["control_delay_samples"] = delay
    return doc


def _with(doc: dict[str, Any], **sections: dict[str, Any]) -> dict[str, Any]:
    """``doc`` with the given sections' fields set (``valve={...}, sensors={...}``)."""
    for section, fields in sections.items():
        doc[section].update(fields)
    return doc


def _rigs() -> dict[str, Rig]:
    rigs = [
        Rig(
            "in-family", "in-family",
            "paper-30m + friction (400/600 N), 1 % dead band, 2-sample delay: inside the model family",
            _base("in-family"),
        ),
        Rig(
            "spool80-sag-drift", "outside",
            "in-family + ~80 Hz second-order spool, 0.5 ms pressure lag; supply sag (0.2, 20 ms), "
            "damping -4 %/s and leakage +6 %/s drift",
            _with(_base("spool80-sag-drift"), valve={"natural_frequency_hz": 80.0, "damping_ratio": 0.7},
                  sensors={"pressure_lag_s": 5e-4}),
            {"supply_sag": {"gain": 0.2, "time_constant_s": 0.02},
             "viscosity_drift": {"damping_rate_per_s": -0.04, "leakage_rate_per_s": 0.06}},
        ),
        Rig(
            "spool55-latency-sag-drift", "outside",
            "in-family with the 2 samples of loop delay split into a 1-sample control delay and a "
            "1-sample encoder latency, + ~55 Hz spool (zeta 0.6, near the ~54 Hz hydraulic mode), "
            "1 ms pressure lag; more supply sag (0.35, 30 ms), damping -7 %/s and leakage +12 %/s drift",
            # (With a 2-sample control delay on top, no gain set searched here kept u_tv <= 0.3.)
            _with(_base("spool55-latency-sag-drift", delay=1),
                  valve={"natural_frequency_hz": 55.0, "damping_ratio": 0.6},
                  sensors={"pressure_lag_s": 1e-3, "encoder_latency_samples": 1}),
            {"supply_sag": {"gain": 0.35, "time_constant_s": 0.03},
             "viscosity_drift": {"damping_rate_per_s": -0.07, "leakage_rate_per_s": 0.12}},
        ),
        Rig(
            "asymmetric", "outside",
            "friction 500/750 N, 1 % dead band, 2-sample delay; flow gain 1.1x opening / 0.75x "
            "closing, friction 1.4x opening / 0.6x closing",
            _base("asymmetric", coulomb=500.0, static=750.0),
            {"flow_gain_asymmetry": {"opening_factor": 1.1, "closing_factor": 0.75},
             "friction_asymmetry": {"opening_factor": 1.4, "closing_factor": 0.6}},
        ),
        Rig(
            "play-drift", "outside",
            "in-family + 0.03 deg linkage play between piston and cover (150 N smoothing); "
            "exponential drift: damping -5 %/s, leakage +8 %/s",
            _base("play-drift"),
            {"linkage_play": {"gap_deg": 0.03, "smoothing_force_n": 150.0},
             "viscosity_drift": {"damping_rate_per_s": -0.05, "leakage_rate_per_s": 0.08, "form": "exp"}},
        ),
        # Unseen: other values and combinations, kept for a final check.
        Rig(
            "unseen-50m-sag-asym", "unseen",
            "paper-50m loads, friction 300/500 N, 1.5 % dead band, 1-sample delay, ~65 Hz spool "
            "(zeta 0.8), 0.3 ms pressure lag; static supply sag 0.25, flow gain 0.9x opening / "
            "1.05x closing, damping -3 %/s drift",
            _with(_base("unseen-50m-sag-asym", loads="paper-50m", coulomb=300.0, static=500.0, deadband=0.015,
                        delay=1),
                  valve={"natural_frequency_hz": 65.0, "damping_ratio": 0.8}, sensors={"pressure_lag_s": 3e-4}),
            {"supply_sag": {"gain": 0.25, "time_constant_s": 0.0},
             "flow_gain_asymmetry": {"opening_factor": 0.9, "closing_factor": 1.05},
             "viscosity_drift": {"damping_rate_per_s": -0.03}},
        ),
        Rig(
            "unseen-play-latency", "unseen",
            "friction 500/700 N, 2 % dead band, 1-sample delay, 7 ms spool lag, 1-sample encoder "
            "latency; 0.02 deg linkage play (300 N), friction 0.7x opening / 1.3x closing, supply "
            "sag (0.15, 50 ms), exponential leakage drift +10 %/s",
            _with(_base("unseen-play-latency", coulomb=500.0, static=700.0, deadband=0.02, delay=1),
                  valve={"time_constant_s": 0.007}, sensors={"encoder_latency_samples": 1}),
            {"linkage_play": {"gap_deg": 0.02, "smoothing_force_n": 300.0},
             "friction_asymmetry": {"opening_factor": 0.7, "closing_factor": 1.3},
             "supply_sag": {"gain": 0.15, "time_constant_s": 0.05},
             "viscosity_drift": {"leakage_rate_per_s": 0.1, "form": "exp"}},
        ),
        # Added when the product came to model direction-dependent flow, a quasi-static supply sag
        # and linear drift (docs/model.md), which put unseen-50m-sag-asym inside the family: an
        # unseen rig whose sag lags, whose drift is exponential and whose friction is asymmetric.
        Rig(
            "unseen-sagdyn-fricasym", "unseen",
            "friction 450/650 N, 1.5 % dead band, 2-sample delay, ~90 Hz spool (zeta 0.7), 0.4 ms "
            "pressure lag; supply sag (0.25, 40 ms), flow gain 1.05x opening / 0.9x closing, friction "
            "1.25x opening / 0.8x closing, exponential drift: damping -4 %/s, leakage +6 %/s",
            _with(_base("unseen-sagdyn-fricasym", coulomb=450.0, static=650.0, deadband=0.015, delay=2),
                  valve={"natural_frequency_hz": 90.0, "damping_ratio": 0.7}, sensors={"pressure_lag_s": 4e-4}),
            {"supply_sag": {"gain": 0.25, "time_constant_s": 0.04},
             "flow_gain_asymmetry": {"opening_factor": 1.05, "closing_factor": 0.9},
             "friction_asymmetry": {"opening_factor": 1.25, "closing_factor": 0.8},
             "viscosity_drift": {"damping_rate_per_s": -0.04, "leakage_rate_per_s": 0.06, "form": "exp"}},
        ),
    ]
    return {r.name: r for r in rigs}


RIGS: dict[str, Rig] = _rigs()
IN_FAMILY = [n for n, r in RIGS.items() if r.kind == "in-family"]
OUTSIDE = [n for n, r in RIGS.items() if r.kind == "outside"]
UNSEEN = [n for n, r in RIGS.items() if r.kind == "unseen"]


def get_rig(rig: Rig | str) -> Rig:
    if isinstance(rig, Rig):
        return rig
    try:
        return RIGS[rig]
    except KeyError:
        raise KeyError(f"unknown rig {rig!r} (known: {', '.join(RIGS)})") from None


# ---------------------------------------------------------------------------------------------
# Running a rig
# ---------------------------------------------------------------------------------------------


def run(rig: Rig | str, gains: dict[str, float], *, substeps: int = START_SUBSTEPS,
        reference: dict[str, Any] | None = None, seed: int | None = None,
        duration_s: float | None = None) -> dict[str, Any]:
    """One closed-loop run of the rig on the reference simulator (its result dict)."""
    r = get_rig(rig)
    doc = r.document()
    if reference:
        doc["reference"] = {**doc["reference"], **reference}
    if seed is not None:
        doc["sensors"]["noise_seed"] = seed
    if duration_s is not None:
        doc["duration_s"] = float(duration_s)
    return simulate_reference(doc, gains, substeps=substeps, unmodelled=r.unmodelled or None)


def converged_run(rig: Rig | str, gains: dict[str, float], **kw: Any) -> tuple[dict[str, Any], int]:
    """The run at converged substeps and their count: doubled from START_SUBSTEPS until the rmse
    agrees within 0.5 % and the max angle within 0.002 deg with the run at half the steps (a
    diverged run is taken as it is). Returns the finer of the two runs that agree."""
    n = START_SUBSTEPS
    coarse = run(rig, gains, substeps=n, **kw)
    while True:
        fine = run(rig, gains, substeps=2 * n, **kw)
        a, b = coarse["metrics"], fine["metrics"]
        if a["diverged"] and b["diverged"]:
            return fine, 2 * n
        if (not (a["diverged"] or b["diverged"])
                and abs(a["rmse_deg"] - b["rmse_deg"]) <= RMSE_RTOL * b["rmse_deg"]
                and abs(a["max_deg"] - b["max_deg"]) <= MAX_ATOL_DEG):
            return fine, 2 * n
        if 2 * n >= MAX_SUBSTEPS:
            return fine, 2 * n
        n, coarse = 2 * n, fine


def log_run(rig: Rig | str, gains: dict[str, float], *, reference: dict[str, Any] | None = None,
            seed: int = 0, duration_s: float | None = None, substeps: int = 8) -> str:
    """A recorded run of the rig (spec section 13): CSV text with the header
    ``t_s,command_m3_per_s,angle_deg,load_pressure_mpa`` and one row per sample k = 0..N, holding
    the controller's u_k (before the valve clip), the encoder reading and the measured load
    pressure exactly as the controller read them (quantised, late by the encoder latency; lagged
    and noisy). ``reference`` overrides fields of the quintic reference (e.g. ``{"target_deg": 60,
    "move_time_s": 4}``), ``seed`` is the pressure noise's seed, ``duration_s`` the run's length.
    Floats are written with 17 significant digits, so the file round-trips them exactly."""
    res = run(rig, gains, substeps=substeps, reference=reference, seed=seed, duration_s=duration_s)
    if res["metrics"]["diverged"]:
        raise ValueError(f"{get_rig(rig).name}: the run diverged; nothing to log")
    out = io.StringIO()
    out.write(",".join(CSV_HEADER) + "\n")
    for row in zip(res["t"], res["u"], res["angle_meas_deg"], res["pressure_meas_mpa"], strict=True):
        out.write(",".join(repr(float(v)) for v in row) + "\n")
    return out.getvalue()


def hard_constraints(metrics: dict[str, Any]) -> dict[str, bool]:
    """Each hard constraint of spec section 10 on the rig, and the u_tv bound."""
    ok = not metrics["diverged"] and metrics["max_deg"] is not None
    final = metrics["final_err_deg"]
    return {
        "not_diverged": not metrics["diverged"],
        "max_angle": ok and metrics["max_deg"] <= MAX_ANGLE_DEG,
        "final_in_band": ok and final is not None and FINAL_LOW_DEG <= 95.0 + final <= FINAL_HIGH_DEG,
        "u_tv": ok and metrics["u_tv"] is not None and metrics["u_tv"] <= U_TV_MAX,
    }


def judge(rig: Rig | str, gains: dict[str, float]) -> dict[str, Any]:
    """The section-9 metrics of the true cover angle on the rig at converged substeps, plus
    ``substeps``, ``constraints`` (each hard constraint and ``u_tv <= 0.3``) and ``ok`` (all of
    them hold)."""
    res, n = converged_run(rig, gains)
    m = dict(res["metrics"])
    m["substeps"] = n
    m["constraints"] = hard_constraints(m)
    m["ok"] = all(m["constraints"].values())
    return m


def rig_optimum(name: str) -> dict[str, Any]:
    """The stored result of tuning directly on the rig (``tests/rigs/<name>.json``): gains,
    metrics (``judge``), the paper's experimental gains judged on the rig, evaluations, wall
    time and the command that made it."""
    get_rig(name)
    path = RIGS_DIR / f"{name}.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no stored optimum; run python -m bench.rig_optimum --rig {name}")
    return json.loads(path.read_text())


def stored_optima() -> list[str]:
    """Names of the rigs whose optimum is stored."""
    return [n for n in RIGS if (RIGS_DIR / f"{n}.json").exists()]


def paper_gains() -> dict[str, float]:
    """The paper's experimental gains (spec section 7), without the switching term."""
    return dict(PAPER_EXP_GAINS)
