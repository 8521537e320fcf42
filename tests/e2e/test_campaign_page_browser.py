"""The campaign pages in a real Chromium against a real `tuner serve` with one embedded worker
(the harness of tests/e2e/test_dashboard_browser.py), from creation to round 1 with real rounds:
create a campaign on rig-30m through the form; drop three runs of the in-family test rig
(`tests.rigs.log_run`, logged with the paper's gains) on the page's drop zone; start round 0 and
watch it on the page (live progress over the round's event stream, then the result without a
reload); download its gains; log a fourth run with them on the rig and upload it through the
file input; start round 1 and see the rounds table with round 0's predicted and measured
tracking. No console error, nothing but the server's own origin. The screenshot goes to
docs/screenshots/campaign.png.

The runs are tiny (0.25 s, as tests/api/test_campaign_round.py's tiny round; the fourth 3.5 s),
the move fast (95 deg in 3 s) and the search short (8 s, one draw, one validation draw)."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.e2e.test_dashboard_browser import Server, Watched, browser, shot  # noqa: F401
from tests.rigs import log_run, paper_gains

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

SHORT = [({"target_deg": 60, "move_time_s": 1.0}, 4), ({"target_deg": 45, "move_time_s": 0.8}, 5),
         ({"target_deg": 50, "move_time_s": 1.0}, 6)]  # fmt: skip
REFERENCE = {"target_deg": 95.0, "move_time_s": 3.0}
# The page's flow, on a tiny budget (400 simulations of 0.25 s runs). Ranked by the campaign's
# default objective (nominal within 3x) this search found no gains keeping u_tv on its one draw
# (0.39, seed 2; measured 2026-12-22); ranked by the worst case it does. The objective's quality
# is measured on full rounds (bench/campaign.py), not here.
TUNING = ("budget: {max_wall_s: 8, max_simulations: 400}\naggregation: {kind: worst}\nvariations: {draws: 1}\n"
          "validation: {monte_carlo: {draws: 1}}\n")
ROUND_TIMEOUT_MS = 400_000


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = Server(tmp_path_factory.mktemp("campaign-page"))
    try:
        s.wait_ready()
        yield s
    finally:
        s.close()


@pytest.fixture
def page(browser: Any, server: Server) -> Iterator[Watched]:  # noqa: F811
    context = browser.new_context(viewport={"width": 1360, "height": 900}, base_url=server.url,
                                  accept_downloads=True)  # fmt: skip
    w = Watched(context.new_page(), server.url)
    try:
        yield w
        w.check()
    finally:
        context.close()


def drop(p: Any, selector: str, files: dict[str, str]) -> None:
    """Drop `files` ({name: text}) on the element as a user dragging them from a file manager."""
    transfer = p.evaluate_handle(
        """(files) => { const dt = new DataTransfer();
             for (const [name, text] of files) dt.items.add(new File([text], name, {type: "text/csv"}));
             return dt; }""",
        list(files.items()),
    )
    zone = p.locator(selector)
    zone.dispatch_event("dragenter", {"dataTransfer": transfer})
    zone.dispatch_event("dragover", {"dataTransfer": transfer})
    zone.dispatch_event("drop", {"dataTransfer": transfer})


def wait_round(p: Any, n: int) -> None:
    """Round n on the page: the live card, progress events, then the result swapped in."""
    p.locator(f"#round-live[data-round='{n}']").wait_for(timeout=30_000)
    p.evaluate("() => { window.__noReload = 1; window.tunerProgressEvents = 0; }")
    row = p.locator(f"#rounds tr[data-round='{n}']:is([data-state='succeeded'], [data-state='failed'], "
                    "[data-state='cancelled'])")
    row.wait_for(timeout=ROUND_TIMEOUT_MS)
    assert row.get_attribute("data-state") == "succeeded", row.inner_text()
    assert p.evaluate("() => window.__noReload") == 1  # the result arrived without a reload
    assert p.evaluate("() => window.tunerProgressEvents") >= 1  # live progress on the page
    assert p.locator("#round-live").count() == 0


def test_a_campaign_from_creation_to_round_1(page: Watched, server: Server, tmp_path: Path) -> None:
    p = page.page
    runs = {f"run-{i}.csv": log_run("in-family", paper_gains(), reference=ref, seed=seed, duration_s=0.25, substeps=4)
            for i, (ref, seed) in enumerate(SHORT)}  # fmt: skip

    # create on rig-30m through the form
    p.goto("/campaigns")
    p.locator("#base").select_option("rig-30m")
    p.locator("#target_deg").fill(str(REFERENCE["target_deg"]))
    p.locator("#move_time_s").fill(str(REFERENCE["move_time_s"]))
    p.locator("#holdout").fill("run-2.csv")
    p.locator("#tuning").fill(TUNING)
    p.locator("#seed").fill("2")
    p.locator("#create-campaign").click()
    p.wait_for_url(re.compile(r"/campaigns/[0-9a-f-]+$"))
    cid = p.url.rsplit("/", 1)[1]
    spec = server.http.get(f"/v1/campaigns/{cid}").json()["spec"]
    assert spec["base"] == "rig-30m" and spec["reference"]["move_time_s"] == 3.0 and spec["holdout"] == ["run-2.csv"]
    assert p.locator("#start-round").is_disabled()  # no runs yet

    # three runs dropped on the drop zone
    drop(p, "#drop-zone", runs)
    p.locator("#upload-note", has_text="uploaded").wait_for(timeout=30_000)
    assert p.locator(".run-row").count() == 3
    assert sorted(r["name"] for r in server.http.get(f"/v1/campaigns/{cid}/runs").json()["items"]) == sorted(runs)

    # round 0, followed live on the page
    p.locator("#start-round").click()
    wait_round(p, 0)
    row0 = p.locator("#rounds tr[data-round='0']")
    assert row0.locator(".structure").inner_text() not in ("", "-")
    assert row0.locator(".verdict").inner_text() in ("adequate", "marginal", "inadequate")
    status = server.http.get(f"/v1/campaigns/{cid}/rounds/0").json()
    assert status["safe"], status["reason"]
    assert f"{status['predicted']['rmse_deg']:.4g}" in row0.locator(".predicted-rmse").inner_text()
    with p.expect_download() as dl:
        p.locator("#download-gains").click()
    gains = json.loads(Path(dl.value.path()).read_text())
    assert gains["schema"] == "gainset/v1" and gains["campaign"]["round"] == 0
    assert gains["gains"] == server.http.get(f"/v1/campaigns/{cid}/rounds/0/gains").json()["gains"]

    # a fourth run logged on the rig with round 0's gains, through the file input
    fourth = tmp_path / "run-3.csv"
    fourth.write_text(log_run("in-family", gains["gains"], reference=REFERENCE, seed=9, duration_s=3.5, substeps=4))
    p.locator("#run-files").set_input_files(str(fourth))
    p.locator("#upload").click()
    p.locator(".run-row[data-run='run-3.csv'] .logged-with", has_text="0").wait_for(timeout=30_000)

    # round 1: round 0's row gets the tracking measured on the fourth run beside its prediction
    p.locator("#start-round").click()
    wait_round(p, 1)
    row0 = p.locator("#rounds tr[data-round='0']")
    measured = server.http.get(f"/v1/campaigns/{cid}/rounds/1").json()["measured_vs_predicted"]
    assert [m["run"] for m in measured] == ["run-3.csv"] and measured[0]["logged_with_round"] == 0
    assert f"{measured[0]['measured']['rmse_deg']:.4g}" in row0.locator(".measured-rmse").inner_text()
    assert row0.locator(".predicted-rmse").inner_text() not in ("", "-")
    assert p.locator("#rounds tr[data-round='1'] .predicted-rmse").inner_text() not in ("", "-")
    p.wait_for_function(
        "() => { const i = document.getElementById('fit-plot'); return i && i.complete && i.naturalWidth > 0; }",
        timeout=60_000,
    )
    shot(p, "campaign.png")
