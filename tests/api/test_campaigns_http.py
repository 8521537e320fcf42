"""Campaigns over HTTP (issue 18), in process on a real SQLite store: creation checked as
`tuner campaign` checks campaign.yaml; runs uploaded as multipart or text/csv, each validated
before anything is stored (422 naming the file, row and column; 413 over the cap; 409 for a name
taken by other content); rounds are queue jobs (409 while one is active, 422 without runs),
followed through status, ETag and events; gains are 409 until they exist and 422 naming why when
the round found none it calls safe; another tenant's campaign, runs and rounds are 404.

Rounds here run a stand-in round runner (`fake_round`, the real one's result shape): the real
round over HTTP is tests/api/test_campaign_round.py."""

from __future__ import annotations

import base64
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from api import create_app
from jobs.store import CAMPAIGN_ROUND_KIND, JobStore
from jobs.worker import Worker
from tests.api.conftest import TestClient, gainset_doc, make_settings

RECORDINGS = Path(__file__).resolve().parents[2] / "examples" / "recordings"
PROBLEM = "application/problem+json"
KEYS = ["alice:ka-secret", "bob:kb-secret"]
A, B = {"X-API-Key": "ka-secret"}, {"X-API-Key": "kb-secret"}
PNG = b"\x89PNG\r\n\x1a\nfake"


def short_run(name: str, rows: int = 200) -> str:
    lines = (RECORDINGS / name).read_text().splitlines()
    return "\n".join(lines[: rows + 1]) + "\n"


