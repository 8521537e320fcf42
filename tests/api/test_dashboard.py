"""The dashboard through TestClient on a real SQLite store: every page renders for an empty
list and for queued, running, failed, cancelled and succeeded jobs; the htmx / SSE wiring is in
the HTML; the result page's marks and trajectory come from a real simulation of the gain set;
forms check the CSRF token; with keys on, pages ask for a login and show only the key's jobs;
a warm job page is served in <= 50 ms (p50) and the static assets total <= 300 KB."""

from __future__ import annotations

import json
import re
import statistics
import time
from pathlib import Path
from typing import Any

import pytest

import tuner
from api import create_app
from api.dashboard import STATIC_DIR
from api.dashboard.pages import examples
from api.dashboard.views import MAX_POINTS
from jobs.store import Job, JobStore
from models.scenario import preset
from tests.api.conftest import (
    EXAMPLES,
    PAPER_EXPERIMENT_GAINS,
    TestClient,
    gainset_doc,
    make_settings,
    seed_job,
)

STATIC_BUDGET_BYTES = 300 * 1024
PAGE_BUDGET_S = 0.050


def real_gainset(**constraints: Any) -> dict[str, Any]:
    """A gain-set document whose metrics are a real simulation of its gains on paper-30m."""
    result = tuner.simulate("paper-30m", PAPER_EXPERIMENT_GAINS)
    doc = preset("paper-30m").document()
    return gainset_doc(
        metrics={"paper-30m": dict(result.metrics)},
        objective={
            "aggregation": {"kind": "mean"},
            "value_rmse_deg": result.metrics["rmse_deg"],
            "feasible": True,
            "constraints": {"angle_margin_deg": 0.0, **constraints},
        },
        provenance={
            "scenarios": [{"name": "paper-30m", "sha256": "x", "document": doc}],
            "spec": {"name": "seeded", "substeps": 2},
            "seed": 0,
        },
        history=[
            {"simulations": 1, "best_objective": 0.03},
            {"simulations": 40, "best_objective": 0.004},
        ],
        importances={"k1": 0.6, "tau4": 0.4},
        validation={
            "n": 3,
            "hard_constraints_met_fraction": 2 / 3,
            "rmse_deg_mean": 0.002,
            "rmse_deg_worst": 0.004,
            "scenarios": {
                "mc-0": {"rmse_deg": 0.001, "hard_constraints_met": True},
                "mc-1": {"rmse_deg": 0.001, "hard_constraints_met": True},
                "mc-2": {"rmse_deg": 0.004, "hard_constraints_met": False},
            },
        },
        search={"simulations": 40, "rejected_by_certificate": 2, "wall_s": 1.5},
    )


def succeeded_job(store: JobStore, result: dict[str, Any], name: str = "done") -> Job:
    job, _ = store.submit({"name": name, "budget": {"max_simulations": 40}})
    claimed = store.claim("w", 30.0)
    assert claimed is not None and claimed.id == job.id and claimed.lease_token
    assert store.complete(job.id, claimed.lease_token, result)
    return store.get(job.id)


def running_job(store: JobStore, name: str = "busy") -> Job:
    job, _ = store.submit({"name": name, "budget": {"max_simulations": 1500}})
    claimed = store.claim("w", 30.0)
    assert claimed is not None and claimed.lease_token
    progress = {"simulations": 120, "best_objective": 0.0042, "budget_simulations": 1500}
    store.heartbeat(job.id, claimed.lease_token, 30.0, progress | {"phase": "global"})
    return store.get(job.id)


def csrf(client: TestClient) -> str:
    if not client.cookies.get("tuner_csrf"):
        client.get("/new")
    token = client.cookies.get("tuner_csrf")
    assert token
    return token


def script_json(html: str, element_id: str) -> Any:
    m = re.search(rf'<script type="application/json" id="{element_id}">(.*?)</script>', html, re.S)
    assert m, f"no #{element_id} in the page"
    return json.loads(m.group(1))


