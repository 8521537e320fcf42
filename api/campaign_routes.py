"""Route handlers of rig campaigns (`/v1/campaigns`): thin; the work is in
`api.campaign_services`, the error mapping in `api.problems`."""

from __future__ import annotations

import functools
from typing import Annotated, Any

from anyio import to_thread
from fastapi import APIRouter, Depends, Header, Path, Query, Request, Response
from fastapi.responses import JSONResponse, StreamingResponse
from starlette.datastructures import UploadFile

from api import campaign_services as cs
from api import sse
from api.bodies import document_request_body, media_type, read_document
from api.problems import ApiProblem, located, problem_responses
from api.routes import (
    NOT_MODIFIED,
    PNG_IMAGE,
    IdempotencyKey,
    PageCursor,
    PrincipalDep,
    SettingsDep,
)
from api.schemas import (
    CampaignPage,
    CampaignRunList,
    CampaignStatus,
    GainSet,
    JobPageLinks,
    RoundList,
    RoundStatus,
)
from api.services import etag_matches
from jobs.campaign import RUN_NAME
from jobs.store import CampaignJobStore, Round
from models.errors import InvalidInput

MULTIPART = "multipart/form-data"
CSV = "text/csv"
RUN_TYPES = (MULTIPART, CSV)

CampaignId = Annotated[str, Path(min_length=1, max_length=200, description="campaign id")]
RoundNumber = Annotated[int, Path(ge=0, le=1_000_000, description="the round's number (0 first)")]
RunName = Annotated[str, Path(pattern=RUN_NAME.pattern, description="the run's file name")]

campaigns = APIRouter(prefix="/v1/campaigns", tags=["campaigns"])


async def get_campaign_store(request: Request) -> CampaignJobStore:
    """The app's job store, which also holds the campaigns (`jobs.store.CampaignStore`)."""
    store = request.app.state.store
    if not isinstance(store, CampaignJobStore):
        raise ApiProblem(501, "this job store holds no campaigns", slug="not-implemented")
    return store


StoreDep = Annotated[CampaignJobStore, Depends(get_campaign_store)]

CAMPAIGN_EXAMPLE: dict[str, Any] = {
    "base": "rig-30m",
    "tuning": {"budget": {"max_wall_s": 60, "max_simulations": 2000}},
    "seed": 0,
}


