"""The calibration page in a real Chromium against a real `tuner serve` (the harness of
tests/e2e/test_dashboard_browser.py): a calibration submitted over HTTP turns succeeded on its
page without a reload, which then shows the fitted parameters with their 95 % intervals and the
fit plot, and links to a tuning job over the result that the editor validates; a running
calibration is cancelled from its page. No console error, nothing but the server's own origin.
The screenshot goes to docs/screenshots/calibration.png."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
import yaml

from tests.api.conftest import EXAMPLES
from tests.api.test_calibration_http import RECORDINGS, small_calibration
from tests.e2e.test_dashboard_browser import Server, Watched, browser, shot  # noqa: F401

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = Server(tmp_path_factory.mktemp("calibration-page"))
    try:
        s.wait_ready()
        yield s
    finally:
        s.close()


@pytest.fixture
def page(browser: Any, server: Server) -> Iterator[Watched]:  # noqa: F811
    context = browser.new_context(viewport={"width": 1360, "height": 900}, base_url=server.url)
    w = Watched(context.new_page(), server.url)
    try:
        yield w
        w.check()
    finally:
        context.close()


RIG_FIT = {
    "truth_factors.bulk_modulus": {"low": 0.4, "high": 2.0},
    "truth_factors.viscous_damping": {"low": 0.5, "high": 2.0},
    "friction.coulomb_n": {"low": 0, "high": 600},
    "valve.deadband_fraction": {"low": 0.0, "high": 0.05},
    "load[2].force_n": {"low": 0, "high": 20000},
    "control_delay_samples": {"low": 1, "high": 2},
}


def submit(server: Server, doc: dict[str, Any]) -> str:
    r = server.http.post("/v1/calibrations", json=doc)
    assert r.status_code == 202, r.text
    calibration_id: str = r.json()["id"]
    return calibration_id


def test_a_calibration_succeeds_on_its_page_and_leads_to_a_tuning_job(
    page: Watched, server: Server
) -> None:
    p = page.page
    # rig-30m's structure, five of its parameters and the delay, on the first second of the runs
    doc = small_calibration(rows=1000, base="rig-30m", starts=2, parameters=RIG_FIT)
    cal_id = submit(server, doc)
    p.goto(f"/calibrations/{cal_id}")
    p.evaluate("() => { window.__noReload = 1; }")
    p.locator("#state", has_text="succeeded").wait_for(timeout=180_000)
    p.locator("#parameters").wait_for()
    assert p.evaluate("() => window.__noReload") == 1  # the result arrived without a reload
    result = server.http.get(f"/v1/calibrations/{cal_id}/result").json()
    for path, v in result["parameters"].items():
        row = p.locator(f"tr[data-parameter='{path}']")
        assert row.count() == 1
        assert f"{v['estimate']:.6g}" in row.locator(".estimate").inner_text()
        lo, hi = v["ci95"]
        assert row.locator(".ci95").inner_text() == f"[{lo:.6g}, {hi:.6g}]"
    p.wait_for_function(
        "() => { const i = document.getElementById('fit-plot'); return i && i.complete && i.naturalWidth > 0; }",
        timeout=60_000,
    )
    shot(p, "calibration.png")
    p.locator("#tune").click()
    p.wait_for_url(f"**/new?calibration={cal_id}")
    assert "from_calibration" in p.locator("#spec").input_value()
    p.locator("#validate").click()
    p.locator("#errors", has_text="valid").wait_for()
    assert p.locator("#errors code.field").count() == 0


def test_cancel_a_running_calibration_from_its_page(page: Watched, server: Server) -> None:
    p = page.page
    # examples/calibrate.yaml's ten parameters on all three 8 s runs, every delay, 32 starts:
    # minutes of fitting, far longer than the test waits
    example = yaml.safe_load((EXAMPLES / "calibrate.yaml").read_text())
    names = ("fit-a.csv", "fit-b.csv", "holdout.csv")
    long = {
        "base": "paper-30m",
        "runs": {n: (RECORDINGS / n).read_text() for n in names},
        "parameters": {**example["parameters"], "control_delay_samples": {"low": 0, "high": 5}},
        "starts": 32, "max_evaluations": 5000,
    }  # fmt: skip
    cal_id = submit(server, long)
    p.goto(f"/calibrations/{cal_id}")
    p.locator("#state", has_text="running").wait_for(timeout=120_000)
    p.wait_for_function(
        "() => Number(document.getElementById('evaluations').textContent) > 0", timeout=60_000
    )
    p.locator("#cancel").click()
    p.locator("#state", has_text="cancelled").wait_for(timeout=30_000)
    p.locator("#cancelled-note").wait_for()
    assert server.http.get(f"/v1/calibrations/{cal_id}").json()["state"] == "cancelled"
