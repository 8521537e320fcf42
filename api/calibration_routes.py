"""Route handlers of calibration jobs (`/v1/calibrations`): thin; the work is in
`api.calibration_services`, the error mapping in `api.problems`."""

from __future__ import annotations

import functools
from typing import Annotated, Any

from anyio import to_thread
from fastapi import APIRouter, Depends, Header, Path, Query, Request, Response
from fastapi.responses import JSONResponse, StreamingResponse
from starlette.datastructures import UploadFile

from api import calibration_services as cal
from api import sse
from api.bodies import ACCEPTED_TYPES, document_request_body, media_type, read_document
from api.problems import ApiProblem, located, problem_responses
from api.routes import (
    NOT_MODIFIED,
    PNG_IMAGE,
    IdempotencyKey,
    PageCursor,
    PrincipalDep,
    SettingsDep,
    StoreDep,
    next_page_link,
)
from api.schemas import CalibrationDocument, CalibrationPage, CalibrationStatus, JobPageLinks
from api.services import etag, etag_matches
from jobs.store import Job, JobState

MULTIPART = "multipart/form-data"
CALIBRATION_TYPES = (*ACCEPTED_TYPES, MULTIPART)

CalibrationId = Annotated[str, Path(min_length=1, max_length=200, description="calibration id")]

calibrations = APIRouter(prefix="/v1/calibrations", tags=["calibrations"])


def _status_response(job: Job, status_code: int, headers: dict[str, str] | None = None) -> Any:
    hdrs = {"ETag": etag(job), **(headers or {})}
    return JSONResponse(cal.status_document(job), status_code=status_code, headers=hdrs)


async def read_calibration(request: Request) -> cal.CalibrationInput:
    """The request's calibration in either body form (see `api.calibration_services`)."""
    kind = media_type(request)
    if kind != MULTIPART:
        if kind not in ("", *ACCEPTED_TYPES):
            raise ApiProblem(
                415,
                f"unsupported content type {kind!r}: send one of {', '.join(CALIBRATION_TYPES)}",
                slug="unsupported-media-type",
                headers={"Accept-Post": ", ".join(CALIBRATION_TYPES)},
            )
        return cal.from_document(await read_document(request))
    limit = request.app.state.settings.max_calibration_bytes
    async with request.form(
        max_files=cal.MAX_RUN_PARTS, max_fields=cal.MAX_RUN_PARTS, max_part_size=limit
    ) as form:
        parts = []
        for name, value in form.multi_items():
            if isinstance(value, UploadFile):
                content_type = value.headers.get("content-type")
                parts.append(cal.Part(name, value.filename, await value.read(), content_type))
            else:
                parts.append(cal.Part(name, None, value.encode("utf-8")))
    return cal.from_parts(parts)


def calibration_request_body() -> dict[str, Any]:
    """The OpenAPI request body of POST /v1/calibrations (schemas in `api.openapi`)."""
    body = document_request_body(
        {"$ref": "#/components/schemas/CalibrationRequest"},
        "the calibration spec with its runs inline, or the spec and its run files as parts",
    )
    body["content"][MULTIPART] = {
        "schema": {"$ref": "#/components/schemas/CalibrationUpload"},
        "encoding": {cal.SPEC_PART: {"contentType": "application/json"}},
    }
    return body


@calibrations.post(
    "",
    status_code=202,
    response_model=CalibrationStatus,
    summary="Submit a calibration job (its recorded runs inline, or as a multipart upload)",
    description="JSON or YAML: the calibration spec (docs/calibration.md) with `runs` and "
    "`holdout` as `{run name: CSV text}`. `multipart/form-data`: a part `spec` (the spec as "
    "`tuner calibrate` reads it, runs named by file) and one part per run, named after the run "
    "or a file whose filename is the run's (last path component). Everything is validated "
    "before the job is stored: bad fields and bad CSV files are 422 naming them (file, row, "
    "column); bodies over TUNER_MAX_CALIBRATION_BYTES are 413. The job shares the queue, the "
    "leases, retries, cancel and the per-tenant quota with tuning jobs.",
    responses={
        200: {"model": CalibrationStatus, "description": "Replay: what this Idempotency-Key made"},
        **problem_responses(400, 401, 409, 413, 415, 422, 429, 500, 503),
    },
    openapi_extra={"requestBody": calibration_request_body()},
)
async def submit_calibration(
    request: Request,
    store: StoreDep,
    settings: SettingsDep,
    principal: PrincipalDep,
    idempotency_key: IdempotencyKey = None,
) -> Any:
    inp = await read_calibration(request)
    checked = await to_thread.run_sync(cal.check_calibration, inp)
    job, created = await to_thread.run_sync(
        functools.partial(
            cal.submit_calibration, store, settings, checked, idempotency_key, principal=principal
        )
    )
    location = f"/v1/calibrations/{job.id}"
    return _status_response(job, 202 if created else 200, {"Location": location})


