"""A gain set's controller as portable C99 (`tuner export`), generated from the controller's one
CasADi law (`models.controllers`), with test vectors and a C harness that replays them.

The per-sample controller a rig runs is the closed loop's controller half (`tuner.steps`): the
velocity filter of `models.sensors.measure` on the encoder reading, the reference at `t_k = k Ts`,
then `law.step` (observer, adaptation with its projection, optional switching term) and the
normalised spool command `sat(u/Qr)`. Both of its CasADi functions are built here from those same
definitions and written out by CasADi's code generator:

    <c>_law_start(reading[2], g[ng], c[nc]) -> x0[nx]           (first sample: rest-consistent)
    <c>_law_step(x[nx], reading[3], g[ng], c[nc]) -> (out[2], x_next[nx])
    reading = (k, angle_deg [deg], load_pressure_mpa [MPa]) (start: without k)
    out = (flow demand u [m^3/s], spool command clip(u/Qr, -1, 1) [-])
    x = (controller state..., previous position reading [m], previous velocity [m/s])

A small hand-written shell around them (structs of named gains and constants, `init`, `step`) is
the only C not generated; it holds no arithmetic of the law. No allocation, no mutable globals,
only `<math.h>`.

The test vectors are a closed-loop simulation logged in the recorded-run format (spec section 13,
as `tuner.recordings.record_run` logs one, at the gain set's RK4 substeps): per sample, what the
controller read and what it commanded.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import re
import shutil
import subprocess
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from models.controllers import CONTROLLERS, ControllerLaw, Measurement, Reference, Theta
from models.controllers.base import sat
from models.design import DesignModel
from models.errors import InvalidInput, TunerError
from models.metrics import metrics_from_summary, summary_finish, summary_start, summary_update
from models.plant import (
    PlantStructure,
    cover_position,
    delay_shift,
    initial_state,
    load_at,
    plant_parameters,
    rk4_interval,
    valve_input,
)
from models.scenario import Scenario, first_error, load_scenario, scenario_from_document
from models.sensors import SensorStructure, initial_sensor_state, measure, sensor_parameters
from tuner.gains import parse_gains

SCHEMA = "export/v1"
# The strict flags the exported C is checked with (acceptance: C99, every warning an error).
CHECK_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2")
# Largest replay difference in the flow demand, relative to the run's largest |command|.
TOLERANCE = 1e-9
VECTORS = "vectors.csv"
HARNESS = "replay_vectors.c"
MANIFEST = "export.json"

# The controller's constants, in the order of the `c` input: (name, unit, meaning).
CONFIG: tuple[tuple[str, str, str], ...] = (
    ("lever_arm_m", "m", "lever arm r: piston position x1 = r * angle"),
    ("rated_flow_m3_per_s", "m^3/s", "valve rated flow Qr: spool command = clip(u/Qr, -1, 1)"),
    ("velocity_filter_coefficient", "-", "a = Ts/(Ts + 1/(2 pi fc)) of the velocity low-pass"),
    ("th1", "m/s^2/MPa", "design model Ap/m * 1e6"),
    ("th2", "1/s", "design model Bp/m"),
    ("th3", "MPa/m", "design model 4 be Ap/Vt / 1e6"),
    ("th4", "1/s", "design model 4 be Ctp/Vt"),
    ("th5", "MPa/m^3", "design model 4 be/Vt / 1e6"),
    ("reference_start_deg", "deg", "quintic reference: start angle"),
    ("reference_target_deg", "deg", "quintic reference: target angle"),
    ("reference_move_time_s", "s", "quintic reference: move time T (held at the target after T)"),
)

# Units of every gain, in the law's number convention (m, m/s, MPa, m^3/s, s; docs/model.md).
GAIN_UNITS: dict[str, dict[str, str]] = {
    "absmc": {"k1": "1/s", "k2": "1/s", "k3": "1/s", "c1": "MPa/m", "c2": "MPa s/m",
              "tau2": "1/(m^2 s)", "tau3": "1/m^2", "tau4": "1/(MPa^2 s^2)", "b": "1/s",
              "eta": "MPa/s", "phi_b": "MPa"},
    "smc_dob": {"c1": "1/s^2", "c2": "1/s", "k": "1/s", "b": "1/s", "eta": "m/s^3", "phi_b": "m/s^2"},
    "smc": {"c1": "1/s^2", "c2": "1/s", "k": "1/s", "eta": "m/s^3", "phi_b": "m/s^2"},
    "pi": {"kp": "m^2/s", "ki": "m^2/s^2", "kff": "-"},
}


# --- the symbolic controller ---------------------------------------------------------------------


def quintic_reference(start_deg: Any, target_deg: Any, move_time_s: Any, t: Any) -> list[Any]:
    """The quintic reference of `models.reference.quintic_deg` as CasADi expressions of `t`:
    angle [deg] and its first three derivatives (zero outside `[0, T]`), the same operations in
    the same order (a test checks them equal on the sample grid)."""
    s = ca.fmin(ca.fmax(t / move_time_s, 0), 1)
    inside = (t >= 0) * (t <= move_time_s)
    amp = target_deg - start_deg
    p = start_deg + amp * (10 * s**3 - 15 * s**4 + 6 * s**5)
    d1 = amp * (30 * s**2 - 60 * s**3 + 30 * s**4) / move_time_s
    d2 = amp * (60 * s - 180 * s**2 + 120 * s**3) / move_time_s**2
    d3 = amp * (60 - 360 * s + 360 * s**2) / move_time_s**3
    return [p, d1 * inside, d2 * inside, d3 * inside]


@dataclass(frozen=True)
class LawFunctions:
    """The exported controller's two CasADi functions (see the module docstring)."""

    start: ca.Function
    step: ca.Function

    @property
    def n_state(self) -> int:
        return int(self.step.nnz_in(0))