# ---------------------------------------------------------------- the list


def test_empty_list(client: TestClient):
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "No jobs yet" in r.text
    assert 'hx-get="/fragments/jobs?' in r.text and 'hx-trigger="every 2s"' in r.text
    for asset in ("htmx.min.js", "htmx-ext-sse.min.js", "uPlot.iife.min.js", "dashboard.js"):
        assert f'src="/static/vendor/{asset}"' in r.text or f'src="/static/{asset}"' in r.text
    assert "default-src 'self'" in r.headers["content-security-policy"]
    assert "tuner_csrf" in r.headers["set-cookie"]


def test_list_rows_states_filter_and_pages(client: TestClient, store: JobStore):
    busy = running_job(store)
    done = succeeded_job(store, gainset_doc(), "finished")
    failed, _ = store.submit({"name": "broken"})
    claimed = store.claim("w", 30.0)
    assert claimed is not None and claimed.id == failed.id and claimed.lease_token
    store.fail(failed.id, claimed.lease_token, "SimulationError: boom")
    queued = seed_job(store, {"name": "waiting"})

    html = client.get("/").text
    for job, state in (
        (queued, "queued"),
        (busy, "running"),
        (done, "succeeded"),
        (failed, "failed"),
    ):
        row = re.search(rf'<tr class="job-row" data-job-id="{job.id}" data-state="(\w+)">', html)
        assert row and row.group(1) == state
    assert "120 / 1500" in html and "0.0042" in html  # progress of the running job

    only = client.get("/?state=running").text
    assert busy.id in only and queued.id not in only and done.id not in only
    assert client.get("/?state=bogus").status_code == 422

    first = client.get("/?limit=2").text
    assert first.count('class="job-row"') == 2
    next_url = re.search(r'href="(/\?cursor=[^"]+)" id="next-page"', first)
    assert next_url, "a next-page link"
    second = client.get(next_url.group(1).replace("&amp;", "&") + "&limit=2").text
    assert second.count('class="job-row"') == 2
    assert set(re.findall(r'data-job-id="(\w+)"', first)).isdisjoint(
        re.findall(r'data-job-id="(\w+)"', second)
    )

    fragment = client.get("/fragments/jobs?state=failed")
    assert fragment.text.lstrip().startswith('<tbody id="rows"')
    assert failed.id in fragment.text and busy.id not in fragment.text


# ---------------------------------------------------------------- one job


def test_running_job_page_follows_the_event_stream(client: TestClient, store: JobStore):
    job = running_job(store)
    html = client.get(f"/jobs/{job.id}").text
    assert 'hx-ext="sse"' in html
    assert f'sse-connect="/v1/jobs/{job.id}/events"' in html and 'sse-close="done"' in html
    assert 'hx-trigger="sse:progress"' in html
    assert f'hx-get="/jobs/{job.id}/panel" hx-trigger="sse:done"' in html
    assert f'hx-post="/jobs/{job.id}/cancel"' in html
    assert re.search(r'<progress id="progress-bar" max="1500" value="120">', html)
    assert script_json(html, "history-data") == [[120, 0.0042]]
    assert "X-CSRF-Token" in html  # hx-headers on the body
    # the stream the page connects to exists and carries the status documents
    with client.stream("GET", f"/v1/jobs/{job.id}/events") as stream:
        first = next(stream.iter_lines())
        assert first == "event: progress"


def test_queued_job_page(client: TestClient, store: JobStore):
    job = seed_job(store, {"name": "waiting"})
    html = client.get(f"/jobs/{job.id}").text
    assert 'class="state state-queued"' in html and "sse-connect" in html and 'id="cancel"' in html


