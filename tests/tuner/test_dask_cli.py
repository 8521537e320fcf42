"""`tuner tune --dask` against a hand-started cluster: real `dask scheduler` and `dask worker`
processes. A robust job gives exactly the local gain set; an unreachable scheduler is exit code 2
naming it; a scheduler killed mid-job ends the run with `ExecutorLost`."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from tuner.executor import DaskExecutor, ExecutorLost
from tuner.jobspec import parse_job
from tuner.tune import run_tuning

pytest.importorskip("distributed")
ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
pytestmark = pytest.mark.slow

SPEC = {
    "name": "robust-dask", "controller": "absmc", "scenarios": ["paper-30m", "paper-50m"],
    "variations": {"base": "paper-30m", "draws": 18, "seed": 11},
    "aggregation": {"kind": "worst"}, "constraints": {"u_tv_max": 0.3},
    "budget": {"max_simulations": 700, "max_wall_s": 3600},
    "strategy": {"local_fraction": 0.15, "batch_size": 8}, "seed": 2,
}


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    d = tmp_path_factory.mktemp("dask")
    sched_file = d / "scheduler.json"
    log = open(d / "dask.log", "wb")  # noqa: SIM115
    sched = subprocess.Popen(
        [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
         "--scheduler-file", str(sched_file)], env=env(), stdout=log, stderr=subprocess.STDOUT,
    )
    workers = subprocess.Popen(
        [str(BIN / "dask"), "worker", "--nthreads", "1", "--nworkers", "2", "--no-dashboard",
         "--scheduler-file", str(sched_file)], env=env(), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.monotonic() + 60
        address = None
        while address is None and time.monotonic() < deadline:
            try:  # the scheduler writes the file after creating it: empty or partial at first
                address = json.loads(sched_file.read_text())["address"]
            except (FileNotFoundError, json.JSONDecodeError, KeyError):
                time.sleep(0.1)
        assert address is not None, f"no scheduler address in {sched_file} within 60 s"
        yield address, sched
    finally:
        for p in (workers, sched):
            if p.poll() is None:
                p.terminate()
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()


def test_tune_on_a_hand_started_cluster_gives_the_local_gain_set(
    cluster: tuple[str, Any], tmp_path: Path
) -> None:
    address, _ = cluster
    spec_file = tmp_path / "robust.yaml"
    spec_file.write_text(yaml.safe_dump(SPEC))
    out = tmp_path / "dask.json"
    run = subprocess.run(
        [str(BIN / "tuner"), "tune", str(spec_file), "-o", str(out), "--dask", address],
        env=env(), cwd=ROOT, capture_output=True, text=True, timeout=600,
    )
    assert run.returncode in (0, 1), run.stderr[-2000:]
    remote = json.loads(out.read_text())
    local = run_tuning(parse_job(SPEC))
    assert remote["gains"] == local["gains"]
    assert remote["metrics"] == local["metrics"]
    assert remote["search"]["simulations"] == local["search"]["simulations"]
    ex = remote["search"]["executor"]
    assert ex["kind"] == "dask" and ex["address"] == address and ex["workers"] == 2 and ex["tasks"] > 0


def test_unreachable_scheduler_exit_code_2(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    spec_file = tmp_path / "quick.yaml"
    spec_file.write_text(yaml.safe_dump({"budget": {"max_simulations": 50}}))
    run = subprocess.run(
        [str(BIN / "tuner"), "tune", str(spec_file), "-o", str(tmp_path / "x.json"), "--dask", address],
        env=env() | {"TUNER_DASK_CONNECT_TIMEOUT_S": "1"}, cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "--dask" in lines[0] and address in lines[0], run.stderr
    assert not (tmp_path / "x.json").exists()


def test_scheduler_killed_mid_job_raises_executor_lost(cluster: tuple[str, subprocess.Popen[bytes]]) -> None:
    address, sched = cluster  # runs last in this module: it kills the scheduler
    spec = parse_job(SPEC | {"budget": {"max_simulations": 5000, "max_wall_s": 3600}})
    with DaskExecutor(address, min_remote_s=0.0, tile_s=0.02) as ex:

        def kill() -> None:
            deadline = time.monotonic() + 300
            while ex.tasks < 30 and time.monotonic() < deadline:
                time.sleep(0.02)
            sched.kill()

        threading.Thread(target=kill, daemon=True).start()
        with pytest.raises(ExecutorLost) as err:
            run_tuning(spec, executor=ex)
    assert address in str(err.value) and err.value.retry_job
