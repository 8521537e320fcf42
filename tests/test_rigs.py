"""The tests' rigs (tests/rigs.py) and the unmodelled effects of the reference (issue 17).

* each unmodelled effect alone changes the closed loop measurably, and is off when absent: no
  argument, None, {} and every effect at its neutral values give the plain plant bit for bit;
* log_run's CSV parses with the product's parser and holds exactly what the controller read;
* judge agrees with the reference at the substeps it reports, and those substeps are converged;
* every stored optimum (tests/rigs/<name>.json) reproduces, keeps every hard constraint and
  u_tv <= 0.3 on its rig, has Q positive definite and beats the paper's experimental gains there.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from models.certificate import certify
from models.scenario import Scenario
from tests import rigs
from tests.reference_model import (
    PAPER_EXP_GAINS,
    PRESETS,
    UNMODELLED_KEYS,
    design_thetas,
    simulate_reference,
)
from tuner.recordings import parse_recording

SHORT_S = 2.0  # seconds simulated by the effect tests (the move's first third)
GAINS = dict(PAPER_EXP_GAINS, eta=20.0, phi_b=0.5)


def _short(doc: dict) -> dict:
    doc = copy.deepcopy(doc)
    doc["duration_s"] = SHORT_S
    return doc


def _rig30() -> dict:
    return _short(PRESETS["rig-30m"])


def _second_order(doc: dict) -> dict:
    doc = copy.deepcopy(doc)
    doc["valve"]["natural_frequency_hz"] = 70.0
    doc["sensors"]["pressure_lag_s"] = 5e-4
    doc["sensors"]["encoder_latency_samples"] = 1
    return doc


ARRAYS = ("phi_deg", "u", "xp", "PL_pa", "angle_meas_deg", "pressure_meas_mpa")

# Each effect at a strength a rig might have, and at its neutral values.
EFFECTS = {
    "supply_sag": ({"gain": 0.3, "time_constant_s": 0.02}, {"gain": 0.0, "time_constant_s": 0.02}),
    "viscosity_drift": ({"damping_rate_per_s": -0.1, "leakage_rate_per_s": 0.2},
                        {"damping_rate_per_s": 0.0, "leakage_rate_per_s": 0.0}),
    "flow_gain_asymmetry": ({"opening_factor": 0.85, "closing_factor": 1.0},
                            {"opening_factor": 1.0, "closing_factor": 1.0}),
    "friction_asymmetry": ({"opening_factor": 1.5, "closing_factor": 0.5},
                           {"opening_factor": 1.0, "closing_factor": 1.0}),
    "linkage_play": ({"gap_deg": 0.05, "smoothing_force_n": 100.0}, {"gap_deg": 0.0, "smoothing_force_n": 100.0}),
}


def _same(a: dict, b: dict) -> None:
    for key in ARRAYS:
        assert np.array_equal(a[key], b[key], equal_nan=True), key
    assert a["metrics"] == b["metrics"]


def test_every_effect_is_tested() -> None:
    assert set(EFFECTS) == set(UNMODELLED_KEYS)


@pytest.fixture(scope="module")
def plain() -> dict:
    return simulate_reference(_rig30(), GAINS, substeps=2)


@pytest.mark.parametrize("effect", sorted(EFFECTS))
def test_effect_alone_changes_the_run(effect: str, plain: dict) -> None:
    on, _ = EFFECTS[effect]
    res = simulate_reference(_rig30(), GAINS, substeps=2, unmodelled={effect: on})
    m0, m1 = plain["metrics"], res["metrics"]
    assert not m1["diverged"]
    # The true (cover) angle moves by more than two encoder counts somewhere, the command too.
    assert np.max(np.abs(res["phi_deg"] - plain["phi_deg"])) > 2 * 0.0027
    assert np.max(np.abs(res["u"] - plain["u"])) > 1e-3 * 6.667e-4
    assert abs(m1["rmse_deg"] - m0["rmse_deg"]) > 0.003 * m0["rmse_deg"]  # play: 0.5 %, the others 2-90 %


@pytest.mark.parametrize("effect", sorted(EFFECTS))
def test_effect_at_neutral_values_is_the_plain_plant(effect: str, plain: dict) -> None:
    _, neutral = EFFECTS[effect]
    _same(simulate_reference(_rig30(), GAINS, substeps=2, unmodelled={effect: neutral}), plain)


@pytest.mark.parametrize("unmodelled", [None, {}])
def test_absent_is_off_bit_for_bit(unmodelled: dict | None, plain: dict) -> None:
    _same(simulate_reference(_rig30(), GAINS, substeps=2, unmodelled=unmodelled), plain)
    _same(simulate_reference(_rig30(), GAINS, 2, "rk4", unmodelled), plain)


def test_neutral_effects_together_on_a_section14_plant() -> None:
    doc = _second_order(_rig30())
    neutral = {k: v[1] for k, v in EFFECTS.items()}
    _same(simulate_reference(doc, GAINS, substeps=2, unmodelled=neutral), simulate_reference(doc, GAINS, substeps=2))


def test_supply_sags_with_the_flow() -> None:
    res = simulate_reference(_rig30(), GAINS, substeps=2, unmodelled={"supply_sag": {"gain": 0.3}})  # static
    ps = 2e7
    assert res["supply_pa"][0] == ps  # at rest: the full supply
    assert np.all(res["supply_pa"] <= ps)
    assert res["supply_pa"][1000:].max() < ps  # the cover moving: the supply is down
    assert res["supply_pa"].min() < 0.95 * ps


def test_drift_forms_differ_and_a_linear_factor_must_stay_positive() -> None:
    lin = {"damping_rate_per_s": -0.1, "leakage_rate_per_s": 0.2}
    a = simulate_reference(_rig30(), GAINS, substeps=2, unmodelled={"viscosity_drift": lin})
    b = simulate_reference(_rig30(), GAINS, substeps=2, unmodelled={"viscosity_drift": dict(lin, form="exp")})
    assert np.max(np.abs(a["phi_deg"] - b["phi_deg"])) > 0
    with pytest.raises(ValueError, match="damping_rate_per_s"):
        simulate_reference(_rig30(), GAINS, substeps=2, unmodelled={"viscosity_drift": {"damping_rate_per_s": -0.6}})


def test_linkage_play_offsets_the_cover_by_the_load() -> None:
    gap = 0.05
    res = simulate_reference(_rig30(), GAINS, substeps=2,
                             unmodelled={"linkage_play": {"gap_deg": gap, "smoothing_force_n": 1.0}})
    offset = np.degrees(res["xp"] - res["cover_m"]) / 0.3  # deg of cover angle
    # The load opposes the opening throughout this part of the move: the cover sits gap/2 behind.
    assert np.allclose(offset, gap / 2, atol=1e-9)
    assert np.allclose(res["phi_deg"], np.degrees(res["cover_m"] / 0.3))


def test_unknown_effects_and_fields_are_refused() -> None:
    with pytest.raises(ValueError, match="unmodelled.backlash"):
        simulate_reference(_rig30(), GAINS, unmodelled={"backlash": {"gap_deg": 0.1}})
    with pytest.raises(ValueError, match="unmodelled.supply_sag.gian"):
        simulate_reference(_rig30(), GAINS, unmodelled={"supply_sag": {"gian": 0.1}})


# ---------------------------------------------------------------------------------------------
# The rigs
# ---------------------------------------------------------------------------------------------


def test_the_set_of_rigs() -> None:
    assert len(rigs.IN_FAMILY) == 1 and not rigs.RIGS[rigs.IN_FAMILY[0]].unmodelled
    assert len(rigs.OUTSIDE) >= 4 and len(rigs.UNSEEN) >= 2
    section14 = ("natural_frequency_hz", "pressure_lag_s", "encoder_latency_samples")

    def kind(name: str) -> frozenset[str]:
        doc = rigs.RIGS[name].scenario
        present = {f for f in section14 if f in doc["valve"] or f in doc["sensors"]}
        return frozenset(rigs.RIGS[name].unmodelled) | present

    kinds = [kind(n) for n in rigs.OUTSIDE]
    assert len(set(kinds)) == len(kinds)  # of different kinds
    used = set().union(*(rigs.RIGS[n].unmodelled for n in rigs.OUTSIDE + rigs.UNSEEN))
    assert used == set(UNMODELLED_KEYS)
    for name, rig in rigs.RIGS.items():
        assert rig.scenario["name"] == name
        Scenario.model_validate(rig.document())  # a scenario the product accepts (spec 12/14 fields)


def beyond_the_product(unmodelled: dict) -> set[str]:
    """The unmodelled effects the product's scenario fields cannot express (docs/model.md models a
    direction-dependent flow gain, a quasi-static sag, linear drift and quasi-static linkage play)."""
    out = {k for k in unmodelled if k in ("friction_asymmetry",)}
    if unmodelled.get("supply_sag", {}).get("time_constant_s", 0.0) > 0:
        out.add("supply_sag with a time constant")
    if unmodelled.get("viscosity_drift", {}).get("form") == "exp":
        out.add("exponential drift")
    return out


def test_rigs_outside_the_family_hold_what_the_product_cannot_model() -> None:
    """Every outside rig, and every unseen one but the one the product's family grew to hold,
    has an effect the product cannot express: the campaign's gains are judged on such rigs."""
    inside = {"unseen-50m-sag-asym"}  # static sag, flow asymmetry, linear drift: all modelled now
    for name in rigs.OUTSIDE + rigs.UNSEEN:
        found = beyond_the_product(rigs.RIGS[name].unmodelled)
        assert bool(found) == (name not in inside), (name, found)
    assert len([n for n in rigs.UNSEEN if n not in inside]) >= 2