def test_failed_job_page(client: TestClient, store: JobStore):
    job, _ = store.submit({"name": "broken"})
    claimed = store.claim("w", 30.0)
    assert claimed is not None and claimed.lease_token
    store.fail(job.id, claimed.lease_token, "SimulationError: the rollout diverged")
    html = client.get(f"/jobs/{job.id}").text
    assert 'class="state state-failed"' in html
    assert "SimulationError: the rollout diverged" in html
    assert "sse-connect" not in html and 'id="cancel"' not in html and 'id="gains"' not in html


def test_cancelled_job_page(client: TestClient, store: JobStore):
    job = seed_job(store, {"name": "stopped"})
    store.request_cancel(job.id)
    html = client.get(f"/jobs/{job.id}").text
    assert 'class="state state-cancelled"' in html and 'id="cancelled-note"' in html
    assert "sse-connect" not in html and 'id="cancel"' not in html


def test_succeeded_job_page_from_a_real_simulation(client: TestClient, store: JobStore):
    gainset = real_gainset()
    job = succeeded_job(store, gainset)
    r = client.get(f"/jobs/{job.id}")
    assert r.status_code == 200
    html = r.text
    assert "sse-connect" not in html and 'id="cancel"' not in html
    assert re.search(r"<th>k1</th><td class=\"num\">240</td>", html)
    assert 'id="q-min-eig">0.42<' in html
    # a mark per hard constraint, all met by the paper's gains on paper-30m
    assert 'data-check="max_angle"' in html and 'data-check="final_angle"' in html
    assert 'class="mark fail"' not in html.split('id="metrics"')[1].split("</table>")[0]
    # the trajectory is a re-simulation of the gain set: its rmse is the result's
    traj = script_json(html, "trajectory-data")
    assert traj["rmse_deg"] == pytest.approx(gainset["metrics"]["paper-30m"]["rmse_deg"], rel=1e-12)
    n = len(traj["t"])
    assert 2 < n <= MAX_POINTS and all(len(traj[k]) == n for k in ("phi", "ref", "err", "u"))
    assert traj["t"] == sorted(traj["t"]) and traj["t"][-1] == pytest.approx(8.0, abs=0.02)
    assert traj["limits"]["max_angle_deg"] == 95.2
    assert traj["limits"]["in_place_low_deg"] == 94.8
    assert traj["limits"]["rated_flow_lpm"] == pytest.approx(6.667e-4 * 6e4)
    assert script_json(html, "history-data") == [[1, 0.03], [40, 0.004]]
    assert 'id="met-fraction">66.67 %' in html  # validation summary
    assert html.count('class="hbar"') == 10  # the rmse histogram over the draws
    assert '<th>k1</th><td><div class="hbar-h">' in html  # importances
    cmd = "tuner simulate --scenario paper-30m --controller absmc --gains"
    # the metrics name the substeps they converged at: the command lets simulate choose them again
    assert cmd in html and "--substeps" not in html
    # the gain set download is the API's document
    dl = client.get(f"/jobs/{job.id}/gainset.json")
    assert dl.headers["content-disposition"].startswith('attachment; filename="done-')
    assert dl.json() == client.get(f"/v1/jobs/{job.id}/result").json()
    assert client.get(f"/jobs/{job.id}/trajectory/0").json() == traj
    assert client.get(f"/jobs/{job.id}/trajectory/1").status_code == 404
    # the panel the running page swaps in on `done` is the same section
    panel = client.get(f"/jobs/{job.id}/panel").text
    assert panel.lstrip().startswith('<section id="job"') and 'id="gains"' in panel


def test_a_user_constraint_violated_is_marked(client: TestClient, store: JobStore):
    job = succeeded_job(store, real_gainset(u_tv_max=1e-6))
    html = client.get(f"/jobs/{job.id}").text
    table = html.split('id="metrics"')[1].split("</table>")[0]
    assert re.search(r'class="mark fail" data-check="u_tv"[^>]*>&#10007; u_tv &lt;= 1e-06', table)
    assert 'class="mark pass" data-check="max_angle"' in table