def law_functions(controller: str, sample_time_s: float) -> LawFunctions:
    """`start` and `step` of one controller at a sample time [s] (a constant of the code, as in
    the tuner's compiled loop), from its law in `models.controllers`."""
    law: ControllerLaw = CONTROLLERS[controller]
    nc = len(law.state_names)
    g_vec = ca.SX.sym("g", len(law.all_gains))
    c_vec = ca.SX.sym("c", len(CONFIG))
    gains = dict(zip(law.all_gains, ca.vertsplit(g_vec), strict=True))
    c = dict(zip((n for n, _, _ in CONFIG), ca.vertsplit(c_vec), strict=True))
    th = Theta(c["th1"], c["th2"], c["th3"], c["th4"], c["th5"])
    ts, r = sample_time_s, c["lever_arm_m"]
    # The readings are the encoder's and the transducer's: no quantiser or noise is added here.
    sensors = SensorStructure(quantised=False, filtered=True)
    sens = (0, c["velocity_filter_coefficient"])

    def position(angle_deg: Any) -> Any:
        return angle_deg * (ca.pi / 180) * r

    first = ca.SX.sym("reading", 2)
    x1 = position(first[0])
    c0 = law.init(gains, th, Measurement(x1, 0, first[1]))  # v_raw_0 = 0, v_-1 = 0: velocity 0
    start = ca.Function(f"{controller}_law_start", [first, g_vec, c_vec], [ca.vertcat(*c0, x1, 0)],
                        ["reading", "g", "c"], ["x0"])

    x = ca.SX.sym("x", nc + 2)
    reading = ca.SX.sym("reading", 3)
    k, angle_deg, pressure_mpa = ca.vertsplit(reading)
    xs = ca.vertsplit(x)
    cstate, x1m_prev, v_prev = xs[:nc], xs[nc], xs[nc + 1]
    x1m, x2m = measure(sensors, sens, r, ts, position(angle_deg), 0, 0, 0, x1m_prev, v_prev)[:2]
    t = k * ts
    to_m = (ca.pi / 180) * r
    ref = [v * to_m for v in quintic_reference(c["reference_start_deg"], c["reference_target_deg"],
                                                c["reference_move_time_s"], t)]
    u, c_next, _ = law.step(gains, th, Measurement(x1m, x2m, pressure_mpa), Reference(*ref), cstate, ts)
    spool = sat(u / c["rated_flow_m3_per_s"])
    step = ca.Function(f"{controller}_law_step", [x, reading, g_vec, c_vec],
                       [ca.vertcat(u, spool), ca.vertcat(*c_next, x1m, x2m)],
                       ["x", "reading", "g", "c"], ["out", "x_next"])
    return LawFunctions(start, step)


def config_values(sc: Scenario) -> dict[str, float]:
    """The controller's constants for a scenario (`CONFIG` order): what the tuner's closed loop
    gives the law (`tuner.rollout.parameter_vector`, `models.sensors.sensor_parameters`)."""
    if sc.sensors.velocity_filter_hz <= 0:
        raise InvalidInput(
            "sensors.velocity_filter_hz",
            "is 0: the simulated controller reads the true velocity, which a rig cannot measure; "
            "export for a scenario with a velocity filter (--scenario)",
        )
    th = DesignModel.from_nominal(sc.nominal)
    ref = sc.reference
    values = {
        "lever_arm_m": sc.kinematics.lever_arm_m,
        "rated_flow_m3_per_s": sc.valve.rated_flow_m3_per_s,
        "velocity_filter_coefficient": sensor_parameters(sc)[1],
        "th1": th.th1, "th2": th.th2, "th3": th.th3, "th4": th.th4, "th5": th.th5,
        "reference_start_deg": ref.start_deg,
        "reference_target_deg": ref.target_deg,
        "reference_move_time_s": ref.move_time_s,
    }
    return {n: float(values[n]) for n, _, _ in CONFIG}


