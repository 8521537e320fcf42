"""Calibration jobs (spec section 13): spec validation naming the field, the fit's determinism,
and acceptance on recordings made from a known truth with every rig effect on."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from models.errors import InvalidInput
from tuner.calibrate import (
    SCHEMA,
    Stopped,
    get_path,
    parse_path,
    parse_spec,
    prepare_problem,
    read_spec_file,
    run_calibration,
    set_path,
)
from tuner.cli import main

ROOT = Path(__file__).resolve().parents[2]
RECORDINGS = ROOT / "examples" / "recordings"


def runs_text(rows: int | None = None) -> dict[str, str]:
    out = {}
    for name in ("fit-a.csv", "fit-b.csv", "holdout.csv"):
        text = (RECORDINGS / name).read_text()
        if rows is not None:
            text = "\n".join(text.splitlines()[: rows + 1]) + "\n"
        out[name] = text
    return out


SMALL: dict[str, Any] = {
    "base": "rig-30m", "runs": ["fit-a.csv", "fit-b.csv"], "holdout": ["holdout.csv"],
    "parameters": {"truth_factors.bulk_modulus": {"low": 0.4, "high": 2.0},
                   "friction.coulomb_n": {"low": 0, "high": 600},
                   "valve.deadband_fraction": {"low": 0.0, "high": 0.05},
                   "load[2].force_n": {"low": 0, "high": 20000},
                   "control_delay_samples": {"low": 1, "high": 2}},
    "starts": 2,
}


def test_paths_parse_get_and_set() -> None:
    assert parse_path("load[2].force_n") == ["load", 2, "force_n"] == parse_path("load.2.force_n")
    assert parse_path("truth_factors.bulk_modulus") == ["truth_factors", "bulk_modulus"]
    doc = {"load": [{"force_n": 1.0}, {"force_n": 2.0}], "a": {"b": 3}}
    assert get_path(doc, "load[1].force_n") == 2.0
    new = set_path(doc, "load[1].force_n", 5.0)
    assert new["load"][1]["force_n"] == 5.0 and doc["load"][1]["force_n"] == 2.0
    for bad in ("load[2", "2load", "a..b", ""):
        with pytest.raises(InvalidInput, match=r"^parameters\..*not a path"):
            parse_path(bad)


def spec_error(parameters: dict[str, Any], **extra: Any) -> str:
    doc = {"base": "paper-30m", "runs": ["fit-a.csv"], "parameters": parameters, **extra}
    with pytest.raises(InvalidInput) as exc:
        prepare_problem(parse_spec(doc), runs_text(rows=200))
    return str(exc.value)


@pytest.mark.parametrize(("parameters", "expected"), [
    ({"truth_factors.bulk": {"low": 0.5, "high": 2}}, "parameters.truth_factors.bulk: no such field in the scenario"),
    ({"load[9].force_n": {"low": 0, "high": 1}}, "parameters.load[9].force_n: no such field in the scenario (load.9)"),
    ({"valve.pressure_flow_nonlinearity": {"low": 0, "high": 1}}, "parameters.valve.pressure_flow_nonlinearity: not a numeric field (it is a switch)"),
    ({"name": {"low": 0, "high": 1}}, "parameters.name: not a numeric field (it is str)"),
    ({"valve": {"low": 0, "high": 1}}, "parameters.valve: not a numeric field (it is dict)"),
    ({"truth_factors.mass": {"low": 2, "high": 2}}, "parameters.truth_factors.mass.low: must be below high"),
    ({"truth_factors.mass": {"low": 0, "high": 2, "log": True}}, "parameters.truth_factors.mass.low: must be positive with log: true"),
    ({"sensors.noise_seed": {"low": 0, "high": 3}}, "parameters.sensors.noise_seed: an integer field that a replay does not depend on"),
    ({"sensors.pressure_noise_mpa": {"low": 0.001, "high": 0.1}}, "parameters.sensors.pressure_noise_mpa: does not enter the plant"),
    ({"control_delay_samples": {"low": 0, "high": 9}, "truth_factors.mass": {"low": 0.5, "high": 2}},
     "parameters.control_delay_samples.high: must lie within 0..5"),
    ({"control_delay_samples": {"low": 0.5, "high": 2}, "truth_factors.mass": {"low": 0.5, "high": 2}},
     "parameters.control_delay_samples.low: must be whole numbers"),
    ({"truth_factors.viscous_damping": {"low": 0.5, "high": 2}, "nominal.viscous_damping_n_s_per_m": {"low": 1000, "high": 9000}},
     "parameters.nominal.viscous_damping_n_s_per_m: multiplies parameters.truth_factors.viscous_damping"),
    ({"friction.coulomb_n": {"low": 0, "high": 2000}}, "parameters (high values): gives an invalid scenario: friction.static_n"),
    ({"valve.time_constant_s": {"low": 0, "high": 0.02}}, "parameters.valve.time_constant_s.low: must be above 0"),
    ({"valve.deadband_fraction": {"low": 0, "high": 0.5}}, "parameters (high values): gives an invalid scenario: valve.deadband_fraction"),
])
def test_bad_parameters_name_the_field(parameters: dict[str, Any], expected: str) -> None:
    assert spec_error(parameters).startswith(expected)


def test_bad_specs_and_runs_name_the_field() -> None:
    with pytest.raises(InvalidInput, match=r"^runs: List should have at least 1 item"):
        parse_spec({"runs": [], "parameters": {"truth_factors.mass": {"low": 0.5, "high": 2}}})
    with pytest.raises(InvalidInput, match=r"^noise.angle_deg: Input should be greater than 0"):
        parse_spec({"runs": ["a"], "parameters": {"truth_factors.mass": {"low": 0.5, "high": 2}}, "noise": {"angle_deg": 0}})
    with pytest.raises(InvalidInput, match=r"^holdout.0: run 'a' is named twice"):
        parse_spec({"runs": ["a"], "holdout": ["a"], "parameters": {"truth_factors.mass": {"low": 0.5, "high": 2}}})
    assert spec_error({"truth_factors.mass": {"low": 0.5, "high": 2}}, runs=["missing.csv"]).startswith("runs.0: no such run")
    assert spec_error({"truth_factors.mass": {"low": 0.5, "high": 2}}, base="/etc/passwd").startswith("base: unknown preset")
    texts = runs_text(rows=200)
    texts["fit-a.csv"] = texts["fit-a.csv"].replace("\n0.1,", "\n0.1x,", 1)
    with pytest.raises(InvalidInput, match=r"^fit-a.csv, row 102, column t_s: not a number: '0.1x'"):
        run_calibration({"runs": ["fit-a.csv"], "parameters": {"truth_factors.mass": {"low": 0.5, "high": 2}}}, texts)


def test_cli_calibrate_bad_spec_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "cal.yaml"
    spec.write_text(yaml.safe_dump({"runs": ["nope.csv"], "parameters": {"truth_factors.mass": {"low": 0.5, "high": 2}}}))
    assert main(["calibrate", str(spec), "-o", str(tmp_path / "out.json")]) == 2
    assert capsys.readouterr().err.startswith("tuner: error: runs.0: cannot read run file nope.csv")
    spec.write_text(yaml.safe_dump({"runs": [str(RECORDINGS / "fit-a.csv")], "parameters": {"load[2].force_n": {"low": 5, "high": 1}}}))
    assert main(["calibrate", str(spec), "-o", str(tmp_path / "out.json")]) == 2
    assert capsys.readouterr().err.strip() == "tuner: error: parameters.load[2].force_n.low: must be below high"
    assert not (tmp_path / "out.json").exists()


def _strip(doc: dict[str, Any]) -> dict[str, Any]:
    doc = json.loads(json.dumps(doc))
    doc["provenance"].pop("wall_s")
    doc["provenance"].pop("created_at")
    doc["search"].pop("fit_wall_s")
    return doc


def test_same_spec_and_seed_give_the_same_result_and_stop_is_honoured() -> None:
    texts = runs_text(rows=1000)
    seen: list[tuple[int, Any]] = []
    a = run_calibration(SMALL, texts, progress=lambda n, best, **kw: seen.append((n, kw.get("phase"))))
    b = run_calibration(SMALL, texts)
    assert _strip(a) == _strip(b)
    assert a["schema"] == SCHEMA and a["parameters"]["control_delay_samples"]["estimate"] == 2
    assert seen and seen[-1][1] == "done"
    assert set(a["parameters"]["control_delay_samples"]["searched"]) == {"1", "2"}
    with pytest.raises(Stopped):
        run_calibration(SMALL, texts, should_stop=lambda: True)


@pytest.mark.slow
def test_acceptance_calibration_recovers_the_truth(capsys: pytest.CaptureFixture[str]) -> None:
    """examples/calibrate.yaml on examples/recordings (truth: recordings/truth.json, every rig
    effect on, encoder and pressure noise as spec section 6): two fitted runs, one held out."""
    doc, texts, folder = read_spec_file(ROOT / "examples" / "calibrate.yaml")
    result = run_calibration(doc, texts, base_dir=folder)
    truth = json.loads((RECORDINGS / "truth.json").read_text())
    base = parse_spec(doc)
    p = result["parameters"]

    def err(path: str) -> float:
        return abs(p[path]["estimate"] / get_path(truth_doc(truth), path) - 1)

    assert err("truth_factors.bulk_modulus") <= 0.02
    for path in ("truth_factors.viscous_damping", "truth_factors.mass", "valve.time_constant_s"):
        assert err(path) <= 0.05, path
    assert err("friction.coulomb_n") <= 0.10
    assert p["control_delay_samples"]["estimate"] == truth["control_delay_samples"]
    (hold,) = result["holdout"].values()
    assert hold["angle_rmse_deg"] <= 0.002
    # The fitted scenario is a scenario: it replays the holdout the same way through the CLI.
    sc = result["scenario"]
    assert sc["name"] == base.name and sc["control_delay_samples"] == 2
    names = result["correlation"]["names"]
    assert len(result["correlation"]["matrix"]) == len(names) == len(base.parameters) - 1
    for v in p.values():
        assert v["ci95"][0] <= v["estimate"] <= v["ci95"][1]
    inside = sum(v["ci95"][0] <= get_path(truth_doc(truth), k) <= v["ci95"][1] for k, v in p.items())
    print(f"truth inside the 95 % interval for {inside} of {len(p)} parameters")


def truth_doc(truth: dict[str, Any]) -> dict[str, Any]:
    from models.scenario import load_scenario

    return load_scenario(truth).model_dump(mode="json")


def test_an_unseen_log_parameter_has_a_finite_interval():
    """A log-scaled parameter the runs do not see (the error many times the estimate; a linkage
    play's smoothing force fitted to no gap) gets a wide but finite interval, not an overflow."""
    from tuner.calibrate import Z95, Param, _interval

    prm = Param("kinematics.linkage_play_smoothing_force_n", 20.0, 2000.0, True, 100.0)
    lo, hi = _interval(prm, 150.0, 1e6)
    assert 0 < lo < 1e-15 and 1e20 < hi < math.inf
    assert _interval(prm, 150.0, math.inf) == [lo, hi]
    lo, hi = _interval(prm, 150.0, 15.0)  # an ordinary one: multiplicative around the estimate
    assert lo == pytest.approx(150.0 * math.exp(-Z95 * 0.1)) and hi == pytest.approx(150.0 * math.exp(Z95 * 0.1))



def test_race_costs_stop_the_continuation_after_a_stage_lost() -> None:
    """`race_costs`: a fit whose every finalist costs more than the entry of a stage (not the
    last) stops after it (`search.raced_out_at_stage`, its stage costs up to there); costs it
    beats change nothing; a bad entry is refused naming it."""
    texts = runs_text(rows=2500)  # continuation stages of 1002, 2004 and 2500 samples
    spec = {**SMALL, "starts": 1, "parameters": {k: v for k, v in SMALL["parameters"].items()
                                                 if k in ("truth_factors.bulk_modulus", "load[2].force_n")}}
    full = run_calibration(spec, texts)
    assert full["search"]["stage_samples"] == [1002, 2004, 2500]
    assert full["search"]["raced_out_at_stage"] is None and len(full["search"]["stage_costs"]) == 3
    raced = run_calibration({**spec, "race_costs": [1e-6, 1e-6]}, texts)
    assert raced["search"]["raced_out_at_stage"] == 0 and len(raced["search"]["stage_costs"]) == 1
    assert raced["search"]["stage_costs"][0] == full["search"]["stage_costs"][0]
    beaten = run_calibration({**spec, "race_costs": [1e12, 1e12]}, texts)
    assert beaten["search"]["raced_out_at_stage"] is None
    assert beaten["parameters"] == full["parameters"] and beaten["search"]["stage_costs"] == full["search"]["stage_costs"]
    assert spec_error(SMALL["parameters"], race_costs=[1.0, -1.0]).startswith("race_costs.1:")


def test_the_static_excess_keeps_fs_above_fc_in_a_box_and_moves_either_way() -> None:
    """`friction.static_excess_n` (Fs - Fc) fitted beside `friction.coulomb_n`: the plant map's
    Coulomb column moves both forces, the excess's only the static one; on runs of a rig with less
    stiction than the base (rig-30m's 400/600 N, the rig's 300/500 N) the fit finds both forces,
    where the box on `static_n` from the base's up ends at 600 N with an interval of nothing; the
    draws from its intervals keep Fs >= Fc; naming it beside `friction.static_n` is refused."""
    from models.scenario import load_scenario, scenario_from_document
    from tuner.calibrate import STATIC_EXCESS_PATH, set_paths
    from tuner.gains import DEFAULT_GAINS
    from tuner.jobspec import MonteCarlo
    from tuner.recordings import record_run
    from tuner.variations import draw_from_calibration

    doc = {"friction": {"coulomb_n": 400.0, "static_n": 600.0}}
    assert get_path(doc, STATIC_EXCESS_PATH) == 200.0
    # the derived path after its field, whatever the order given
    assert set_paths(doc, [(STATIC_EXCESS_PATH, 50.0), ("friction.coulomb_n", 300.0)])["friction"] == {
        "coulomb_n": 300.0, "static_n": 350.0}
    rig = load_scenario("rig-30m").model_dump(mode="json")
    rig["friction"] = {**rig["friction"], "coulomb_n": 300.0, "static_n": 500.0}
    truth = scenario_from_document(rig)
    texts = {name: "\n".join(record_run(truth, DEFAULT_GAINS[c], c).splitlines()[:2001]) + "\n"
             for name, c in (("a.csv", "absmc"), ("b.csv", "pi"))}
    spec = {"base": "rig-30m", "runs": ["a.csv"], "holdout": ["b.csv"], "starts": 1,
            "parameters": {"friction.coulomb_n": {"low": 0, "high": 1200}, STATIC_EXCESS_PATH: {"low": 0, "high": 1200},
                           "truth_factors.bulk_modulus": {"low": 0.4, "high": 2.0}}}
    prob = prepare_problem(parse_spec(spec), texts)
    assert [p.path for p in prob.params] == ["friction.coulomb_n", STATIC_EXCESS_PATH, "truth_factors.bulk_modulus"]
    assert prob.params[1].initial == 200.0  # rig-30m: 600 - 400
    (fs_row,) = np.flatnonzero(prob.B[:, 1])  # the excess moves one plant entry, Fs, one for one
    assert prob.B[fs_row, 1] == pytest.approx(1.0, rel=1e-9)
    moved = np.flatnonzero(prob.B[:, 0])  # the Coulomb force moves Fc and Fs together
    assert len(moved) == 2 and fs_row in moved and np.allclose(prob.B[moved, 0], 1.0, rtol=1e-9)
    result = run_calibration(spec, texts)
    fr, p = result["scenario"]["friction"], result["parameters"]
    assert fr["static_n"] == pytest.approx(p["friction.coulomb_n"]["estimate"] + p[STATIC_EXCESS_PATH]["estimate"],
                                           rel=1e-12)
    assert fr["coulomb_n"] == pytest.approx(300.0, rel=0.01) and fr["static_n"] == pytest.approx(500.0, rel=0.02)
    assert p[STATIC_EXCESS_PATH]["ci95"][0] <= 200.0 <= p[STATIC_EXCESS_PATH]["ci95"][1]
    old = run_calibration({**spec, "parameters": {**{k: v for k, v in spec["parameters"].items() if k != STATIC_EXCESS_PATH},
                                                  "friction.coulomb_n": {"low": 0, "high": 600},
                                                  "friction.static_n": {"low": 600, "high": 1800}}}, texts)
    assert old["parameters"]["friction.static_n"]["at_bound"]  # the box the campaign had until 2026-12-25
    draws = draw_from_calibration(MonteCarlo(draws=20, seed=1, from_calibration=result), "variations")
    assert all(d.friction.static_n >= d.friction.coulomb_n for d in draws)
    assert len({d.friction.static_n for d in draws}) == 20
    with pytest.raises(InvalidInput, match=rf"^parameters.{STATIC_EXCESS_PATH}: is friction.static_n measured"):
        prepare_problem(parse_spec({**spec, "parameters": {**spec["parameters"],
                                                          "friction.static_n": {"low": 0, "high": 900}}}), texts)


def test_the_delay_is_the_pair_that_fits_most_prefixes_best() -> None:
    """`stage_wins`: spool80-sag-drift's first-fold costs (round 0 of the bench, 2026-12-25): the
    rig's 2 samples of delay cost least on the first 1, 2 and 4 s, 3 samples on the whole 8 s;
    the fit keeps 2. A pair raced out early counts where it was fitted but cannot be kept; on
    prefixes that agree, the whole runs' lowest cost is kept as before."""
    from tuner.calibrate import stage_wins

    costs = {(2, 0): [32202.4, 178444.8, 469551.2, 2716144.7], (2, 1): [148635.7],
             (3, 0): [64322.0, 207503.0, 627379.6, 2108411.5]}
    wins = stage_wins(costs, {(2, 0), (3, 0)})
    assert wins == {(2, 0): 3, (3, 0): 1}
    assert max(wins, key=lambda d: (wins[d], -costs[d][-1])) == (2, 0)
    assert stage_wins({(1, 0): [5.0, 9.0], (1, 1): [1.0]}, {(1, 0)}) == {(1, 0): 1}
    agree = stage_wins({(2, 0): [1.0, 2.0, 3.0], (3, 0): [2.0, 4.0, 6.0]}, {(2, 0), (3, 0)})
    assert agree == {(2, 0): 3, (3, 0): 0}


def test_a_pair_much_worse_on_the_whole_runs_is_not_kept_for_its_prefixes() -> None:
    """`kept_pair`: the prefixes' winner is kept while its whole-run cost is within `STAGE_RATIO`
    of the lowest (spool80's 1.29x); at 3x the lowest whole-run cost is kept; a tie in wins goes
    to the lower whole-run cost."""
    from tuner.calibrate import kept_pair

    spool80 = {(2, 0): [32202.4, 178444.8, 469551.2, 2716144.7], (3, 0): [64322.0, 207503.0, 627379.6, 2108411.5]}
    assert kept_pair({d: v[-1] for d, v in spool80.items()}, spool80) == (2, 0)
    far = {(2, 0): [1.0, 2.0, 3.0, 30.0], (3, 0): [2.0, 4.0, 6.0, 10.0]}
    assert kept_pair({d: v[-1] for d, v in far.items()}, far) == (3, 0)
    tie = {(1, 0): [1.0, 5.0], (1, 1): [2.0, 4.0]}
    assert kept_pair({d: v[-1] for d, v in tie.items()}, tie) == (1, 1)
