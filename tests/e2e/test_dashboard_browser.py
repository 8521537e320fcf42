"""The dashboard in a real Chromium (Debian's, through Playwright's `executable_path`) against a
real `tuner serve` subprocess (free loopback port, SQLite in a temp dir, one embedded worker).

In order: submit examples/quick.yaml through the form and watch its page turn succeeded without
a reload (gains, pass marks, drawn charts); a job whose list row turns succeeded live; a bad spec
names the field; cancel a running job from its page; the list and the compare page. Every page
must log no console error and request nothing but the server's own origin. Screenshots go to
docs/screenshots/.
"""

from __future__ import annotations

import contextlib
import re
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.api.conftest import EXAMPLES, REPO
from tests.api.test_e2e import Served

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
SCREENSHOTS = REPO / "docs" / "screenshots"

# a small job with a validation set (the finished page's histogram, the compare page)
VALIDATED_JOB = {
    "name": "validated",
    "scenarios": ["paper-30m"],
    "budget": {"max_simulations": 400, "max_wall_s": 120},
    "seed": 1,
    "validation": {"monte_carlo": {"base": "paper-30m", "draws": 12, "seed": 7}},
}
LONG_JOB = {
    "name": "long-run",
    "scenarios": ["paper-30m"],
    "budget": {"max_simulations": 20000, "max_wall_s": 600},
}


