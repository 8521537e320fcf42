"""Calibration jobs over HTTP (issue 9, criterion 5): submitted as JSON/YAML with the runs inline
or as a multipart upload, run by a real worker (`jobs.worker.Worker` with its default runners)
on a real SQLite store, followed through status and events, their result fed inline to a tuning
job over HTTP; bad bodies are 413 / 415 / 422 naming the field (file, row, column), and nothing
is stored; another tenant's calibration is 404; a running calibration is cancelled."""

from __future__ import annotations

import json
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from api import create_app
from jobs.store import JobStore
from jobs.worker import Worker
from tests.api.conftest import make_settings

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

RECORDINGS = Path(__file__).resolve().parents[2] / "examples" / "recordings"
FIT = {"truth_factors.bulk_modulus": {"low": 0.4, "high": 2.0},
       "truth_factors.viscous_damping": {"low": 0.5, "high": 2.0}}  # fmt: skip


def short_run(name: str, rows: int) -> str:
    """The first `rows` samples of an example recording (8 s runs of a known truth)."""
    lines = (RECORDINGS / name).read_text().splitlines()
    return "\n".join(lines[: rows + 1]) + "\n"


def small_calibration(rows: int = 300, **extra: Any) -> dict[str, Any]:
    """A calibration that fits in well under a second: two parameters, one start, short runs."""
    return {
        "name": "rig-fit", "base": "paper-30m",
        "runs": {"fit-a.csv": short_run("fit-a.csv", rows)},
        "holdout": {"holdout.csv": short_run("holdout.csv", rows)},
        "parameters": FIT, "starts": 1, "max_evaluations": 20, **extra,
    }  # fmt: skip


def wait_for(get: Callable[[], dict[str, Any]], states: set[str], timeout: float = 120) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        doc = get()
        if doc.get("state") in states:
            return doc
        assert time.monotonic() < deadline, f"still {doc.get('state')}: {doc}"
        time.sleep(0.05)


@pytest.fixture
def worker(store: JobStore) -> Iterator[Worker]:
    """A real worker, default runners (tuning: tuner.service, calibration: jobs.calibration)."""
    w = Worker(store, heartbeat_s=0.1, poll_s=0.05, lease_s=10.0, cancel_grace_s=5.0)
    thread = threading.Thread(target=w.run_forever, daemon=True)
    thread.start()
    yield w
    w.stop(drain=True)
    thread.join(30)


def status(client: TestClient, url: str) -> Callable[[], dict[str, Any]]:
    def get() -> dict[str, Any]:
        r = client.get(url)
        assert r.status_code == 200, r.text
        doc: dict[str, Any] = r.json()
        return doc

    return get


