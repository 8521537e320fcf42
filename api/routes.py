"""Route handlers: thin. Parsing and documentation here; the work in `api.services`, the error
mapping in `api.problems`."""

from __future__ import annotations

import functools
from typing import Annotated, Any
from urllib.parse import urlencode

from anyio import to_thread
from fastapi import APIRouter, Depends, Header, Path, Query, Request, Response
from fastapi.responses import JSONResponse, StreamingResponse

from api import services, sse
from api.auth import Principal
from api.bodies import document_request_body, read_document
from api.metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE
from api.metrics import Metrics
from api.problems import ApiProblem, located, problem_responses
from api.schemas import (
    GainSet,
    Health,
    JobPage,
    JobPageLinks,
    JobStatus,
    Readiness,
    ScenarioLink,
    ScenarioList,
    SimulateRequest,
    SimulateResponse,
)
from api.settings import Settings
from jobs.sqlrows import CURSOR_PATTERN
from jobs.store import Job, JobState, JobStore
from models.errors import InvalidInput
from models.scenario import PRESET_NAMES, Scenario, preset

# ---------------------------------------------------------------- dependencies


async def get_store(request: Request) -> JobStore:
    store: JobStore = request.app.state.store
    return store


async def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


async def get_metrics(request: Request) -> Metrics:
    metrics: Metrics = request.app.state.metrics
    return metrics


async def get_principal(request: Request) -> Principal | None:
    """The request's tenant (`api.auth.AuthMiddleware`); None when auth is off."""
    principal: Principal | None = getattr(request.state, "principal", None)
    if principal is None and request.app.state.settings.auth_enabled:  # never fail open
        raise ApiProblem(401, "missing API key", slug="unauthorized")
    return principal


StoreDep = Annotated[JobStore, Depends(get_store)]
PrincipalDep = Annotated[Principal | None, Depends(get_principal)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
JobId = Annotated[str, Path(min_length=1, max_length=200, description="job id")]
IdempotencyKey = Annotated[
    str | None,
    Header(
        alias="Idempotency-Key",
        min_length=1,
        max_length=200,
        description="repeat a submission safely: the same key returns the same job (200)",
    ),
]
PageCursor = Annotated[
    str | None,
    Query(
        pattern=CURSOR_PATTERN,
        description="next_cursor of the previous page; a well-formed cursor that no page "
        "returned is a 404 (no such page)",
    ),
]


NOT_MODIFIED: dict[int | str, dict[str, Any]] = {304: {"description": "Not modified (the ETag matches)"}}
"""OpenAPI response of a conditional GET whose ETag matched."""

PNG_IMAGE: dict[int | str, dict[str, Any]] = {
    200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}}, "description": "PNG image"}
}
"""OpenAPI 200 response of a plot route."""


def next_page_link(path: str, state: JobState | None, limit: int, cursor: str | None) -> str | None:
    """The URL of the page after this one (same filter and size), or None on the last page."""
    if cursor is None:
        return None
    params = {"state": state.value} if state is not None else {}
    return f"{path}?" + urlencode({**params, "limit": limit, "cursor": cursor})

JOB_EXAMPLE: dict[str, Any] = {
    "name": "example",
    "scenarios": ["paper-30m"],
    "controller": "absmc",
    "bounds": {"k1": {"low": 10.0, "high": 1000.0}},
    "budget": {"max_simulations": 200},
}

# ---------------------------------------------------------------- jobs

jobs = APIRouter(prefix="/v1/jobs", tags=["jobs"])


def _status_response(job: Job, status_code: int, headers: dict[str, str] | None = None) -> Any:
    body = services.job_status(job).model_dump(mode="json")
    hdrs = {"ETag": services.etag(job), **(headers or {})}
    return JSONResponse(body, status_code=status_code, headers=hdrs)


