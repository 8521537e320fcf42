"""`tuner export`: the C controller generated from the CasADi law replays its own closed-loop test
vectors, compiles under the strict flags, and in closed loop with the project's plant reproduces
the gain set's metrics (issue 20, acceptance 1 and 2)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from models.reference import quintic_deg
from models.scenario import load_scenario
from tuner import export as ex
from tuner.cli import main
from tuner.jobspec import parse_job
from tuner.tune import run_tuning

GCC = shutil.which("gcc")
needs_gcc = pytest.mark.skipif(GCC is None, reason="gcc is required (the acceptance runs it in CI)")

# Small real tuning jobs on rig-30m (friction, dead band, 1-sample delay): a handful of candidates
# each, so the gain sets are tuned documents as `tuner tune` writes them, in seconds.
JOBS = {
    "absmc": {"fixed": {"eta": 5.0, "phi_b": 0.5}},  # the switching term on
    "smc_dob": {},
    "smc": {},
    "pi": {},
}


def tuned(controller: str) -> dict:
    spec = parse_job({"name": f"export-{controller}", "controller": controller, "scenarios": ["rig-30m"],
                      "budget": {"max_simulations": 48, "max_wall_s": 60},
                      "strategy": {"global": "random", "local": "none", "batch_size": 16}, **JOBS[controller]})
    return run_tuning(spec)


@pytest.fixture(scope="module")
def gainsets(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("gainsets")
    out = {}
    for controller in JOBS:
        path = d / f"{controller}.json"
        path.write_text(json.dumps(tuned(controller)))
        out[controller] = path
    return out


def test_the_reference_is_the_tuners_on_the_sample_grid():
    sc = load_scenario("rig-30m")
    t = ca.SX.sym("t")
    f = ca.Function("ref", [t], [ca.vertcat(*ex.quintic_reference(0.0, 95.0, 6.0, t))])
    grid = np.arange(sc.n_samples + 1) * sc.sample_time_s
    mine = np.array(f.map(grid.size)(grid.reshape(1, -1))).reshape(4, -1)
    np.testing.assert_allclose(mine, quintic_deg(sc.reference, grid), rtol=1e-14, atol=1e-12)


def test_every_gain_and_constant_has_a_unit():
    from models.controllers import CONTROLLERS

    for name, law in CONTROLLERS.items():
        assert set(ex.GAIN_UNITS[name]) == set(law.all_gains), name
    assert all(unit for _, unit, _ in ex.CONFIG)


@needs_gcc
@pytest.mark.slow
@pytest.mark.parametrize("controller", list(JOBS))
def test_export_replays_its_vectors_and_closes_the_loop(controller, gainsets, tmp_path, capsys):
    doc = json.loads(gainsets[controller].read_text())
    out = tmp_path / "c"
    assert main(["export", str(gainsets[controller]), "-o", str(out)]) == 0
    header = (out / f"{controller}_controller.h").read_text()
    for gain, unit in ex.GAIN_UNITS[controller].items():  # the gains, in their units, in the header
        assert f"double {gain};" in header and f"[{unit}]" in header
        assert f".{gain} = {ex._c_number(doc['gains'][gain])}," in header
    rows = (out / "vectors.csv").read_text().splitlines()
    assert rows[0] == "t_s,command_m3_per_s,angle_deg,load_pressure_mpa" and len(rows) == 8002

    capsys.readouterr()
    assert main(["export", "--check", str(out)]) == 0  # gcc, -std=c99 -Wall -Wextra -Werror -pedantic
    printed = capsys.readouterr().out
    assert "samples 8001" in printed and "PASS" in printed
    result = ex.check(out)
    assert result.passed and result.samples == 8001
    assert result.relative_difference <= 1e-9
    assert {"-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"} <= set(result.compile_command)

    # The exported step in closed loop with the project's plant: the gain set's metrics.
    metrics = ex.closed_loop(out)
    want = doc["metrics"]["rig-30m"]
    assert metrics["diverged"] is False
    for name in ("rmse_deg", "max_deg", "max_abs_err_deg", "u_tv"):
        assert metrics[name] == pytest.approx(want[name], rel=1e-6), name
    assert metrics["sat_frac"] == pytest.approx(want["sat_frac"], abs=2 / 8001)


@needs_gcc
@pytest.mark.slow
def test_the_absmc_export_has_its_switching_term_and_no_mutable_state(gainsets, tmp_path):
    out = tmp_path / "c"
    ex.export(json.loads(gainsets["absmc"].read_text()), out)
    manifest = json.loads((out / "export.json").read_text())
    assert manifest["gains"]["eta"] == 5.0 and manifest["scenario"]["name"] == "rig-30m"
    source = (out / "absmc_controller.c").read_text()
    assert "malloc" not in source and "free(" not in source
    obj = tmp_path / "absmc.o"
    subprocess.run([GCC, *ex.CHECK_FLAGS, "-c", str(out / "absmc_controller.c"), "-o", str(obj)], check=True)
    symbols = subprocess.run(["nm", str(obj)], capture_output=True, text=True, check=True).stdout.split("\n")
    writable = [s for s in symbols if len(s.split()) == 3 and s.split()[1] in "bBdDcC"]
    assert writable == [], writable  # no globals: only code and read-only data
    includes = {line.split()[1] for line in (source + (out / "absmc_controller.h").read_text()).splitlines()
                if line.startswith("#include")}
    assert includes == {"<math.h>", '"absmc_controller.h"'}


@needs_gcc
@pytest.mark.slow
def test_check_fails_when_a_command_is_off_and_when_the_c_does_not_compile(gainsets, tmp_path, capsys):
    out = tmp_path / "c"
    ex.export(json.loads(gainsets["pi"].read_text()), out)
    vectors = out / "vectors.csv"
    rows = vectors.read_text().splitlines()
    peak = max(abs(float(r.split(",")[1])) for r in rows[1:])
    t, u, angle, p = rows[4000].split(",")
    rows[4000] = ",".join([t, repr(float(u) + 1e-8 * peak), angle, p])  # 1e-8 of the peak: 10x the tolerance
    vectors.write_text("\n".join(rows) + "\n")
    capsys.readouterr()
    assert main(["export", "--check", str(out)]) == 1
    assert "FAIL" in capsys.readouterr().out
    # A warning is an error under the check's flags.
    src = out / "pi_controller.c"
    src.write_text(src.read_text() + "\nstatic int unused_helper(void) { return 0; }\n")
    assert main(["export", "--check", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("tuner: failed: the exported C does not compile") and len(err.splitlines()) == 1


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    gainset = tmp_path / "g.json"
    gainset.write_text(json.dumps({"schema": "gainset/v1", "controller": "absmc", "gains": {},
                                   "provenance": {"scenarios": []}}))
    cases = [
        (["export", str(gainset)], "-o: required"),
        (["export", "--check", str(tmp_path / "nothing")], "no export.json"),
        (["export", str(tmp_path / "missing.json"), "-o", str(tmp_path / "o")], "file not found"),
        (["export", str(gainset), "-o", str(tmp_path / "o")], "provenance.scenarios"),
        (["export", str(gainset), "-o", str(tmp_path / "o"), "--check", str(tmp_path)], "--check"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, (argv, err)
    assert not (tmp_path / "o").exists()


def test_a_scenario_without_a_velocity_filter_is_refused():
    with pytest.raises(ex.InvalidInput, match="sensors.velocity_filter_hz"):
        ex.config_values(load_scenario("paper-ideal"))


@needs_gcc
@pytest.mark.slow
def test_the_four_controllers_link_into_one_program(gainsets, tmp_path):
    sources, includes, calls = [], [], []
    for controller, path in gainsets.items():
        out = tmp_path / controller
        ex.export(json.loads(path.read_text()), out)
        sources.append(str(out / f"{controller}_controller.c"))
        includes += ["-I", str(out)]
        calls.append(f"  {{ {controller}_state s; {controller}_init(&s); }}")
    main_c = tmp_path / "main.c"
    main_c.write_text("".join(f'#include "{c}_controller.h"\n' for c in gainsets)
                      + "int main(void) {\n" + "\n".join(calls) + "\n  return 0;\n}\n")
    exe = tmp_path / "all"
    subprocess.run([GCC, *ex.CHECK_FLAGS, *includes, str(main_c), *sources, "-o", str(exe), "-lm"], check=True)
    assert subprocess.run([str(exe)]).returncode == 0  # no symbol of one export clashes with another's


@needs_gcc
@pytest.mark.slow
def test_a_rig_with_servo_and_sensor_dynamics_exports_and_closes_the_loop(gainsets, tmp_path):
    """The second-order spool, the transducer lag and the encoder latency are the plant's and the
    sensors': the exported controller is the same law, fed what the lagged sensors read."""
    from tuner.simulate import simulate

    doc = load_scenario("rig-30m").document() | {"name": "rig-30m-servo"}
    doc["valve"] = doc["valve"] | {"natural_frequency_hz": 80.0, "damping_ratio": 0.7}
    doc["sensors"] = doc["sensors"] | {"pressure_lag_s": 0.002, "encoder_latency_samples": 1}
    scenario = tmp_path / "servo.json"
    scenario.write_text(json.dumps(doc))
    gainset = json.loads(gainsets["smc_dob"].read_text())
    out = tmp_path / "c"
    assert main(["export", str(gainsets["smc_dob"]), "-o", str(out), "--scenario", str(scenario)]) == 0
    result = ex.check(out)
    assert result.passed and result.samples == 8001 and result.relative_difference <= 1e-9
    metrics = ex.closed_loop(out)
    want = simulate(doc, gainset["gains"], "smc_dob", substeps=gainset["integration"]["substeps"]).metrics
    assert metrics["rmse_deg"] == pytest.approx(want["rmse_deg"], rel=1e-6)
    assert metrics["u_tv"] == pytest.approx(want["u_tv"], rel=1e-6)