# --- C sources -----------------------------------------------------------------------------------


def _c_number(v: float) -> str:
    text = repr(float(v))
    return text if any(ch in text for ch in ".eE") else text + ".0"


_FUNCTION_DEF = re.compile(r"^((?:static )?[A-Za-z_][\w \*]*?\b\w+\(([^()]*)\)\s*)\{", re.M)


def _mark_parameters_used(source: str) -> str:
    """CasADi's generated functions share one signature and leave some parameters unused, which
    `-Wextra -Werror` refuses: each definition gets `(void)name;` for its parameters (a no-op)."""

    def voids(m: re.Match[str]) -> str:
        params = m.group(2).strip()
        if params in ("", "void"):
            return m.group(0)
        names = [re.findall(r"(\w+)\s*$", p.strip())[0] for p in params.split(",")]
        return m.group(0) + " " + " ".join(f"(void){n};" for n in names)

    return _FUNCTION_DEF.sub(voids, source)


def generated_code(fns: LawFunctions, controller: str) -> str:
    """CasADi's C for both functions (no header, scalars in locals, helpers prefixed)."""
    opts: dict[str, Any] = {"with_header": False, "casadi_int": "long", "prefix": f"{controller}_cg_", "indent": 2}
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{controller}_law.c", opts)
        cg.add(fns.start)
        cg.add(fns.step)
        cg.generate(tmp + os.sep)
        return _mark_parameters_used(Path(tmp, f"{controller}_law.c").read_text())


@dataclass(frozen=True)
class Sources:
    header: str
    source: str
    harness: str


def _struct_fields(names: Sequence[str], units: Mapping[str, str], notes: Mapping[str, str] | None = None) -> str:
    lines = []
    for n in names:
        note = f"  {notes[n]}" if notes and n in notes else ""
        lines.append(f"  double {n};{' ' * max(1, 28 - len(n))}/* [{units[n]}]{note} */")
    return "\n".join(lines)


def _initializer(values: Mapping[str, float]) -> str:
    return " \\\n".join(["{"] + [f"    .{n} = {_c_number(v)}," for n, v in values.items()] + ["}"])


