"""The dashboard's calibration page through TestClient on a real SQLite store: it renders for a
queued, running, failed, cancelled and succeeded calibration; a live one follows its event
stream and can be cancelled (CSRF-checked); a finished one shows the fitted parameters with
their 95 % intervals, the fit plot and the link to a tuning job over the result, whose spec the
API accepts; another tenant's calibration is 404. Calibrations come through the API's own
validation (`check_calibration`) and a fit's result shape (`calibration/v1`)."""

from __future__ import annotations

import re
from typing import Any

import yaml

from api import calibration_services as cal
from api import create_app
from jobs.store import CALIBRATION_KIND, Job, JobStore
from models.scenario import preset
from tests.api.conftest import TestClient, make_settings
from tests.api.test_calibration_http import FIT, small_calibration
from tests.api.test_dashboard import csrf


def submit(store: JobStore, owner: str | None = None, **extra: Any) -> Job:
    checked = cal.check_calibration(cal.from_document(small_calibration(rows=150, **extra)))
    job, _ = store.submit(checked.spec, kind=CALIBRATION_KIND, inputs=checked.inputs, owner=owner)
    return job


def fitted_result() -> dict[str, Any]:
    """A calibration/v1 document as `tuner.calibrate.build_result` writes it."""
    scenario = preset("paper-30m").document() | {"name": "rig-fit"}
    scenario["truth_factors"] = {**scenario["truth_factors"], "bulk_modulus": 0.71}
    return {
        "schema": "calibration/v1",
        "scenario": scenario,
        "parameters": {
            "truth_factors.bulk_modulus": {"estimate": 0.71, "std_error": 0.004, "ci95": [0.702, 0.718],
                                           "initial": 0.8, "bounds": [0.4, 2.0], "at_bound": False},
            "truth_factors.viscous_damping": {"estimate": 2.0, "std_error": 0.3, "ci95": [1.4, 2.6],
                                              "initial": 1.3, "bounds": [0.5, 2.0], "at_bound": True},
        },
        "correlation": {"names": list(FIT), "matrix": [[1.0, 0.2], [0.2, 1.0]]},
        "fit": {"fit-a.csv": {"angle_rmse_deg": 0.0011, "load_pressure_rmse_mpa": 0.012, "samples": 151}},
        "holdout": {"holdout.csv": {"angle_rmse_deg": 0.0021, "load_pressure_rmse_mpa": 0.015, "samples": 151}},
        "warnings": ["truth_factors.viscous_damping ended at a bound: widen its bounds"],
        "statistics": {"weighted_rms": 0.81},
        "search": {"replays": 14, "jacobians": 12, "starts": 1, "delays": [0], "fit_wall_s": 0.04},
        "provenance": {"spec": {"substeps": 2}},
    }  # fmt: skip


def claimed(store: JobStore, job: Job) -> str:
    c = store.claim("w", 30.0)
    assert c is not None and c.id == job.id and c.lease_token
    return c.lease_token


def test_live_calibration_page_follows_its_stream_and_cancels(client: TestClient, store: JobStore):
    job = submit(store)
    html = client.get(f"/calibrations/{job.id}").text
    assert 'class="state state-queued"' in html and 'id="cancel"' in html
    assert f'sse-connect="/v1/calibrations/{job.id}/events"' in html and 'sse-close="done"' in html
    assert f'hx-get="/calibrations/{job.id}/panel" hx-trigger="sse:done"' in html
    assert 'data-chart="history"' in html and "truth_factors.bulk_modulus" in html  # the spec
    token = claimed(store, job)
    store.heartbeat(job.id, token, 30.0, {"simulations": 42, "best_objective": 3.5, "phase": "screening delay 0 start 1/1"})  # fmt: skip
    html = client.get(f"/calibrations/{job.id}").text
    assert 'class="state state-running"' in html
    assert '<span id="evaluations">42</span>' in html and "screening delay 0" in html
    with client.stream("GET", f"/v1/calibrations/{job.id}/events") as stream:
        assert next(stream.iter_lines()) == "event: progress"
    assert client.post(f"/calibrations/{job.id}/cancel").status_code == 403  # no CSRF token
    r = client.post(f"/calibrations/{job.id}/cancel", data={"csrf_token": csrf(client)})
    assert r.status_code == 200 and "cancel requested" in r.text
    assert store.get(job.id).cancel_requested