def test_calibration_end_to_end_then_a_tuning_job_on_its_result(
    client: TestClient, worker: Worker
) -> None:
    r = client.post("/v1/calibrations", json=small_calibration())
    assert r.status_code == 202, r.text
    cal = r.json()
    assert r.headers["location"] == f"/v1/calibrations/{cal['id']}" == cal["links"]["self"]
    assert cal["state"] == "queued" and cal["name"] == "rig-fit" and cal["base"] == "paper-30m"
    assert cal["parameters"] == list(FIT)
    assert cal["runs"]["fit-a.csv"]["rows"] == 300 and cal["runs"]["fit-a.csv"]["fitted"]
    assert cal["runs"]["holdout.csv"]["fitted"] is False
    done = wait_for(status(client, cal["links"]["self"]), {"succeeded", "failed"})
    assert done["state"] == "succeeded", done["error"]
    assert done["progress"]["evaluations"] > 0 and done["progress"]["phase"] == "done"
    assert done["progress"]["best_weighted_rms"] > 0
    tag = client.get(cal["links"]["self"]).headers["etag"]
    assert client.get(cal["links"]["self"], headers={"If-None-Match": tag}).status_code == 304

    result = client.get(cal["links"]["result"]).json()
    assert result["schema"] == "calibration/v1" and set(result["parameters"]) == set(FIT)
    assert set(result["fit"]) == {"fit-a.csv"} and set(result["holdout"]) == {"holdout.csv"}
    assert result["scenario"]["name"] == "rig-fit"
    for p in result["parameters"].values():
        assert p["ci95"][0] <= p["estimate"] <= p["ci95"][1]
    events = client.get(cal["links"]["events"]).text
    assert "event: done" in events and '"state":"succeeded"' in events
    plot = client.get(cal["links"]["plot"])
    assert plot.status_code == 200 and plot.content.startswith(b"\x89PNG")

    # one queue, two APIs: each lists and serves only its own kind
    assert [c["id"] for c in client.get("/v1/calibrations").json()["items"]] == [cal["id"]]
    assert client.get("/v1/jobs").json()["items"] == []
    assert client.get(f"/v1/jobs/{cal['id']}").status_code == 404

    # from measurement to gains: the result inline as the scenario and the variations' source
    spec = {
        "name": "on-calibrated",
        "scenarios": [{"calibration": result}],
        "variations": {"from_calibration": result, "draws": 2, "seed": 1},
        "aggregation": {"kind": "worst"},
        "budget": {"max_simulations": 16, "max_wall_s": 60},
        "strategy": {"local": "none", "batch_size": 8},
    }
    r = client.post("/v1/jobs", json=spec)
    assert r.status_code == 202, r.text
    job = r.json()
    assert client.get(f"/v1/calibrations/{job['id']}").status_code == 404
    done = wait_for(status(client, job["links"]["self"]), {"succeeded", "failed"})
    assert done["state"] == "succeeded", done["error"]
    gains = client.get(job["links"]["result"]).json()
    scenarios = gains["provenance"]["scenarios"]
    assert len(scenarios) == 3 and scenarios[0]["document"] == result["scenario"]
    for drawn in scenarios[1:]:
        for path, p in result["parameters"].items():
            section, field = path.split(".")
            lo, hi = max(p["ci95"][0], p["bounds"][0]), min(p["ci95"][1], p["bounds"][1])
            assert lo - 1e-12 <= drawn["document"][section][field] <= hi + 1e-12
    assert [j["id"] for j in client.get("/v1/jobs").json()["items"]] == [job["id"]]


def test_yaml_and_multipart_bodies_and_cancel_while_queued(client: TestClient) -> None:
    doc = small_calibration(rows=150)
    r = client.post("/v1/calibrations", content=yaml.safe_dump(doc),
                    headers={"content-type": "application/yaml"})  # fmt: skip
    assert r.status_code == 202, r.text
    spec = {k: v for k, v in doc.items() if k not in ("runs", "holdout")}
    spec |= {"runs": ["recordings/fit-a.csv"], "holdout": ["recordings/holdout.csv"]}
    files = [
        ("spec", ("calibrate.yaml", yaml.safe_dump(spec), "application/yaml")),
        ("run", ("fit-a.csv", doc["runs"]["fit-a.csv"], "text/csv")),  # matched by file name
        ("recordings/holdout.csv", ("h.csv", doc["holdout"]["holdout.csv"], "text/csv")),
    ]
    r = client.post("/v1/calibrations", files=files, headers={"Idempotency-Key": "up-1"})
    assert r.status_code == 202, r.text
    up = r.json()
    assert set(up["runs"]) == {"recordings/fit-a.csv", "recordings/holdout.csv"}
    assert client.post("/v1/calibrations", files=files,
                       headers={"Idempotency-Key": "up-1"}).json()["id"] == up["id"]  # fmt: skip
    other = files[:1] + [("run", ("fit-a.csv", short_run("fit-b.csv", 150), "text/csv"))] + files[2:]
    assert client.post("/v1/calibrations", files=other,
                       headers={"Idempotency-Key": "up-1"}).status_code == 409  # fmt: skip
    for path in ("", "/result", "/plot.png", "/events"):  # not a tuning job
        assert client.get(f"/v1/jobs/{up['id']}{path}").status_code == 404
    assert client.post(f"/v1/jobs/{up['id']}/cancel").status_code == 404
    r = client.post(up["links"]["cancel"])
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    assert client.get(up["links"]["result"]).status_code == 409
    assert client.post(up["links"]["cancel"]).status_code == 409
    assert len(client.get("/v1/calibrations").json()["items"]) == 2
    assert client.get("/v1/calibrations?state=cancelled").json()["items"][0]["id"] == up["id"]