def test_unknown_job_is_a_404_page(client: TestClient):
    r = client.get("/jobs/nope")
    assert r.status_code == 404 and "job nope not found" in r.text


def test_job_page_speed_and_static_size(client: TestClient, store: JobStore):
    """Acceptance 3: a warm job page in <= 50 ms (p50 of 30) and static assets <= 300 KB."""
    job = succeeded_job(store, real_gainset())
    assert client.get(f"/jobs/{job.id}").status_code == 200  # simulates once, then cached
    times = []
    for _ in range(30):
        t0 = time.perf_counter()
        r = client.get(f"/jobs/{job.id}")
        times.append(time.perf_counter() - t0)
        assert r.status_code == 200
    p50 = statistics.median(times)
    assert p50 <= PAGE_BUDGET_S, f"job page p50 {p50 * 1e3:.1f} ms > {PAGE_BUDGET_S * 1e3:.0f} ms"

    files = [p for p in Path(STATIC_DIR).rglob("*") if p.is_file()]
    total = sum(p.stat().st_size for p in files)
    assert total <= STATIC_BUDGET_BYTES, f"static assets {total} bytes > {STATIC_BUDGET_BYTES}"
    html = r.text
    served = 0
    for url in re.findall(r'(?:src|href)="(/static/[^"]+)"', html):
        asset = client.get(url)
        assert asset.status_code == 200, url
        served += len(asset.content)
    assert 0 < served <= total


# ---------------------------------------------------------------- forms


def test_new_page_is_prefilled_from_the_examples(client: TestClient):
    html = client.get("/new").text
    quick = (EXAMPLES / "quick.yaml").read_text()
    assert "name: quick" in html and quick.splitlines()[-1] in html
    for name in ("quick", "paper-30m", "robust"):
        assert f'href="/new?example={name}"' in html
    assert "name: robust" in client.get("/new?example=robust").text
    assert 'hx-post="/new/validate"' in html


def test_packaged_examples_are_the_repositorys():
    packaged = Path(STATIC_DIR).parent / "examples"
    for name, text in examples().items():
        copy = packaged / f"{name}.yaml"
        if copy.exists():
            assert copy.read_text() == text, f"api/dashboard/examples/{name}.yaml is stale"


def test_validate_names_the_field_like_the_api(client: TestClient):
    token = csrf(client)
    bad = "budget: {max_simulations: 0}"
    r = client.post("/new/validate", data={"spec": bad, "csrf_token": token})
    assert r.status_code == 200
    assert '<code class="field">body.budget.max_simulations</code>' in r.text
    api = client.post("/v1/jobs", json={"budget": {"max_simulations": 0}})
    assert api.status_code == 422
    assert api.json()["errors"][0]["field"] == "body.budget.max_simulations"
    assert api.json()["errors"][0]["message"] in r.text
    ok = client.post("/new/validate", data={"spec": "{}", "csrf_token": token})
    assert "The spec is valid" in ok.text
    garbled = client.post("/new/validate", data={"spec": "a: [1,", "csrf_token": token})
    assert '<code class="field">body</code>' in garbled.text and "line" in garbled.text
    assert client.get("/v1/jobs").json()["items"] == []  # nothing was enqueued


def test_submit_redirects_to_the_new_job(client: TestClient, store: JobStore):
    token = csrf(client)
    spec = (EXAMPLES / "quick.yaml").read_text()
    r = client.post("/new", data={"spec": spec, "csrf_token": token}, follow_redirects=False)
    assert r.status_code == 303
    job_id = r.headers["location"].rsplit("/", 1)[1]
    assert r.headers["location"] == f"/jobs/{job_id}"
    assert store.get(job_id).spec["name"] == "quick"
    bad = client.post("/new", data={"spec": "controller: nope", "csrf_token": token})
    assert '<code class="field">body.controller</code>' in bad.text
    assert "controller: nope" in bad.text  # the text is kept in the editor


