"""The search keeps its margin at the substeps a gain set reports (`Search._substep_gap`)."""

from models.scenario import load_scenario
from tuner.gains import PAPER_EXPERIMENT_GAINS
from tuner.jobspec import parse_job
from tuner.objective import Objective
from tuner.search import GAP_SLACK_DEG, Search
from tuner.simulate import simulate_many
from tuner.tune import tuning_scenarios

PAPER = dict(PAPER_EXPERIMENT_GAINS)
STIFF = dict(PAPER, k1=3 * PAPER["k1"], k2=3 * PAPER["k2"])  # overshoots: the largest angle matters


def roomy(name):
    """A preset with the angle limit at 96 deg: both gain sets feasible, so both are measured."""
    doc = load_scenario(name).document()
    return doc | {"name": f"{name}-roomy", "limits": doc["limits"] | {"max_angle_deg": 96.0}}


def job(**kw):
    doc = {"name": "gap", "scenarios": [roomy("rig-30m"), roomy("paper-ideal")], "constraints": {"angle_margin_deg": 0.0},
           "budget": {"max_simulations": 4000, "max_wall_s": 600}}  # affords the measurement
    return parse_job(doc | kw)


def test_the_converged_excess_of_the_largest_angle_joins_the_margin_and_kept_points_are_judged_again():
    spec = job()
    obj = Objective(spec.controller, tuning_scenarios(spec), spec.aggregation, spec.constraints)
    search = Search(spec, obj)
    evals = obj.evaluate([PAPER, STIFF])
    assert all(e.feasible for e in evals)
    search.best = evals[1]
    search.top = list(evals)
    search._substep_gap(evals)
    expected = []
    for k, sc in enumerate(obj.scenarios):
        conv = simulate_many(sc, [PAPER, STIFF])
        gap = max(c["max_deg"] - e.metrics[k]["max_deg"] for c, e in zip(conv, evals, strict=True))
        expected.append(gap + GAP_SLACK_DEG if gap > 0 else 0.0)
    assert expected[0] > GAP_SLACK_DEG  # rig-30m's friction and dead band: the 2-substep run is low
    assert obj.angle_offsets_deg == expected
    assert search.substep_gap["offsets_deg"] == [round(o, 6) for o in expected]
    again = obj.rescore(evals[1])
    assert again.metrics == evals[1].metrics
    excess = [m["max_deg"] - sc.limits.max_angle_deg + o for sc, m, o in zip(obj.scenarios, again.metrics, expected, strict=True)]
    assert again.violations["max_angle"] == max(excess)  # each scenario's excess moved by its offset
    assert all(t.feasible for t in search.top)  # infeasible ones are no longer finalists


def test_a_job_that_names_its_substeps_is_judged_at_them():
    spec = job(substeps=2)
    obj = Objective(spec.controller, tuning_scenarios(spec), spec.aggregation, spec.constraints, 2)
    search = Search(spec, obj)
    evals = obj.evaluate([STIFF])
    search.best = evals[0]
    search._substep_gap(evals)
    assert obj.angle_offsets_deg == [0.0, 0.0] and search.substep_gap == {}


def test_the_final_pick_is_made_at_the_substeps_the_gain_set_reports():
    """A finalist feasible at the search's 2 substeps but past the limit converged gives way to
    one that holds it there (`Search._converged_pick`)."""
    sharp = dict(PAPER, k1=2.5 * PAPER["k1"], k2=2.5 * PAPER["k2"])
    coarse = simulate_many("rig-30m", [sharp], substeps=2)[0]["max_deg"]
    conv = simulate_many("rig-30m", [sharp])[0]["max_deg"]
    assert conv > coarse + 1e-4  # the converged run overshoots further
    doc = load_scenario("rig-30m").document()
    limit = (coarse + conv) / 2  # between the two: feasible as searched, not as reported
    sc = doc | {"name": "tight", "limits": doc["limits"] | {"max_angle_deg": limit}}
    spec = job(scenarios=[sc])
    obj = Objective(spec.controller, tuning_scenarios(spec), spec.aggregation, spec.constraints)
    search = Search(spec, obj)
    a, b = obj.evaluate([sharp, PAPER])
    assert a.feasible and b.feasible  # both within the limit at 2 substeps
    search.best, search.top = a, [a, b]  # the search's pick: `a`
    search.history = [(10, float(a.objective))]
    search._converged_pick()
    assert search.converged_pick["feasible"] == [False, True] and search.converged_pick["kept"] == 1
    assert search.best.gains == b.gains
    assert search.history[-1][1] == b.objective  # the history ends at what the gain set reports
    # when the pick so far holds the limit converged too, it stays
    search.best, search.top = b, [a, b]
    search._converged_pick()
    assert search.best.gains == b.gains and search.converged_pick["kept"] == 0


def test_when_no_finalist_holds_converged_the_best_point_measured_to_hold_there_is_kept():
    """The gap measurement simulated `PAPER` at converged substeps (it held every constraint);
    the local phase's finalist `sharp` is past the limit converged: the search returns the point
    known to hold (`Search._verified_fallback`), not gains it cannot call safe."""
    sharp = dict(PAPER, k1=2.5 * PAPER["k1"], k2=2.5 * PAPER["k2"])
    coarse = simulate_many("rig-30m", [sharp], substeps=2)[0]["max_deg"]
    conv = simulate_many("rig-30m", [sharp])[0]["max_deg"]
    doc = load_scenario("rig-30m").document()
    sc = doc | {"name": "tight", "limits": doc["limits"] | {"max_angle_deg": (coarse + conv) / 2}}
    spec = job(scenarios=[sc])
    obj = Objective(spec.controller, tuning_scenarios(spec), spec.aggregation, spec.constraints)
    search = Search(spec, obj)
    a, b = obj.evaluate([sharp, PAPER])
    search.best = b
    search._substep_gap([b])
    assert [e.gains for e, _ in search.verified] == [b.gains]
    search.best, search.top, search.finalists = a, [a], []
    search._converged_pick()
    assert search.converged_pick["feasible"] == [False]
    assert search.best.gains == b.gains and search.best.feasible
    assert search.converged_pick["verified_fallback"]["objective"] == search.verified[0][1]
    # nothing measured to hold: the pick stays, and says so
    search = Search(spec, obj)
    search.best, search.top = a, [a]
    search._converged_pick()
    assert search.best.gains == a.gains and search.converged_pick["verified_fallback"] is None
