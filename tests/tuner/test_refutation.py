"""Corners a run logged with the last round's gains refutes (`tuner.refutation.refute_corners`)."""

from models.scenario import preset, scenario_from_document
from tuner.gains import PAPER_EXPERIMENT_GAINS
from tuner.refutation import refute_corners
from tuner.simulate import simulate_many

GAINS = dict(PAPER_EXPERIMENT_GAINS)


def scenarios():
    base = preset("rig-30m")
    doc = base.document()
    late = scenario_from_document({**doc, "name": "late", "control_delay_samples": base.control_delay_samples + 1})
    slow = scenario_from_document({**doc, "name": "slow",
                                   "valve": {**doc["valve"], "time_constant_s": 1.5 * base.valve.time_constant_s}})
    return base, [late, slow]


def max_deg(sc):
    return simulate_many(sc, [GAINS])[0]["max_deg"]


def test_a_corner_predicting_the_gains_past_the_rig_by_more_than_the_margin_is_refuted():
    base, corners = scenarios()
    nominal, late, slow = max_deg(base), *map(max_deg, corners)
    measured = nominal + 0.01  # the model predicted the run within half the margin
    margin = 0.1
    assert late - measured > margin > slow - measured  # the extra sample of delay overshoots, the slow spool not
    kept, ev = refute_corners(base, corners, GAINS, [measured], margin)
    assert [sc.name for sc in kept] == ["slow"] and ev["refuted"] == ["late"] and ev["model_agrees"]
    assert ev["predicted_max_deg"]["late"] == round(late, 4) and ev["threshold_deg"] == round(measured + margin, 4)
    # A second run that went higher, within the margin of the corner: it must be above every run.
    margin = 0.12
    higher = late - margin + 0.005
    assert late - measured > margin and abs(higher - nominal) <= margin / 2  # (what the check rests on)
    assert [sc.name for sc in refute_corners(base, corners, GAINS, [measured], margin)[0]] == ["slow"]
    kept, ev = refute_corners(base, corners, GAINS, [measured, higher], margin)
    assert len(kept) == 2 and ev["refuted"] == [] and ev["model_agrees"]


def test_nothing_is_refuted_when_the_model_itself_missed_the_run():
    base, corners = scenarios()
    measured = max_deg(base) + 0.08  # over half the margin from the calibrated model's prediction
    kept, ev = refute_corners(base, corners, GAINS, [measured], 0.1)
    assert len(kept) == 2 and ev["refuted"] == [] and ev["model_agrees"] is False and ev["threshold_deg"] is None


def test_no_runs_no_evidence():
    base, corners = scenarios()
    kept, ev = refute_corners(base, corners, GAINS, [], 0.1)
    assert kept == corners and ev == {}
