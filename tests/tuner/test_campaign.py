"""`tuner campaign` (issue 17): bad input exits 2 with one line naming it and writes nothing; a
small round against a test rig the model cannot describe keeps every hard constraint there."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from models.scenario import preset
from tests.rigs import judge, log_run, paper_gains
from tuner.campaign import merge, model_error_corners
from tuner.cli import main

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
    names = [s.name for s in model_error_corners(preset("rig-30m"))]
    assert names == ["rig-30m-slow-spool", "rig-30m-delay+1", "rig-30m-sensors-late"]


SHORT = [({"target_deg": 60, "move_time_s": 3}, 4), ({"target_deg": 45, "move_time_s": 2.5}, 5),
         ({"target_deg": 50, "move_time_s": 3}, 6)]


@pytest.mark.slow
@pytest.mark.acceptance
def test_a_small_round_keeps_the_hard_constraints_on_the_rig(tmp_path, capsys):
    """A CI-sized round on the in-family rig (three 4 s runs, one held out: one fold per
    candidate structure; a 20 s search): the gains it calls safe keep every hard constraint and
    u_tv <= 0.3 on the rig itself (judged by the reference simulator), and beat the paper's.
    The full-size rounds on every test rig: `python -m bench.campaign`."""
    runs = {f"run-{i}.csv": log_run("in-family", paper_gains(), reference=ref, seed=seed, duration_s=4.0, substeps=4)
            for i, (ref, seed) in enumerate(SHORT)}
    spec = "base: rig-30m\nholdout: [run-2.csv]\ntuning: {budget: {max_wall_s: 20, max_simulations: 3000}}\n"
    d = folder(tmp_path, runs, spec)
    out = tmp_path / "gains.json"
    code = main(["campaign", str(d), "-o", str(out)])
    assert code in (0, 1)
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