def test_forms_need_the_csrf_token(client: TestClient, store: JobStore):
    csrf(client)
    assert client.post("/new", data={"spec": "{}"}).status_code == 403
    assert client.post("/new", data={"spec": "{}", "csrf_token": "forged"}).status_code == 403
    job = seed_job(store)
    assert client.post(f"/jobs/{job.id}/cancel").status_code == 403
    assert store.get(job.id).state.value == "queued"


def test_cancel_from_the_page(client: TestClient, store: JobStore):
    token = csrf(client)
    job = seed_job(store)
    r = client.post(f"/jobs/{job.id}/cancel", headers={"X-CSRF-Token": token, "HX-Request": "true"})
    assert r.status_code == 200 and "cancel requested" in r.text
    assert store.get(job.id).state.value == "cancelled"
    again = client.post(
        f"/jobs/{job.id}/cancel", headers={"X-CSRF-Token": token, "HX-Request": "true"}
    )
    assert again.status_code == 409


# ---------------------------------------------------------------- compare


def test_compare_two_jobs(client: TestClient, store: JobStore):
    a = succeeded_job(store, real_gainset(), "alpha")
    other = dict(PAPER_EXPERIMENT_GAINS, k1=300.0)
    metrics = dict(tuner.simulate("paper-30m", other).metrics)
    b = succeeded_job(
        store, real_gainset() | {"gains": other, "metrics": {"paper-30m": metrics}}, "beta"
    )
    html = client.get(f"/compare?ids={a.id},{b.id}").text
    assert "alpha" in html and "beta" in html
    assert '<td class="num">240</td>' in html and '<td class="num">300</td>' in html
    overlay = script_json(html, "overlay-data")
    assert overlay["labels"] == [f"alpha {a.id[:8]}", f"beta {b.id[:8]}"]
    assert len(overlay["phi"]) == 2 and len(overlay["phi"][1]) == len(overlay["t"])
    # the list's checkboxes send ids=a&ids=b
    assert client.get(f"/compare?ids={a.id}&ids={b.id}").status_code == 200
    assert client.get(f"/compare?ids={a.id}").status_code == 422
    assert client.get("/compare?ids=" + ",".join([a.id, b.id, "c", "d", "e"])).status_code == 422
    assert client.get(f"/compare?ids={a.id},missing").status_code == 404


def test_pages_are_not_in_the_openapi_document(client: TestClient):
    paths = client.get("/openapi.json").json()["paths"]
    assert all(p.startswith("/v1") or p in {"/healthz", "/readyz", "/metrics"} for p in paths)


# ---------------------------------------------------------------- auth


@pytest.fixture
def keyed(store: JobStore) -> Any:
    settings = make_settings(api_keys=["alice:alice-key", "bob:bob-key"])
    with TestClient(create_app(settings, store=store), raise_server_exceptions=False) as c:
        yield c