@calibrations.get(
    "",
    response_model=CalibrationPage,
    summary="List calibrations, newest first (a tenant sees its own; admins all)",
    responses=problem_responses(401, 404, 422, 500, 503),
)
def list_calibrations(
    store: StoreDep,
    principal: PrincipalDep,
    state: Annotated[JobState | None, Query(description="only calibrations in this state")] = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    cursor: PageCursor = None,
) -> CalibrationPage:
    with located("query"):
        items, next_cursor = cal.list_calibrations(
            store, principal=principal, state=state, limit=limit, cursor=cursor
        )
    return CalibrationPage(
        items=[cal.calibration_status(j) for j in items],
        next_cursor=next_cursor,
        links=JobPageLinks(next=next_page_link("/v1/calibrations", state, limit, next_cursor)),
    )


@calibrations.get(
    "/{calibration_id}",
    response_model=CalibrationStatus,
    summary="Calibration status and progress (ETag / If-None-Match)",
    responses={**NOT_MODIFIED, **problem_responses(401, 404, 422, 500, 503)},
)
def get_calibration(
    store: StoreDep,
    principal: PrincipalDep,
    calibration_id: CalibrationId,
    if_none_match: Annotated[str | None, Header(alias="If-None-Match")] = None,
) -> Any:
    job = cal.get_calibration(store, calibration_id, principal=principal)
    tag = etag(job)
    if etag_matches(if_none_match, tag):
        return Response(status_code=304, headers={"ETag": tag})
    return _status_response(job, 200)


@calibrations.get(
    "/{calibration_id}/result",
    response_model=CalibrationDocument,
    summary="The calibration/v1 result (409 until the calibration succeeded)",
    responses=problem_responses(401, 404, 409, 422, 500, 503),
)
def get_result(store: StoreDep, principal: PrincipalDep, calibration_id: CalibrationId) -> Any:
    job, doc = cal.calibration_result(store, calibration_id, principal=principal)
    return JSONResponse(doc, headers={"ETag": etag(job)})


@calibrations.post(
    "/{calibration_id}/cancel",
    status_code=202,
    response_model=CalibrationStatus,
    summary="Request cancellation (202; 200 when it is already cancelled)",
    responses={
        200: {"model": CalibrationStatus, "description": "The calibration is cancelled"},
        **problem_responses(401, 404, 409, 422, 500, 503),
    },
)
def cancel_calibration(
    store: StoreDep, principal: PrincipalDep, calibration_id: CalibrationId
) -> Any:
    job = cal.cancel_calibration(store, calibration_id, principal=principal)
    return _status_response(job, 200 if job.finished else 202)


def existing_calibration(
    store: StoreDep, principal: PrincipalDep, calibration_id: CalibrationId
) -> Job:
    """Dependency: resolves before a stream starts, so an unknown id is a plain 404."""
    return cal.get_calibration(store, calibration_id, principal=principal)


@calibrations.get(
    "/{calibration_id}/events",
    response_class=StreamingResponse,
    summary="Server-Sent Events: `progress` on every change, then one `done`",
    description="Each event's data is the calibration's status document (CalibrationStatus), "
    "its id the version. The stream ends after `done`, or after TUNER_SSE_MAX_S; reconnect "
    "with `Last-Event-ID` to continue without repeats.",
    responses={
        **sse.events_openapi(sse.event_schema("CalibrationStatus")),
        **problem_responses(401, 404, 422, 500, 503),
    },
)
def calibration_events(
    request: Request,
    job: Annotated[Job, Depends(existing_calibration)],
    settings: SettingsDep,
    last_event_id: Annotated[str | None, Header(alias="Last-Event-ID", max_length=50)] = None,
) -> StreamingResponse:
    return sse.events_response(
        request, job, max_s=settings.sse_max_s, last_event_id=last_event_id, render=cal.status_document
    )


@calibrations.get(
    "/{calibration_id}/plot.png",
    response_class=Response,
    summary="PNG of every run, measured vs replayed on the fitted scenario, with residuals",
    responses={**PNG_IMAGE, **problem_responses(401, 404, 409, 422, 500, 503)},
)
def get_plot(
    request: Request, store: StoreDep, principal: PrincipalDep, calibration_id: CalibrationId
) -> Response:
    job, png = cal.calibration_plot(
        store, request.app.state.fit_plots, calibration_id, principal=principal
    )
    return Response(png, media_type="image/png", headers={"ETag": etag(job)})
