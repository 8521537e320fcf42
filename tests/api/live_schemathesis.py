"""`schemathesis run --checks all` against a real `tuner serve` (issue 13's acceptance run).

    .venv/bin/python -m tests.api.live_schemathesis [--max-examples 100] [--seed 1] [--workers 0]

Starts `tuner serve --workers 0` on a temporary SQLite database, runs one small tuning job and
one small calibration to success with `tuner worker --once` (so `/result` and `/plot.png` of
both have a real result to serve), then runs the stock schemathesis CLI with every check and
phase, event streams excluded, the cross-field hook (`tests/api/schemathesis_hooks.py`), and
their ids as the `job_id` and `calibration_id` values (stateful links still follow the ids
POST /v1/jobs and POST /v1/calibrations return). Every coverage case is sent (the in-process
test, tests/api/test_schemathesis.py, sends each distinct one once). Exits with schemathesis'
code."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from tests.api.conftest import free_port
from tests.api.test_e2e import tuner_command
from tests.api.test_schemathesis import CALIBRATION

SMALL_JOB = {"name": "seed", "scenarios": ["paper-ideal"], "budget": {"max_simulations": 40}}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--max-examples", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    repo = Path(__file__).resolve().parents[2]
    with tempfile.TemporaryDirectory(prefix="tuner-live-st-") as tmp:
        db = f"sqlite:///{tmp}/jobs.db"
        env = {k: v for k, v in os.environ.items() if not k.startswith("TUNER_")}
        env |= {"TUNER_DATABASE_URL": db, "XDG_DATA_HOME": f"{tmp}/xdg"}
        for k in ("TUNER_CACHE_DIR", "TUNER_NO_COMPILE"):
            if k in os.environ:
                env[k] = os.environ[k]
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        log = open(f"{tmp}/serve.log", "wb")  # noqa: SIM115
        serve = subprocess.Popen(
            tuner_command() + ["serve", "--port", str(port), "--workers", "0", "--log-level", "warning"],
            env=env, stdout=log, stderr=log,
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 90
            while True:
                try:
                    if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline or serve.poll() is not None:
                    print(Path(f"{tmp}/serve.log").read_text(), file=sys.stderr)
                    return 1
                time.sleep(0.3)
            job = httpx.post(f"{url}/v1/jobs", json=SMALL_JOB, timeout=30).json()
            calibration = httpx.post(f"{url}/v1/calibrations", json=CALIBRATION, timeout=30).json()
            for _ in range(2):  # the oldest queued job first: the tuning job, the calibration
                worker = tuner_command() + ["worker", "--once"]
                subprocess.run(worker, env=env, check=True, timeout=600)
            for kind, doc in (("jobs", job), ("calibrations", calibration)):
                state = httpx.get(f"{url}/v1/{kind}/{doc['id']}", timeout=30).json()["state"]
                assert state == "succeeded", (kind, state)
            config = Path(tmp) / "schemathesis.toml"
            config.write_text(
                f'[parameters]\njob_id = "{job["id"]}"\ncalibration_id = "{calibration["id"]}"\n'
                # error feedback (a generation heuristic) reads the `body.` prefix of our problem
                # fields as a property named `body` (tests/api/test_schemathesis.py)
                "[phases.fuzzing.error-feedback]\nenabled = false\n"
            )
            cmd = [
                str(Path(sys.executable).with_name("schemathesis")), "--config-file", str(config),
                "run", f"{url}/openapi.json", "--checks", "all",
                "--max-examples", str(args.max_examples), "--seed", str(args.seed),
                "--exclude-path-regex", "/events$", "--request-timeout", "60",
            ]  # fmt: skip
            print("$", " ".join(cmd), flush=True)
            env_st = os.environ | {"SCHEMATHESIS_HOOKS": "tests.api.schemathesis_hooks"}
            return subprocess.run(cmd, env=env_st, cwd=repo).returncode
        finally:
            serve.terminate()
            serve.wait(60)
            log.close()


if __name__ == "__main__":
    sys.exit(main())