def test_login_once_then_only_your_jobs(keyed: TestClient, store: JobStore):
    r = keyed.get("/jobs/x?y=1", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/login?next=%2Fjobs%2Fx%3Fy%3D1"
    assert keyed.get("/", follow_redirects=False).headers["location"] == "/login?next=%2F"
    mine = keyed.post("/v1/jobs", json={"name": "alices"}, headers={"X-API-Key": "alice-key"})
    theirs = keyed.post("/v1/jobs", json={"name": "bobs"}, headers={"X-API-Key": "bob-key"})
    assert mine.status_code == 202 and theirs.status_code == 202

    page = keyed.get("/login?next=/")
    assert page.status_code == 200 and 'type="password"' in page.text
    token = keyed.cookies.get("tuner_csrf")
    wrong = keyed.post("/login", data={"api_key": "nope", "csrf_token": token, "next": "/"})
    assert "not accepted" in wrong.text and not keyed.cookies.get("tuner_session")
    r = keyed.post(
        "/login",
        data={"api_key": "alice-key", "csrf_token": token, "next": "/"},
        follow_redirects=False,
    )
    assert r.status_code == 303 and r.headers["location"] == "/"
    cookie = r.headers["set-cookie"]
    assert "tuner_session=alice-key" in cookie and "HttpOnly" in cookie
    assert "samesite=strict" in cookie.lower()
    assert "alice-key" not in r.headers["location"]

    html = keyed.get("/").text
    assert "alices" in html and "bobs" not in html
    assert keyed.get(f"/jobs/{theirs.json()['id']}").status_code == 404
    assert keyed.get(f"/jobs/{mine.json()['id']}").status_code == 200
    # the page's event stream authenticates by the same cookie
    with keyed.stream("GET", f"/v1/jobs/{mine.json()['id']}/events") as stream:
        assert stream.status_code == 200
    # forms submit as the logged-in tenant
    sub = keyed.post(
        "/new", data={"spec": "name: via-form", "csrf_token": token}, follow_redirects=False
    )
    assert sub.status_code == 303
    assert store.get(sub.headers["location"].rsplit("/", 1)[1]).spec["name"] == "via-form"
    # an open redirect through next= is refused
    r = keyed.post(
        "/login",
        data={"api_key": "alice-key", "csrf_token": token, "next": "//evil.example"},
        follow_redirects=False,
    )
    assert r.headers["location"] == "/"


def test_trajectory_of_each_tuning_scenario(client: TestClient, store: JobStore):
    gainset = real_gainset()
    m50 = dict(tuner.simulate("paper-50m", PAPER_EXPERIMENT_GAINS).metrics)
    gainset["metrics"]["paper-50m"] = m50
    doc50 = preset("paper-50m").document()
    gainset["provenance"]["scenarios"].append({"name": "paper-50m", "document": doc50})
    job = succeeded_job(store, gainset)
    html = client.get(f"/jobs/{job.id}").text
    assert '<select id="traj-scenario"' in html and '<option value="1">paper-50m</option>' in html
    second = client.get(f"/jobs/{job.id}/trajectory/1").json()
    assert second["scenario"] == "paper-50m"
    assert second["rmse_deg"] == pytest.approx(m50["rmse_deg"], rel=1e-12)
    assert html.count('class="mark pass" data-check="max_angle"') == 2
    assert client.get(f"/jobs/{job.id}/trajectory/2").status_code == 404


def test_running_page_starts_its_chart_from_the_study_of_record(
    client: TestClient, store: JobStore
):
    import optuna

    job = running_job(store)
    url = getattr(store, "optuna_storage_url", None)
    assert url, "the SQLite store names its Optuna storage"
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(study_name=f"job-{job.id}", storage=url)
    dist = {"k1": optuna.distributions.FloatDistribution(1.0, 1e3)}
    for sims, value, feasible in ((1, 0.03, True), (20, 0.5, False), (60, 0.008, True)):
        study.add_trial(
            optuna.trial.create_trial(
                params={"k1": 240.0},
                distributions=dist,
                value=value,
                user_attrs={"simulations": sims, "feasible": feasible},
            )
        )
    html = client.get(f"/jobs/{job.id}").text
    # the improvements so far (infeasible ones left out), then the latest progress report
    assert script_json(html, "history-data") == [[1, 0.03], [60, 0.008], [120, 0.0042]]
    other = running_job(store, "no study yet")
    assert script_json(client.get(f"/jobs/{other.id}").text, "history-data") == [[120, 0.0042]]


def test_fragment_errors_are_escaped(client: TestClient):
    r = client.get("/fragments/jobs", params={"cursor": "<script>x</script>"})
    assert r.status_code in (404, 422)
    message = re.search(r"<td[^>]*>(.*)</td>", r.text, re.S)
    assert message and "cursor" in message.group(1)
    assert "<" not in message.group(1) and ">" not in message.group(1)