def problem(r: Any, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body: dict[str, Any] = r.json()
    return body


def fake_round(safe: bool = True, delay_s: float = 0.0) -> Callable[[dict[str, Any], Any], dict[str, Any]]:
    """A stand-in for `jobs.campaign.run_round_job`: the same result shape, at once."""

    def run(spec: dict[str, Any], ctx: Any) -> dict[str, Any]:
        n = spec["round"]
        ctx.progress(0, None, phase="structure", message=f"round {n}: choosing the model structure")
        deadline = time.monotonic() + delay_s
        while time.monotonic() < deadline:
            if ctx.should_stop():
                from tuner.service import JobStopped

                raise JobStopped("stopped")
            time.sleep(0.02)
        gainset = gainset_doc()
        reason = "every hard constraint holds" if safe else "rig-30m: max 95.19 deg above 95.170"
        gainset["campaign"] = {
            "round": n, "runs": sorted(ctx.inputs["runs"]), "structure": {"chosen": "first-order spool"},
            "adequacy": {"verdict": "adequate", "runs": {}}, "margin_deg": 0.03, "safe": safe, "reason": reason,
            "predicted": {"rmse_deg": 0.01, "rmse_deg_range": [0.01, 0.02], "max_deg": 95.0, "max_deg_worst": 95.1},
            "measured_vs_predicted": [],
        }  # fmt: skip
        record = {"round": n, "runs": sorted(ctx.inputs["runs"]), "gains": gainset["gains"] if safe else None}
        ctx.progress(10, 0.01, phase="done", message=reason)
        return {"round": n, "safe": safe, "reason": reason, "record": record, "gainset": gainset,
                "calibrated": {"schema": "calibration/v1"}, "report": f"# Campaign round {n}\n",
                "fit_png": base64.b64encode(PNG).decode()}  # fmt: skip

    return run


class Rounds:
    """A real worker whose campaign-round runner is swappable (`runner`)."""

    def __init__(self, store: JobStore) -> None:
        self.runner = fake_round()
        self.worker = Worker(store, heartbeat_s=0.05, poll_s=0.02, lease_s=10.0, cancel_grace_s=5.0,
                             runners={CAMPAIGN_ROUND_KIND: lambda spec, ctx: self.runner(spec, ctx)})  # fmt: skip
        self.thread = threading.Thread(target=self.worker.run_forever, daemon=True)


@pytest.fixture
def rounds(store: JobStore) -> Iterator[Rounds]:
    r = Rounds(store)
    r.thread.start()
    yield r
    r.worker.stop(drain=True)
    r.thread.join(30)


@pytest.fixture
def tenants(store: JobStore) -> Iterator[TestClient]:
    app = create_app(make_settings(api_keys=KEYS, max_calibration_bytes=64 * 1024), store=store)
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def wait_round(client: TestClient, url: str, headers: dict[str, str] | None = None, timeout: float = 30) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        doc = client.get(url, headers=headers).json()
        if doc["state"] in ("succeeded", "failed", "cancelled"):
            return doc
        assert time.monotonic() < deadline, doc
        time.sleep(0.02)


def upload(client: TestClient, cid: str, runs: dict[str, str], headers: dict[str, str] | None = None) -> Any:
    files = [("run", (name, text.encode(), "text/csv")) for name, text in runs.items()]
    return client.post(f"/v1/campaigns/{cid}/runs", files=files, headers=headers)


def test_a_campaign_from_creation_to_round_1(client: TestClient, rounds: Rounds, store: JobStore) -> None:
    r = client.post("/v1/campaigns", content="base: rig-30m\nseed: 3\nholdout: [c.csv]\n",
                    headers={"content-type": "application/yaml", "Idempotency-Key": "make-it"})  # fmt: skip
    assert r.status_code == 201, r.text
    camp = r.json()
    cid = camp["id"]
    assert r.headers["location"] == f"/v1/campaigns/{cid}" == camp["links"]["self"]
    assert camp["base"] == "rig-30m" and camp["spec"]["seed"] == 3 and (camp["runs"], camp["rounds"]) == (0, 0)
    replay = client.post("/v1/campaigns", content="base: rig-30m\nseed: 3\nholdout: [c.csv]\n",
                         headers={"content-type": "application/yaml", "Idempotency-Key": "make-it"})  # fmt: skip
    assert replay.status_code == 200 and replay.json()["id"] == cid
    problem(client.post(f"/v1/campaigns/{cid}/rounds"), 422)  # no runs yet

    r = upload(client, cid, {"a.csv": short_run("fit-a.csv"), "dir/b.csv": short_run("fit-b.csv")})
    assert r.status_code == 201, r.text
    assert [(x["name"], x["rows"], x["created"]) for x in r.json()["items"]] == [("a.csv", 200, True), ("b.csv", 200, True)]
    body = problem(client.post(f"/v1/campaigns/{cid}/rounds"), 422)  # the holdout run is missing
    assert body["errors"][0]["field"] == "holdout.0"
    r = client.post(f"/v1/campaigns/{cid}/runs?name=c.csv", content=short_run("holdout.csv"),
                    headers={"content-type": "text/csv"})  # fmt: skip
    assert r.status_code == 201 and r.headers["location"] == f"/v1/campaigns/{cid}/runs/c.csv"
    again = upload(client, cid, {"a.csv": short_run("fit-a.csv")})  # same content: kept
    assert again.status_code == 200 and again.json()["items"][0]["created"] is False
    problem(upload(client, cid, {"a.csv": short_run("fit-a.csv", 150)}), 409)  # other content
    assert client.get(f"/v1/campaigns/{cid}/runs/b.csv").text == short_run("fit-b.csv")

    r = client.post(f"/v1/campaigns/{cid}/rounds", headers={"Idempotency-Key": "r0"})
    assert r.status_code == 202, r.text
    r0 = r.json()
    assert r.headers["location"] == f"/v1/campaigns/{cid}/rounds/0" == r0["links"]["self"]
    assert r0["round"] == 0 and r0["runs"] == ["a.csv", "b.csv", "c.csv"]
    assert client.post(f"/v1/campaigns/{cid}/rounds", headers={"Idempotency-Key": "r0"}).json()["id"] == r0["id"]
    done = wait_round(client, r0["links"]["self"])
    assert done["state"] == "succeeded" and done["safe"] and done["gains"] == gainset_doc()["gains"]
    assert done["structure"]["chosen"] == "first-order spool" and done["adequacy"]["verdict"] == "adequate"
    assert done["predicted"]["rmse_deg"] == 0.01 and done["progress"]["phase"] == "done"
    tag = client.get(r0["links"]["self"]).headers["etag"]
    assert client.get(r0["links"]["self"], headers={"If-None-Match": tag}).status_code == 304
    gains = client.get(r0["links"]["gains"])
    assert gains.status_code == 200 and gains.json()["schema"] == "gainset/v1"
    assert client.get(r0["links"]["plot"]).content == PNG
    report = client.get(r0["links"]["report"])
    assert report.text.startswith("# Campaign round 0") and report.headers["content-type"].startswith("text/markdown")
    events = client.get(r0["links"]["events"]).text
    assert "event: done" in events and '"state":"succeeded"' in events
    assert client.get(f"{r0['links']['self']}/result").json()["record"]["round"] == 0
    assert [x["logged_with_round"] for x in client.get(f"/v1/campaigns/{cid}/runs").json()["items"]] == [None] * 3

    rounds.runner = fake_round(safe=False)
    upload(client, cid, {"d.csv": short_run("fit-a.csv", 300)})
    r1 = client.post(f"/v1/campaigns/{cid}/rounds").json()
    assert r1["round"] == 1 and r1["runs"] == ["a.csv", "b.csv", "c.csv", "d.csv"]
    assert store.inputs(r1["id"])["rounds"] == [{"round": 0, "runs": ["a.csv", "b.csv", "c.csv"],
                                                "gains": gainset_doc()["gains"]}]  # fmt: skip
    done = wait_round(client, r1["links"]["self"])
    assert done["state"] == "succeeded" and done["safe"] is False and done["gains"] is None
    body = problem(client.get(r1["links"]["gains"]), 422)
    assert "no gains it can call safe" in body["detail"] and "95.19" in body["detail"]
    runs = client.get(f"/v1/campaigns/{cid}/runs").json()["items"]
    assert [x["logged_with_round"] for x in runs] == [None, None, None, 0]
    listed = client.get(f"/v1/campaigns/{cid}/rounds").json()["items"]
    assert [x["round"] for x in listed] == [0, 1]
    got = client.get(f"/v1/campaigns/{cid}")
    camp = got.json()
    assert (camp["runs"], camp["rounds"]) == (4, 2)
    assert client.get(f"/v1/campaigns/{cid}", headers={"If-None-Match": got.headers["etag"]}).status_code == 304
    assert [c["id"] for c in client.get("/v1/campaigns").json()["items"]] == [cid]
    assert client.get("/v1/jobs").json()["items"] == []  # rounds are not tuning jobs


def test_one_round_at_a_time_gains_409_until_there_and_cancel(client: TestClient, rounds: Rounds) -> None:
    rounds.runner = fake_round(delay_s=30)
    cid = client.post("/v1/campaigns", json={"base": "rig-30m"}).json()["id"]
    upload(client, cid, {"a.csv": short_run("fit-a.csv")})
    r0 = client.post(f"/v1/campaigns/{cid}/rounds").json()
    body = problem(client.post(f"/v1/campaigns/{cid}/rounds"), 409)
    assert "one round at a time" in body["detail"]
    problem(client.get(r0["links"]["gains"]), 409)
    problem(client.get(r0["links"]["plot"]), 409)
    deadline = time.monotonic() + 20
    while client.get(r0["links"]["self"]).json()["state"] != "running":
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert client.post(r0["links"]["cancel"]).status_code == 202
    assert wait_round(client, r0["links"]["self"])["state"] == "cancelled"
    problem(client.post(r0["links"]["cancel"]), 409)
    rounds.runner = fake_round()
    again = client.post(f"/v1/campaigns/{cid}/rounds").json()
    assert again["round"] == 0 and again["id"] != r0["id"]  # a cancelled round starts again
    assert wait_round(client, again["links"]["self"])["state"] == "succeeded"


def test_bad_campaigns_are_422_naming_the_field(client: TestClient) -> None:
    cases = [
        ({"base": "rig-31m"}, "body.base"),
        ({"base": "rig-30m", "basis": 1}, "body.basis"),
        ({"base": "rig-30m", "seed": -1}, "body.seed"),
        ({"base": "rig-30m", "tuning": {"constraints": {"u_tv_maximum": 0.3}}}, "body.tuning.constraints.u_tv_maximum"),
        ({"base": {"name": "x", "nominal": {"mass_kg": -1}}}, "body.base"),
    ]
    for doc, field in cases:
        body = problem(client.post("/v1/campaigns", json=doc), 422)
        assert body["errors"][0]["field"].startswith(field), (doc, body)
    assert client.get("/v1/campaigns").json()["items"] == []
    problem(client.post("/v1/campaigns", content="base,x", headers={"content-type": "text/csv"}), 415)


def test_tenants_caps_and_bad_csv_store_nothing(tenants: TestClient, store: JobStore) -> None:
    """Acceptance 2: another tenant's campaign, runs and rounds are 404; uploads over the cap
    413; a bad CSV 422 naming the row and column, and nothing of the upload is stored."""
    c = tenants
    cid = c.post("/v1/campaigns", json={"base": "rig-30m"}, headers=A).json()["id"]
    good = short_run("fit-a.csv")
    assert upload(c, cid, {"a.csv": good}, A).status_code == 201
    r0 = c.post(f"/v1/campaigns/{cid}/rounds", headers=A).json()
    base = f"/v1/campaigns/{cid}"
    for method, path in [("get", base), ("get", f"{base}/runs"), ("get", f"{base}/runs/a.csv"),
                         ("get", f"{base}/rounds"), ("get", f"{base}/rounds/0"), ("get", f"{base}/rounds/0/gains"),
                         ("get", f"{base}/rounds/0/plot.png"), ("get", f"{base}/rounds/0/report"),
                         ("get", f"{base}/rounds/0/events"), ("get", f"{base}/rounds/0/result"),
                         ("post", f"{base}/rounds"), ("post", f"{base}/rounds/0/cancel")]:  # fmt: skip
        problem(getattr(c, method)(path, headers=B), 404)
    problem(upload(c, cid, {"b.csv": good}, B), 404)
    assert c.get("/v1/campaigns", headers=B).json()["items"] == []
    assert [x["id"] for x in c.get("/v1/campaigns", headers=A).json()["items"]] == [cid]
    problem(c.get(base), 401)
    assert c.get(f"{base}/rounds/0", headers=A).json()["id"] == r0["id"]

    lines = good.splitlines()
    lines[57] = lines[57].replace(",", ",x", 1)  # row 58, column command_m3_per_s
    bad = "\n".join(lines) + "\n"
    body = problem(upload(c, cid, {"b.csv": good, "c.csv": bad}, A), 422)
    err = body["errors"][0]
    assert err["field"] == "body.run.c.csv" and "c.csv, row 58, column command_m3_per_s" in err["message"], err
    body = problem(c.post(f"{base}/runs?name=d.csv", content=bad, headers={**A, "content-type": "text/csv"}), 422)
    assert "row 58, column command_m3_per_s" in body["detail"]
    big = "t_s,command_m3_per_s,angle_deg\n" + "0.000,0,0\n" * 8000  # > 64 KiB
    problem(upload(c, cid, {"e.csv": big}, A), 413)
    problem(c.post(f"{base}/runs?name=e.csv", content=big, headers={**A, "content-type": "text/csv"}), 413)
    problem(c.post(f"{base}/runs", content=good, headers={**A, "content-type": "text/csv"}), 422)  # no ?name=
    problem(upload(c, cid, {"e.txt": good}, A), 422)  # not a .csv name
    problem(c.post(f"{base}/runs", json={"run": good}, headers=A), 415)
    assert [x["name"] for x in c.get(f"{base}/runs", headers=A).json()["items"]] == ["a.csv"]
    assert c.get(base, headers=A).json()["runs"] == 1


def test_the_openapi_document_carries_the_campaign_routes_with_links(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    paths = doc["paths"]
    for p in ("/v1/campaigns", "/v1/campaigns/{campaign_id}/runs", "/v1/campaigns/{campaign_id}/rounds/{n}/gains",
              "/v1/campaigns/{campaign_id}/rounds/{n}/events", "/v1/campaigns/{campaign_id}/rounds/{n}/report"):
        assert p in paths, p
    created = paths["/v1/campaigns"]["post"]["responses"]["201"]["links"]
    assert {"GetCampaign", "UploadCampaignRuns", "StartRound"} <= set(created)
    started = paths["/v1/campaigns/{campaign_id}/rounds"]["post"]["responses"]["202"]["links"]
    assert started["GetRoundGains"]["parameters"] == {"campaign_id": "$response.body#/campaign_id",
                                                       "n": "$response.body#/round"}  # fmt: skip
    assert "CampaignRequest" in doc["components"]["schemas"]
    upload_body = paths["/v1/campaigns/{campaign_id}/runs"]["post"]["requestBody"]["content"]
    assert set(upload_body) == {"multipart/form-data", "text/csv"}
