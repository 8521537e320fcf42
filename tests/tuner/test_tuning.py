"""The tuner's contract: certificate gate, budgets, determinism, bad specs."""

import json

import pytest

import tuner
from models.errors import InvalidInput
from models.scenario import preset
from tuner.jobspec import parse_job
from tuner.objective import Objective, aggregate
from tuner.tune import run_tuning, tuning_scenarios


def small_job(**kw):
    doc = {"name": "t", "scenarios": ["paper-ideal"], "budget": {"max_simulations": 200, "max_wall_s": 600}}
    doc.update(kw)
    return parse_job(doc)


def test_non_positive_definite_q_is_never_simulated():
    spec = small_job()
    obj = Objective("absmc", tuning_scenarios(spec))
    bad_q = {"k1": 1e-3, "k2": 1e-3, "k3": 1e-3, "c1": 1e-3, "c2": 1e-3, "tau2": 0, "tau3": 0, "tau4": 0, "b": 500}
    bad_gain = {"k1": 240, "k2": -150, "k3": 60, "c1": 40, "c2": 80, "tau2": 0, "tau3": 0, "tau4": 0, "b": 500}
    good = {"k1": 240, "k2": 150, "k3": 60, "c1": 40, "c2": 80, "tau2": 0, "tau3": 0, "tau4": 0, "b": 500}
    evals = obj.evaluate([bad_q, bad_gain, good])
    assert obj.rollouts == 1 and obj.simulations == 1 and obj.rejected == 2
    assert [e.admissible for e in evals] == [False, False, True]
    assert evals[0].metrics == [] and not evals[0].feasible and evals[2].feasible


def test_search_counts_rejections_and_stays_in_budget():
    spec = small_job()
    doc = run_tuning(spec)
    s = doc["search"]
    assert s["simulations"] <= 200
    # every trial that was simulated cost one rollout per scenario; rejected ones cost nothing
    assert s["rollouts"] + s["rejected_by_certificate"] >= s["trials"] - 1
    assert doc["objective"]["feasible"] and doc["certificate"]["admissible"]


def test_same_spec_and_seed_give_the_same_gains():
    a = run_tuning(small_job(seed=3))
    b = run_tuning(small_job(seed=3))
    c = run_tuning(small_job(seed=4))
    assert a["gains"] == b["gains"]
    assert a["history"] == b["history"]
    assert c["gains"] != a["gains"]


def test_wall_budget_is_enforced():
    spec = small_job(budget={"max_simulations": 10_000_000, "max_wall_s": 3})
    # Compile first what the search builds on first use (its batches' SIMD lanes, the local
    # phase's gradients, the fine pick's model at 4x the substeps: 5-30 s each on a cold cache),
    # so the wall measured is the search's, not the compiler's.
    import tuner
    from tuner.search import FINE_FACTOR
    from tuner.simulate import prepare

    for n in (2, FINE_FACTOR * 2):
        tuner.simulate_many("paper-ideal", [tuner.PAPER_EXPERIMENT_GAINS] * 2, substeps=n)
    assert prepare("paper-ideal").model.gradient is not None
    doc = run_tuning(spec)
    s = doc["search"]
    assert s["simulations"] < 10_000_000  # the wall, not the simulation budget, ended it
    # At most a few batches past the limit, measured in this run's own batch time (on a
    # loaded machine a batch takes longer; the budget is checked between batches), plus the fine
    # pick after it (a few batches at 4x the substeps: ~4 s seen on a 2-core machine at load 5).
    per_batch = s["wall_s"] / max(1.0, s["simulations"] / spec.strategy.batch_size)
    assert s["wall_s"] < 3 + max(4.0, 10 * per_batch), s