@jobs.post(
    "",
    status_code=202,
    response_model=JobStatus,
    summary="Submit a tuning job (JSON or YAML)",
    description="The body is a tuning job spec (`JobSpec`) as JSON or YAML (`application/yaml`, "
    "`application/x-yaml`, `text/yaml`). At most TUNER_MAX_ACTIVE_JOBS_PER_TENANT queued + "
    "running jobs per tenant (429 with Retry-After beyond).",
    responses={
        200: {"model": JobStatus, "description": "Replay: the job this Idempotency-Key made"},
        **problem_responses(400, 401, 409, 413, 415, 422, 429, 500, 503),
    },
    openapi_extra={
        "requestBody": document_request_body(
            {"$ref": "#/components/schemas/JobSpec"}, "the tuning job spec", JOB_EXAMPLE
        )
    },
)
async def submit_job(
    request: Request,
    store: StoreDep,
    settings: SettingsDep,
    principal: PrincipalDep,
    idempotency_key: IdempotencyKey = None,
) -> Any:
    spec = await read_document(request)
    job, created = await to_thread.run_sync(
        functools.partial(
            services.submit_job, store, settings, spec, idempotency_key, principal=principal
        )
    )
    location = f"/v1/jobs/{job.id}"
    return _status_response(job, 202 if created else 200, {"Location": location})


@jobs.get(
    "",
    response_model=JobPage,
    summary="List jobs, newest first (a tenant sees its own; admins every job)",
    responses=problem_responses(401, 404, 422, 500, 503),
)
def list_jobs(
    store: StoreDep,
    principal: PrincipalDep,
    state: Annotated[JobState | None, Query(description="only jobs in this state")] = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    cursor: PageCursor = None,
) -> JobPage:
    with located("query"):
        items, next_cursor = services.list_jobs(
            store, principal=principal, state=state, limit=limit, cursor=cursor
        )
    return JobPage(
        items=[services.job_status(j) for j in items],
        next_cursor=next_cursor,
        links=JobPageLinks(next=next_page_link("/v1/jobs", state, limit, next_cursor)),
    )


@jobs.get(
    "/{job_id}",
    response_model=JobStatus,
    summary="Job status (ETag / If-None-Match)",
    responses={**NOT_MODIFIED, **problem_responses(401, 404, 422, 500, 503)},
)
async def get_job(
    request: Request,
    job_id: JobId,
    if_none_match: Annotated[str | None, Header(alias="If-None-Match")] = None,
) -> Any:
    # the hottest route: store and principal read directly, not as dependencies (FastAPI's
    # dependency resolution was ~40 % of its time in process; docs/service.md)
    principal = await get_principal(request)
    tag, body = await services.job_status_body_async(
        request.app.state.store,
        request.app.state.status_cache,
        job_id,
        principal=principal,
        if_none_match=if_none_match,
    )
    if body is None:
        return Response(status_code=304, headers={"ETag": tag})
    return Response(body, media_type="application/json", headers={"ETag": tag})


@jobs.get(
    "/{job_id}/result",
    response_model=GainSet,
    summary="The job's gain set (409 until the job succeeded)",
    responses=problem_responses(401, 404, 409, 422, 500, 503),
)
def get_result(store: StoreDep, principal: PrincipalDep, job_id: JobId) -> Any:
    job, doc = services.job_result(store, job_id, principal=principal)
    return JSONResponse(doc, headers={"ETag": services.etag(job)})


@jobs.post(
    "/{job_id}/cancel",
    status_code=202,
    response_model=JobStatus,
    summary="Request cancellation (202; 200 when the job is already cancelled)",
    responses={
        200: {"model": JobStatus, "description": "The job is cancelled"},
        **problem_responses(401, 404, 409, 422, 500, 503),
    },
)
def cancel_job(store: StoreDep, principal: PrincipalDep, job_id: JobId) -> Any:
    job = services.cancel_job(store, job_id, principal=principal)
    return _status_response(job, 200 if job.finished else 202)


def existing_job(store: StoreDep, principal: PrincipalDep, job_id: JobId) -> Job:
    """Dependency: resolves before a stream starts, so an unknown id is a plain 404."""
    return services.get_job(store, job_id, principal=principal)


