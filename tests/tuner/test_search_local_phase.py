"""The local phase runs only when its share of the budget leaves room for a gradient step after
the final picks' reserve (`Search._local_reachable`); otherwise its code is not even compiled."""

import pytest

from models.scenario import load_scenario
from tuner.jobspec import parse_job
from tuner.objective import Objective
from tuner.search import Search
from tuner.tune import tuning_scenarios


def search(local_fraction: float, n_scenarios: int = 1, max_simulations: int = 2000) -> Search:
    doc = load_scenario("paper-ideal").document()
    spec = parse_job({"name": "local", "scenarios": [doc | {"name": f"s{k}"} for k in range(n_scenarios)],
                      "strategy": {"local": "slsqp", "local_fraction": local_fraction},
                      "budget": {"max_simulations": max_simulations, "max_wall_s": 600}})
    return Search(spec, Objective(spec.controller, tuning_scenarios(spec), spec.aggregation, spec.constraints))


def test_a_campaign_rounds_budget_leaves_the_local_phase_no_room():
    # A round's job: 40000 simulations, 5 % local, 10 scenarios: the fine pick keeps 6 x 10 x 4 and
    # the converged pick 6 x 10 x 31 simulations, 2100 in all, more than the local 2000.
    s = search(0.05, n_scenarios=10, max_simulations=40000)
    assert s._final_reserve() == 2100
    assert not s._local_reachable(0.05)
    assert s._local_reachable(0.1)


@pytest.mark.parametrize(("local_fraction", "gradients"), [(0.05, False), (0.3, True)])
def test_the_local_phase_runs_only_where_it_has_room(local_fraction, gradients):
    s = search(local_fraction)
    model = s.obj.preps[0].model
    before = model._derivs  # (another test in this process may have compiled them already)
    result = s.run()
    assert result.best.feasible
    assert (result.stats["gradient_evaluations"] > 0) is gradients
    if not gradients:
        assert model._derivs is before  # nothing asked for the gradient code
    assert result.stats["fine_pick"] == {} or result.stats["fine_pick"]["candidates"] >= 2
