"""`tuner campaign` (issue 17): bad input exits 2 with one line naming it and writes nothing; a
small round against a test rig the model cannot describe keeps every hard constraint there."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest

from models.scenario import preset, scenario_from_document
from tests.rigs import judge, log_run, paper_gains
from tuner.campaign import (
    FINAL_EVALUATIONS,
    FIRST_TUNING_OVERHEAD_S,
    LINKAGE_PLAY_PARAMETERS,
    MIN_RETUNE_WALL_S,
    MIN_TUNING_WALL_S,
    POLISH_EVALUATIONS,
    RETUNE_SEED_STEP,
    ROUND_WALL_S,
    SCREEN_SUBSTEPS,
    attach_integer_evidence,
    bound_advice,
    common_parameters,
    failed_draws_only,
    final_spec,
    first_tuning_wall_s,
    integer_alternatives,
    integer_evidence,
    job_scenarios,
    judge_prediction,
    keep_proven,
    load_campaign,
    measured_tracking,
    merge,
    merge_tuning,
    model_error_corners,
    replay_misfit_deg,
    report_md,
    retune_failures,
    retune_job,
    retune_wall_s,
    unpinned_integers,
)
from tuner.cli import main
from tuner.gains import PAPER_EXPERIMENT_GAINS, PAPER_SIMULATION_GAINS
from tuner.jobspec import Constraints, parse_job
from tuner.recordings import parse_recording
from tuner.search import FINE_FACTOR
from tuner.structure import (
    RACE_DROP,
    choose_structure,
    drop_unseen_effects,
    reduce_structure,
    spool_candidates,
)
from tuner.trust_step import blend
from tuner.tune import gainset_for

REFS = [({"target_deg": 95, "move_time_s": 6}, 1), ({"target_deg": 70, "move_time_s": 4}, 2),
        ({"target_deg": 85, "move_time_s": 5}, 3)]


@pytest.fixture(scope="module")
def logged() -> dict[str, str]:
    """Three runs of the in-family test rig, logged with the paper's experimental gains."""
    return {f"run-{i}.csv": log_run("in-family", paper_gains(), reference=ref, seed=seed, substeps=4)
            for i, (ref, seed) in enumerate(REFS)}


def folder(tmp_path: Path, runs: dict[str, str], spec: str = "base: rig-30m\n") -> Path:
    d = tmp_path / "campaign"
    (d / "runs").mkdir(parents=True)
    (d / "campaign.yaml").write_text(spec)
    for name, text in runs.items():
        (d / "runs" / name).write_text(text)
    return d


def snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def bad(tmp_path: Path, capsys: pytest.CaptureFixture[str], d: Path, needle: str) -> None:
    before = snapshot(d)
    out = tmp_path / "gains.json"
    assert main(["campaign", str(d), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert snapshot(d) == before and not out.exists()


def test_empty_runs_folder(tmp_path, capsys):
    bad(tmp_path, capsys, folder(tmp_path, {}), "no runs")


def test_a_run_with_another_sample_time_names_the_file_and_row(tmp_path, capsys, logged):
    lines = logged["run-0.csv"].splitlines()
    t, rest = lines[3].split(",", 1)
    lines[3] = f"{float(t) * 2},{rest}"  # row 3 off the 1 ms grid
    d = folder(tmp_path, {"run-0.csv": "\n".join(lines) + "\n", "run-1.csv": logged["run-1.csv"]})
    bad(tmp_path, capsys, d, "run-0.csv")


def test_an_unknown_path_in_tuning_names_it(tmp_path, capsys, logged):
    d = folder(tmp_path, logged, "base: rig-30m\ntuning: {constraints: {u_tv_maximum: 0.3}}\n")
    bad(tmp_path, capsys, d, "tuning.constraints.u_tv_maximum")


def test_an_unknown_campaign_field_and_a_missing_holdout(tmp_path, capsys, logged):
    bad(tmp_path, capsys, folder(tmp_path, logged, "base: rig-30m\nbasis: 1\n"), "basis")
    shutil.rmtree(tmp_path / "campaign")
    bad(tmp_path, capsys, folder(tmp_path, logged, "base: rig-30m\nholdout: [nope.csv]\n"), "holdout.0")


def test_merge_and_corners():
    assert merge({"a": {"b": 1, "c": 2}, "d": 1}, {"a": {"b": 3}}) == {"a": {"b": 3, "c": 2}, "d": 1}
    default = {"aggregation": {"kind": "nominal", "worst_within": 3.0}, "budget": {"max_simulations": 1}}
    assert merge_tuning(default, {"aggregation": {"kind": "worst"}, "budget": {"max_wall_s": 5}}) == {
        "aggregation": {"kind": "worst"}, "budget": {"max_simulations": 1, "max_wall_s": 5}}  # one choice, replaced
    assert merge_tuning(default, {})["aggregation"] == default["aggregation"]
    names = [s.name for s in model_error_corners(preset("rig-30m"))]
    assert names == ["rig-30m-slow-spool", "rig-30m-delay+1", "rig-30m-sensors-late"]


def _calibration(verdict: str, **ci95: tuple[float, float]) -> dict:
    return {"adequacy": {"verdict": verdict},
            "parameters": {path.replace("__", "."): {"estimate": sum(v) / 2, "ci95": list(v)} for path, v in ci95.items()}}


def test_corners_follow_the_adequacy():
    """An adequate calibration: one corner, the spool and pressure lag at the slow ends of their
    intervals, delay and latency as fitted; otherwise the wide fixed corners, at least as slow as
    the intervals' ends."""
    sc = preset("rig-30m")
    tv = sc.valve.time_constant_s
    (ends,) = model_error_corners(sc, _calibration("adequate", valve__time_constant_s=(0.9 * tv, 1.1 * tv),
                                                   sensors__pressure_lag_s=(0.0, 2e-4)))
    assert ends.name == "rig-30m-interval-ends"
    assert ends.valve.time_constant_s == pytest.approx(1.1 * tv) and ends.sensors.pressure_lag_s == pytest.approx(2e-4)
    assert ends.control_delay_samples == sc.control_delay_samples
    assert ends.sensors.encoder_latency_samples == sc.sensors.encoder_latency_samples
    for verdict in ("marginal", "inadequate"):
        slow, late, lag = model_error_corners(sc, _calibration(verdict, valve__time_constant_s=(0.5 * tv, 3 * tv)))
        assert slow.valve.time_constant_s == pytest.approx(3 * tv)  # the interval's end is slower than 1.5x
        assert late.control_delay_samples == sc.control_delay_samples + 1
        assert lag.sensors.encoder_latency_samples == sc.sensors.encoder_latency_samples + 1
    slow = model_error_corners(sc, _calibration("inadequate", valve__time_constant_s=(0.9 * tv, 1.1 * tv)))[0]
    assert slow.valve.time_constant_s == pytest.approx(1.5 * tv)
    doc = sc.document()
    doc["valve"] |= {"natural_frequency_hz": 80.0, "damping_ratio": 0.7}
    second = scenario_from_document(doc)
    (ends,) = model_error_corners(second, _calibration("adequate", valve__natural_frequency_hz=(75.0, 85.0)))
    assert ends.valve.natural_frequency_hz == pytest.approx(75.0)
    assert model_error_corners(second)[0].valve.natural_frequency_hz == pytest.approx(56.0)


def _metrics(**kw: float) -> dict:
    return {"rmse_deg": 0.01, "max_deg": 95.0, "final_err_deg": 0.0, "u_tv": 0.1, "diverged": False} | kw


def test_judge_prediction_uses_each_scenarios_limits():
    """The hard constraints are the scenario's own (its angle limit less the margin, its in-place
    band around its target), not fixed numbers; u_tv is the job's bound."""
    sc = preset("rig-30m")
    doc = sc.document() | {"name": "low-limit", "limits": {"max_angle_deg": 95.1, "in_place_low_deg": 94.95,
                                                              "in_place_high_deg": 95.05}}
    low = scenario_from_document(doc)
    gs = {"metrics": {"a": _metrics(max_deg=95.08)}, "certificate": {"admissible": True},
          "validation": {"scenarios": {"b": _metrics(final_err_deg=-0.1)}}}
    c = Constraints(angle_margin_deg=0.03, u_tv_max=0.3)
    ok, why, pred = judge_prediction(gs, {"a": sc, "validation:b": sc}, c)
    assert ok, why
    assert pred["scenarios"] == 2 and pred["max_deg_worst"] == 95.08
    ok, why, _ = judge_prediction(gs, {"a": low, "validation:b": low}, c)
    assert not ok and "a: max 95.0800 deg above 95.070" in why and "validation:b: final angle 94.9000" in why
    ok, why, _ = judge_prediction(gs, {"a": sc, "validation:b": sc}, Constraints(angle_margin_deg=0.2, u_tv_max=0.05))
    assert not ok and "above 95.000" in why and "u_tv 0.1 above 0.05" in why
    ok, why, _ = judge_prediction({**gs, "certificate": {"admissible": False}}, {"a": sc, "validation:b": sc}, c)
    assert not ok and "certificate" in why


def _searched(verdict: str, delay: int, latency: int, cost: float, delays: dict, latencies: dict,
              **extra: dict) -> dict:
    """A calibration that searched the integers: `searched` costs per delay and per latency, and
    the fit's own (whole-run) cost."""
    cal = _calibration(verdict)
    cal["parameters"] |= {
        "control_delay_samples": {"estimate": delay, "ci95": [delay, delay], "bounds": [0, 3],
                                  "searched": {str(k): v for k, v in delays.items()}, **extra},
        "sensors.encoder_latency_samples": {"estimate": latency, "ci95": [latency, latency], "bounds": [0, 2],
                                            "searched": {str(k): v for k, v in latencies.items()}}}
    return cal | {"statistics": {"cost": cost}}


def test_a_known_delay_or_latency_is_held_and_gets_no_corner(tmp_path, capsys, logged):
    """`known` in campaign.yaml (the datasheet's delay or encoder latency): set in the base, held
    by every structure candidate's fits (not searched), and no corner adds a sample of it; a path
    other than the two, or a value out of range, is refused naming it (exit 2)."""
    d = folder(tmp_path, logged, "base: rig-30m\nknown: {sensors.encoder_latency_samples: 1}\n")
    c = load_campaign(d)
    assert c.base.sensors.encoder_latency_samples == 1 and c.spec.known == {"sensors.encoder_latency_samples": 1}
    sc = preset("rig-30m")
    unknown = {x.name.removeprefix("rig-30m-"): x for x in model_error_corners(sc, None)}
    known = {x.name.removeprefix("rig-30m-"): x for x in model_error_corners(sc, None, None, c.spec.known)}
    assert unknown["sensors-late"].sensors.encoder_latency_samples == sc.sensors.encoder_latency_samples + 1
    assert known["sensors-late"].sensors.encoder_latency_samples == sc.sensors.encoder_latency_samples
    assert "delay+1" in known  # the delay is not known: its corner stays
    assert "delay+1" not in model_error_corners(sc, None, None, {"control_delay_samples": 1}) and all(
        "delay+1" not in x.name for x in model_error_corners(sc, None, None, {"control_delay_samples": 1}))
    # the structure search: the known path is set in each fit's base and never fitted
    common = {"truth_factors.bulk_modulus": {"low": 0.3, "high": 3.0},
              "control_delay_samples": {"low": 0, "high": 3}, "sensors.encoder_latency_samples": {"low": 0, "high": 2}}
    seen = []

    def calibrate(doc, texts):
        seen.append((set(doc["parameters"]), doc["base"].get("sensors", {}).get("encoder_latency_samples")))
        return {"fit": {}, "holdout": {h: {"angle_rmse_deg": 0.001} for h in doc["holdout"]},
                "parameters": {"control_delay_samples": {"estimate": 1}} if "control_delay_samples" in doc["parameters"]
                else {}}

    spec = {"base": sc.model_dump(mode="json"), "noise": {"angle_deg": 0.0027}}
    _, report = choose_structure(spec, sc, ["a", "b"], [], {}, common, calibrate, known=c.spec.known)
    assert seen and all("sensors.encoder_latency_samples" not in params and n == 1 for params, n in seen)
    assert report["integers"]["values"] == {"sensors.encoder_latency_samples": 1, "control_delay_samples": 1}
    shutil.rmtree(tmp_path / "campaign")
    bad(tmp_path, capsys, folder(tmp_path, logged, "base: rig-30m\nknown: {valve.time_constant_s: 0.005}\n"),
        "known.valve.time_constant_s")
    shutil.rmtree(tmp_path / "campaign")
    bad(tmp_path, capsys, folder(tmp_path, logged, "base: rig-30m\nknown: {control_delay_samples: 9}\n"),
        "known.control_delay_samples")


def test_the_delay_and_latency_corners_follow_the_search_of_the_integers():
    """Not adequate: one more sample of delay (latency) is tuned on unless the search of the
    integers found 10x the fit's cost there (or, per pair, 10x the chosen pair's screen); without
    evidence, or past the searched range, it stays."""
    sc = preset("rig-30m")
    d, n = sc.control_delay_samples, sc.sensors.encoder_latency_samples
    assert d + 1 <= 3 and n + 1 <= 2
    lat = {k: 1e5 for k in range(3)}

    def names(cal, integers=None):
        return [c.name.removeprefix("rig-30m-") for c in model_error_corners(sc, cal, integers)]

    def corner(cal, name, integers=None):
        return next(c for c in model_error_corners(sc, cal, integers) if c.name == f"rig-30m-{name}")

    ruled_out = _searched("inadequate", d, n, 4e6, {0: 3e5, 1: 3e5, 2: 3e5, 3: 3e5} | {d + 1: 4e7}, lat)
    assert names(ruled_out) == ["slow-spool", "sensors-late"]
    assert corner(ruled_out, "sensors-late").sensors.encoder_latency_samples == n + 1  # latency not ruled out
    assert names(_searched("marginal", d, n, 4e6, {d: 3e5, d + 1: 4e7}, lat)) == ["slow-spool", "sensors-late"]
    # Within 10x of the fit's cost (a screen on the runs' first 0.5 s, 10x the chosen delay's screen, too):
    # not ruled out.
    assert "delay+1" in names(_searched("inadequate", d, n, 4e6, {d: 3e5, d + 1: 3.9e7}, lat))
    # Without evidence the corner stays: no calibration, no searched costs, no cost at one more sample.
    assert "delay+1" in names(None) and "delay+1" in names(_calibration("inadequate"))
    assert "delay+1" in names(_searched("inadequate", d, n, 4e6, {d: 3e5}, lat))
    no_cost = _searched("inadequate", d, n, 4e6, {d: 3e5, d + 1: 4e7}, lat)
    del no_cost["statistics"]
    assert "delay+1" in names(no_cost)
    # One more sample outside the searched range: no evidence.
    at_top = _searched("inadequate", 3, n, 4e6, {0: 4e7, 1: 4e7, 2: 4e7, 3: 3e5}, lat)
    assert "delay+1" in names(at_top)
    # The latency by the same rule: sensors-late keeps the fitted latency, its pressure lag slowed.
    late = corner(_searched("inadequate", d, n, 4e6, {d: 3e5}, lat | {n + 1: 5e7}), "sensors-late")
    assert late.sensors.encoder_latency_samples == n
    assert late.sensors.pressure_lag_s == pytest.approx(2 * sc.sensors.pressure_lag_s + 0.0005)
    # An adequate model has no delay corner at all.
    assert names(_searched("adequate", d, n, 4e6, {d: 3e5}, lat)) == ["interval-ends"]
    # Per-pair screens where recorded decide on their own footing: the chosen pair's screen against
    # the pair with one more sample.
    pairs = {f"{d},{n}": 1e4, f"{d + 1},{n}": 1e5}
    assert names(_searched("inadequate", d, n, 4e6, {d: 3e5}, lat, screened=pairs)) == ["slow-spool", "sensors-late"]
    close = {f"{d},{n}": 1e4, f"{d + 1},{n}": 9e4}
    assert "delay+1" in names(_searched("inadequate", d, n, 4e6, {d: 3e5, d + 1: 4e7}, lat, screened=close))
    # In a round the final fit holds the integers (nothing searched): the evidence comes from the
    # structure report's `integers` (the chosen structure's first-fold fit).
    final = _calibration("inadequate")
    fold = _searched("inadequate", d, n, 4e6, {d: 3e5, d + 1: 4e7}, lat)
    ints = {"values": {"control_delay_samples": d}, "evidence": integer_evidence(fold)}
    assert names(final, ints) == ["slow-spool", "sensors-late"] and "delay+1" in names(final)
    assert "delay+1" in names(final, {"values": {}, "evidence": None})  # held integers: no evidence
    assert integer_evidence(final) is None


def test_judge_prediction_keeps_half_the_margin_on_the_validation_draws():
    """The validation's Monte-Carlo draws keep half the margin to the limit; the tuning scenarios
    (the calibrated one, corners, tuning draws) and explicit validation scenarios keep all of it."""
    sc = preset("rig-30m")
    assert sc.limits.max_angle_deg == 95.2
    c = Constraints(angle_margin_deg=0.10, u_tv_max=0.3)
    names = {"a": sc, "validation:mc-0": sc, "validation:mc-7": sc, "validation:mc-1#1": sc, "validation:b": sc}

    def judge_at(tuned: float = 95.0, **draws: float) -> tuple[bool, str]:
        """The judgement with the tuning scenario `a` at `tuned` deg and validation scenarios at `draws`."""
        gs = {"metrics": {"a": _metrics(max_deg=tuned)}, "certificate": {"admissible": True},
              "validation": {"scenarios": {k: _metrics(max_deg=v) for k, v in draws.items()}}}
        ok, why, _ = judge_prediction(gs, names, c)
        return ok, why

    ok, why = judge_at(95.09, **{"mc-0": 95.104, "mc-7": 95.149})  # unseen-sagdyn-fricasym's draw: 95.104 deg
    assert ok, why
    assert "0.1 deg margin (0.05 deg, half, on the 2 validation draws)" in why
    ok, why = judge_at(**{"mc-0": 95.151})
    assert not ok and "validation:mc-0: max 95.1510 deg above 95.150 (the limit less half the margin" in why
    ok, why = judge_at(**{"mc-1#1": 95.16})
    assert not ok and "validation:mc-1#1: max 95.1600" in why
    ok, why = judge_at(95.104)  # a tuning scenario just over: the full margin
    assert not ok and "a: max 95.1040 deg above 95.100 (the limit less the margin, 0.1 deg)" in why
    ok, why = judge_at(b=95.104)  # an explicit validation scenario: not a draw, the full margin
    assert not ok and "validation:b: max 95.1040 deg above 95.100 (the limit less the margin" in why
    ok, why = judge_at(95.1)  # at the margin: holds
    assert ok and "half" not in why


def test_only_failed_validation_draws_send_the_round_to_a_second_tuning():
    """`failed_draws_only` names the failed validation draws when nothing else failed; `retune_job`
    adds them to the tuning scenarios, the failed gains to the warm starts, and moves the
    validation's seed (fresh draws), leaving the job it was given as it was."""
    sc = preset("rig-30m")
    c = Constraints(angle_margin_deg=0.10, u_tv_max=0.3)
    names = {"a": sc, "validation:mc-0": sc, "validation:mc-1": sc, "validation:b": sc}

    def failed(tuned: float = 95.0, certificate: bool = True, **draws: float) -> list[str]:
        gs = {"metrics": {"a": _metrics(max_deg=tuned)}, "certificate": {"admissible": certificate},
              "validation": {"scenarios": {k: _metrics(max_deg=v) for k, v in draws.items()}}}
        return failed_draws_only(gs, names, c)

    assert failed(**{"mc-0": 95.16, "mc-1": 95.12}) == ["validation:mc-0"]
    assert failed(**{"mc-0": 95.16, "mc-1": 95.17}) == ["validation:mc-0", "validation:mc-1"]
    assert failed(**{"mc-0": 95.14}) == []  # nothing failed
    assert failed(95.104, **{"mc-0": 95.16}) == []  # a tuning scenario failed too: no second tuning helps
    assert failed(certificate=False, **{"mc-0": 95.16}) == []
    assert failed(b=95.104, **{"mc-0": 95.16}) == []  # an explicit validation scenario is not a draw

    def retune(tuned: float = 95.0, certificate: bool = True, **draws: float) -> list[str] | None:
        gs = {"metrics": {"a": _metrics(max_deg=tuned)}, "certificate": {"admissible": certificate},
              "validation": {"scenarios": {k: _metrics(max_deg=v) for k, v in draws.items()}}}
        return retune_failures(gs, names, c)

    # `retune_failures`: any hard-constraint failure is worth a second search (a tuning scenario's
    # too: the search ran out of budget), the draws it failed joining; nothing else is
    assert retune(**{"mc-0": 95.16, "mc-1": 95.12}) == ["validation:mc-0"]
    assert retune(95.104, **{"mc-0": 95.16}) == ["validation:mc-0"]
    assert retune(95.104, **{"mc-0": 95.12}) == []
    assert retune(**{"mc-0": 95.14}) is None  # nothing failed
    assert retune(certificate=False, **{"mc-0": 95.16}) is None
    gs = {"metrics": {"a": None}, "certificate": {"admissible": True}, "validation": {"scenarios": {}}}
    assert retune_failures(gs, names, c) is None  # no metrics: the certificate refused them, or a run failed
    job = {"scenarios": [sc.document()], "warm_start": [dict(PAPER_EXPERIMENT_GAINS)],
           "validation": {"monte_carlo": {"draws": 8, "seed": 3}}}
    before = json.dumps(job, sort_keys=True)
    draw = scenario_from_document({**sc.document(), "name": "mc-0", "truth_factors": {"bulk_modulus": 0.8}})
    out = retune_job(job, [draw], {"k1": 1.0})
    assert json.dumps(job, sort_keys=True) == before
    assert out["scenarios"][-1]["name"] == "mc-0-seed3" and len(out["scenarios"]) == 2
    assert scenario_from_document(out["scenarios"][-1]).truth_factors.bulk_modulus == 0.8
    assert out["warm_start"][-1] == {"k1": 1.0} and out["validation"]["monte_carlo"]["seed"] == 3 + RETUNE_SEED_STEP
    assert parse_job(out | {"controller": "absmc"}).validation.monte_carlo.seed == 3 + RETUNE_SEED_STEP
    again = retune_job(out, [draw], {"k1": 2.0})  # a third tuning: the same draw name from the next seed
    assert [d["name"] for d in again["scenarios"][1:]] == ["mc-0-seed3", f"mc-0-seed{3 + RETUNE_SEED_STEP}"]
    assert again["validation"]["monte_carlo"]["seed"] == 3 + 2 * RETUNE_SEED_STEP


def test_the_searches_get_what_is_left_of_the_round_wall():
    """`retune_wall_s`: the round's target wall less the time spent and the first tuning's work
    beyond its search (compile, converged metrics, validation), at most the job's own wall, and
    no further tuning when under `MIN_RETUNE_WALL_S` is left."""
    gs = {"provenance": {"wall_s": 115.0}, "search": {"wall_s": 100.0}}  # 15 s beyond the search
    assert retune_wall_s(gs, 100.0, 100.0) == 100.0  # plenty left: the job's own wall
    assert retune_wall_s(gs, 200.0, 100.0) == ROUND_WALL_S - 200.0 - 15.0
    assert retune_wall_s(gs, ROUND_WALL_S - 15.0 - MIN_RETUNE_WALL_S + 1, 100.0) is None
    assert retune_wall_s({}, 0.0, 900.0) == ROUND_WALL_S  # no record of the first: the round's whole wall
    # the first search: what the round leaves after the calibration, less the work after a search
    assert first_tuning_wall_s(60.0, 100.0) == 100.0
    assert first_tuning_wall_s(172.0, 100.0) == ROUND_WALL_S - 172.0 - FIRST_TUNING_OVERHEAD_S
    assert first_tuning_wall_s(270.0, 100.0) == MIN_TUNING_WALL_S  # never under the floor
    assert first_tuning_wall_s(270.0, 20.0) == 20.0  # nor over the job's own


def test_structure_race_searches_the_integers_once_per_candidate_and_drops_the_far_behind():
    """Each candidate searches the delay and latency on its first fold and holds them (set in its
    base, not fitted) on its other folds; a candidate more than RACE_DROP x the best on the first
    fold is not scored further and cannot win; the report names the chosen one's integers."""
    base = preset("rig-30m")
    common = {"truth_factors.bulk_modulus": {"low": 0.3, "high": 3.0},
              "control_delay_samples": {"low": 0, "high": 3}, "sensors.encoder_latency_samples": {"low": 0, "high": 2}}
    misfit = {"first-order spool": 1.0, "second-order spool": 1.1, "first-order spool + pressure lag": 3 * RACE_DROP,
              "second-order spool + pressure lag": 1.2}
    delay = {"first-order spool": 2, "second-order spool": 1, "first-order spool + pressure lag": 2,
             "second-order spool + pressure lag": 1}
    cands = spool_candidates(base, common)
    calls = []

    def calibrate(doc, texts):
        name = next(c.name for c in cands if set(doc["parameters"]) | set(common) == set(c.parameters))
        searched = "control_delay_samples" in doc["parameters"]
        calls.append((name, searched, doc["base"].get("control_delay_samples")))
        result = {"fit": {}, "holdout": {h: {"angle_rmse_deg": misfit[name] * 0.00078} for h in doc["holdout"]},
                  "parameters": {}}
        if searched:
            result["parameters"] = {"control_delay_samples": {"estimate": delay[name]},
                                    "sensors.encoder_latency_samples": {"estimate": 0}}
        return result

    spec = {"base": base.model_dump(mode="json"), "noise": {"angle_deg": 0.0027}}
    fits: dict = {}
    docs: list = []
    seen: list = []
    traced = calibrate

    def calibrate(doc, texts):  # noqa: F811  (the fake above, and the docs it is handed)
        seen.append(doc)
        return traced(doc, texts)

    chosen, report = choose_structure(spec, base, ["a", "b", "c"], [], {}, common, calibrate, fits=fits,
                                      prefetch=lambda d: docs.extend(d) or None)
    # every candidate's first-fold spec was handed over before the first fit, each as it then ran
    assert docs == seen[: len(cands)]
    assert sorted(n for n, searched, _ in calls if searched) == sorted(c.name for c in cands)  # once each
    assert all(d == delay[n] for n, searched, d in calls if not searched)  # its own integers, held
    lagged = next(c for c in report["candidates"] if c["name"] == "first-order spool + pressure lag")
    assert "dropped" in lagged and len(lagged["fold_scores"]) == 1
    assert sum(1 for c in calls if c[0] == "first-order spool + pressure lag") == 1
    assert chosen.name == "first-order spool"  # the lowest score, with the fewest parameters
    assert report["integers"]["values"] == {"control_delay_samples": 2, "sensors.encoder_latency_samples": 0}
    assert set(fits) == {c.name for c in cands}  # every first-fold fit kept (the final starts from one)


def test_first_folds_race_the_most_flexible_candidates_stage_costs():
    """The first folds run the most flexible candidate first; each later one is handed
    `race_costs`: 1.5^2 x the best stage costs so far (per continuation stage, fits of the same
    runs). A fit that stops on them (`raced_out_at_stage`) is dropped, named as such, not scored
    on the other folds, and cannot win although its held-out score is the best."""
    base = preset("rig-30m")
    common = {"truth_factors.bulk_modulus": {"low": 0.3, "high": 3.0}}
    cands = spool_candidates(base, common)
    stage = {"second-order spool + pressure lag": [10.0, 40.0, 100.0], "second-order spool": [12.0, 30.0, 80.0],
             "first-order spool + pressure lag": [30.0, 200.0, 900.0], "first-order spool": [11.0, 50.0, 130.0]}
    misfit = {"second-order spool + pressure lag": 1.3, "second-order spool": 1.2,
              "first-order spool + pressure lag": 0.5, "first-order spool": 1.4}
    calls: list[tuple[str, list[float] | None]] = []

    def calibrate(doc, texts):
        name = next(c.name for c in cands if set(doc["parameters"]) | set(common) == set(c.parameters))
        race = doc.get("race_costs")
        calls.append((name, race))
        costs = stage[name]
        out = next((i for i, c in enumerate(costs[:-1]) if race and c > race[i]), None)
        return {"fit": {}, "holdout": {h: {"angle_rmse_deg": misfit[name] * 0.00078} for h in doc["holdout"]},
                "parameters": {}, "search": {"stage_samples": [1002, 2004, 8001], "raced_out_at_stage": out,
                                             "stage_costs": costs if out is None else costs[: out + 1]}}

    spec = {"base": base.model_dump(mode="json"), "noise": {"angle_deg": 0.0027}}
    chosen, report = choose_structure(spec, base, ["a", "b", "c"], [], {}, common, calibrate)
    firsts = calls[:4]
    assert [n for n, _ in firsts] == ["second-order spool + pressure lag", "second-order spool",
                                      "first-order spool + pressure lag", "first-order spool"]
    assert firsts[0][1] is None and firsts[1][1] == [22.5, 90.0, 225.0]
    assert firsts[2][1] == [22.5, 67.5, 180.0]  # the best of the two before, stage by stage
    by = {c["name"]: c for c in report["candidates"]}
    assert "stopped after continuation stage 1" in by["first-order spool + pressure lag"]["dropped"]
    assert [n for n, _ in calls].count("first-order spool + pressure lag") == 1
    assert chosen.name == "second-order spool"  # 1.2: the best of those not dropped (the raced-out one scored 0.5)
    assert [c["name"] for c in report["candidates"]] == [c.name for c in cands]  # the report keeps its order
    calls.clear()  # one fold (a holdout, or a campaign's forward fold): no race inside it
    chosen, report = choose_structure(spec, base, ["a", "b"], ["c"], {}, common, calibrate)
    assert all(race is None for _, race in calls) and chosen.name == "first-order spool + pressure lag"


def test_a_pressure_lag_that_fits_zero_is_not_scored_further():
    """A "+ pressure lag" candidate whose first-fold fit cannot tell the lag from 0 and that scores
    no better than the same spool without it (within SIMPLER_WITHIN) is not run on the other
    folds (it could not win); one whose lag is pinned, or that scores clearly better, is."""
    base = preset("rig-30m")
    common = {"truth_factors.bulk_modulus": {"low": 0.3, "high": 3.0}}
    misfit = {"first-order spool": 1.0, "second-order spool": 1.2, "first-order spool + pressure lag": 0.99,
              "second-order spool + pressure lag": 1.0}
    lag_ci = {"first-order spool + pressure lag": [0.0, 2e-4], "second-order spool + pressure lag": [0.0, 1e-4]}
    cands = spool_candidates(base, common)
    calls = []

    def calibrate(doc, texts):
        name = next(c.name for c in cands if set(doc["parameters"]) | set(common) == set(c.parameters))
        calls.append(name)
        params = {"sensors.pressure_lag_s": {"estimate": 1e-5, "ci95": lag_ci[name]}} if name in lag_ci else {}
        return {"fit": {}, "holdout": {h: {"angle_rmse_deg": misfit[name] * 0.00078} for h in doc["holdout"]},
                "parameters": params}

    spec = {"base": base.model_dump(mode="json"), "noise": {"angle_deg": 0.0027}}
    chosen, report = choose_structure(spec, base, ["a", "b", "c"], [], {}, common, calibrate)
    by = {c["name"]: c for c in report["candidates"]}
    # First order + lag: its lag holds 0 and 0.99 is within 5 % of 1.0: dropped after one fold.
    assert "pressure lag" in by["first-order spool + pressure lag"].get("dropped", "")
    assert calls.count("first-order spool + pressure lag") == 1
    # Second order + lag scores 1.0 against its parent's 1.2 (better by more than 5 %): run on.
    assert "dropped" not in by["second-order spool + pressure lag"]
    assert calls.count("second-order spool + pressure lag") == 3
    assert chosen.name == "first-order spool"
    # A lag the fit pins (its interval above 0) is scored on every fold.
    lag_ci["first-order spool + pressure lag"] = [1e-4, 3e-4]
    calls.clear()
    _, report = choose_structure(spec, base, ["a", "b", "c"], [], {}, common, calibrate)
    assert calls.count("first-order spool + pressure lag") == 3


def test_a_linkage_play_the_runs_cannot_tell_from_zero_is_dropped():
    """The chosen fit's play gap interval holds 0 and the structure without the play (neither
    play field fitted, both out of its base: the play absent, off) scores within SIMPLER_WITHIN:
    the play is dropped. A gap the fit pins (interval above 0), or a structure that scores worse
    without it, keeps it."""
    base = preset("rig-30m")
    common = {"truth_factors.bulk_modulus": {"low": 0.3, "high": 3.0}} | LINKAGE_PLAY_PARAMETERS
    (cand,) = [c for c in spool_candidates(base, common) if c.name == "first-order spool"]
    play = ("kinematics.linkage_play_deg", "kinematics.linkage_play_smoothing_force_n")
    doc = base.model_dump(mode="json")
    doc["kinematics"] = {**doc["kinematics"], "linkage_play_deg": 0.09, "linkage_play_smoothing_force_n": 2000.0}
    spec = {"base": doc, "noise": {"angle_deg": 0.0027}}
    seen: list[dict] = []
    misfit = {True: 1.0, False: 1.03}  # with play, without

    def calibrate(d, texts):
        seen.append(d)
        with_play = "kinematics.linkage_play_deg" in d["parameters"]
        return {"fit": {}, "holdout": {h: {"angle_rmse_deg": misfit[with_play] * 0.00078} for h in d["holdout"]},
                "parameters": {}}

    def run(ci):
        seen.clear()
        result = {"parameters": {"kinematics.linkage_play_deg": {"estimate": 0.09, "ci95": ci}}}
        report = {"candidates": [{"name": cand.name, "score": 1.0}], "reason": "lowest score", "chosen": cand.name,
                  "integers": {"values": {"control_delay_samples": 2}}}
        return drop_unseen_effects(cand, result, report, spec, base, ["a", "b", "c"], [], {}, calibrate), report

    reduced, report = run([-0.06, 0.24])
    assert reduced.name == "first-order spool without linkage play" and report["chosen"] == reduced.name
    assert not set(play) & set(reduced.parameters) and "linkage play dropped" in report["reason"]
    assert len(seen) == 3 and all(not set(play) & set(d["parameters"]) for d in seen)  # one fit per fold
    assert all(not any(k.startswith("linkage_play") for k in d["base"]["kinematics"]) for d in seen)
    assert scenario_from_document(seen[0]["base"]).kinematics.linkage_play_deg is None  # absent: off
    assert run([0.02, 0.16])[0] is cand and not seen  # pinned: not tried
    misfit[False] = 1.2
    assert run([-0.06, 0.24])[0] is cand and len(seen) == 3  # worse without: kept


def test_the_fits_without_an_effect_start_from_the_folds_fits_with_it():
    """Given the chosen structure's fit of each fold (`fold_fits`), the structure without the play
    is fitted on that fold from it, the play's fields out of it (absent: off), on the whole runs at
    once (no continuation), holding the integers; every new fold fit is kept by (name, fold). A
    fold without such a fit (or one without a scenario) starts from the base, as before. The
    play is tested only if its interval holds 0 in every fold's fit."""
    base = preset("rig-30m")
    common = {"truth_factors.bulk_modulus": {"low": 0.3, "high": 3.0}} | LINKAGE_PLAY_PARAMETERS
    (cand,) = [c for c in spool_candidates(base, common) if c.name == "first-order spool"]
    spec = {"base": base.model_dump(mode="json"), "noise": {"angle_deg": 0.0027}}
    seen: list[dict] = []

    def calibrate(d, texts):
        seen.append(d)
        return {"fit": {}, "holdout": {h: {"angle_rmse_deg": 0.00078} for h in d["holdout"]}, "parameters": {},
                "scenario": d["base"]}

    def fitted(k):  # the chosen structure's fit of fold k: its own bulk modulus factor, a play
        doc = base.model_dump(mode="json")
        doc["truth_factors"] = {**doc["truth_factors"], "bulk_modulus": 1.0 + 0.1 * k}
        doc["kinematics"] = {**doc["kinematics"], "linkage_play_deg": 0.01, "linkage_play_smoothing_force_n": 2000.0}
        return {"parameters": {}, "scenario": doc}

    fold_fits = {(cand.name, 0): fitted(0), (cand.name, 1): fitted(1), (cand.name, 2): {"parameters": {}}}
    result = {"parameters": {"kinematics.linkage_play_deg": {"estimate": 0.01, "ci95": [-0.06, 0.24]}}}
    report = {"candidates": [{"name": cand.name, "score": 1.0}], "reason": "lowest score", "chosen": cand.name,
              "integers": {"values": {"control_delay_samples": 2}}}
    reduced = drop_unseen_effects(cand, result, report, spec, base, ["a", "b", "c"], [], {}, calibrate,
                                  fold_fits=fold_fits)
    assert reduced.name == "first-order spool without linkage play"
    assert [d.get("continuation") for d in seen] == [False, False, None]  # fold 3 had no scenario: from the base
    assert [d["base"]["truth_factors"]["bulk_modulus"] for d in seen] == [1.0, 1.1,
                                                                         spec["base"]["truth_factors"]["bulk_modulus"]]
    assert all(not any(k.startswith("linkage_play") for k in d["base"]["kinematics"]) for d in seen)
    assert all(d["base"]["control_delay_samples"] == 2 and "control_delay_samples" not in d["parameters"] for d in seen)
    assert [d["runs"] for d in seen] == [["b", "c"], ["a", "c"], ["a", "b"]]
    assert {k for k in fold_fits if k[0] == reduced.name} == {(reduced.name, k) for k in range(3)}
    # A play pinned in one fold's fit (its interval above 0 there) is not tested: kept, said.
    seen.clear()
    fold_fits = {(cand.name, 0): fitted(0), (cand.name, 1): fitted(1) | {
        "parameters": {"kinematics.linkage_play_deg": {"estimate": 0.05, "ci95": [0.02, 0.08]}}}}
    report = {"candidates": [{"name": cand.name, "score": 1.0}], "reason": "lowest score", "chosen": cand.name,
              "integers": {"values": {"control_delay_samples": 2}}}
    assert drop_unseen_effects(cand, result, report, spec, base, ["a", "b", "c"], [], {}, calibrate,
                               fold_fits=fold_fits) is cand
    assert not seen and report["kept_pinned"] == [{"effect": "linkage play", "structure": cand.name, "folds": [2]}]
    assert "linkage play kept on first-order spool (its interval does not hold 0 in the fit of fold 2)" in report["reason"]


def test_effects_are_tested_again_on_the_fit_without_the_one_dropped():
    """`reduce_structure`: the friction's interval is pinned beside the play and holds 0 once the
    play is dropped and the structure fitted again: the second pass drops it too (scored no
    worse); friction pinned in the refit too: one refit, friction never tried."""
    base = preset("rig-30m")
    common = ({"truth_factors.bulk_modulus": {"low": 0.3, "high": 3.0}, "friction.coulomb_n": {"low": 0.0, "high": 2000.0},
               "friction.static_n": {"low": 0.0, "high": 3000.0}} | LINKAGE_PLAY_PARAMETERS)
    (cand,) = [c for c in spool_candidates(base, common) if c.name == "first-order spool"]
    spec = {"base": base.model_dump(mode="json"), "noise": {"angle_deg": 0.0027}}
    folds_fitted: list[tuple[str, ...]] = []

    def calibrate(d, texts):
        folds_fitted.append(tuple(sorted(d["parameters"])))
        return {"fit": {}, "holdout": {h: {"angle_rmse_deg": 0.00078} for h in d["holdout"]}, "parameters": {}}

    def fit_result(friction_ci):
        return {"parameters": {"kinematics.linkage_play_deg": {"estimate": 0.01, "ci95": [-0.06, 0.24]},
                               "friction.coulomb_n": {"estimate": 300.0, "ci95": friction_ci},
                               "friction.static_n": {"estimate": 500.0, "ci95": [c + 200 for c in friction_ci]}}}

    def run(refit_friction_ci):
        folds_fitted.clear()
        refits: list[str] = []

        def refit(c):
            refits.append(c.name)
            res = fit_result(refit_friction_ci)
            if "kinematics.linkage_play_deg" not in c.parameters:
                del res["parameters"]["kinematics.linkage_play_deg"]
            if "friction.coulomb_n" not in c.parameters:
                del res["parameters"]["friction.coulomb_n"], res["parameters"]["friction.static_n"]
            return res

        report = {"candidates": [{"name": cand.name, "score": 1.0}], "reason": "lowest score", "chosen": cand.name,
                  "integers": {"values": {"control_delay_samples": 2}}}
        chosen, _ = reduce_structure(cand, fit_result([100.0, 500.0]), refit, report, spec, base, ["a", "b", "c"], [],
                                     {}, calibrate)
        return chosen, refits, report

    chosen, refits, report = run([-300.0, 600.0])
    assert chosen.name == "first-order spool without linkage play without friction" == report["chosen"]
    assert refits == ["first-order spool without linkage play", chosen.name]
    assert not {"friction.coulomb_n", "kinematics.linkage_play_deg"} & set(chosen.parameters)
    assert len(folds_fitted) == 6  # three folds per effect tried
    chosen, refits, _ = run([100.0, 500.0])
    assert chosen.name == "first-order spool without linkage play" and refits == [chosen.name]
    assert len(folds_fitted) == 3


def test_the_final_fit_holds_the_integers_and_starts_from_the_fold_fit():
    """The final calibration spec: the structure's parameters without the integers, which are set
    in its base (also where the start's document leaves them out, at their defaults), from the
    first-fold fit's scenario with one start; without a start, the base and two starts."""
    base = preset("rig-30m")
    (cand,) = [c for c in spool_candidates(base, common_parameters(base)) if c.name == "first-order spool"]
    start_doc = base.document() | {"name": "fold-fit", "truth_factors": {**base.document().get("truth_factors", {}),
                                                                          "bulk_modulus": 0.8}}
    assert "encoder_latency_samples" not in start_doc.get("sensors", {})  # absent = off in a document
    ints = {"control_delay_samples": 2, "sensors.encoder_latency_samples": 1}
    spec = {"name": "x", "base": base.model_dump(mode="json"), "substeps": 4, "max_evaluations": 30, "starts": 1}
    doc = final_spec(spec, spec["base"], cand, ["a.csv", "b.csv"], [], ints, {"scenario": start_doc})
    assert doc["starts"] == 1 and "substeps" not in doc and doc["max_evaluations"] == FINAL_EVALUATIONS
    assert doc["fit_substeps"] == SCREEN_SUBSTEPS and doc["polish_evaluations"] == POLISH_EVALUATIONS
    assert not set(ints) & set(doc["parameters"]) and "valve.time_constant_s" in doc["parameters"]
    assert doc["base"]["control_delay_samples"] == 2 and doc["base"]["sensors"]["encoder_latency_samples"] == 1
    assert doc["base"]["truth_factors"]["bulk_modulus"] == 0.8
    assert scenario_from_document(doc["base"]).sensors.encoder_latency_samples == 1
    doc = final_spec(spec, spec["base"], cand, ["a.csv"], ["b.csv"], ints)
    assert doc["starts"] == 2 and doc["holdout"] == ["b.csv"] and doc["base"]["control_delay_samples"] == 2


def test_integer_pairs_the_screen_cannot_tell_apart_are_tuned_on_alike():
    """A (delay, latency) pair screened within the structure choice's tie of the fitted pair's
    screen (an RMS within SIMPLER_WITHIN, a cost within 1.05^2), or below it, is one the runs do
    not tell from it, unless the calibration's fit on twice the screen's prefix puts it past the
    tie; a pair against a stated value is not one; without a per-pair screen there are none.
    Each becomes the calibrated scenario with that pair, a nominal scenario of the
    round's job."""
    sc = preset("rig-30m")
    # unseen-play-latency's round 0 (2026-12-24): the rig has (1, 1), the fit chose (1, 0)
    screened = {"0,0": 5345.0, "0,1": 4891.8, "0,2": 5246.4, "1,0": 2140.1, "1,1": 1950.4, "1,2": 2297.1,
                "2,0": 5117.6, "2,1": 4963.7, "2,2": 5003.5, "3,0": 11735.9}
    fold = _searched("inadequate", 1, 0, 58896.6, {1: 2297.0}, {0: 5117.6}, screened=screened)
    ev = integer_evidence(fold)
    got = unpinned_integers(ev)
    assert [(u["control_delay_samples"], u["sensors.encoder_latency_samples"]) for u in got] == [(1, 1), (1, 2)]
    assert got[1]["screen_ratio"] == pytest.approx(2297.1 / 2140.1)
    # 1.1 x the fitted pair's cost is past the tie (1.05^2 = 1.1025 is not)
    assert unpinned_integers({**ev, "screened": {"1,0": 1.0, "1,1": 1.11, "2,0": 1.1025}}) == [
        {"control_delay_samples": 2, "sensors.encoder_latency_samples": 0, "screen_ratio": 1.1025, "first_stage_ratio": None}]
    assert [u["sensors.encoder_latency_samples"] for u in unpinned_integers(ev, {"control_delay_samples": 1})] == [1, 2]
    assert unpinned_integers(ev, {"sensors.encoder_latency_samples": 0}) == []  # (1, 0) is the only one
    no_screen = {k: v for k, v in ev.items() if k != "screened"}
    assert unpinned_integers(no_screen) == [] and unpinned_integers(None) == []
    alts = integer_alternatives(sc, got)
    assert [a.name for a in alts] == ["rig-30m-delay1-latency1", "rig-30m-delay1-latency2"]
    assert [(a.control_delay_samples, a.sensors.encoder_latency_samples) for a in alts] == [(1, 1), (1, 2)]
    assert alts[0].document() | {"name": "x", "control_delay_samples": 0, "sensors": {}} == \
        sc.document() | {"name": "x", "control_delay_samples": 0, "sensors": {}}  # nothing else moved
    # ... unless the calibration, fitting its finalists on twice the screen's prefix, found them
    # over the tie there. unseen-play-latency again (2026-12-25, the same fold): (1, 1) and (1, 2)
    # at 0.90x and 0.88x on the first prefix (the whole runs later put them at 1.14x and dropped
    # (1, 2) at 4.1x: the model's drift, not its timing): both stay.
    cont = {"stage_samples": [1002, 2004, 4008, 8001],
            "costs": {"1,0": [3944.8, 7844.6, 21048.6, 58896.6], "1,1": [3543.4, 6854.6, 28939.0, 67222.1],
                      "1,2": [3483.6, 32044.0]}}
    ev_c = integer_evidence(_searched("inadequate", 1, 0, 58896.6, {1: 2297.0}, {0: 5117.6}, screened=screened,
                                      continued=cont))
    assert ev_c is not None and ev_c["continued"] == cont
    kept = unpinned_integers(ev_c)
    assert [(u["sensors.encoder_latency_samples"], round(u["first_stage_ratio"], 3)) for u in kept] == [(1, 0.898), (2, 0.883)]
    far = {**cont, "costs": {**cont["costs"], "1,1": [1.11 * 3944.8, 6854.6]}}
    assert [u["sensors.encoder_latency_samples"] for u in unpinned_integers({**ev_c, "continued": far})] == [2]
    # spool55-latency-sag-drift (the rig has (1, 1)): (1, 2) screened at 0.745x, but 3.2x the
    # fitted pair's cost on the first prefix, as was (1, 0) at 4.3x: no alternative
    s55 = {"1,0": 110601.0, "1,1": 96387.4, "1,2": 71777.1, "2,1": 112141.0, "0,1": 188412.0}
    c55 = {"stage_samples": [1002, 2004, 4008, 8001],
           "costs": {"1,0": [242497.3], "1,1": [56042.7, 477983.9, 2331731.6, 8805946.6], "1,2": [181367.0]}}
    ev55 = integer_evidence(_searched("inadequate", 1, 1, 8805946.6, {1: 71777.1}, {2: 71777.1}, screened=s55,
                                      continued=c55))
    assert [u["control_delay_samples"] for u in unpinned_integers({**ev55, "continued": None})] == [1]  # screen only
    assert unpinned_integers(ev55) == []


def test_later_rounds_read_round_0s_search_of_the_integers():
    """Round 0's first-fold fits searched the integers: their evidence goes to the structure
    report (the searching candidate's) and into round.json; a later round, whose fits held the
    integers, reads it from there (`evidence_from_round`); a candidate that searched anew in this
    round uses its own."""
    searched = _searched("inadequate", 1, 0, 5.9e4, {1: 2.3e3}, {0: 5.1e3}, screened={"1,0": 2140.0, "1,1": 1950.0})
    held = _calibration("inadequate")
    report = {"chosen": "first-order spool", "integers": {"values": {}, "searched_by": "first-order spool"}}
    zero = attach_integer_evidence(report, {"first-order spool": searched, "second-order spool": held}, [])
    assert set(zero) == {"first-order spool"} and report["integers"]["evidence"] == integer_evidence(searched)
    assert "evidence_from_round" not in report["integers"]
    record = {"round": 0, "integer_evidence": json.loads(json.dumps(zero))}
    later = {"chosen": "first-order spool", "integers": {"values": {}, "searched_by": "first-order spool"}}
    attach_integer_evidence(later, {"first-order spool": held}, [record])
    assert later["integers"]["evidence"] == zero["first-order spool"] and later["integers"]["evidence_from_round"] == 0
    anew = {"chosen": "second-order spool", "integers": {"values": {}, "searched_by": "second-order spool"}}
    both = attach_integer_evidence(anew, {"second-order spool": searched}, [record])
    assert set(both) == {"first-order spool", "second-order spool"} and "evidence_from_round" not in anew["integers"]
    old = {"chosen": "first-order spool", "integers": {"values": {}, "searched_by": "first-order spool"}}
    attach_integer_evidence(old, {"first-order spool": held}, [{"round": 0}])  # a round 0 that kept none
    assert old["integers"]["evidence"] is None


def test_later_rounds_hold_the_integers_round_0_found():
    """`held`: a candidate with integers from an earlier round fits with them set in its base
    and never searches them; one without searches as in round 0."""
    base = preset("rig-30m")
    common = {"truth_factors.bulk_modulus": {"low": 0.3, "high": 3.0},
              "control_delay_samples": {"low": 0, "high": 3}, "sensors.encoder_latency_samples": {"low": 0, "high": 2}}
    cands = spool_candidates(base, common)
    held = {c.name: {"control_delay_samples": 1 + (i % 2), "sensors.encoder_latency_samples": i % 3}
            for i, c in enumerate(cands) if c.name != "second-order spool"}
    calls = []

    def calibrate(doc, texts):
        name = next(c.name for c in cands if set(doc["parameters"]) | set(common) == set(c.parameters))
        searched = "control_delay_samples" in doc["parameters"]
        calls.append((name, searched, doc["base"].get("control_delay_samples"),
                      doc["base"].get("sensors", {}).get("encoder_latency_samples")))
        result = {"fit": {}, "holdout": {h: {"angle_rmse_deg": 0.00078} for h in doc["holdout"]}, "parameters": {}}
        if searched:
            result["parameters"] = {"control_delay_samples": {"estimate": 3},
                                    "sensors.encoder_latency_samples": {"estimate": 0}}
        return result

    spec = {"base": base.model_dump(mode="json"), "noise": {"angle_deg": 0.0027}}
    _, report = choose_structure(spec, base, ["a", "b"], ["c"], {}, common, calibrate, held=held)
    assert {n for n, searched, *_ in calls if searched} == {"second-order spool"}
    for name, searched, delay, latency in calls:
        if not searched:
            assert (delay, latency) == (held[name]["control_delay_samples"], held[name]["sensors.encoder_latency_samples"])
    ints = {e["name"]: e["integers"] for e in report["candidates"]}
    assert ints["second-order spool"] == {"control_delay_samples": 3, "sensors.encoder_latency_samples": 0}
    assert all(ints[n] == held[n] for n in held)


def tiny_job() -> dict:
    sc = preset("paper-30m").document() | {"duration_s": 2.0, "name": "tiny"}
    sc["reference"] = {**sc["reference"], "target_deg": 40.0, "move_time_s": 1.5}
    sc["limits"] = {"max_angle_deg": 40.3, "in_place_low_deg": 39.8, "in_place_high_deg": 40.2}  # both gain sets safe
    return {"name": "t", "controller": "absmc", "scenarios": [sc], "seed": 0,
            "constraints": {"u_tv_max": 0.6, "angle_margin_deg": 0.1}}


def test_gains_that_ran_safely_are_kept_unless_new_ones_are_safe_and_predicted_better():
    """`keep_proven` on a real job: newly tuned gains replace the ones a logged run proved only
    when judged safe and better on the calibrated (first) scenario; otherwise the proven gains
    are deployed (safe), with the logged run and both predictions in the reason."""
    spec = parse_job(tiny_job())
    sim, exp = gainset_for(spec, PAPER_SIMULATION_GAINS), gainset_for(spec, PAPER_EXPERIMENT_GAINS)
    rmse = {k: next(iter(g["metrics"].values()))["rmse_deg"] for k, g in (("sim", sim), ("exp", exp))}
    assert rmse["sim"] != rmse["exp"] and exp["search"]["kept"] == "given gains, not searched"
    better, worse = ("sim", "exp") if rmse["sim"] < rmse["exp"] else ("exp", "sim")
    gs = {"sim": sim, "exp": exp}
    gains = {"sim": PAPER_SIMULATION_GAINS, "exp": PAPER_EXPERIMENT_GAINS}
    comparison = [{"run": "run-3.csv", "measured": {"rmse_deg": 0.01, "max_deg": 95.0}}]
    previous = {"round": 0}

    def keep(new: str, proven: str, safe: bool = True, refuted: tuple[str, ...] = ()):
        return keep_proven(gs[new], safe, "new ok", {}, gains[proven], spec, job_scenarios(spec), previous,
                           comparison, lambda _m: None, refuted)

    g, safe, why, _, kept, steps = keep(better, worse)
    assert kept is None and steps is None and safe and g["gains"] == gs[better]["gains"] and "against" in why
    g, safe, why, _, kept, steps = keep(worse, better)
    assert kept == 0 and steps is None and safe and g["gains"] == gs[better]["gains"] and "run-3.csv" in why
    # new gains not safe: steps toward them from the proven ones are judged, the first safe one
    # predicted better deployed, else the proven gains stay
    g, safe, why, _, kept, steps = keep(better, worse, safe=False)
    assert steps is not None and steps["tuned_gains"] == gs[better]["gains"] and steps["tried"]
    assert safe and "not safe (new ok)" in why and steps["deployed_fraction"] == 0.5  # half way is safe and better
    half = blend(gains[worse], gains[better], 0.5)
    assert kept is None and {k: g["gains"][k] for k in half} == pytest.approx(half) and "a step 0.5" in why
    assert steps["tried"][-1]["safe"] and steps["tried"][-1]["objective_deg"] < rmse[worse]
    # ... but not when the rig refuted a model-error corner: the proven gains stay
    g, safe, why, _, kept, steps = keep(better, worse, safe=False, refuted=("cal-delay+1",))
    assert steps is None and kept == 0 and g["gains"] == gs[worse]["gains"] and "refuted model-error corners (cal-delay+1)" in why


def test_measured_tracking_holds_the_valve_wear():
    """A logged run's u_tv is the total variation of its logged command (the rig's own)."""
    text = log_run("in-family", paper_gains(), reference=REFS[0][0], seed=1, substeps=4, duration_s=2.0)
    run = parse_recording(text, "r.csv", 0.001)
    sc = preset("rig-30m")
    m = measured_tracking(run, sc.reference, sc.limits)
    assert m["u_tv"] == pytest.approx(float(sum(abs(b - a) for a, b in zip(run.command_m3_per_s[:-1],
                                                                           run.command_m3_per_s[1:], strict=True))))
    assert m["u_tv"] > 0


def test_replay_misfit_is_the_worst_angle_residual():
    """The misfit that refuses a round: the largest angle residual RMS over every run."""
    cal = {"adequacy": {"runs": {"a": {"angle": {"rms": 0.02}}, "b": {"angle": {"rms": 0.27}, "pressure": {"rms": 9}},
                                 "c": {"pressure": {"rms": 1.0}}}}}
    assert replay_misfit_deg(cal) == 0.27
    assert replay_misfit_deg({"adequacy": {"runs": {}}}) is None


SHORT = [({"target_deg": 60, "move_time_s": 3}, 4), ({"target_deg": 45, "move_time_s": 2.5}, 5),
         ({"target_deg": 50, "move_time_s": 3}, 6)]


@pytest.mark.slow
@pytest.mark.acceptance
def test_a_small_round_keeps_the_hard_constraints_on_the_rig(tmp_path, capsys, monkeypatch):
    """A CI-sized round on the in-family rig (three 4 s runs, one held out: one fold per
    candidate structure; a 20 s search): the gains it calls safe keep every hard constraint and
    u_tv <= 0.3 on the rig itself (judged by the reference simulator), and beat the paper's.
    One whole-run fit, of the structure chosen after the drops (they read the fold fits).
    The full-size rounds on every test rig: `python -m bench.campaign`."""
    import tuner.campaign as campaign

    runs = {f"run-{i}.csv": log_run("in-family", paper_gains(), reference=ref, seed=seed, duration_s=4.0, substeps=4)
            for i, (ref, seed) in enumerate(SHORT)}
    spec = "base: rig-30m\nholdout: [run-2.csv]\ntuning: {budget: {max_wall_s: 20, max_simulations: 3000}}\n"
    d = folder(tmp_path, runs, spec)
    out = tmp_path / "gains.json"
    calibrations: list[dict] = []
    real = campaign.run_calibration

    def traced(doc, texts, **kw):  # the real calibration, each spec it is handed recorded
        calibrations.append(doc)
        return real(doc, texts, **kw)

    monkeypatch.setattr(campaign, "run_calibration", traced)
    import tuner.objective as objective

    prefetched: list = []  # the models the round compiles during the whole-run fit ...
    built: list = []  # ... and the ones its tunings' objectives build (every scenario, draws too)
    real_prefetch, real_build = campaign.prefetch_models, objective.build_models
    monkeypatch.setattr(campaign, "prefetch_models", lambda keys: (prefetched.append(list(keys)),
                                                                   real_prefetch(prefetched[-1]))[1])
    monkeypatch.setattr(objective, "build_models", lambda keys, *a: (built.append(list(keys)),
                                                                     real_build(built[-1], *a))[1])
    code = main(["campaign", str(d), "-o", str(out)])
    assert code in (0, 1)
    assert len(prefetched) == 1 and built
    fine = {dataclasses.replace(k, substeps=FINE_FACTOR * k.substeps) for k in built[0]}
    assert set(built[0]) | fine == set(prefetched[0])  # the tuning's structures, at 2 and 8 substeps
    assert "scenarios + 6 draws (search wall" in capsys.readouterr().err  # the progress names the job's draws
    finals = [doc for doc in calibrations if "polish_evaluations" in doc]  # `final_spec`'s whole-run fits
    assert calibrations[-1] is finals[0] and len(finals) == 1
    structure = json.loads((d / "rounds" / "0" / "gains.json").read_text())["campaign"]["structure"]
    scored = {c["name"]: c for c in structure["candidates"]}
    assert sorted(finals[0]["parameters"]) == sorted(
        p for p in scored[structure["chosen"]]["parameters"] if p not in structure["integers"]["values"])
    rounds = d / "rounds" / "0"
    assert {p.name for p in rounds.iterdir()} >= {"calibrated.json", "gains.json", "report.md", "fit.png", "round.json"}
    if code == 1:
        assert not out.exists()
        pytest.fail("the small round found no gains it could call safe: " + (rounds / "report.md").read_text()[:300])
    doc = json.loads(out.read_text())
    assert doc["schema"] == "gainset/v1" and doc["campaign"]["round"] == 0 and doc["campaign"]["safe"]
    assert doc["campaign"]["structure"]["scored_on"] == "holdout"
    assert doc["campaign"]["structure"]["chosen"] and doc["campaign"]["adequacy"]["verdict"]
    on_rig = judge("in-family", doc["gains"])
    assert on_rig["ok"], on_rig
    assert on_rig["rmse_deg"] < judge("in-family", paper_gains())["rmse_deg"]


def test_the_report_lists_the_steps_toward_the_tuned_gains():
    """report.md's table of the steps judged from the proven gains, and which one is deployed."""
    steps = {"from_round": 0, "tuned_gains": {"k1": 300.0}, "tuned_reason": "mc-1: max 95.24 deg above 95.15",
             "tried": [{"fraction": 0.5, "gains": {"k1": 270.0}, "safe": False, "reason": "delay+1: max 95.4 | u_tv",
                        "objective_deg": 0.1},
                       {"fraction": 0.25, "gains": {"k1": 255.0}, "safe": True, "reason": "ok", "objective_deg": 0.2}],
             "deployed_fraction": 0.25}
    cal = {"adequacy": {"verdict": "inadequate", "runs": {}, "interval_inflation": 1.0}, "parameters": {}}
    structure = {"chosen": "second-order spool", "reason": "lowest score", "scored_on": "run-3.csv", "candidates": []}

    def report(s):
        gs = {"gains": {"k1": 255.0}, "campaign": {"safe": True, "reason": "a step", "predicted": {}, "margin_deg": 0.1,
                                                   "steps_toward_tuned": s}}
        return report_md(1, cal, gs, structure, [])

    text = report(steps)
    assert "## Steps toward the tuned gains" in text and "the step 0.25 is deployed" in text
    assert "| 0.5 | no | 0.1 | delay+1: max 95.4 / u_tv |" in text and "| 0.25 | yes | 0.2 | ok |" in text
    assert "none was safe" in report({**steps, "deployed_fraction": None})
    assert "Steps toward" not in report(None)
    unpinned = [{"control_delay_samples": 1, "sensors.encoder_latency_samples": 1, "screen_ratio": 0.911}]
    gs = {"gains": {"k1": 255.0}, "campaign": {"safe": True, "reason": "ok", "predicted": {}, "margin_deg": 0.1,
                                               "integers_unpinned": unpinned}}
    assert "cannot tell the fitted delay and latency from delay 1 with latency 1 (screened at 0.911x)" in \
        report_md(1, cal, gs, structure, [])
    assert "cannot tell" not in text
    assert "at its bound" not in text


def test_the_report_says_what_to_change_when_the_friction_ends_at_the_bases_bound():
    """A static force fitted at its lower bound (the base's static friction: unseen-50m-sag-asym's
    500 N against the base's 600) or a Coulomb force at its upper one: report.md marks the
    parameter and says which way to move the base's `static_n`; inside its box, nothing."""
    structure = {"chosen": "first-order spool", "reason": "lowest score", "scored_on": "holdout", "candidates": []}
    gs = {"gains": {"k1": 255.0}, "campaign": {"safe": True, "reason": "ok", "predicted": {}, "margin_deg": 0.03}}

    def cal(static: float, coulomb: float) -> dict:
        def prm(est: float, lo: float, hi: float) -> dict:
            at = min(est - lo, hi - est) <= 1e-6 * (hi - lo)
            return {"estimate": est, "ci95": [est - 1.0, est + 1.0], "bounds": [lo, hi], "at_bound": at}
        return {"adequacy": {"verdict": "adequate", "runs": {}, "interval_inflation": 1.0},
                "parameters": {"friction.coulomb_n": prm(coulomb, 0.0, 600.0),
                               "friction.static_n": prm(static, 600.0, 1800.0)}}

    low = report_md(0, cal(600.0, 291.5), gs, structure, [])
    assert "| friction.static_n | 600 | [599, 601] (at its bound) |" in low
    assert "friction.static_n ended at its lower bound, 600 N" in low and "smaller `friction.static_n`" in low
    assert bound_advice(cal(600.0, 291.5)) and "larger" not in low
    high = report_md(0, cal(900.0, 600.0), gs, structure, [])
    assert "friction.coulomb_n ended at its upper bound, 600 N" in high and "larger `friction.static_n`" in high
    assert bound_advice(cal(1800.0, 300.0)) == []  # the static force's upper bound is not the base's
    assert bound_advice(cal(700.0, 300.0)) == [] and "at its bound" not in report_md(0, cal(700.0, 300.0), gs,
                                                                                         structure, [])
    # The box since 2026-12-25: the Coulomb force and the excess each in [0, 2 x the base's 600 N]
    # (common_parameters); at 0 they are the physics' ends (no friction, no stiction peak), no advice.

    def box(coulomb: float, excess: float) -> dict:
        def prm(est: float) -> dict:
            return {"estimate": est, "ci95": [est - 1.0, est + 1.0], "bounds": [0.0, 1200.0],
                    "at_bound": est in (0.0, 1200.0)}
        return {"parameters": {"friction.coulomb_n": prm(coulomb), "friction.static_excess_n": prm(excess)}}

    assert common_parameters(preset("rig-30m"))["friction.static_excess_n"] == {"low": 0.0, "high": 1200.0}
    assert "friction.static_n" not in common_parameters(preset("rig-30m"))
    assert bound_advice(box(300.0, 0.0)) == [] == bound_advice(box(0.0, 0.0)) == bound_advice(box(300.0, 200.0))
    (line,) = bound_advice(box(300.0, 1200.0))
    assert "friction.static_excess_n ended at its upper bound, 1200 N" in line and "larger `friction.static_n`" in line
