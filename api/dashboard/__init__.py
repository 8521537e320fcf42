"""The web dashboard: server-rendered pages (Jinja2 + htmx) served by the same app as `/v1`.

Pages: `/` (job list), `/jobs/{id}` (live progress, then the result), `/new` (submit a spec),
`/compare?ids=a,b[,c[,d]]`, `/calibrations/{id}` (a calibration job),
`/campaigns` and `/campaigns/{id}` (rig campaigns: runs, rounds), `/login`. Static assets (htmx, its SSE extension, uPlot: vendored,
no CDN) are under `/static/`. See docs/dashboard.md.
"""

from __future__ import annotations

import threading
from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).resolve().parent / "static"


def install_dashboard(app: FastAPI) -> None:
    """Mount the dashboard's pages and its vendored static assets on `app`."""
    from api.dashboard import calibration_pages, campaign_pages, history, pages, views, web

    app.state.dashboard_memo = views.Memo()
    app.state.dashboard_history = history.StudyHistory(
        getattr(app.state.store, "optuna_storage_url", None)
    )
    # trajectories simulated at once by the pages (like /v1/simulate's limit)
    app.state.dashboard_sim_slots = threading.BoundedSemaphore(
        app.state.settings.max_concurrent_simulations
    )
    app.add_exception_handler(web.LoginRequired, web.login_redirect)
    app.add_exception_handler(web.CsrfFailed, web.csrf_failed)
    app.include_router(pages.router)
    app.include_router(calibration_pages.router)
    app.include_router(campaign_pages.router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