def _json(doc: Any, status_code: int = 200, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(doc, status_code=status_code, headers=headers)


def _campaign_response(c: Any, status_code: int, headers: dict[str, str] | None = None) -> JSONResponse:
    hdrs = {"ETag": cs.campaign_etag(c), **(headers or {})}
    return _json(cs.campaign_status(c).model_dump(mode="json"), status_code, hdrs)


def _round_response(r: Round, status_code: int, headers: dict[str, str] | None = None) -> JSONResponse:
    hdrs = {"ETag": cs.round_etag(r.job), **(headers or {})}
    return _json(cs.round_document(r), status_code, hdrs)


# ---------------------------------------------------------------- campaigns


@campaigns.post(
    "",
    status_code=201,
    response_model=CampaignStatus,
    summary="Create a campaign (its campaign.yaml fields, JSON or YAML)",
    description="`base` (a preset name or a scenario document: the server reads no files), "
    "optional `reference`, `holdout` (run file names scored, never fitted), `tuning` (a job-spec "
    "fragment merged over the round's defaults) and `seed`: docs/campaign.md. Checked as "
    "`tuner campaign` checks campaign.yaml (422 naming the field).",
    responses={
        200: {"model": CampaignStatus, "description": "Replay: what this Idempotency-Key made"},
        **problem_responses(400, 401, 409, 413, 415, 422, 500, 503),
    },
    openapi_extra={
        "requestBody": document_request_body(
            {"$ref": "#/components/schemas/CampaignRequest"}, "the campaign.yaml fields", CAMPAIGN_EXAMPLE
        )
    },
)
async def create_campaign(
    request: Request, store: StoreDep, principal: PrincipalDep, idempotency_key: IdempotencyKey = None
) -> Any:
    doc = await read_document(request)
    campaign, created = await to_thread.run_sync(
        functools.partial(cs.create_campaign, store, doc, idempotency_key, principal=principal)
    )
    return _campaign_response(campaign, 201 if created else 200, {"Location": f"/v1/campaigns/{campaign.id}"})


@campaigns.get(
    "",
    response_model=CampaignPage,
    summary="List campaigns, newest first (a tenant sees its own; admins all)",
    responses=problem_responses(401, 404, 422, 500, 503),
)
def list_campaigns(
    store: StoreDep,
    principal: PrincipalDep,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    cursor: PageCursor = None,
) -> CampaignPage:
    with located("query"):
        items, next_cursor = cs.list_campaigns(store, principal=principal, limit=limit, cursor=cursor)
    nxt = None if next_cursor is None else f"/v1/campaigns?limit={limit}&cursor={next_cursor}"
    return CampaignPage(items=[cs.campaign_status(c) for c in items], next_cursor=next_cursor,
                        links=JobPageLinks(next=nxt))  # fmt: skip


@campaigns.get(
    "/{campaign_id}",
    response_model=CampaignStatus,
    summary="A campaign: its fields, runs and rounds counts, links (ETag / If-None-Match)",
    responses={**NOT_MODIFIED, **problem_responses(401, 404, 422, 500, 503)},
)
def get_campaign(
    store: StoreDep,
    principal: PrincipalDep,
    campaign_id: CampaignId,
    if_none_match: Annotated[str | None, Header(alias="If-None-Match")] = None,
) -> Any:
    campaign = cs.get_campaign(store, campaign_id, principal=principal)
    tag = cs.campaign_etag(campaign)
    if etag_matches(if_none_match, tag):
        return Response(status_code=304, headers={"ETag": tag})
    return _campaign_response(campaign, 200)


# ---------------------------------------------------------------- runs


def runs_request_body() -> dict[str, Any]:
    return {
        "required": True,
        "description": "the runs as CSV files: multipart parts named `run` (their file names are "
        "the run names), or one CSV body named by `?name=`",
        "content": {
            MULTIPART: {
                "schema": {"$ref": "#/components/schemas/CampaignRunUpload"},
                "encoding": {cs.RUN_PART: {"contentType": CSV}},
            },
            CSV: {"schema": {"type": "string", "description": "one run's CSV text"}},
        },
    }


async def read_runs(request: Request, name: str | None) -> list[cs.RunPart]:
    kind = media_type(request)
    if kind == CSV:
        if name is None:
            raise InvalidInput("query.name", "a text/csv run upload needs ?name= (the run's file name)")
        return [cs.RunPart(name, await request.body())]
    if kind != MULTIPART:
        raise ApiProblem(
            415, f"unsupported content type {kind!r}: send one of {', '.join(RUN_TYPES)}",
            slug="unsupported-media-type", headers={"Accept-Post": ", ".join(RUN_TYPES)},
        )  # fmt: skip
    limit = request.app.state.settings.max_calibration_bytes
    parts = []
    async with request.form(max_files=cs.MAX_RUN_PARTS, max_fields=cs.MAX_RUN_PARTS, max_part_size=limit) as form:
        for field, value in form.multi_items():
            if isinstance(value, UploadFile):
                parts.append(cs.RunPart(value.filename, await value.read(), field))
            else:
                parts.append(cs.RunPart(None, value.encode("utf-8"), field))
    return parts


@campaigns.post(
    "/{campaign_id}/runs",
    status_code=201,
    response_model=CampaignRunList,
    summary="Upload logged runs (multipart parts named run, or one text/csv body with ?name=)",
    description="Every run is checked against the base's sample time before any is stored: a bad "
    "one is a 422 naming the file, row and column, and nothing is stored. Over "
    "TUNER_MAX_CALIBRATION_BYTES: 413. A name already stored with the same content is kept (200 "
    "when every run was there already, `created: false`); with other content, 409 (runs are "
    "never replaced).",
    responses={
        200: {"model": CampaignRunList, "description": "Every run was there already, same content"},
        **problem_responses(400, 401, 404, 409, 413, 415, 422, 500, 503),
    },
    openapi_extra={"requestBody": runs_request_body()},
)
async def upload_runs(
    request: Request,
    store: StoreDep,
    principal: PrincipalDep,
    campaign_id: CampaignId,
    name: Annotated[str | None, Query(pattern=RUN_NAME.pattern, description="the run's file name (text/csv body)")] = None,
) -> Any:
    parts = await read_runs(request, name)
    stored = await to_thread.run_sync(
        functools.partial(cs.upload_runs, store, campaign_id, parts, principal=principal)
    )
    rounds = await to_thread.run_sync(store.list_rounds, campaign_id)
    items = [cs.run_info(campaign_id, run, rounds, created) for run, created in stored]
    created = any(c for _, c in stored)
    doc = CampaignRunList(items=items).model_dump(mode="json")
    headers = {"Location": items[0].links.self} if len(items) == 1 else None
    return _json(doc, 201 if created else 200, headers)


@campaigns.get(
    "/{campaign_id}/runs",
    response_model=CampaignRunList,
    summary="The campaign's runs: name, rows, uploaded at, which round's gains it was logged with",
    responses=problem_responses(401, 404, 422, 500, 503),
)
def list_runs(store: StoreDep, principal: PrincipalDep, campaign_id: CampaignId) -> CampaignRunList:
    return CampaignRunList(items=cs.list_runs(store, campaign_id, principal=principal))


@campaigns.get(
    "/{campaign_id}/runs/{name}",
    response_class=Response,
    summary="A run's CSV as uploaded",
    responses={
        200: {"content": {CSV: {"schema": {"type": "string"}}}, "description": "the run's CSV"},
        **problem_responses(401, 404, 422, 500, 503),
    },
)
def get_run(store: StoreDep, principal: PrincipalDep, campaign_id: CampaignId, name: RunName) -> Response:
    run, text = cs.run_csv(store, campaign_id, name, principal=principal)
    return Response(text, media_type=CSV, headers={"ETag": f'"{run.sha256}"'})


# ---------------------------------------------------------------- rounds


@campaigns.post(
    "/{campaign_id}/rounds",
    status_code=202,
    response_model=RoundStatus,
    summary="Start the next round (a job in the queue)",
    description="Calibrates on every run uploaded so far, chooses the model structure, tunes gains "
    "safe on the rig (docs/campaign.md). 409 while another round of the campaign is queued or "
    "running; 422 without runs; 429 over the tenant's quota of active jobs. A round that failed or "
    "was cancelled is started again under its number.",
    responses={
        200: {"model": RoundStatus, "description": "Replay: the round this Idempotency-Key started"},
        **problem_responses(401, 404, 409, 422, 429, 500, 503),
    },
)
def start_round(
    store: StoreDep,
    settings: SettingsDep,
    principal: PrincipalDep,
    campaign_id: CampaignId,
    idempotency_key: IdempotencyKey = None,
) -> Any:
    r, created = cs.start_round(store, settings, campaign_id, idempotency_key, principal=principal)
    return _round_response(r, 202 if created else 200, {"Location": f"/v1/campaigns/{campaign_id}/rounds/{r.n}"})


@campaigns.get(
    "/{campaign_id}/rounds",
    response_model=RoundList,
    summary="The campaign's rounds, 0 first",
    responses=problem_responses(401, 404, 422, 500, 503),
)
def list_rounds(store: StoreDep, principal: PrincipalDep, campaign_id: CampaignId) -> RoundList:
    rounds = cs.list_rounds(store, campaign_id, principal=principal)
    return RoundList(items=[cs.round_status(r) for r in rounds])


@campaigns.get(
    "/{campaign_id}/rounds/{n}",
    response_model=RoundStatus,
    summary="A round: state, progress, structure, adequacy, predicted and measured tracking (ETag)",
    responses={**NOT_MODIFIED, **problem_responses(401, 404, 422, 500, 503)},
)
def get_round(
    store: StoreDep,
    principal: PrincipalDep,
    campaign_id: CampaignId,
    n: RoundNumber,
    if_none_match: Annotated[str | None, Header(alias="If-None-Match")] = None,
) -> Any:
    r = cs.get_round(store, campaign_id, n, principal=principal)
    tag = cs.round_etag(r.job)
    if etag_matches(if_none_match, tag):
        return Response(status_code=304, headers={"ETag": tag})
    return _round_response(r, 200)


@campaigns.get(
    "/{campaign_id}/rounds/{n}/gains",
    response_model=GainSet,
    summary="The gain set to deploy (409 until the round succeeded; 422 naming why when it found none it calls safe)",
    responses=problem_responses(401, 404, 409, 422, 500, 503),
)
def get_gains(store: StoreDep, principal: PrincipalDep, campaign_id: CampaignId, n: RoundNumber) -> Any:
    r = cs.get_round(store, campaign_id, n, principal=principal)
    return _json(cs.round_gains(r), headers={"ETag": cs.round_etag(r.job)})


@campaigns.get(
    "/{campaign_id}/rounds/{n}/result",
    response_model=dict[str, Any],
    summary="The round folder as JSON: round.json, gains.json, calibrated.json, report.md, fit.png (base64)",
    description="What `tuner campaign --url` writes as DIR/rounds/N/: `record`, `gainset` (also when "
    "not safe, for inspection), `calibrated`, `report`, `fit_png`, `safe`, `reason`. 409 until the "
    "round succeeded.",
    responses=problem_responses(401, 404, 409, 422, 500, 503),
)
def get_round_result(store: StoreDep, principal: PrincipalDep, campaign_id: CampaignId, n: RoundNumber) -> Any:
    r = cs.get_round(store, campaign_id, n, principal=principal)
    return _json(cs.round_result(r), headers={"ETag": cs.round_etag(r.job)})


@campaigns.get(
    "/{campaign_id}/rounds/{n}/plot.png",
    response_class=Response,
    summary="The round's fit plot: every run measured vs replayed on the calibrated model (409 until it succeeded)",
    responses={**PNG_IMAGE, **problem_responses(401, 404, 409, 422, 500, 503)},
)
def get_plot(store: StoreDep, principal: PrincipalDep, campaign_id: CampaignId, n: RoundNumber) -> Response:
    r = cs.get_round(store, campaign_id, n, principal=principal)
    return Response(cs.round_plot(r), media_type="image/png", headers={"ETag": cs.round_etag(r.job)})


@campaigns.get(
    "/{campaign_id}/rounds/{n}/report",
    response_class=Response,
    summary="The round's report.md (409 until it succeeded)",
    responses={
        200: {"content": {"text/markdown": {"schema": {"type": "string"}}}, "description": "report.md"},
        **problem_responses(401, 404, 409, 422, 500, 503),
    },
)
def get_report(store: StoreDep, principal: PrincipalDep, campaign_id: CampaignId, n: RoundNumber) -> Response:
    r = cs.get_round(store, campaign_id, n, principal=principal)
    return Response(cs.round_report(r), media_type="text/markdown", headers={"ETag": cs.round_etag(r.job)})


@campaigns.post(
    "/{campaign_id}/rounds/{n}/cancel",
    status_code=202,
    response_model=RoundStatus,
    summary="Request the round's cancellation (202; 200 when it is already cancelled)",
    responses={
        200: {"model": RoundStatus, "description": "The round is cancelled"},
        **problem_responses(401, 404, 409, 422, 500, 503),
    },
)
def cancel_round(store: StoreDep, principal: PrincipalDep, campaign_id: CampaignId, n: RoundNumber) -> Any:
    r = cs.cancel_round(store, campaign_id, n, principal=principal)
    return _round_response(r, 200 if r.job.finished else 202)


def existing_round(store: StoreDep, principal: PrincipalDep, campaign_id: CampaignId, n: RoundNumber) -> Round:
    """Dependency: resolves before a stream starts, so an unknown round is a plain 404."""
    return cs.get_round(store, campaign_id, n, principal=principal)


@campaigns.get(
    "/{campaign_id}/rounds/{n}/events",
    response_class=StreamingResponse,
    summary="Server-Sent Events: `progress` on every change, then one `done`",
    description="Each event's data is the round's status document (RoundStatus), its id the "
    "version. The stream ends after `done`, or after TUNER_SSE_MAX_S; reconnect with "
    "`Last-Event-ID` to continue without repeats.",
    responses={
        **sse.events_openapi(sse.event_schema("RoundStatus")),
        **problem_responses(401, 404, 422, 500, 503),
    },
)
def round_events(
    request: Request,
    r: Annotated[Round, Depends(existing_round)],
    settings: SettingsDep,
    last_event_id: Annotated[str | None, Header(alias="Last-Event-ID", max_length=50)] = None,
) -> StreamingResponse:
    def render(job: Any) -> dict[str, Any]:
        return cs.round_document(Round(r.campaign_id, r.n, job))

    return sse.events_response(request, r.job, max_s=settings.sse_max_s, last_event_id=last_event_id, render=render)
