"""The real campaign round over HTTP (issue 18, acceptance 1): `tuner campaign --url` against a
server running `tuner.campaign.run_round` in the job queue, on the same folder as the local
command.

- default (fast): a tiny campaign (three 0.25 s runs of the in-family test rig, one held out,
  a 160-simulation search) through an in-process server and worker: round 0 over HTTP, the
  folder written as the local command writes it, the gains pulled over HTTP;
- `acceptance`: `tuner serve` as a subprocess, a campaign on rig-30m with three runs: round 0
  over HTTP gives the same gains as `tuner campaign` locally on a copy of the folder (same seed);
  a fourth run logged with them, round 1 both ways, the same gains again, and its report sets
  the new run's measured tracking beside round 0's prediction."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from api import create_app
from jobs.store import JobStore
from jobs.worker import Worker
from tests.api.conftest import LiveServer, make_settings
from tests.rigs import log_run, paper_gains
from tuner.cli import main

SHORT = [({"target_deg": 60, "move_time_s": 1.0}, 4), ({"target_deg": 45, "move_time_s": 0.8}, 5),
         ({"target_deg": 50, "move_time_s": 1.0}, 6)]  # fmt: skip
TINY = ("base: rig-30m\nseed: 2\nholdout: [run-2.csv]\n"
        "tuning: {budget: {max_wall_s: 900, max_simulations: 160}, variations: {draws: 1}, "
        "validation: {monte_carlo: {draws: 1}}}\n")  # fmt: skip


def campaign_folder(root: Path, spec: str, runs: dict[str, str]) -> Path:
    d = root / "campaign"
    (d / "runs").mkdir(parents=True)
    (d / "campaign.yaml").write_text(spec)
    for name, text in runs.items():
        (d / "runs" / name).write_text(text)
    return d


@pytest.fixture
def served(store: JobStore) -> Iterator[LiveServer]:
    """The app under uvicorn and one real worker (default runners) on one SQLite store."""
    worker = Worker(store, heartbeat_s=0.2, poll_s=0.05, lease_s=60.0)
    thread = threading.Thread(target=worker.run_forever, daemon=True)
    thread.start()
    with LiveServer(create_app(make_settings(), store=store)) as server:
        yield server
    worker.stop(drain=True)
    thread.join(60)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_tiny_round_over_http_writes_the_folder_and_the_gains(
    tmp_path: Path, served: LiveServer, capsys: pytest.CaptureFixture[str]
) -> None:
    runs = {f"run-{i}.csv": log_run("in-family", paper_gains(), reference=ref, seed=seed, duration_s=0.25, substeps=4)
            for i, (ref, seed) in enumerate(SHORT)}  # fmt: skip
    d = campaign_folder(tmp_path, TINY, runs)
    out = tmp_path / "gains.json"
    code = main(["campaign", "--url", served.url, str(d), "-o", str(out)])
    captured = capsys.readouterr()
    assert code in (0, 1), captured.err
    state = json.loads((d / ".campaign-server.json").read_text())
    cid = state[served.url]["campaign_id"]
    assert "uploaded 3 run(s)" in captured.err and "round 0 queued" in captured.err
    assert "tuning" in captured.err  # progress lines followed on stderr
    rounds = d / "rounds" / "0"
    assert {p.name for p in rounds.iterdir()} == {"calibrated.json", "gains.json", "round.json", "report.md", "fit.png"}
    record = json.loads((rounds / "round.json").read_text())
    assert record["round"] == 0 and record["runs"] == sorted(runs)
    http = httpx.Client(base_url=served.url, timeout=30)
    status = http.get(f"/v1/campaigns/{cid}/rounds/0").json()
    assert status["state"] == "succeeded" and status["structure"]["chosen"] and status["adequacy"]["verdict"]
    assert status["predicted"]["rmse_deg"] > 0 and status["runs"] == sorted(runs)
    assert (rounds / "fit.png").read_bytes() == http.get(f"/v1/campaigns/{cid}/rounds/0/plot.png").content
    if code == 0:
        pulled = http.get(f"/v1/campaigns/{cid}/rounds/0/gains").json()
        assert json.loads(out.read_text())["gains"] == pulled["gains"] == status["gains"]
        assert pulled["campaign"]["round"] == 0 and pulled["campaign"]["safe"]
    else:
        assert not out.exists() and status["safe"] is False
        assert http.get(f"/v1/campaigns/{cid}/rounds/0/gains").status_code == 422
    # again: nothing to upload, the campaign is found by its id, round 1 needs no new run
    assert main(["campaign", "--url", served.url, "/nonexistent/folder", "-o", str(out)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def _round_both_ways(url: str, remote: Path, local: Path, n: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """Round n through the server on `remote` and locally on `local`; both gain sets."""
    code_remote = main(["campaign", "--url", url, str(remote), "-o", str(remote.parent / f"remote-{n}.json")])
    code_local = main(["campaign", str(local), "-o", str(local.parent / f"local-{n}.json")])
    assert code_remote == code_local == 0, (code_remote, code_local)
    return (json.loads((remote / "rounds" / str(n) / "gains.json").read_text()),
            json.loads((local / "rounds" / str(n) / "gains.json").read_text()))  # fmt: skip


REFS = [({"target_deg": 95, "move_time_s": 6}, 1), ({"target_deg": 70, "move_time_s": 4}, 2),
        ({"target_deg": 85, "move_time_s": 5}, 3)]  # fmt: skip
ACCEPTANCE = ("base: rig-30m\nseed: 7\nholdout: [run-2.csv]\n"
              "tuning: {budget: {max_wall_s: 3000, max_simulations: 2000}}\n")  # fmt: skip


@pytest.mark.slow
@pytest.mark.acceptance
@pytest.mark.timeout(3600)
def test_acceptance_rounds_0_and_1_over_tuner_serve_equal_the_local_command(tmp_path: Path) -> None:
    from tests.api.test_e2e import Served

    runs = {f"run-{i}.csv": log_run("in-family", paper_gains(), reference=ref, seed=seed, duration_s=4.0, substeps=4)
            for i, (ref, seed) in enumerate(REFS)}  # fmt: skip
    remote = campaign_folder(tmp_path / "remote", ACCEPTANCE, runs)
    local = campaign_folder(tmp_path / "local", ACCEPTANCE, runs)
    server = Served(tmp_path, workers=1)
    try:
        server.wait_ready()
        g_remote, g_local = _round_both_ways(server.url, remote, local, 0)
        assert g_remote["gains"] == g_local["gains"], (g_remote["gains"], g_local["gains"])
        cid = json.loads((remote / ".campaign-server.json").read_text())[server.url]["campaign_id"]
        assert server.http.get(f"/v1/campaigns/{cid}/rounds/0/gains").json()["gains"] == g_local["gains"]
        fourth = log_run("in-family", g_local["gains"], reference={"target_deg": 80, "move_time_s": 5},
                         seed=9, duration_s=4.0, substeps=4)  # fmt: skip
        for d in (remote, local):
            (d / "runs" / "run-3.csv").write_text(fourth)
        g_remote, g_local = _round_both_ways(server.url, remote, local, 1)
        assert g_remote["gains"] == g_local["gains"]
        status = server.http.get(f"/v1/campaigns/{cid}/rounds/1").json()
        compared = status["measured_vs_predicted"]
        assert [x["run"] for x in compared] == ["run-3.csv"] and compared[0]["logged_with_round"] == 0
        runs_listed = server.http.get(f"/v1/campaigns/{cid}/runs").json()["items"]
        assert [r["logged_with_round"] for r in runs_listed] == [None, None, None, 0]
        assert "Measured against predicted" in server.http.get(f"/v1/campaigns/{cid}/rounds/1/report").text
    finally:
        server.terminate()
        server.close()