def problem(r: Any, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body: dict[str, Any] = r.json()
    return body


def test_bad_bodies_name_the_field_and_store_nothing(store: JobStore) -> None:
    app = create_app(make_settings(max_calibration_bytes=64 * 1024), store=store)
    with TestClient(app, raise_server_exceptions=False) as client:
        bad_csv = small_calibration(rows=150)
        lines = bad_csv["runs"]["fit-a.csv"].splitlines()
        lines[4] = lines[4].replace(",-0.0,", ",oops,")  # row 5: the angle of t = 0.003 s
        bad_csv["runs"]["fit-a.csv"] = "\n".join(lines)
        err = problem(client.post("/v1/calibrations", json=bad_csv), 422)["errors"][0]
        assert err["field"] == "body.runs.fit-a.csv" and err["pointer"] == "/runs/fit-a.csv"
        assert err["message"] == "fit-a.csv, row 5, column angle_deg: not a number: 'oops'"

        short = small_calibration(rows=50)
        err = problem(client.post("/v1/calibrations", json=short), 422)["errors"][0]
        assert err["field"] == "body.runs.fit-a.csv"
        assert err["message"] == "fit-a.csv, row 51: 50 data rows; at least 100 are required"

        bounds = small_calibration(parameters={"load[2].force_n": {"low": 5, "high": 1}})
        err = problem(client.post("/v1/calibrations", json=bounds), 422)["errors"][0]
        assert (err["field"], err["message"]) == (
            "body.parameters.load[2].force_n.low", "must be below high"
        )
        assert err["pointer"] == "/parameters/load[2].force_n/low"

        path = small_calibration(parameters={"truth_factors.bulk": {"low": 0.5, "high": 2}})
        err = problem(client.post("/v1/calibrations", json=path), 422)["errors"][0]
        assert err["field"] == "body.parameters.truth_factors.bulk"
        assert err["message"].startswith("no such field in the scenario")

        for field, value, where in [
            ("starts", "2", "body.starts"),  # numbers are numbers, not strings
            ("seed", True, "body.seed"),  # nor booleans
            ("noise", {"angle_deg": 0}, "body.noise.angle_deg"),
            ("base", "/etc/passwd", "body.base"),  # presets or documents: no server files
            ("runs", ["fit-a.csv"], "body.runs"),  # inline runs are CSV texts by name
            ("extra", 1, "body.extra"),
        ]:
            err = problem(client.post("/v1/calibrations", json=small_calibration(**{field: value})),
                          422)["errors"][0]  # fmt: skip
            assert err["field"] == where, (field, err)

        twice = small_calibration()
        twice["holdout"] = {"fit-a.csv": twice["runs"]["fit-a.csv"]}
        err = problem(client.post("/v1/calibrations", json=twice), 422)["errors"][0]
        assert err["field"] == "body.holdout.fit-a.csv" and "named twice" in err["message"]

        spec = {"base": "paper-30m", "runs": ["a.csv", "b.csv"], "parameters": FIT}
        text = short_run("fit-a.csv", 150)
        r = client.post("/v1/calibrations", files=[
            ("spec", ("s.json", json.dumps(spec), "application/json")), ("a.csv", ("a.csv", text))])
        err = problem(r, 422)["errors"][0]
        assert (err["field"], err["message"]) == ("body.runs.1", "no such run: b.csv")
        r = client.post("/v1/calibrations", files=[
            ("spec", ("s.json", json.dumps(spec), "application/json")), ("a.csv", ("a.csv", text)),
            ("b.csv", ("b.csv", text)), ("c", ("c.csv", text))])  # fmt: skip
        err = problem(r, 422)["errors"][0]
        assert err["field"] == "body.c" and "not named in the spec's runs" in err["message"]
        r = client.post("/v1/calibrations", files=[("a.csv", ("a.csv", text))])
        assert problem(r, 422)["errors"][0]["field"] == "body.spec"

        r = client.post("/v1/calibrations", content=b"runs: [", headers={"content-type": "text/csv"})
        assert "multipart/form-data" in problem(r, 415)["detail"]
        big = small_calibration(rows=2000)  # ~125 kB > the 64 KiB limit of this server
        problem(client.post("/v1/calibrations", json=big), 413)
        r = client.post("/v1/calibrations", files=[("spec", ("s.yaml", yaml.safe_dump(spec))),
                                                   ("a.csv", ("a.csv", short_run("fit-a.csv", 2000)))])
        problem(r, 413)
        # the limit of the other routes is not raised by this one
        assert client.post("/v1/jobs", json={"name": "x" * 1_100_000}).status_code == 413
        assert client.get("/v1/calibrations").json()["items"] == []
        assert store.list() == ([], None)  # nothing stored, of any kind


def test_tenants_see_only_their_own_calibrations(store: JobStore) -> None:
    settings = make_settings(api_keys=["alice:ka", "bob:kb"], admin_keys=["ops:ko"])
    app = create_app(settings, store=store)
    with TestClient(app, raise_server_exceptions=False) as client:
        alice, bob, ops = ({"X-API-Key": k} for k in ("ka", "kb", "ko"))
        assert client.post("/v1/calibrations", json=small_calibration()).status_code == 401
        r = client.post("/v1/calibrations", json=small_calibration(rows=150), headers=alice)
        assert r.status_code == 202, r.text
        cal = r.json()
        assert cal["owner"] == "alice"
        links = cal["links"]
        for url in (links["self"], links["result"], links["plot"], links["events"]):
            problem(client.get(url, headers=bob), 404)
        problem(client.post(links["cancel"], headers=bob), 404)
        assert client.get("/v1/calibrations", headers=bob).json()["items"] == []
        assert client.get(links["self"], headers=ops).status_code == 200
        assert client.get(links["self"], headers=alice).status_code == 200
        assert [c["id"] for c in client.get("/v1/calibrations", headers=alice).json()["items"]] == [
            cal["id"]
        ]
        assert client.post(links["cancel"], headers=alice).json()["state"] == "cancelled"


def test_a_running_calibration_is_cancelled(client: TestClient, worker: Worker) -> None:
    # full 8 s runs, four parameters, every delay, many starts: far longer than the test waits
    long = {
        "base": "paper-30m",
        "runs": {"fit-a.csv": (RECORDINGS / "fit-a.csv").read_text()},
        "parameters": {**FIT, "truth_factors.mass": {"low": 0.5, "high": 2.0},
                       "control_delay_samples": {"low": 0, "high": 5}},
        "starts": 32, "max_evaluations": 5000,
    }  # fmt: skip
    r = client.post("/v1/calibrations", json=long)
    assert r.status_code == 202, r.text
    links = r.json()["links"]
    running = wait_for(status(client, links["self"]), {"running", "succeeded", "failed"})
    assert running["state"] == "running", running
    assert client.post(links["cancel"]).status_code == 202
    t0 = time.monotonic()
    done = wait_for(status(client, links["self"]), {"cancelled", "succeeded", "failed"}, timeout=30)
    assert done["state"] == "cancelled" and time.monotonic() - t0 < 10
    assert client.get(links["result"]).status_code == 409