def c_sources(
    controller: str, gains: Mapping[str, float], config: Mapping[str, float], sample_time_s: float, provenance: str
) -> Sources:
    """The header, the source and the replay harness of one controller with its gains."""
    law = CONTROLLERS[controller]
    fns = law_functions(controller, sample_time_s)
    P, U = controller, controller.upper()
    units = GAIN_UNITS[controller]
    config_units = {n: u for n, u, _ in CONFIG}
    config_notes = {n: m for n, _, m in CONFIG}
    state_doc = ", ".join([*law.state_names, "previous position reading [m]", "previous velocity [m/s]"])
    header = f"""/* {P}_controller.h: the {P} controller of a barrel-tuner gain set, portable C99.
 *
 * Generated by `tuner export` from the same CasADi law the tuner simulates ({provenance}).
 * Do not edit: export again. The law, sample by sample, is written out in docs/model.md.
 *
 * Per sample k (t_k = k * {U}_SAMPLE_TIME_S), in this order:
 *   1. read the encoder angle [deg] and the measured load pressure P1 - P2 [MPa];
 *   2. {P}_step(): position x1 = r * angle, velocity x2 = the low-pass of the backward
 *      difference of x1, the reference at t_k, then the control law and its state update;
 *   3. send out.flow_m3_per_s (a flow demand) or out.spool_command (the same, normalised to
 *      [-1, 1] by the rated flow: +1 = full opening) to the valve drive, and hold it to k + 1.
 * Call {P}_init() once before sample 0: the first step starts the law's state (observer,
 * adaptation, integral) and the velocity filter from its readings (the cover at rest). Units are in the names and comments: pressure is in MPa.
 * No allocation, no global state; only <math.h>. State: {state_doc}.
 */
#ifndef {U}_CONTROLLER_H
#define {U}_CONTROLLER_H

#ifdef __cplusplus
extern "C" {{
#endif

#define {U}_N_STATE {fns.n_state}
/* [s] the sample time Ts: a constant of the generated law (export again for another one) */
#define {U}_SAMPLE_TIME_S {_c_number(sample_time_s)}

/* Gains, in the law's units (position m, velocity m/s, pressure MPa, flow m^3/s, time s). */
typedef struct {{
{_struct_fields(law.all_gains, units)}
}} {P}_gains;

/* Constants of the rig the gains were tuned for (from the scenario). */
typedef struct {{
{_struct_fields([n for n, _, _ in CONFIG], config_units, config_notes)}
}} {P}_config;

typedef struct {{
  double x[{U}_N_STATE];   /* {state_doc} */
  int started;             /* 0 until the first step */
}} {P}_state;

typedef struct {{
  double flow_m3_per_s;    /* [m^3/s] flow demand u, before any clip */
  double spool_command;    /* [-] clip(u / rated_flow_m3_per_s, -1, 1), for a current/voltage drive */
}} {P}_output;

/* The tuned gains and the rig's constants: `const {P}_gains g = {U}_TUNED_GAINS;` */
#define {U}_TUNED_GAINS {_initializer(gains)}

#define {U}_RIG_CONFIG {_initializer(config)}

/* Resets the controller (before sample 0). */
void {P}_init({P}_state *state);

/* One sample: k the sample index from 0, angle_deg the encoder angle [deg], load_pressure_mpa
 * the measured load pressure [MPa]. Writes *out; returns 0 (nonzero: internal error). */
int {P}_step({P}_state *state, const {P}_gains *gains, const {P}_config *config, long k,
             double angle_deg, double load_pressure_mpa, {P}_output *out);

#ifdef __cplusplus
}} /* extern "C" */
#endif

#endif /* {U}_CONTROLLER_H */
"""
    f_start, f_step = fns.start, fns.step
    sz = {n: max(1, int(max(getattr(f_start, n)(), getattr(f_step, n)()))) for n in ("sz_arg", "sz_res", "sz_iw", "sz_w")}
    gains_list = ", ".join(f"gains->{n}" for n in law.all_gains)
    config_list = ", ".join(f"config->{n}" for n, _, _ in CONFIG)
    shell = f"""
/* --- the hand-written shell: named structs in, the generated law out (no arithmetic here) --- */

#include "{P}_controller.h"

void {P}_init({P}_state *state) {{
  int j;
  for (j = 0; j < {U}_N_STATE; ++j) state->x[j] = 0.0;
  state->started = 0;
}}

int {P}_step({P}_state *state, const {P}_gains *gains, const {P}_config *config, long k,
             double angle_deg, double load_pressure_mpa, {P}_output *out) {{
  const casadi_real g[{len(law.all_gains)}] = {{{gains_list}}};
  const casadi_real c[{len(CONFIG)}] = {{{config_list}}};
  const casadi_real reading[3] = {{(casadi_real)k, angle_deg, load_pressure_mpa}};
  const casadi_real *arg[{sz['sz_arg']}];
  casadi_real *res[{sz['sz_res']}];
  casadi_int iw[{sz['sz_iw']}];
  casadi_real w[{sz['sz_w']}];
  casadi_real y[2], x_next[{U}_N_STATE];
  int j;
  if (!state->started) {{
    arg[0] = reading + 1; arg[1] = g; arg[2] = c;
    res[0] = state->x;
    if ({P}_law_start(arg, res, iw, w, 0)) return 1;
    state->started = 1;
  }}
  arg[0] = state->x; arg[1] = reading; arg[2] = g; arg[3] = c;
  res[0] = y; res[1] = x_next;
  if ({P}_law_step(arg, res, iw, w, 0)) return 1;
  for (j = 0; j < {U}_N_STATE; ++j) state->x[j] = x_next[j];
  out->flow_m3_per_s = y[0];
  out->spool_command = y[1];
  return 0;
}}
"""
    source = (f"/* {P}_controller.c: generated by `tuner export` ({provenance}); see {P}_controller.h. */\n"
              f"/* The law below is CasADi's code generation of {_module(controller)}. */\n"
              + generated_code(fns, controller) + shell)
    return Sources(header, source, _harness(controller))


def _module(controller: str) -> str:
    """The source file of a controller's law, e.g. `models/controllers/absmc.py`."""
    return CONTROLLERS[controller].step.__module__.replace(".", "/") + ".py"