@pytest.mark.parametrize(
    ("doc", "field"),
    [
        ({"controller": "lqr"}, "controller"),
        ({"scenarios": ["paper-99m"]}, "scenarios.0"),
        ({"scenarios": [{"nominal": {"mass_kg": -1}}]}, "scenarios.0.nominal.mass_kg"),
        ({"bounds": {"k9": {"low": 1, "high": 2}}}, "bounds.k9"),
        ({"bounds": {"k1": {"low": 5, "high": 2}}}, "bounds.k1.low"),
        ({"budget": {"max_simulations": 0}}, "budget.max_simulations"),
        ({"aggregation": {"kind": "cvar", "alpha": 2}}, "aggregation.alpha"),
        ({"aggregation": {"kind": "mean", "worst_within": 2}}, "aggregation.worst_within"),
        ({"aggregation": {"kind": "nominal", "worst_within": 0.5}}, "aggregation.worst_within"),
        ({"aggregation": {"kind": "mean", "nominal_scenarios": 2}}, "aggregation.nominal_scenarios"),
        ({"aggregation": {"kind": "nominal", "nominal_scenarios": 2}}, "aggregation.nominal_scenarios"),
        ({"warm_start": [{"k1": float("nan")}]}, "warm_start.0.k1"),
        ({"strategy": {"global": "grid"}}, "strategy.global"),
        ({"bogus": 1}, "bogus"),
    ],
)
def test_bad_spec_names_the_field(doc, field):
    with pytest.raises(InvalidInput) as exc:
        parse_job(doc)
    assert exc.value.field == field, str(exc.value)


def test_gainset_document_contract():
    doc = run_tuning(small_job(validation={"scenarios": ["paper-30m"]}))
    assert doc["schema"] == "gainset/v1" and doc["controller"] == "absmc"
    assert set(doc["gains"]) >= {"k1", "k2", "k3", "c1", "c2", "tau2", "tau3", "tau4", "b"}
    assert doc["units"]["pressure"] == "MPa" and doc["units"]["flow"] == "m^3/s"
    assert set(doc["certificate"]) >= {"q_minors", "q_min_eig", "admissible"}
    assert "paper-ideal" in doc["metrics"] and "rmse_deg" in doc["metrics"]["paper-ideal"]
    assert doc["validation"]["n"] == 1 and 0 <= doc["validation"]["hard_constraints_met_fraction"] <= 1
    prov = doc["provenance"]
    assert prov["seed"] == 0 and prov["budget"]["max_simulations"] == 200
    assert len(prov["scenarios"][0]["sha256"]) == 64 and "casadi" in prov["software"]
    assert doc["history"] and doc["history"][-1]["best_objective"] == doc["objective"]["value_rmse_deg"]
    integ = doc["integration"]
    assert integ["fine_substeps"] == 4 * integ["substeps"] and "paper-ideal" in integ["scenarios"]
    json.dumps(doc)  # serialisable


def test_stopped_job_resumes_from_its_optuna_study(tmp_path):
    from tuner.search import Stopped

    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    spec = small_job(budget={"max_simulations": 600, "max_wall_s": 600})
    seen = []

    def progress(sims, best, **_):
        seen.append(sims)

    with pytest.raises(Stopped):
        run_tuning(spec, storage=storage, study_name="job-1", progress=progress, should_stop=lambda: seen[-1] >= 300)
    first = seen[-1]
    doc = run_tuning(spec, storage=storage, study_name="job-1")
    s = doc["search"]
    # the second attempt counted the first one's simulations and did only the rest
    assert s["simulations"] <= 600
    assert s["rollouts"] <= 600 - first + 1 + 16  # + the re-scored best, + at most one batch
    assert doc["objective"]["feasible"]

    import optuna

    record = optuna.load_study(study_name="job-1", storage=storage)
    assert record.user_attrs["simulations"] == s["simulations"]
    assert len(record.trials) >= 1


