"""POST /v1/jobs: validation by the tuner (422 naming the field), the server's budget caps,
Location, Idempotency-Key."""

from __future__ import annotations

import json

import pytest

from api import create_app
from tests.api.conftest import TestClient, make_settings

PROBLEM = "application/problem+json"
SPEC = {
    "name": "api-test",
    "scenarios": ["paper-30m"],
    "budget": {"max_simulations": 50, "max_wall_s": 10},
}


def problem(r, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body = r.json()
    assert body["status"] == status and body["title"] and body["type"] and body["detail"]
    return body


def fields(body: dict) -> list[str]:
    return [e["field"] for e in body["errors"]]


def test_submit_202_location_and_status(client):
    r = client.post("/v1/jobs", json=SPEC)
    assert r.status_code == 202, r.text
    body = r.json()
    assert r.headers["location"] == f"/v1/jobs/{body['id']}"
    assert r.headers["etag"] == f'"{body["id"]}.{body["version"]}"'
    assert body["state"] == "queued" and body["name"] == "api-test"
    assert body["budget"] == {"max_simulations": 50, "max_wall_s": 10}
    again = client.get(r.headers["location"])
    assert again.status_code == 200 and again.json()["id"] == body["id"]


def test_empty_spec_is_a_valid_job_with_defaults(client):
    r = client.post("/v1/jobs", json={})
    assert r.status_code == 202, r.text
    assert r.json()["budget"]["max_simulations"] >= 1


def test_idempotency_key_replays_the_same_job(client):
    headers = {"Idempotency-Key": "order-42"}
    first = client.post("/v1/jobs", json=SPEC, headers=headers)
    assert first.status_code == 202
    replay = client.post("/v1/jobs", json=SPEC, headers=headers)
    assert replay.status_code == 200
    assert replay.json()["id"] == first.json()["id"]
    assert replay.headers["location"] == first.headers["location"]
    other = client.post("/v1/jobs", json=SPEC)
    assert other.status_code == 202 and other.json()["id"] != first.json()["id"]
    assert len(client.get("/v1/jobs").json()["items"]) == 2


def test_idempotency_key_with_another_spec_is_409(client):
    headers = {"Idempotency-Key": "order-43"}
    assert client.post("/v1/jobs", json=SPEC, headers=headers).status_code == 202
    body = problem(client.post("/v1/jobs", json={**SPEC, "seed": 7}, headers=headers), 409)
    assert "order-43" in body["detail"]


def test_idempotency_key_too_long(client):
    body = problem(client.post("/v1/jobs", json=SPEC, headers={"Idempotency-Key": "k" * 201}), 422)
    assert fields(body) == ["header.idempotency-key"]


@pytest.mark.parametrize(
    ("spec", "field"),
    [
        (
            {"scenarios": [{"load": [{"kind": "gravity"}, {"kind": "decaying", "force_n": "big"}]}]},
            "body.scenarios.0.load.1.force_n",
        ),
        ({"scenarios": ["paper-30m"], "colour": "red"}, "body.colour"),
        ({"controller": "lqr"}, "body.controller"),
        ({"budget": {"max_simulations": 0}}, "body.budget.max_simulations"),
        ({"bounds": {"k9": {"low": 1, "high": 2}}}, "body.bounds.k9"),
        ({"scenarios": []}, "body.scenarios"),
        ({"scenarios": ["paper-99m"]}, "body.scenarios.0"),
        ({"validation": {"scenarios": ["paper-30m", "nope"]}}, "body.validation.scenarios.1"),
        ({"variations": {"base": "/etc/hosts"}}, "body.variations.base"),
    ],
)  # fmt: skip
def test_bad_spec_is_422_naming_the_field(client, spec, field):
    body = problem(client.post("/v1/jobs", json=spec), 422)
    assert fields(body) == [field], body
    assert body["errors"][0]["pointer"] == "/" + "/".join(field.split(".")[1:])
    assert body["type"].endswith("invalid-input")
    assert client.get("/v1/jobs").json()["items"] == []  # nothing was queued


def test_scenario_file_paths_are_not_read(client, tmp_path):
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({"name": "from-a-file"}))
    body = problem(client.post("/v1/jobs", json={"scenarios": [str(path)]}), 422)
    assert fields(body) == ["body.scenarios.0"]
    assert "does not read files" in body["errors"][0]["message"]


def test_request_validation_names_the_body(client):
    body = problem(client.post("/v1/jobs", json=["not", "an", "object"]), 422)
    assert fields(body) == ["body"]
    body = problem(client.post("/v1/jobs"), 422)
    assert fields(body) == ["body"]


# ---------------------------------------------------------------- budget caps


def _client(store, **settings):
    return TestClient(
        create_app(make_settings(**settings), store=store), raise_server_exceptions=False
    )


def test_budget_over_the_cap_is_rejected(store):
    with _client(store, max_simulations=100, max_wall_s=30) as c:
        body = problem(c.post("/v1/jobs", json={"budget": {"max_simulations": 101}}), 422)
        assert fields(body) == ["body.budget.max_simulations"]
        assert "100" in body["errors"][0]["message"]
        body = problem(c.post("/v1/jobs", json={"budget": {"max_wall_s": 31.5}}), 422)
        assert fields(body) == ["body.budget.max_wall_s"]
        ok = c.post("/v1/jobs", json={"budget": {"max_simulations": 100, "max_wall_s": 30}})
        assert ok.status_code == 202
        assert ok.json()["budget"] == {"max_simulations": 100, "max_wall_s": 30}


def test_default_budget_is_lowered_to_the_cap(store):
    with _client(store, max_simulations=100, max_wall_s=30) as c:
        r = c.post("/v1/jobs", json={})
        assert r.status_code == 202, r.text
        assert r.json()["budget"] == {"max_simulations": 100, "max_wall_s": 30}
        job = store.get(r.json()["id"])
        assert job.spec["budget"] == {"max_simulations": 100, "max_wall_s": 30}


def test_budget_policy_clamp(store):
    with _client(store, max_simulations=100, max_wall_s=30, budget_policy="clamp") as c:
        r = c.post("/v1/jobs", json={"budget": {"max_simulations": 5000, "max_wall_s": 20}})
        assert r.status_code == 202, r.text
        assert r.json()["budget"] == {"max_simulations": 100, "max_wall_s": 20}