def _harness(controller: str) -> str:
    P, U = controller, controller.upper()
    return f"""/* replay_vectors.c: replays a recorded run (t_s, command_m3_per_s, angle_deg,
 * load_pressure_mpa) through {P}_step and reports the largest difference in the flow demand.
 * Usage: replay_vectors VECTORS.csv [TOLERANCE]   (relative to the largest |command|; default {TOLERANCE:g})
 * Exit 0: within the tolerance; 1: not; 2: bad input. Generated by `tuner export`. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "{P}_controller.h"

#define HEADER "t_s,command_m3_per_s,angle_deg,load_pressure_mpa"

int main(int argc, char **argv) {{
  const {P}_gains gains = {U}_TUNED_GAINS;
  const {P}_config config = {U}_RIG_CONFIG;
  {P}_state state;
  {P}_output out;
  char line[1024];
  double tolerance = {TOLERANCE:g}, worst = 0.0, peak = 0.0, relative;
  long k = 0, worst_k = -1;
  FILE *f;
  if (argc < 2 || argc > 3) {{
    fprintf(stderr, "usage: %s VECTORS.csv [TOLERANCE]\\n", argv[0]);
    return 2;
  }}
  if (argc == 3) tolerance = strtod(argv[2], NULL);
  f = fopen(argv[1], "r");
  if (f == NULL) {{
    fprintf(stderr, "%s: cannot open\\n", argv[1]);
    return 2;
  }}
  if (fgets(line, sizeof line, f) == NULL || strncmp(line, HEADER, strlen(HEADER)) != 0) {{
    fprintf(stderr, "%s, row 1: the header must be %s\\n", argv[1], HEADER);
    fclose(f);
    return 2;
  }}
  {P}_init(&state);
  while (fgets(line, sizeof line, f) != NULL) {{
    double v[4], d;
    char *p = line, *end;
    int j;
    for (j = 0; j < 4; ++j) {{
      v[j] = strtod(p, &end);
      if (end == p) {{
        fprintf(stderr, "%s, row %ld, column %d: not a number\\n", argv[1], k + 2, j + 1);
        fclose(f);
        return 2;
      }}
      p = (*end == ',') ? end + 1 : end;
    }}
    if (fabs(v[0] - (double)k * {U}_SAMPLE_TIME_S) > 1e-3 * {U}_SAMPLE_TIME_S) {{
      fprintf(stderr, "%s, row %ld: t_s %.17g is not sample %ld of %g s\\n", argv[1], k + 2, v[0], k,
              {U}_SAMPLE_TIME_S);
      fclose(f);
      return 2;
    }}
    if ({P}_step(&state, &gains, &config, k, v[2], v[3], &out) != 0) {{
      fprintf(stderr, "sample %ld: {P}_step failed\\n", k);
      fclose(f);
      return 1;
    }}
    d = fabs(out.flow_m3_per_s - v[1]);
    if (!(d <= worst)) {{
      worst = d;
      worst_k = k;
    }}
    if (fabs(v[1]) > peak) peak = fabs(v[1]);
    ++k;
  }}
  fclose(f);
  relative = peak > 0.0 ? worst / peak : worst;
  printf("samples %ld\\n", k);
  printf("largest difference %.6e m^3/s at sample %ld\\n", worst, worst_k);
  printf("largest |command| %.6e m^3/s\\n", peak);
  printf("relative difference %.6e (tolerance %.1e)\\n", relative, tolerance);
  printf("%s\\n", relative <= tolerance ? "PASS" : "FAIL");
  return relative <= tolerance ? 0 : 1;
}}
"""


# --- the gain set and the export directory -------------------------------------------------------


