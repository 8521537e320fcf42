"""The app factory."""

from __future__ import annotations

import re
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib import metadata
from typing import Any

import anyio
from fastapi import FastAPI
from starlette.types import ASGIApp, Receive, Scope, Send

from api.auth import AuthMiddleware
from api.calibration_routes import calibrations
from api.calibration_services import FitPlotCache
from api.campaign_routes import campaigns
from api.dashboard import install_dashboard
from api.metrics import Metrics
from api.middleware import BodySizeLimitMiddleware, MetricsMiddleware
from api.openapi import build_openapi
from api.problems import install_handlers
from api.routes import jobs, ops, sim
from api.services import PlotCache, StatusCache
from api.settings import Settings
from api.sse import JobFeed
from jobs.connect import open_store
from jobs.store import JobState, JobStore

DESCRIPTION = """\
Tunes the gains of the adaptive backstepping sliding-mode controller (and its baselines) of an
underwater missile's barrel-cover hydraulic servo. Submit a tuning job, follow it (status,
ETag polling or Server-Sent Events), fetch its gain set. Every error is
`application/problem+json` (RFC 9457) with an `errors` list naming the offending fields.
"""


def _version() -> str:
    try:
        return metadata.version("barrel-tuner")
    except metadata.PackageNotFoundError:  # pragma: no cover - not installed
        return "0.0.0"


UPLOAD_PATHS = frozenset({"/v1/calibrations"})
"""POST bodies that carry recorded runs: limited by TUNER_MAX_CALIBRATION_BYTES instead."""
UPLOAD_PATH_PATTERN = re.compile(r"^/v1/campaigns/[^/]+/runs$")
"""The same for a campaign's run uploads."""


class PerPathBodyLimit:
    """`BodySizeLimitMiddleware` with the upload limit on `UPLOAD_PATHS`, the request limit
    everywhere else."""

    def __init__(self, app: ASGIApp, max_bytes: int, upload_bytes: int) -> None:
        self.default = BodySizeLimitMiddleware(app, max_bytes=max_bytes)
        self.upload = BodySizeLimitMiddleware(app, max_bytes=upload_bytes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path") or ""
        upload = scope["type"] == "http" and (path in UPLOAD_PATHS or bool(UPLOAD_PATH_PATTERN.match(path)))
        await (self.upload if upload else self.default)(scope, receive, send)


def create_app(settings: Settings | None = None, store: JobStore | None = None) -> FastAPI:
    """The HTTP API on `store` (opened from `settings.database_url` when not given; then the
    app closes it on shutdown)."""
    settings = settings or Settings()
    owns_store = store is None
    job_store: JobStore = open_store(settings.database_url) if store is None else store

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        try:
            yield
        finally:
            if owns_store:
                job_store.close()

    app = FastAPI(
        title="barrel-tuner",
        version=_version(),
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.store = job_store
    app.state.metrics = Metrics(job_store.counts, tuple(s.value for s in JobState))
    app.state.plots = PlotCache()
    app.state.fit_plots = FitPlotCache()
    app.state.status_cache = StatusCache()
    app.state.job_feed = JobFeed(job_store.get, settings.sse_poll_s)
    app.state.sim_limiter = anyio.CapacityLimiter(settings.max_concurrent_simulations)

    install_handlers(app)
    app.include_router(jobs)
    app.include_router(calibrations)
    app.include_router(campaigns)
    app.include_router(sim)
    app.include_router(ops)
    install_dashboard(app)

    # added innermost first: metrics -> auth -> size limit -> app
    app.add_middleware(
        PerPathBodyLimit,
        max_bytes=settings.max_request_bytes,
        upload_bytes=settings.max_calibration_bytes,
    )
    app.add_middleware(AuthMiddleware, keyring=settings.keyring)
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = build_openapi(app, settings)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