def test_log_run_parses_and_holds_what_the_controller_read() -> None:
    rig = rigs.RIGS["spool55-latency-sag-drift"]  # pressure lag and encoder latency
    ref = {"target_deg": 60, "move_time_s": 4}
    text = rigs.log_run(rig, PAPER_EXP_GAINS, reference=ref, seed=3, duration_s=1.0)
    assert text.splitlines()[0] == "t_s,command_m3_per_s,angle_deg,load_pressure_mpa"
    rec = parse_recording(text, "run.csv", rig.scenario["sample_time_s"])
    res = rigs.run(rig, PAPER_EXP_GAINS, substeps=8, reference=ref, seed=3, duration_s=1.0)
    assert rec.n_samples == 1000
    assert np.array_equal(rec.t_s, res["t"])
    assert np.array_equal(rec.command_m3_per_s, res["u"])
    assert np.array_equal(rec.angle_deg, res["angle_meas_deg"])
    assert np.array_equal(rec.load_pressure_mpa, res["pressure_meas_mpa"])
    # The reading: the quantised cover angle one sample late (the encoder latency).
    q = rig.scenario["sensors"]["encoder_resolution_deg"]
    quantised = np.round(res["phi_deg"] / q) * q
    assert np.allclose(rec.angle_deg[1:], quantised[:-1], atol=1e-9)
    assert np.max(np.abs(rec.angle_deg - res["phi_deg"])) > q  # not the true angle
    # The reference override took: 60 deg in 4 s rises faster than 95 in 6 s early on.
    base = rigs.run(rig, PAPER_EXP_GAINS, substeps=8, seed=3, duration_s=1.0)
    assert not np.array_equal(res["phi_d_deg"], base["phi_d_deg"])
    # The seed is the pressure noise's.
    other = parse_recording(rigs.log_run(rig, PAPER_EXP_GAINS, reference=ref, seed=4, duration_s=1.0), "b", 1e-3)
    assert not np.array_equal(other.load_pressure_mpa, rec.load_pressure_mpa)