class _ProvenanceScenario(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: str
    document: dict[str, Any]


class _Provenance(BaseModel):
    model_config = ConfigDict(extra="allow")
    scenarios: list[_ProvenanceScenario] = Field(min_length=1)


class GainSetInput(BaseModel):
    """The fields of a gain-set document (spec section 11) that an export reads."""

    model_config = ConfigDict(extra="allow")
    schema_: str = Field(alias="schema", pattern="^gainset/v1$")
    controller: str
    gains: dict[str, Any]
    metrics: dict[str, Any] = {}
    provenance: _Provenance
    integration: dict[str, Any] = {}


class Manifest(BaseModel):
    """`export.json`: what `tuner export --check` needs to build and run the harness."""

    model_config = ConfigDict(extra="allow")
    schema_: str = Field(alias="schema", pattern="^export/v1$")
    controller: str
    files: dict[str, str]
    tolerance_relative: float = Field(gt=0)


def read_gainset(doc: Any, label: str = "gainset") -> GainSetInput:
    if not isinstance(doc, dict):
        raise InvalidInput(label, "must be a gain-set document (JSON object)")
    try:
        gs = GainSetInput.model_validate(doc)
    except ValidationError as exc:
        raise first_error(exc, label) from None
    if gs.controller not in CONTROLLERS:
        raise InvalidInput(f"{label}.controller", f"unknown controller {gs.controller!r} (one of {', '.join(CONTROLLERS)})")
    return gs


def export_scenario(gs: GainSetInput, scenario: str | None) -> Scenario:
    """The scenario to export for: the gain set's first tuning scenario, or `scenario` (the name
    of one of its tuning scenarios, a preset, a scenario file or a calibration result)."""
    from tuner.calibrate import load_any_scenario

    if scenario is None:
        return scenario_from_document(gs.provenance.scenarios[0].document, "gainset.provenance.scenarios.0.document")
    for i, s in enumerate(gs.provenance.scenarios):
        if s.name == scenario:
            return scenario_from_document(s.document, f"gainset.provenance.scenarios.{i}.document")
    return load_any_scenario(scenario, "--scenario")


@dataclass(frozen=True)
class ExportResult:
    directory: Path
    files: dict[str, str]
    samples: int
    scenario: str


def export(gainset: Any, out_dir: str | Path, scenario: str | None = None, label: str = "gainset") -> ExportResult:
    """Write the C controller of a gain set, its test vectors and the replay harness to `out_dir`."""
    from tuner.recordings import format_recording
    from tuner.rollout import DEFAULT_SUBSTEPS
    from tuner.simulate import simulate

    gs = read_gainset(gainset, label)
    controller = gs.controller
    gains = parse_gains(controller, gs.gains, field=f"{label}.gains")
    sc = export_scenario(gs, scenario)
    config = config_values(sc)
    digest = hashlib.sha256(json.dumps(gainset, sort_keys=True).encode()).hexdigest()
    provenance = f"gain set sha256 {digest[:16]}, scenario {sc.name}"
    src = c_sources(controller, gains, config, sc.sample_time_s, provenance)
    own = (gs.metrics.get(sc.name) or {}).get("substeps")
    # Logged as record_run logs a run, at the substeps of the gain set's metrics: chosen again
    # (as they were) when the metrics name them, else the gain set's integration substeps.
    fixed = None if isinstance(own, int) else int(gs.integration.get("substeps") or DEFAULT_SUBSTEPS)
    run = simulate(sc, gains, controller, substeps=fixed)
    substeps = run.substeps
    angle_deg = np.asarray(run.signals["x1m"]) / sc.kinematics.lever_arm_m * (180 / np.pi)
    vectors = format_recording(run.t, np.asarray(run.signals["u"]), angle_deg, np.asarray(run.signals["x3m"]))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {"header": f"{controller}_controller.h", "source": f"{controller}_controller.c",
             "harness": HARNESS, "vectors": VECTORS}
    texts = {"header": src.header, "source": src.source, "harness": src.harness, "vectors": vectors}
    for role, name in files.items():
        (out / name).write_text(texts[role])
    manifest = {
        "schema": SCHEMA, "controller": controller, "files": files, "tolerance_relative": TOLERANCE,
        "check_flags": list(CHECK_FLAGS), "gains": gains, "gain_units": GAIN_UNITS[controller],
        "config": config, "scenario": sc.document(), "gainset_sha256": digest,
        "gainset_metrics": gs.metrics.get(sc.name), "substeps": substeps,
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return ExportResult(out, files, vectors.count("\n") - 1, sc.name)


def read_manifest(directory: str | Path) -> Manifest:
    d = Path(directory)
    path = d / MANIFEST
    if not path.is_file():
        raise InvalidInput(str(d), f"no {MANIFEST}: not a directory written by `tuner export`")
    try:
        doc = json.loads(path.read_text())
        m = Manifest.model_validate(doc)
    except json.JSONDecodeError as exc:
        raise InvalidInput(str(path), f"not valid JSON: {exc}") from None
    except ValidationError as exc:
        raise first_error(exc, str(path)) from None
    for role in ("header", "source", "harness", "vectors"):
        if role not in m.files:
            raise InvalidInput(f"{path}.files.{role}", "missing")
        if not (d / m.files[role]).is_file():
            raise InvalidInput(str(d / m.files[role]), "file not found")
    return m


def c_compiler() -> str:
    """The system C compiler (`$CC`, else gcc, else cc)."""
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise TunerError("no C compiler found (set CC, or install gcc)")
    return cc


@dataclass(frozen=True)
class CheckResult:
    passed: bool
    samples: int
    largest_difference: float
    relative_difference: float
    tolerance: float
    compile_command: list[str]
    output: str


def check(directory: str | Path, tolerance: float | None = None) -> CheckResult:
    """Build the harness with the system compiler and the strict flags, replay the vectors."""
    d = Path(directory)
    m = read_manifest(d)
    tol = m.tolerance_relative if tolerance is None else tolerance
    with tempfile.TemporaryDirectory() as tmp:
        exe = Path(tmp, "replay_vectors")
        cmd = [c_compiler(), *CHECK_FLAGS, str(d / m.files["harness"]), str(d / m.files["source"]), "-o", str(exe), "-lm"]
        built = subprocess.run(cmd, capture_output=True, text=True)
        if built.returncode != 0:
            first = next((ln for ln in built.stderr.splitlines() if "error" in ln), built.stderr.strip()[:300])
            raise TunerError(f"the exported C does not compile: {first}")
        ran = subprocess.run([str(exe), str(d / m.files["vectors"]), repr(tol)], capture_output=True, text=True)
    if ran.returncode == 2 or "samples" not in ran.stdout:
        raise InvalidInput(str(d / m.files["vectors"]), (ran.stderr.strip() or ran.stdout.strip()).splitlines()[0])
    values = dict(_parse_report(ran.stdout))
    return CheckResult(ran.returncode == 0, int(values["samples"]), values["largest difference"],
                       values["relative difference"], tol, cmd, ran.stdout)


def _parse_report(text: str) -> list[tuple[str, float]]:
    out = []
    for label in ("samples", "largest difference", "relative difference"):
        m = re.search(rf"^{label} ([-+0-9.eEinfa]+)", text, re.M)
        if m:
            out.append((label, float(m.group(1))))
    return out


# --- the exported step in the project's closed loop ----------------------------------------------


class _Step:
    """The exported C compiled as a shared library, stepped through ctypes."""

    def __init__(self, directory: Path, m: Manifest, workdir: Path) -> None:
        law = CONTROLLERS[m.controller]
        lib = workdir / f"{m.controller}_controller.so"
        cmd = [c_compiler(), *CHECK_FLAGS, "-fPIC", "-shared", str(directory / m.files["source"]), "-o", str(lib), "-lm"]
        built = subprocess.run(cmd, capture_output=True, text=True)
        if built.returncode != 0:
            raise TunerError(f"the exported C does not compile: {built.stderr.strip()[:300]}")
        n_state = len(law.state_names) + 2

        class Gains(ctypes.Structure):
            _fields_ = [(n, ctypes.c_double) for n in law.all_gains]

        class Config(ctypes.Structure):
            _fields_ = [(n, ctypes.c_double) for n, _, _ in CONFIG]

        class State(ctypes.Structure):
            _fields_ = [("x", ctypes.c_double * n_state), ("started", ctypes.c_int)]

        class Output(ctypes.Structure):
            _fields_ = [("flow_m3_per_s", ctypes.c_double), ("spool_command", ctypes.c_double)]

        self._dll = ctypes.CDLL(str(lib))
        self._init = getattr(self._dll, f"{m.controller}_init")
        self._step = getattr(self._dll, f"{m.controller}_step")
        self._step.restype = ctypes.c_int
        self._step.argtypes = [ctypes.POINTER(State), ctypes.POINTER(Gains), ctypes.POINTER(Config), ctypes.c_long,
                               ctypes.c_double, ctypes.c_double, ctypes.POINTER(Output)]
        self.gains_t, self.config_t, self.state, self.out = Gains, Config, State(), Output()

    def start(self) -> None:
        self._init(ctypes.byref(self.state))

    def __call__(self, gains: Any, config: Any, k: int, angle_deg: float, pressure_mpa: float) -> float:
        if self._step(ctypes.byref(self.state), ctypes.byref(gains), ctypes.byref(config), k, angle_deg, pressure_mpa,
                      ctypes.byref(self.out)) != 0:
            raise TunerError(f"sample {k}: the exported step failed")
        return float(self.out.flow_m3_per_s)


def _plant_functions(sc: Scenario, substeps: int) -> tuple[ca.Function, ca.Function, list[float]]:
    """The plant half of `tuner.steps.build_step` for the closed loop with an outside controller:
    `read(X, S, noise, p, f_now) -> ((x1m [m], x3m [MPa], phi [deg], xp [m]), S_next)` (the sensors
    on the cover, `f_now` [N] the time-only load now,
    `S` their state: lagged pressure, latency register) and `advance(X, u, f_stage, p, t) -> X_next`
    (valve, delay, RK4), `X` = plant state + delay register; and `X0, S0` flattened."""
    st = PlantStructure.of(sc)
    p = ca.SX.sym("p", len(plant_parameters(sc)))
    plant_p = ca.vertsplit(p)
    nx = len(initial_state(st, plant_p))
    X = ca.SX.sym("X", nx + st.delay_samples)
    xs = ca.vertsplit(X)
    plant_x, register = xs[:nx], xs[nx:]
    ss = SensorStructure.of(sc)
    sens = tuple(sensor_parameters(sc))
    ts = sc.sample_time_s
    r = sc.kinematics.lever_arm_m
    S = ca.SX.sym("S", ss.n_states)
    noise = ca.SX.sym("noise")
    f_now = ca.SX.sym("f_now")  # the time-only load now [N]: the cover's side of a linkage's play
    xc = cover_position(st, plant_p, plant_x[0], plant_x[1], f_now)
    x1m, _, x3m, s_next = measure(ss, sens, r, ts, xc, plant_x[1], plant_x[2], noise, 0, 0, ca.vertsplit(S))
    read = ca.Function("read", [X, S, noise, p, f_now], [ca.vertcat(x1m, x3m, xc / r * (180 / ca.pi), plant_x[0]),
                                                          ca.vertcat(*s_next)])
    u = ca.SX.sym("u")
    f_stage = ca.SX.sym("f", 2 * substeps + 1)
    t = ca.SX.sym("t")
    i_drive, register_next = delay_shift(register, valve_input(st, plant_p, u))
    x_next = rk4_interval(st, plant_p, plant_x, i_drive, ts, substeps, ca.vertsplit(f_stage), t)
    advance = ca.Function("advance", [X, u, f_stage, p, t], [ca.vertcat(*x_next, *register_next)])
    p_num = plant_parameters(sc)
    x0 = initial_state(st, p_num)
    xc0 = cover_position(st, p_num, x0[0], x0[1], load_at(st, p_num, 0, 0, 0, part="time"))
    s0 = initial_sensor_state(ss, sens, r, xc0, x0[2])
    start = [float(v) for v in ca.vertsplit(ca.DM(ca.vertcat(*x0, *[0] * st.delay_samples, *s0)))]
    return read, advance, start


def closed_loop(directory: str | Path, scenario: Any = None, substeps: int | None = None) -> dict[str, Any]:
    """The section-9 metrics of the exported C step (compiled from `directory`) in closed loop with
    the project's plant on `scenario` (its valve, delay, RK4 interval, loads and sensors; default:
    the export's scenario, at the gain set's RK4 substeps)."""
    from tuner.rollout import DEFAULT_SUBSTEPS, input_columns, model_key, parameter_vector

    d = Path(directory)
    m = read_manifest(d)
    extra = dict(m.model_extra or {})
    sc = load_scenario(extra["scenario"] if scenario is None else scenario)
    substeps = substeps or extra.get("substeps") or DEFAULT_SUBSTEPS
    key = model_key(sc, m.controller, substeps)
    cols = input_columns(sc, key, parameter_vector(sc))  # t, x1d (4 rows), noise, stage loads
    p = np.array(plant_parameters(sc))
    read, advance, start = _plant_functions(sc, substeps)
    nxr = read.nnz_in(0)
    X, S = np.array(start[:nxr]), np.array(start[nxr:])
    r = sc.kinematics.lever_arm_m
    lo, hi = sc.limits.in_place_low_deg, sc.limits.in_place_high_deg
    acc_sym = ca.SX.sym("acc", len(summary_start()))
    smp = ca.SX.sym("smp", 5)  # t, phi, phi_d, u, xp
    fold = ca.Function("fold", [acc_sym, smp], [ca.vertcat(*summary_update(
        ca.vertsplit(acc_sym), smp[0], smp[1], smp[2], smp[3], smp[4], sc.valve.rated_flow_m3_per_s, lo, hi))])
    finish = ca.Function("finish", [acc_sym], [summary_finish(ca.vertsplit(acc_sym))])
    with tempfile.TemporaryDirectory() as tmp:
        step = _Step(d, m, Path(tmp))
        gains = step.gains_t(**parse_gains(m.controller, extra.get("gains", {}), field=f"{MANIFEST}.gains"))
        config = step.config_t(**config_values(sc))
        step.start()
        acc = ca.DM(summary_start())
        to_deg = 180 / np.pi / r
        for k in range(sc.n_samples + 1):
            y, s_next = read(X, S, cols[5, k], p, cols[6, k])
            x1m, x3m, phi, xp = np.array(y).ravel()
            S = np.array(s_next).ravel()
            u = step(gains, config, k, x1m / r * (180 / np.pi), x3m)
            acc = fold(acc, ca.vertcat(cols[0, k], phi, cols[1, k] * to_deg, u, xp))
            X = np.array(advance(X, u, cols[6:, k], p, cols[0, k])).ravel()
    summary: NDArray[np.float64] = np.array(finish(acc)).ravel()
    from models.metrics import reference_entry_s

    t_ref = reference_entry_s(sc, cols[0], cols[1] * to_deg)
    return metrics_from_summary(sc, summary, t_ref)
