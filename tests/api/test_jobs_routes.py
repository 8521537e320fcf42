"""Job routes on a real SQLite store: status, ETag/304, listing and pagination, result (409 until
ready), cancel, Server-Sent Events, plot."""

from __future__ import annotations

import threading

from api.client import parse_sse
from jobs.store import JobState
from tests.api.conftest import gainset_doc, run_to_success, seed_job

PROBLEM = "application/problem+json"


def assert_problem(r, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body = r.json()
    assert body["status"] == status
    assert {"type", "title", "status", "detail", "errors"} <= set(body)
    assert isinstance(body["errors"], list)
    return body


# ---------------------------------------------------------------- status and ETag


def test_status_document(client, store):
    job = seed_job(store)
    r = client.get(f"/v1/jobs/{job.id}")
    assert r.status_code == 200
    body = r.json()
    assert body["id"] == job.id
    assert body["state"] == "queued"
    assert body["attempts"] == 0 and body["max_attempts"] == 3
    assert body["progress"] == {"simulations": 0, "best_objective": None}
    assert body["created_at"].endswith("Z") and body["started_at"] is None
    assert body["links"] == {
        "self": f"/v1/jobs/{job.id}",
        "result": f"/v1/jobs/{job.id}/result",
        "events": f"/v1/jobs/{job.id}/events",
        "plot": f"/v1/jobs/{job.id}/plot.png",
        "cancel": f"/v1/jobs/{job.id}/cancel",
    }


def test_unknown_job_is_404_problem(client):
    body = assert_problem(client.get("/v1/jobs/doesnotexist"), 404)
    assert "doesnotexist" in body["detail"]
    assert_problem(client.get("/v1/jobs/doesnotexist/result"), 404)
    assert_problem(client.post("/v1/jobs/doesnotexist/cancel"), 404)
    assert_problem(client.get("/v1/jobs/doesnotexist/events"), 404)
    assert_problem(client.get("/v1/jobs/doesnotexist/plot.png"), 404)


def test_etag_and_304(client, store):
    job = seed_job(store)
    r = client.get(f"/v1/jobs/{job.id}")
    tag = r.headers["etag"]
    assert tag == f'"{job.id}.{job.version}"'

    r304 = client.get(f"/v1/jobs/{job.id}", headers={"If-None-Match": tag})
    assert r304.status_code == 304
    assert r304.content == b""
    assert r304.headers["etag"] == tag
    # weak form, lists and * match too
    assert (
        client.get(f"/v1/jobs/{job.id}", headers={"If-None-Match": f"W/{tag}"}).status_code == 304
    )
    assert (
        client.get(f"/v1/jobs/{job.id}", headers={"If-None-Match": f'"x", {tag}'}).status_code
        == 304
    )
    assert client.get(f"/v1/jobs/{job.id}", headers={"If-None-Match": "*"}).status_code == 304
    assert client.get(f"/v1/jobs/{job.id}", headers={"If-None-Match": '"other"'}).status_code == 200

    # a change of the job changes its ETag
    claimed = store.claim("w", 30.0)
    assert claimed is not None
    r2 = client.get(f"/v1/jobs/{job.id}", headers={"If-None-Match": tag})
    assert r2.status_code == 200
    assert r2.headers["etag"] != tag
    assert r2.json()["state"] == "running"
    assert r2.json()["attempts"] == 1


# ---------------------------------------------------------------- listing


def test_list_pagination_newest_first(client, store):
    ids = [seed_job(store, {"n": i}).id for i in range(7)]
    seen: list[str] = []
    url = "/v1/jobs?limit=3"
    pages = 0
    while url:
        r = client.get(url)
        assert r.status_code == 200, r.text
        page = r.json()
        assert len(page["items"]) <= 3
        seen += [j["id"] for j in page["items"]]
        pages += 1
        url = page["links"]["next"]
        if page["next_cursor"] is None:
            assert url is None
        else:
            assert f"cursor={page['next_cursor']}" in url
    assert pages == 3
    assert seen == list(reversed(ids))


def test_list_filter_by_state(client, store):
    a = seed_job(store, {"n": 1})
    b = seed_job(store, {"n": 2})
    client.post(f"/v1/jobs/{a.id}/cancel")
    r = client.get("/v1/jobs", params={"state": "cancelled"})
    assert [j["id"] for j in r.json()["items"]] == [a.id]
    r = client.get("/v1/jobs", params={"state": "queued", "limit": 1})
    assert [j["id"] for j in r.json()["items"]] == [b.id]
    assert r.json()["next_cursor"] is None


def test_list_bad_parameters_name_the_field(client):
    body = assert_problem(client.get("/v1/jobs", params={"cursor": "not-a-cursor"}), 422)
    assert [e["field"] for e in body["errors"]] == ["query.cursor"]
    body = assert_problem(client.get("/v1/jobs", params={"limit": 0}), 422)
    assert [e["field"] for e in body["errors"]] == ["query.limit"]
    body = assert_problem(client.get("/v1/jobs", params={"limit": "many"}), 422)
    assert [e["field"] for e in body["errors"]] == ["query.limit"]
    body = assert_problem(client.get("/v1/jobs", params={"state": "sleeping"}), 422)
    assert [e["field"] for e in body["errors"]] == ["query.state"]
    assert body["errors"][0]["pointer"] is None


# ---------------------------------------------------------------- result


def test_result_409_until_succeeded(client, store):
    job = seed_job(store)
    body = assert_problem(client.get(f"/v1/jobs/{job.id}/result"), 409)
    assert "queued" in body["detail"]
    claimed = store.claim("w", 30.0)
    assert claimed is not None
    body = assert_problem(client.get(f"/v1/jobs/{job.id}/result"), 409)
    assert "running" in body["detail"]
    assert claimed.lease_token is not None
    store.complete(claimed.id, claimed.lease_token, gainset_doc())
    r = client.get(f"/v1/jobs/{job.id}/result")
    assert r.status_code == 200
    assert r.headers["content-type"] == "application/json"
    doc = r.json()
    assert doc["schema"] == "gainset/v1"
    assert doc["gains"]["k1"] == 240.0
    assert doc["certificate"]["admissible"] is True
    assert doc["units"] == {"position": "m", "pressure": "MPa", "flow": "m^3/s"}


def test_result_of_failed_job_is_409_with_the_error(client, store):
    job = seed_job(store)
    claimed = store.claim("w", 30.0)
    assert claimed is not None and claimed.lease_token is not None
    store.fail(claimed.id, claimed.lease_token, "InvalidInput: scenarios.0: boom")
    body = assert_problem(client.get(f"/v1/jobs/{job.id}/result"), 409)
    assert "failed" in body["detail"] and "boom" in body["detail"]
    status = client.get(f"/v1/jobs/{job.id}").json()
    assert status["state"] == "failed"
    assert status["error"] == "InvalidInput: scenarios.0: boom"


# ---------------------------------------------------------------- cancel


def test_cancel_queued_then_finished_conflict(client, store):
    job = seed_job(store)
    r = client.post(f"/v1/jobs/{job.id}/cancel")
    assert r.status_code == 200
    assert r.json()["state"] == "cancelled"
    assert r.json()["cancel_requested"] is True
    body = assert_problem(client.post(f"/v1/jobs/{job.id}/cancel"), 409)
    assert "cancelled" in body["detail"]
    assert_problem(client.get(f"/v1/jobs/{job.id}/result"), 409)


def test_cancel_running_is_accepted(client, store):
    job = seed_job(store)
    assert store.claim("w", 30.0) is not None
    r = client.post(f"/v1/jobs/{job.id}/cancel")
    assert r.status_code == 202
    assert r.json()["state"] == "running"
    assert r.json()["cancel_requested"] is True
    # asking again is harmless while the worker has not stopped yet
    assert client.post(f"/v1/jobs/{job.id}/cancel").status_code == 202


# ---------------------------------------------------------------- events


def _events(client, job_id: str, **headers: str):
    with client.stream("GET", f"/v1/jobs/{job_id}/events", headers=headers) as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        return list(parse_sse(r.iter_lines()))


def test_events_of_a_finished_job(client, store):
    job = seed_job(store)
    run_to_success(store, job)
    events = _events(client, job.id)
    assert [e.event for e in events] == ["progress", "done"]
    assert events[-1].data["state"] == "succeeded"
    assert events[-1].id == str(store.get(job.id).version)


def test_events_follow_a_running_job_to_done(client, store):
    job = seed_job(store)
    claimed = store.claim("w", 30.0)
    assert claimed is not None and claimed.lease_token is not None
    token = claimed.lease_token
    events: list = []
    seen = threading.Condition()

    def wait_for(sims: int) -> None:  # the worker goes on once the stream has shown its last step
        with seen:
            assert seen.wait_for(
                lambda: any(e.event == "progress" and e.data["progress"].get("simulations") == sims for e in events),
                timeout=20,
            ), f"the stream never showed simulations={sims}"

    def work() -> None:
        with seen:
            seen.wait_for(lambda: bool(events), timeout=20)
        for i in range(1, 4):
            store.heartbeat(job.id, token, 30.0, {"simulations": 10 * i, "best_objective": 1.0 / i})
            wait_for(10 * i)
        store.complete(job.id, token, gainset_doc())

    t = threading.Thread(target=work)
    t.start()
    try:
        with client.stream("GET", f"/v1/jobs/{job.id}/events") as r:
            assert r.status_code == 200
            for e in parse_sse(r.iter_lines()):
                with seen:
                    events.append(e)
                    seen.notify_all()
    finally:
        t.join()
    kinds = [e.event for e in events]
    assert kinds[-1] == "done" and kinds.count("done") == 1
    assert kinds.count("progress") >= 4  # the running job, then each of its three steps
    versions = [int(e.id) for e in events if e.event == "progress"]
    assert versions == sorted(set(versions))  # one event per version, increasing
    sims = [e.data["progress"].get("simulations", 0) for e in events if e.event == "progress"]
    assert sims == sorted(sims) and sims[-1] == 30
    assert events[-1].data["state"] == "succeeded"


def test_events_resume_after_last_event_id(client, store):
    job = seed_job(store)
    done = run_to_success(store, job)
    events = _events(client, job.id, **{"Last-Event-ID": str(done.version)})
    assert [e.event for e in events] == ["done"]


def test_events_of_cancelled_job(client, store):
    job = seed_job(store)
    client.post(f"/v1/jobs/{job.id}/cancel")
    events = _events(client, job.id)
    assert events[-1].event == "done"
    assert events[-1].data["state"] == JobState.CANCELLED.value


# ---------------------------------------------------------------- plot


def test_plot_409_before_result(client, store):
    job = seed_job(store)
    assert_problem(client.get(f"/v1/jobs/{job.id}/plot.png"), 409)


def test_plot_png(client, store):
    job = seed_job(store)
    run_to_success(store, job)
    r = client.get(f"/v1/jobs/{job.id}/plot.png")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png"
    assert r.content.startswith(b"\x89PNG\r\n\x1a\n")