class Server(Served):
    """`tuner serve` with one embedded worker and a fast SSE poll, plus job helpers."""

    def __init__(self, tmp: Path) -> None:
        super().__init__(tmp, env={"TUNER_SSE_POLL_S": "0.2"}, log_level="warning")

    def submit(self, spec: dict[str, Any]) -> str:
        r = self.http.post("/v1/jobs", json=spec)
        assert r.status_code == 202, r.text
        job_id: str = r.json()["id"]
        return job_id

    def wait_state(self, job_id: str, states: set[str], timeout: float = 180.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            status: dict[str, Any] = self.http.get(f"/v1/jobs/{job_id}").json()
            if status["state"] in states:
                return status
            assert time.monotonic() < deadline, (status, self.logs())
            time.sleep(0.2)

    def close(self) -> None:
        """SIGTERM (the worker drains), then the base class kills what is left."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(60)
        super().close()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = Server(tmp_path_factory.mktemp("dashboard"))
    try:
        s.wait_ready()
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not CHROMIUM.exists():
        pytest.skip(
            "SKIPPED LOUDLY: /usr/bin/chromium is missing, so the dashboard's browser tests "
            "cannot run (apt-get install chromium; scripts/test installs it)"
        )
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


class Watched:
    """A page whose console errors, page errors, failed requests and request URLs are kept."""

    def __init__(self, page: Any, origin: str) -> None:
        self.page = page
        self.origin = origin
        self.errors: list[str] = []
        self.urls: list[str] = []
        page.on(
            "console",
            lambda m: (
                self.errors.append(f"console.{m.type}: {m.text}") if m.type == "error" else None
            ),
        )
        page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        page.on("request", lambda r: self.urls.append(r.url))

    def check(self) -> None:
        assert not self.errors, self.errors
        foreign = [
            u for u in self.urls if not (u == self.origin or u.startswith(self.origin + "/"))
        ]
        assert not foreign, f"requests to other origins: {foreign}"
        assert self.urls, "the page made no request at all?"


@pytest.fixture
def page(browser: Any, server: Server) -> Iterator[Watched]:
    context = browser.new_context(viewport={"width": 1360, "height": 900}, base_url=server.url)
    w = Watched(context.new_page(), server.url)
    try:
        yield w
        w.check()
    finally:
        context.close()


def shot(page: Any, name: str, full: bool = True) -> None:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / name), full_page=full)


JOBS: dict[str, str] = {}  # ids of the jobs made by the tests above, for the ones below


def test_submit_quick_through_the_form_and_watch_it_succeed(page: Watched, server: Server):
    p = page.page
    p.goto("/new?example=quick")
    spec = (EXAMPLES / "quick.yaml").read_text()
    assert p.locator("#spec").input_value().strip() == spec.strip()
    p.locator("#submit").click()
    p.wait_for_url(re.compile(r"/jobs/[0-9a-f]+$"))
    job_id = p.url.rsplit("/", 1)[1]
    JOBS["quick"] = job_id
    p.evaluate("() => { window.__noReload = 1; }")
    assert p.locator("#live progress").count() == 1
    p.locator("#state", has_text="succeeded").wait_for(timeout=240_000)
    # the progress events updated the page, then the result section arrived without a reload
    assert p.evaluate("() => window.__noReload") == 1
    assert p.evaluate("() => window.tunerProgressEvents") >= 2
    p.locator("#gains").wait_for()
    assert p.locator("#gains th", has_text="k1").count() == 1
    assert p.locator("#metrics .mark.pass").count() >= 2
    assert p.locator("#metrics .mark.fail").count() == 0
    rmse = server.http.get(f"/v1/jobs/{job_id}/result").json()["metrics"]["paper-30m"]["rmse_deg"]
    assert p.locator("#metrics td").nth(1).inner_text() == f"{rmse:.4g}"
    p.wait_for_function(
        "() => document.querySelectorAll('#trajectory [data-panel] canvas').length === 4"
    )
    assert p.locator("#history-chart canvas").count() == 1
    assert p.locator("#cancel").count() == 0
    assert "tuner simulate --scenario paper-30m" in p.locator("pre.command").first.inner_text()
    with p.expect_download() as dl:
        p.locator("#download").click()
    assert dl.value.suggested_filename.endswith(".json")


def test_list_rows_update_live_and_validation_shows(page: Watched, server: Server):
    p = page.page
    p.goto("/")
    assert p.locator(f"tr[data-job-id='{JOBS['quick']}'] .state", has_text="succeeded").count() == 1
    job_id = server.submit(VALIDATED_JOB)
    JOBS["validated"] = job_id
    row = p.locator(f"tr[data-job-id='{job_id}']")
    row.wait_for(timeout=15_000)  # appears without a reload (the rows poll)
    row.locator(".state", has_text="succeeded").wait_for(timeout=240_000)
    p.goto(f"/jobs/{job_id}")
    assert p.locator("#met-fraction").count() == 1
    assert p.locator("#validation .hbar").count() >= 1


def test_bad_spec_names_the_field(page: Watched):
    p = page.page
    p.goto("/new")
    p.locator("#spec").fill("name: broken\nbudget:\n  max_simulations: 0\n")
    p.locator("#validate").click()
    field = p.locator("#errors code.field")
    field.wait_for()
    assert field.inner_text() == "body.budget.max_simulations"
    assert "greater than or equal to 1" in p.locator("#errors .message").inner_text()
    shot(p, "submit-error.png", full=False)
    # submitting it anyway: the same error, nothing enqueued, the text kept
    p.locator("#submit").click()
    p.locator("#errors code.field", has_text="body.budget.max_simulations").wait_for()
    assert p.url.endswith("/new")
    assert "max_simulations: 0" in p.locator("#spec").input_value()


def test_cancel_a_running_job_from_its_page(page: Watched, server: Server):
    p = page.page
    job_id = server.submit(LONG_JOB)
    JOBS["long"] = job_id
    p.goto(f"/jobs/{job_id}")
    p.locator("#state", has_text="running").wait_for(timeout=120_000)
    p.wait_for_function(
        "() => Number(document.getElementById('sims').textContent) > 100", timeout=120_000
    )
    # improvements arrive as events and are drawn on the chart (the screenshot shows a few)
    p.wait_for_function(
        "() => (document.getElementById('history-chart')._points || []).length >= 4",
        timeout=60_000,
    )
    assert p.locator("#history-chart canvas").count() == 1
    shot(p, "job-running.png")
    p.locator("#cancel").click()
    p.locator("#state", has_text="cancelled").wait_for(timeout=30_000)
    p.locator("#cancelled-note").wait_for()
    assert server.http.get(f"/v1/jobs/{job_id}").json()["state"] == "cancelled"


def test_list_and_finished_job_screenshots(page: Watched):
    p = page.page
    p.goto("/")
    for key, state in (("quick", "succeeded"), ("validated", "succeeded"), ("long", "cancelled")):
        assert p.locator(f"tr[data-job-id='{JOBS[key]}'] .state", has_text=state).count() == 1
    shot(p, "jobs.png", full=False)
    p.goto("/?state=cancelled")
    assert p.locator("tr.job-row").count() == 1
    p.goto(f"/jobs/{JOBS['validated']}")
    p.wait_for_function("() => document.querySelectorAll('#trajectory canvas').length === 4")
    shot(p, "job-finished.png")


def test_compare_two_jobs(page: Watched):
    p = page.page
    p.goto("/")
    p.locator(f"#cmp-{JOBS['quick']}").check()
    p.locator(f"#cmp-{JOBS['validated']}").check()
    p.get_by_role("button", name="Compare selected").click()
    p.wait_for_url(re.compile(r"/compare\?"))
    table = p.locator("#compare-table")
    assert table.locator("th", has_text="quick").count() == 1
    assert table.locator("th", has_text="validated").count() == 1
    assert table.locator("tr", has_text="k1").count() == 1
    p.wait_for_function("() => document.querySelectorAll('#overlay canvas').length === 4")
    shot(p, "compare.png")
