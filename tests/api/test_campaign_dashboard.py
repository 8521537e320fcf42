"""The dashboard's campaign pages through TestClient on a real SQLite store: the list and its
create form (CSRF-checked; a bad field is shown naming it, as `POST /v1/campaigns` names it);
a campaign's page with its runs uploaded through the page's form route (a bad CSV names the
file and row, nothing stored), *Start round 0* (the live card on the round's event stream),
a finished round (structure, adequacy, predicted tracking with its spread, safe, fit plot,
report, gains download), a fourth run taken as logged with round 0's gains and round 1's
measured-vs-predicted shown on round 0's row; another tenant's campaign is a 404 page.

Rounds are completed by hand (claim, heartbeat, complete) with a result of the real round's
shape: the real round in a browser is tests/e2e/test_campaign_page_browser.py."""

from __future__ import annotations

import base64
import re
from pathlib import Path
from typing import Any

from api import create_app
from jobs.store import CAMPAIGN_ROUND_KIND, JobStore
from tests.api.conftest import TestClient, gainset_doc, make_settings
from tests.api.test_dashboard import csrf

RECORDINGS = Path(__file__).resolve().parents[2] / "examples" / "recordings"
PNG = b"\x89PNG\r\n\x1a\nfake"


def short_run(name: str = "fit-a.csv", rows: int = 120) -> str:
    lines = (RECORDINGS / name).read_text().splitlines()
    return "\n".join(lines[: rows + 1]) + "\n"


def create(client: TestClient, **fields: str) -> str:
    data = {"base": "rig-30m", "seed": "3", "tuning": "budget: {max_wall_s: 30}\n", **fields}
    r = client.post("/campaigns", data={**data, "csrf_token": csrf(client)}, follow_redirects=False)
    assert r.status_code == 303, r.text
    m = re.fullmatch(r"/campaigns/([0-9a-f-]+)", r.headers["location"])
    assert m, r.headers["location"]
    return m.group(1)


def upload(client: TestClient, cid: str, runs: dict[str, str], **kw: Any) -> Any:
    files = [("run", (name, text.encode(), "text/csv")) for name, text in runs.items()]
    return client.post(f"/campaigns/{cid}/runs", data={"csrf_token": csrf(client)}, files=files, **kw)


