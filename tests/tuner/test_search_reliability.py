"""Search reliability (issue 8): the default strategy lands in the best basin of
`examples/paper-30m.yaml` whatever the seed, within the default budget. The full check is
`python -m bench.seeds` (seeds 0-9); this runs the two seeds that ended in worse basins (0.00098
and 0.00106 deg at 10 substeps, u_tv 0.45-0.6, against ~0.00061) with the single IPOP CMA-ES
run of before."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.seeds import FINE_SUBSTEPS, TOLERANCE, run_seed

EXAMPLE = str(Path(__file__).resolve().parents[2] / "examples" / "paper-30m.yaml")


@pytest.mark.slow
def test_the_formerly_bad_seeds_land_in_the_same_basin_within_the_budget() -> None:
    rows = [run_seed(EXAMPLE, seed) for seed in (3, 9)]
    best = min(r["rmse_deg_fine"] for r in rows)
    for r in rows:
        assert r["feasible"] and r["simulations"] <= r["budget"] == 4000
        assert r["rmse_deg_fine"] <= best * (1 + TOLERANCE), (r["seed"], r["rmse_deg_fine"], best, FINE_SUBSTEPS)
        assert r["u_tv"] < 0.2, r  # not the chattering basin (u_tv 0.45-0.6)


def test_the_race_stays_in_budget_and_is_deterministic() -> None:
    from tuner.jobspec import parse_job
    from tuner.tune import run_tuning

    spec = parse_job({"name": "race", "scenarios": ["paper-ideal"], "seed": 1,
                      "budget": {"max_simulations": 1200, "max_wall_s": 600}})
    a, b = run_tuning(spec), run_tuning(spec)
    assert a["search"]["race"]["runs"] == 4  # 1080 global simulations afford 4 runs of 15 generations
    assert a["search"]["simulations"] <= 1200
    assert a["gains"] == b["gains"] and a["history"] == b["history"]