def test_finished_failed_and_cancelled_pages(client: TestClient, store: JobStore):
    failed = submit(store)
    store.fail(failed.id, claimed(store, failed), "InvalidInput: the fitted values violate ...")
    html = client.get(f"/calibrations/{failed.id}").text
    assert 'class="state state-failed"' in html and "the fitted values violate" in html
    assert "sse-connect" not in html and 'id="parameters"' not in html

    stopped = submit(store)
    store.request_cancel(stopped.id)
    assert 'id="cancelled-note"' in client.get(f"/calibrations/{stopped.id}").text

    done = submit(store)
    assert store.complete(done.id, claimed(store, done), fitted_result())
    html = client.get(f"/calibrations/{done.id}").text
    assert 'class="state state-succeeded"' in html and "sse-connect" not in html
    row = re.search(r'<tr data-parameter="truth_factors.bulk_modulus">(.*?)</tr>', html, re.S)
    assert row and "0.71" in row.group(1) and "[0.702, 0.718]" in row.group(1)
    assert 'data-parameter="truth_factors.viscous_damping" class="at-bound"' in html
    assert "ended at a bound" in html and 'data-holdout="holdout.csv"' in html
    assert f'src="/v1/calibrations/{done.id}/plot.png"' in html
    assert f'href="/calibrations/{done.id}/calibrated.json"' in html
    download = client.get(f"/calibrations/{done.id}/calibrated.json")
    assert download.json()["schema"] == "calibration/v1"
    assert "rig-fit.json" in download.headers["content-disposition"]
    assert client.get(f"/calibrations/{stopped.id}/calibrated.json").status_code == 409

    # "Tune on this calibration": /new prefilled with a tuning job over the result, accepted
    assert f'href="/new?calibration={done.id}"' in html
    new = client.get(f"/new?calibration={done.id}").text
    text = re.search(r'<textarea id="spec" name="spec"[^>]*>(.*?)</textarea>', new, re.S)
    assert text
    import html as html_lib

    spec = yaml.safe_load(html_lib.unescape(text.group(1)))
    assert spec["variations"]["from_calibration"]["scenario"]["name"] == "rig-fit"
    r = client.post("/v1/jobs", json=spec)
    assert r.status_code == 202, r.text
    assert client.get("/new?calibration=nope").status_code == 404
    assert client.get(f"/new?calibration={failed.id}").status_code == 409
    assert client.get("/calibrations/nope").status_code == 404
    listing = client.get("/calibrations").text
    ids = re.findall(r'class="calibration-row" data-calibration-id="(\w+)" data-state="(\w+)"', listing)
    assert ids == [(done.id, "succeeded"), (stopped.id, "cancelled"), (failed.id, "failed")]
    assert done.id not in client.get("/").text  # the job list has tuning jobs only
    only = client.get("/calibrations?state=failed").text
    assert failed.id in only and done.id not in only
    assert client.get("/calibrations?state=bogus").status_code == 422
    assert client.get(f"/jobs/{done.id}").status_code == 404  # a calibration is not a job page


def test_a_tenant_sees_only_its_own_calibration_pages(store: JobStore):
    app = create_app(make_settings(api_keys=["alice:ka", "bob:kb"]), store=store)
    job = submit(store, owner="alice")
    with TestClient(app) as client:
        assert client.get(f"/calibrations/{job.id}", follow_redirects=False).status_code == 303
        client.post("/login", data={"api_key": "kb", "csrf_token": csrf(client)})
        assert client.get(f"/calibrations/{job.id}").status_code == 404
        assert client.get(f"/calibrations/{job.id}/calibrated.json").status_code == 404
        assert job.id not in client.get("/calibrations").text
    with TestClient(app) as client:
        client.post("/login", data={"api_key": "ka", "csrf_token": csrf(client)})
        page = client.get(f"/calibrations/{job.id}", follow_redirects=False)
        assert page.status_code == 200 and 'data-calibration-id="' + job.id in page.text
        assert job.id in client.get("/calibrations").text