def test_judge_agrees_with_the_reference_at_converged_substeps() -> None:
    rig = rigs.RIGS["in-family"]
    m = rigs.judge(rig, PAPER_EXP_GAINS)
    n = m["substeps"]
    ref = simulate_reference(rig.document(), PAPER_EXP_GAINS, substeps=n)["metrics"]
    assert {k: m[k] for k in ref} == ref
    half = simulate_reference(rig.document(), PAPER_EXP_GAINS, substeps=n // 2)["metrics"]
    assert abs(half["rmse_deg"] - ref["rmse_deg"]) <= 0.005 * ref["rmse_deg"]
    assert m["constraints"] == rigs.hard_constraints(ref)
    # The paper's experimental gains chatter on this rig (2-sample delay): u_tv over 0.3.
    assert m["u_tv"] > rigs.U_TV_MAX and not m["constraints"]["u_tv"] and not m["ok"]
    assert m["ok"] == all(m["constraints"].values())


def test_judge_reads_the_cover_angle() -> None:
    rig = rigs.RIGS["play-drift"]
    res = rigs.run(rig, PAPER_EXP_GAINS, substeps=4)
    assert np.array_equal(res["phi_deg"], np.degrees(res["cover_m"] / 0.3))
    assert np.max(np.abs(res["phi_deg"] - np.degrees(res["xp"] / 0.3))) > 0.01


def test_hard_constraints() -> None:
    ok = {"diverged": False, "max_deg": 95.1, "final_err_deg": 0.05, "u_tv": 0.2}
    assert all(rigs.hard_constraints(ok).values())
    assert not rigs.hard_constraints(dict(ok, max_deg=95.21))["max_angle"]
    assert not rigs.hard_constraints(dict(ok, final_err_deg=-0.21))["final_in_band"]
    assert not rigs.hard_constraints(dict(ok, u_tv=0.31))["u_tv"]
    assert not any(rigs.hard_constraints({"diverged": True, "max_deg": None, "final_err_deg": None,
                                          "u_tv": None}).values())


# ---------------------------------------------------------------------------------------------
# The stored optima
# ---------------------------------------------------------------------------------------------

STORED = rigs.stored_optima()


def test_optima_are_stored_for_every_rig() -> None:
    missing = sorted(set(rigs.RIGS) - set(STORED))
    assert not missing, f"no stored optimum for {missing}: python -m bench.rig_optimum --rig NAME"


@pytest.mark.slow  # 2 runs of the rig at its converged substeps: 3-20 s a rig
@pytest.mark.parametrize("name", STORED)
def test_stored_optimum_holds_on_its_rig_and_beats_the_paper(name: str) -> None:
    opt = rigs.rig_optimum(name)
    assert opt["rig"] == name
    gains, stored = opt["gains"], opt["metrics"]
    th1 = design_thetas(rigs.RIGS[name].scenario["nominal"])[0]
    cert = certify("absmc", gains, th1)
    assert cert.admissible and cert.q_min_eig > 0
    n = stored["substeps"]
    m = rigs.run(name, gains, substeps=n)["metrics"]  # reproduces at the stored substeps
    assert m["rmse_deg"] == pytest.approx(stored["rmse_deg"], rel=1e-9)
    assert m["max_deg"] == pytest.approx(stored["max_deg"], abs=1e-9)
    c = rigs.hard_constraints(m)
    assert all(c.values()), c
    assert m["u_tv"] <= rigs.U_TV_MAX
    paper = rigs.run(name, PAPER_EXP_GAINS, substeps=opt["paper_experimental"]["metrics"]["substeps"])["metrics"]
    assert paper["rmse_deg"] == pytest.approx(opt["paper_experimental"]["metrics"]["rmse_deg"], rel=1e-9)
    assert m["rmse_deg"] < paper["rmse_deg"]


def test_the_optimum_search_starts_from_the_gains_a_campaign_deployed_and_held(tmp_path) -> None:
    """`bench.rig_optimum --bench SUMMARY.json` adds, for the rig searched, every round's gains
    that held on it (only those), clipped into the search's bounds (an adaptation rate of 0 at its
    lower bound, a switching term left out at the start's)."""
    import json

    from bench.rig_optimum import PARAMS, START, start_points

    summary = tmp_path / "bench.json"
    summary.write_text(json.dumps({"rows": [
        {"rig": "in-family", "round": 0, "gains": {**rigs.paper_gains(), "k1": 300.0, "tau2": 0.0}, "ok_on_rig": True},
        {"rig": "in-family", "round": 1, "gains": {**rigs.paper_gains(), "k1": 301.0}, "ok_on_rig": False},
        {"rig": "asymmetric", "round": 0, "gains": {**rigs.paper_gains(), "k1": 302.0}, "ok_on_rig": True},
        {"rig": "in-family", "round": 1, "gains": None, "ok_on_rig": False}]}))
    got = start_points("paper", tmp_path, "in-family", [summary])
    assert list(got) == ["paper", "campaign:bench.json:round-0"]
    start = got["campaign:bench.json:round-0"]
    low = {p: lo for p, lo, _ in PARAMS}
    assert start["k1"] == 300.0 and start["tau2"] == low["tau2"] and start["eta"] == START["eta"]
    assert set(start) == set(low)