@jobs.get(
    "/{job_id}/events",
    response_class=StreamingResponse,
    summary="Server-Sent Events: `progress` on every change, then one `done`",
    description="Each event's data is the job's status document (JobStatus), its id the job's "
    "version. The stream ends after the `done` event (the job finished), or after "
    "TUNER_SSE_MAX_S; reconnect with `Last-Event-ID` to continue without repeats.",
    responses={**sse.events_openapi(sse.EVENT_SCHEMA), **problem_responses(401, 404, 422, 500, 503)},
)
def job_events(
    request: Request,
    job: Annotated[Job, Depends(existing_job)],
    settings: SettingsDep,
    last_event_id: Annotated[str | None, Header(alias="Last-Event-ID", max_length=50)] = None,
) -> StreamingResponse:
    return sse.events_response(request, job, max_s=settings.sse_max_s, last_event_id=last_event_id)


@jobs.get(
    "/{job_id}/plot.png",
    response_class=Response,
    summary="PNG of angle, error and control of the gain set on its first scenario",
    responses={**PNG_IMAGE, **problem_responses(401, 404, 409, 422, 500, 503)},
)
def get_plot(
    request: Request, store: StoreDep, principal: PrincipalDep, job_id: JobId
) -> Response:
    job, png = services.job_plot(store, request.app.state.plots, job_id, principal=principal)
    return Response(png, media_type="image/png", headers={"ETag": services.etag(job)})


# ---------------------------------------------------------------- simulation and scenarios

sim = APIRouter(prefix="/v1", tags=["simulation"])


@sim.post(
    "/simulate",
    response_model=SimulateResponse,
    summary="Simulate one gain set on one scenario (synchronous)",
    responses=problem_responses(400, 401, 413, 422, 500),
)
async def simulate(request: Request, body: SimulateRequest) -> SimulateResponse:
    metrics: Metrics = request.app.state.metrics
    try:
        # validation first, outside the queue of simulations: a bad request answers at once
        checked = await to_thread.run_sync(services.check_simulation, body)
        result = await to_thread.run_sync(
            services.simulate, body, checked, limiter=request.app.state.sim_limiter
        )
    except Exception as exc:
        metrics.simulations.labels("invalid" if isinstance(exc, InvalidInput) else "error").inc()
        raise
    metrics.simulations.labels("ok").inc()
    return result


@sim.get(
    "/scenarios",
    response_model=ScenarioList,
    summary="Preset scenario names",
    responses=problem_responses(401, 500),
)
def list_scenarios() -> ScenarioList:
    return ScenarioList(
        names=list(PRESET_NAMES),
        items=[ScenarioLink(name=n, href=f"/v1/scenarios/{n}") for n in PRESET_NAMES],
    )


@sim.get(
    "/scenarios/{name}",
    response_model=Scenario,
    summary="A preset scenario document",
    responses=problem_responses(401, 404, 422, 500),
)
def get_scenario(name: Annotated[str, Path(max_length=200)]) -> Any:
    return JSONResponse(preset(name).model_dump(mode="json"))


# ---------------------------------------------------------------- operations

ops = APIRouter(tags=["operations"])


@ops.get("/healthz", response_model=Health, summary="Liveness")
def healthz() -> Health:
    return Health()


@ops.get(
    "/readyz",
    response_model=Readiness,
    summary="Readiness (the job store answers)",
    responses=problem_responses(500, 503),
)
def readyz(store: StoreDep) -> Readiness:
    try:
        store.ping()
    except Exception as exc:
        raise ApiProblem(
            503, f"job store not ready: {exc}", slug="unavailable", headers={"Retry-After": "5"}
        ) from exc
    return Readiness()


@ops.get(
    "/metrics",
    response_class=Response,
    summary="Prometheus metrics",
    responses={
        200: {
            "content": {METRICS_CONTENT_TYPE.split(";")[0]: {"schema": {"type": "string"}}},
            "description": "Prometheus text exposition",
        },
        **problem_responses(401, 500),
    },
)
def metrics(request: Request) -> Response:
    return Response(request.app.state.metrics.render(), media_type=METRICS_CONTENT_TYPE)
