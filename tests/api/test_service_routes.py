"""Simulation, scenarios, operations endpoints, auth, request limits, problem+json, OpenAPI."""

from __future__ import annotations

import pytest

from api import create_app
from tests.api.conftest import PAPER_EXPERIMENT_GAINS, TestClient, gainset_doc, make_settings

PROBLEM = "application/problem+json"


def assert_problem(r, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body = r.json()
    assert body["status"] == status
    assert body["type"] and body["title"]
    assert isinstance(body["errors"], list)
    return body


def fields(body: dict) -> list[str]:
    return [e["field"] for e in body["errors"]]


# ---------------------------------------------------------------- operations


def test_health_and_ready(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json() == {"status": "ready"}


def test_readyz_503_when_the_store_is_gone(store, settings):
    app = create_app(settings, store=store)
    with TestClient(app, raise_server_exceptions=False) as c:

        def broken() -> None:
            from jobs.errors import StoreUnavailable

            raise StoreUnavailable("database is down")

        store.ping = broken  # type: ignore[method-assign]
        body = assert_problem(c.get("/readyz"), 503)
        assert "database is down" in body["detail"]
        assert c.get("/healthz").status_code == 200


def test_metrics(client, store):
    store.submit({"n": 1})
    client.get("/v1/jobs")
    client.get("/v1/jobs/nope")
    text = client.get("/metrics").text
    assert 'tuner_http_requests_total{method="GET",route="/v1/jobs",status="200"} 1.0' in text
    assert 'route="/v1/jobs/{job_id}",status="404"' in text  # route templates, not raw paths
    assert "tuner_http_request_duration_seconds_bucket" in text
    assert 'tuner_jobs{state="queued"} 1.0' in text
    assert 'tuner_jobs{state="succeeded"} 0.0' in text


def test_two_apps_in_one_process_have_separate_metrics(store, settings):
    a = TestClient(create_app(settings, store=store))
    b = TestClient(create_app(settings, store=store))
    a.get("/healthz")
    assert 'route="/healthz"' in a.get("/metrics").text
    assert 'route="/healthz"' not in b.get("/metrics").text


# ---------------------------------------------------------------- scenarios


def test_scenarios(client):
    r = client.get("/v1/scenarios")
    from models.scenario import PRESET_NAMES

    names = r.json()["names"]
    assert names == list(PRESET_NAMES)
    assert {"paper-30m", "paper-50m", "paper-ideal"} <= set(names)
    doc = client.get("/v1/scenarios/paper-50m").json()
    assert doc["name"] == "paper-50m"
    forces = {t["kind"]: t for t in doc["load"]}
    assert forces["decaying"]["force_n"] == 13300
    assert forces["sine"]["amplitude_n"] == 2000
    assert doc["sensors"]["encoder_resolution_deg"] == 0.0027


def test_unknown_scenario_404(client):
    body = assert_problem(client.get("/v1/scenarios/paper-99m"), 404)
    assert "paper-99m" in body["detail"]


# ---------------------------------------------------------------- simulate


def test_simulate_preset_with_bare_gains(client):
    r = client.post("/v1/simulate", json={"scenario": "paper-30m", "gains": PAPER_EXPERIMENT_GAINS})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["scenario"] == "paper-30m" and body["controller"] == "absmc"
    m = body["metrics"]
    assert m["diverged"] is False
    assert 0 < m["rmse_deg"] < 0.1
    assert m["max_deg"] <= 95.2
    assert body["trajectories"] is None
    # Accurate by default: the substeps where the metrics converged, named.
    assert body["substeps"] >= 8 and body["substeps_converged"] is True
    import tuner

    assert m["rmse_deg"] == tuner.simulate("paper-30m", PAPER_EXPERIMENT_GAINS).metrics["rmse_deg"]


def test_simulate_document_with_gainset_and_trajectories(client):
    scenario = client.get("/v1/scenarios/paper-ideal").json()
    r = client.post(
        "/v1/simulate",
        json={
            "scenario": scenario,
            "gains": gainset_doc(),
            "trajectories": True,
            "max_points": 101,
        },
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["scenario"] == "paper-ideal"
    assert body["gains"]["k1"] == 240.0
    traj = body["trajectories"]
    assert 50 <= len(traj["t"]) <= 101
    assert len(traj["t"]) == len(traj["phi_deg"]) == len(traj["phi_d_deg"]) == len(traj["u"])
    assert traj["t"][0] == 0.0


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        ({"scenario": "paper-99m", "gains": PAPER_EXPERIMENT_GAINS}, "body.scenario"),
        # strings are preset names, never paths: the server reads no file a client names
        ({"scenario": "/etc/passwd", "gains": PAPER_EXPERIMENT_GAINS}, "body.scenario"),
        (
            {"scenario": {"load": [{"kind": "drag", "coefficient_n_m_s2": -1}]},
             "gains": PAPER_EXPERIMENT_GAINS},
            "body.scenario.load.0.coefficient_n_m_s2",
        ),
        ({"scenario": {"colour": "red"}, "gains": PAPER_EXPERIMENT_GAINS}, "body.scenario.colour"),
        ({"scenario": "paper-30m", "gains": {**PAPER_EXPERIMENT_GAINS, "k9": 1}}, "body.gains.k9"),
        ({"scenario": "paper-30m", "gains": {**PAPER_EXPERIMENT_GAINS, "k1": "x"}}, "body.gains.k1"),
        ({"scenario": "paper-30m", "gains": {"k1": 240}}, "body.gains.k2"),
        ({"scenario": "paper-30m", "controller": "lqr", "gains": {}}, "body.controller"),
        ({"gains": PAPER_EXPERIMENT_GAINS}, "body.scenario"),
        ({"scenario": "paper-30m", "gains": {}, "extra": 1}, "body.extra"),
    ],
)  # fmt: skip
def test_simulate_bad_input_names_the_field(client, payload, field):
    body = assert_problem(client.post("/v1/simulate", json=payload), 422)
    assert field in fields(body), body
    err = next(e for e in body["errors"] if e["field"] == field)
    assert err["pointer"] == "/" + "/".join(field.split(".")[1:])
    assert err["message"]


# ---------------------------------------------------------------- problem+json for framework errors


def test_invalid_json_body(client):
    r = client.post(
        "/v1/simulate", content=b"{not json", headers={"content-type": "application/json"}
    )
    body = assert_problem(r, 422)
    assert fields(body) == ["body"]
    assert "invalid JSON" in body["errors"][0]["message"]


def test_unknown_route_and_method(client):
    assert_problem(client.get("/v2/nothing"), 404)
    r = client.delete("/v1/scenarios")
    assert_problem(r, 405)
    assert "GET" in r.headers["allow"]


# ---------------------------------------------------------------- auth


@pytest.fixture
def auth_client(store):
    app = create_app(make_settings(api_keys=["key-one", "key-two"]), store=store)
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def test_auth_required(auth_client):
    for method, path in [("GET", "/v1/jobs"), ("POST", "/v1/jobs"), ("GET", "/v1/scenarios"),
                         ("POST", "/v1/simulate"), ("GET", "/metrics"), ("GET", "/openapi.json"),
                         ("GET", "/v1/jobs/x/events")]:  # fmt: skip
        r = auth_client.request(method, path)
        body = assert_problem(r, 401)
        assert "missing API key" in body["detail"]
        assert r.headers["www-authenticate"].startswith("Bearer")
    body = assert_problem(auth_client.get("/v1/jobs", headers={"X-API-Key": "nope"}), 401)
    assert "invalid API key" in body["detail"]
    assert_problem(auth_client.get("/v1/jobs", headers={"Authorization": "Bearer nope"}), 401)
    assert_problem(auth_client.get("/v1/jobs", headers={"Authorization": "Basic key-one"}), 401)


def test_auth_accepts_either_header(auth_client):
    assert auth_client.get("/v1/jobs", headers={"X-API-Key": "key-one"}).status_code == 200
    assert (
        auth_client.get("/v1/jobs", headers={"Authorization": "Bearer key-two"}).status_code == 200
    )
    assert (
        auth_client.get("/v1/jobs", headers={"authorization": "bearer key-one"}).status_code == 200
    )


def test_health_is_exempt_from_auth(auth_client):
    assert auth_client.get("/healthz").status_code == 200
    assert auth_client.get("/readyz").status_code == 200


def test_api_keys_from_the_environment(monkeypatch):
    from api.settings import Settings

    monkeypatch.setenv("TUNER_API_KEYS", " a, b ,,c ")
    assert Settings().api_keys == ["a", "b", "c"]
    monkeypatch.setenv("TUNER_API_KEYS", "")
    assert Settings().api_keys == []
    assert Settings().auth_enabled is False


def test_openapi_documents_security_when_auth_is_on(auth_client):
    doc = auth_client.get("/openapi.json", headers={"X-API-Key": "key-one"}).json()
    assert set(doc["components"]["securitySchemes"]) == {"ApiKeyAuth", "BearerAuth"}
    assert doc["paths"]["/healthz"]["get"]["security"] == []
    assert "401" in doc["paths"]["/v1/jobs"]["get"]["responses"]


# ---------------------------------------------------------------- request size


@pytest.fixture
def small_client(store):
    app = create_app(make_settings(max_request_bytes=2048), store=store)
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def test_request_too_large_by_content_length(small_client):
    body = assert_problem(small_client.post("/v1/jobs", json={"pad": "x" * 4000}), 413)
    assert "2048" in body["detail"]


def test_request_too_large_streamed(small_client):
    def chunks():
        for _ in range(8):
            yield b" " * 512

    r = small_client.post(
        "/v1/simulate", content=chunks(), headers={"content-type": "application/json"}
    )
    assert_problem(r, 413)


def test_small_request_passes_the_limit(small_client):
    r = small_client.post("/v1/simulate", json={"scenario": "nope", "gains": {}})
    assert_problem(r, 422)


# ---------------------------------------------------------------- OpenAPI


def test_openapi_errors_are_problem_json(client):
    doc = client.get("/openapi.json").json()
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    assert {"Problem", "FieldError", "JobStatus", "JobPage", "GainSet", "SimulateResponse"} <= set(
        doc["components"]["schemas"]
    )
    for path, item in doc["paths"].items():
        for method, op in item.items():
            for code, response in op["responses"].items():
                if int(code) >= 400:
                    assert list(response["content"]) == [PROBLEM], (method, path, code)
    submit = doc["paths"]["/v1/jobs"]["post"]
    assert {"200", "202", "409", "413", "422"} <= set(submit["responses"])
    assert any(p["name"] == "Idempotency-Key" for p in submit["parameters"])
    assert "304" in doc["paths"]["/v1/jobs/{job_id}"]["get"]["responses"]
    events = doc["paths"]["/v1/jobs/{job_id}/events"]["get"]["responses"]["200"]["content"]
    assert "text/event-stream" in events
    plot = doc["paths"]["/v1/jobs/{job_id}/plot.png"]["get"]["responses"]["200"]["content"]
    assert "image/png" in plot
