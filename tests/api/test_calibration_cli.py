"""`tuner submit` with a calibration spec file (as `tuner calibrate` reads it) against a live
server: the spec's run files (relative to it) and its base scenario file go up as a multipart
upload, `--wait` follows the calibration's events, `status` and `result` take its id."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from api.cli import main
from jobs.store import JobStore
from jobs.worker import Worker
from models.scenario import preset
from tests.api.conftest import LiveServer
from tests.api.test_calibration_http import FIT, short_run


@pytest.fixture
def worker(store: JobStore) -> Iterator[Worker]:
    w = Worker(store, heartbeat_s=0.1, poll_s=0.05, lease_s=10.0)
    thread = threading.Thread(target=w.run_forever, daemon=True)
    thread.start()
    yield w
    w.stop(drain=True)
    thread.join(30)


def test_submit_a_calibration_spec_wait_and_fetch_its_result(
    tmp_path: Path, live: LiveServer, worker: Worker, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "fit-a.csv").write_text(short_run("fit-a.csv", 200))
    (tmp_path / "runs" / "holdout.csv").write_text(short_run("holdout.csv", 200))
    (tmp_path / "base.json").write_text(json.dumps(preset("paper-30m").document() | {"name": "mine"}))
    spec = tmp_path / "cal.yaml"
    spec.write_text(yaml.safe_dump({
        "name": "from-cli", "base": "base.json", "runs": ["runs/fit-a.csv"],
        "holdout": ["runs/holdout.csv"], "parameters": FIT, "starts": 1, "max_evaluations": 20,
    }))  # fmt: skip
    url = ["--url", live.url]
    assert main(["submit", str(spec), "--wait", *url]) == 0
    out = capsys.readouterr()
    cal_id = out.out.strip()
    assert "evaluations=" in out.err and f"calibration {cal_id} succeeded" in out.err
    assert main(["status", cal_id, *url]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["state"] == "succeeded" and set(status["runs"]) == {"runs/fit-a.csv", "runs/holdout.csv"}
    assert status["base"] is None  # the base file went up inline
    result = tmp_path / "calibrated.json"
    assert main(["result", cal_id, "-o", str(result), *url]) == 0
    doc = json.loads(result.read_text())
    assert doc["schema"] == "calibration/v1" and doc["scenario"]["name"] == "from-cli"
    assert doc["provenance"]["base"]["name"] == "mine"

    spec.write_text(yaml.safe_dump({"runs": ["nope.csv"], "parameters": FIT}))
    assert main(["submit", str(spec), *url]) == 2
    assert "runs.0: cannot read run file nope.csv" in capsys.readouterr().err
    bad = short_run("fit-a.csv", 200).replace("\n0.003,", "\n0.003x,", 1)
    (tmp_path / "runs" / "fit-a.csv").write_text(bad)
    spec.write_text(yaml.safe_dump({"runs": ["runs/fit-a.csv"], "parameters": FIT}))
    assert main(["submit", str(spec), *url]) == 2  # the server's 422, naming file, row, column
    assert "fit-a.csv, row 5, column t_s: not a number: '0.003x'" in capsys.readouterr().err