def test_integration_check_takes_the_fine_runs_it_is_given_scenario_by_scenario():
    """The check at 4x the substeps reuses the search's fine-pick runs when it has them: the
    same figures as simulating again, each scenario's own (not another's)."""
    from tuner.gains import PAPER_EXPERIMENT_GAINS, parse_gains
    from tuner.simulate import simulate_many
    from tuner.tune import integration_check

    heavier = preset("paper-ideal").document() | {"name": "paper-ideal-heavier"}
    heavier["load"][2]["force_n"] = 13300.0  # the same model structure as paper-ideal (compiled once)
    spec = small_job(scenarios=["paper-ideal", heavier])
    tuning = tuning_scenarios(spec)
    g = parse_gains("absmc", PAPER_EXPERIMENT_GAINS)
    coarse = Objective("absmc", tuning).evaluate([g])[0].metrics
    fine = Objective("absmc", tuning, substeps=8).evaluate([g])[0].metrics
    fresh = integration_check(spec, tuning, g, coarse)
    assert integration_check(spec, tuning, g, coarse, fine) == fresh
    assert integration_check(spec, tuning, g, coarse, fine[::-1]) != fresh
    for sc in tuning:
        assert fresh["scenarios"][sc.name]["rmse_deg_fine"] == simulate_many(sc, [g], substeps=8)[0]["rmse_deg"]


def test_nominal_aggregation_ranks_on_the_first_scenario_and_constrains_on_all():
    """`nominal`: the objective is the first scenario's rmse alone; a gain set that breaks a hard
    constraint on another scenario is still infeasible."""
    heavy = {"name": "heavy", "nominal": {"mass_kg": 300}}
    spec = small_job(scenarios=["paper-ideal", heavy], aggregation={"kind": "nominal"})
    obj = Objective("absmc", tuning_scenarios(spec), spec.aggregation, parse_job({"name": "c"}).constraints)
    g = dict(tuner.PAPER_EXPERIMENT_GAINS)
    (e,) = obj.evaluate([g])
    rmse = [m["rmse_deg"] for m in e.metrics]
    assert rmse[0] != rmse[1] and e.objective == rmse[0]
    agg = parse_job({"name": "w", "aggregation": {"kind": "nominal", "worst_within": 3}}).aggregation
    assert aggregate([1.0, 2.0, 2.5], agg) == 1.0 and aggregate([1.0, 6.0, 2.5], agg) == 2.0  # max(v0, max/3)
    two = parse_job({"name": "w", "scenarios": ["paper-30m", "rig-30m"],
                     "aggregation": {"kind": "nominal", "worst_within": 3, "nominal_scenarios": 2}}).aggregation
    assert aggregate([1.0, 2.0, 2.5], two) == 2.0 and aggregate([1.0, 0.5, 9.0], two) == 3.0  # max(v0, v1, rest/3)
    tight = Objective("absmc", tuning_scenarios(spec), spec.aggregation,
                      parse_job({"name": "c", "constraints": {"u_tv_max": 1e-6}}).constraints)
    (t,) = tight.evaluate([g])
    assert t.objective == rmse[0] and not t.feasible and t.violations["u_tv"] > 0
    for a in ({"kind": "nominal"}, {"kind": "nominal", "worst_within": 1.5}):  # the polish's both forms
        doc = run_tuning(small_job(scenarios=["paper-ideal", heavy], aggregation=a,
                                   budget={"max_simulations": 300, "max_wall_s": 600}))
        rm = [doc["metrics"][k]["rmse_deg"] for k in ("paper-ideal", "heavy")]
        assert doc["search"]["gradient_evaluations"] > 0
        expect = aggregate(rm, parse_job({"name": "a", "scenarios": ["paper-ideal", heavy], "aggregation": a}).aggregation)
        assert doc["objective"]["value_rmse_deg"] == pytest.approx(expect, rel=0.02)
    # Every scenario nominal: the worst of them, searched (global and polish) as kind worst is.
    both, worst = (run_tuning(small_job(scenarios=["paper-ideal", heavy], aggregation=a,
                                        budget={"max_simulations": 300, "max_wall_s": 600}))
                   for a in ({"kind": "nominal", "nominal_scenarios": 2}, {"kind": "worst"}))
    assert both["search"]["gradient_evaluations"] > 0 and both["gains"] == worst["gains"]
    assert both["objective"]["value_rmse_deg"] == worst["objective"]["value_rmse_deg"]