def round_result(n: int, runs: list[str], measured: list[dict[str, Any]] | None = None,
                 refuted: dict[str, Any] | None = None, steps: dict[str, Any] | None = None,
                 unpinned: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """A round job's result as `jobs.campaign.round_result` returns it."""
    gainset = gainset_doc()
    reason = "every hard constraint holds on 6 scenarios with a 0.03 deg margin and u_tv <= 0.3"
    gainset["campaign"] = {
        "round": n, "runs": runs, "new_runs": runs, "margin_deg": 0.03, "safe": True, "reason": reason,
        "structure": {"chosen": "first-order spool", "reason": "lowest held-out score"},
        "adequacy": {"verdict": "marginal", "runs": {r: "marginal" for r in runs}},
        "predicted": {"rmse_deg": 0.00405, "rmse_deg_range": [0.00405, 0.00427], "max_deg": 95.0082,
                      "max_deg_worst": 95.0084, "scenarios": 6},
        "measured_vs_predicted": measured or [], "corners_refuted": refuted, "steps_toward_tuned": steps,
        "integers_unpinned": unpinned or [],
    }  # fmt: skip
    return {"round": n, "safe": True, "reason": reason, "gainset": gainset,
            "record": {"round": n, "runs": runs, "gains": gainset["gains"], "predicted": gainset["campaign"]["predicted"]},
            "calibrated": {"schema": "calibration/v1"}, "report": f"# Campaign round {n}\n\nthe report\n",
            "fit_png": base64.b64encode(PNG).decode()}  # fmt: skip


def finish_round(store: JobStore, result: dict[str, Any]) -> None:
    job = store.claim("test-worker", 30.0)
    assert job is not None and job.kind == CAMPAIGN_ROUND_KIND and job.lease_token
    store.heartbeat(job.id, job.lease_token, 30.0, {"simulations": 0, "phase": "structure",
                                                     "message": "structure: first-order spool, fold 1/1"})  # fmt: skip
    assert store.complete(job.id, job.lease_token, result)


def test_the_list_and_the_create_form_name_a_bad_field(client: TestClient) -> None:
    page = client.get("/campaigns")
    assert page.status_code == 200 and "No campaigns yet" in page.text
    assert '<a href="/campaigns">Campaigns</a>' in page.text  # the nav bar
    assert 'id="campaign-form"' in page.text and '<option value="rig-30m" selected>' in page.text
    assert client.post("/campaigns", data={"base": "rig-30m"}).status_code == 403  # no CSRF token
    token = csrf(client)
    for data, field in [
        ({"base": "rig-30m", "seed": "three"}, "body.seed"),
        ({"base": "rig-30m", "target_deg": "ninety"}, "body.reference.target_deg"),
        ({"base": "rig-31m"}, "body.base"),
        ({"base": "rig-30m", "tuning": "constraints: {u_tv_maximum: 0.3}\n"}, "body.tuning.constraints.u_tv_maximum"),
        ({"base": "document", "base_document": "[1, 2]"}, "body.base"),
    ]:
        r = client.post("/campaigns", data={**data, "csrf_token": token})
        assert r.status_code == 200, r.text  # the form again, the error beside it
        assert f'<code class="field">{field}</code>' in r.text, (field, r.text[-3000:])
        assert "No campaigns yet" in r.text  # nothing was created
    cid = create(client, target_deg="95", move_time_s="1.2", holdout="run-2.csv")
    page = client.get("/campaigns").text
    assert f'data-campaign-id="{cid}"' in page and "95 deg in 1.2 s" in page
    spec = client.get(f"/v1/campaigns/{cid}").json()["spec"]
    assert spec["reference"]["move_time_s"] == 1.2 and spec["holdout"] == ["run-2.csv"] and spec["seed"] == 3


def test_a_campaign_page_from_runs_to_round_1(client: TestClient, store: JobStore) -> None:
    cid = create(client)
    html = client.get(f"/campaigns/{cid}").text
    assert "No runs yet" in html and "No rounds yet" in html
    assert 'id="start-round" class="primary" disabled' in html
    assert 'id="drop-zone"' in html and 'type="file" id="run-files" name="run"' in html
    assert 'src="/static/campaign.js"' in html

    # the page's form route: CSRF-checked; a bad run names the file and row, nothing stored
    files = [("run", ("a.csv", short_run().encode(), "text/csv"))]
    assert client.post(f"/campaigns/{cid}/runs", files=files).status_code == 403
    bad = short_run().replace("\n0.003,", "\n0.0035,", 1)
    r = upload(client, cid, {"good.csv": short_run(), "bad.csv": bad})
    assert r.status_code == 200 and 'id="upload-errors"' in r.text
    assert "body.run.bad.csv" in r.text and "row" in r.text, r.text
    assert client.get(f"/v1/campaigns/{cid}/runs").json()["items"] == []
    # three runs, as the file input's form posts them (a redirect back) and as the drop zone does
    r = upload(client, cid, {"run-0.csv": short_run("fit-a.csv"), "run-1.csv": short_run("fit-b.csv")},
               follow_redirects=False)  # fmt: skip
    assert r.status_code == 303 and r.headers["location"] == f"/campaigns/{cid}"
    r = upload(client, cid, {"run-2.csv": short_run("holdout.csv")}, headers={"HX-Request": "true"})
    assert r.status_code == 200 and r.text.lstrip().startswith('<section id="campaign"')
    assert "uploaded run-2.csv" in r.text and r.text.count('class="run-row"') == 3

    # start round 0 (htmx: the panel comes back with the live card on the round's stream)
    assert client.post(f"/campaigns/{cid}/rounds").status_code == 403
    r = client.post(f"/campaigns/{cid}/rounds", data={"csrf_token": csrf(client)}, headers={"HX-Request": "true"})
    assert r.status_code == 200 and 'id="round-live"' in r.text
    assert f'sse-connect="/v1/campaigns/{cid}/rounds/0/events"' in r.text and 'sse-close="done"' in r.text
    assert f'hx-get="/campaigns/{cid}/panel" hx-trigger="sse:done"' in r.text
    assert 'id="start-round"' not in r.text  # one round at a time
    again = client.post(f"/campaigns/{cid}/rounds", data={"csrf_token": csrf(client)})
    assert again.status_code == 200 and 'id="round-errors"' in again.text  # 409: one is queued
    finish_round(store, round_result(0, ["run-0.csv", "run-1.csv", "run-2.csv"]))

    html = client.get(f"/campaigns/{cid}").text
    assert 'id="round-live"' not in html and "Start next round (1)" in html
    row = re.search(r'<tr class="round-row" data-round="0".*?</tr>', html, re.S)
    assert row, html
    cells = row.group(0)
    assert "succeeded" in cells and "first-order spool" in cells and "marginal" in cells
    assert "0.00405" in cells and "[0.00405, 0.00427]" in cells and "95.0082" in cells and "worst 95.0084" in cells
    assert "&#10003; safe" in cells or "✓ safe" in cells
    assert f'src="/v1/campaigns/{cid}/rounds/0/plot.png"' in html and "the report" in html
    assert client.get(f"/v1/campaigns/{cid}/rounds/0/plot.png").content == PNG
    dl = client.get(f"/campaigns/{cid}/rounds/0/gains.json")
    assert dl.status_code == 200 and "attachment" in dl.headers["content-disposition"]
    assert dl.json()["gains"]["k1"] == 240.0 and dl.json()["campaign"]["round"] == 0
    assert f'href="/campaigns/{cid}/rounds/0/gains.json"' in html

    # a fourth run, logged with round 0's gains; round 1 sets its measured tracking on round 0
    upload(client, cid, {"run-3.csv": short_run("fit-a.csv", 150)})
    html = client.get(f"/campaigns/{cid}").text
    assert re.search(r'data-run="run-3.csv">.*?class="num logged-with">0<', html, re.S)
    client.post(f"/campaigns/{cid}/rounds", data={"csrf_token": csrf(client)})
    measured = [{"run": "run-3.csv", "logged_with_round": 0, "predicted": {"rmse_deg": 0.00405},
                 "measured": {"rmse_deg": 0.0123, "max_deg": 95.0311, "final_err_deg": 0.002,
                              "hard_constraints_met": True}}]  # fmt: skip
    refuted = {"measured_max_deg": [95.0311], "predicted_max_deg": {"cal": 95.03, "cal-delay+1": 95.2, "cal-slow": 95.04},
               "model_agrees": True, "threshold_deg": 95.0611, "refuted": ["cal-delay+1"]}  # fmt: skip
    steps = {"from_round": 0, "tuned_gains": {"k1": 300.0}, "tuned_reason": "mc-1: max 95.24 deg above 95.15",
             "tried": [{"fraction": 0.5, "gains": {"k1": 270.0}, "safe": False, "reason": "mc-1", "objective_deg": 0.1},
                       {"fraction": 0.25, "gains": {"k1": 255.0}, "safe": True, "reason": "ok", "objective_deg": 0.2}],
             "deployed_fraction": 0.25}  # fmt: skip
    unpinned = [{"control_delay_samples": 1, "sensors.encoder_latency_samples": 1, "screen_ratio": 0.911},
                {"control_delay_samples": 1, "sensors.encoder_latency_samples": 2, "screen_ratio": 1.07}]
    finish_round(store, round_result(1, ["run-0.csv", "run-1.csv", "run-2.csv", "run-3.csv"], measured, refuted, steps,
                                     unpinned))
    one = client.get(f"/v1/campaigns/{cid}/rounds/1").json()
    assert one["corners_refuted"]["refuted"] == ["cal-delay+1"] and one["steps_toward_tuned"]["deployed_fraction"] == 0.25
    assert one["integers_unpinned"] == unpinned
    zero = client.get(f"/v1/campaigns/{cid}/rounds/0").json()
    assert zero["corners_refuted"] is None and zero["steps_toward_tuned"] is None and zero["integers_unpinned"] == []
    html = client.get(f"/campaigns/{cid}").text
    row1 = re.search(r'<tr class="round-row" data-round="1".*?</tr>', html, re.S)
    assert row1 and "corners refuted: cal-delay+1" in row1.group(0)
    assert "a step 0.25 of the way from round 0's gains toward the tuned ones" in row1.group(0)
    assert "also tuned on (delay, latency) (1, 1), (1, 2)" in row1.group(0)
    row0 = re.search(r'<tr class="round-row" data-round="0".*?</tr>', html, re.S)
    assert row0 and "0.0123" in row0.group(0) and "95.0311" in row0.group(0) and "run-3.csv" in row0.group(0)
    assert "corners refuted" not in row0.group(0) and "a step" not in row0.group(0) and "also tuned" not in row0.group(0)
    assert 'data-round="1" data-state="succeeded"' in html and "Start next round (2)" in html
    assert "Round 1 <span" in html  # the latest finished round's gains, plot and report


def test_another_tenants_campaign_is_a_404_page(store: JobStore) -> None:
    app = create_app(make_settings(api_keys=["alice:ka", "bob:kb"]), store=store)
    with TestClient(app) as alice:
        assert alice.get("/campaigns", follow_redirects=False).status_code == 303  # to /login
        alice.post("/login", data={"api_key": "ka", "csrf_token": csrf(alice)})
        cid = create(alice)
        assert alice.get(f"/campaigns/{cid}").status_code == 200
    with TestClient(app) as bob:
        bob.post("/login", data={"api_key": "kb", "csrf_token": csrf(bob)})
        for url in (f"/campaigns/{cid}", f"/campaigns/{cid}/panel", f"/campaigns/{cid}/rounds/0/gains.json"):
            r = bob.get(url)
            assert r.status_code == 404 and "not found" in r.text, url
        assert upload(bob, cid, {"run-0.csv": short_run()}).status_code == 404
        assert bob.post(f"/campaigns/{cid}/rounds", data={"csrf_token": csrf(bob)}).status_code == 404
        assert cid not in bob.get("/campaigns").text
    assert store.list_runs(cid) == []
