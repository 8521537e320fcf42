"""The dashboard's campaign pages: `/campaigns` (the campaigns the key may see, and a form to
create one) and `/campaigns/{id}` (its logged runs with a drag-and-drop upload, its rounds as a
table: structure, adequacy, predicted tracking with its spread, measured tracking when a run
logged with the round's gains came in, safe or why not; the latest round's fit plot, report and
gains; *Start next round*; live progress over `/v1/campaigns/{id}/rounds/{n}/events` while a
round runs). Data comes from `api.campaign_services` with the request's principal (the API's
isolation: another tenant's campaign is a 404 page)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Annotated, Any

import yaml
from fastapi import APIRouter, Form, Query, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from markupsafe import escape
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from api import campaign_services as cs
from api.dashboard import views
from api.dashboard.web import (
    PAGE_SIZE,
    _settings,
    check_csrf,
    not_found,
    principal_of,
    render,
)
from api.problems import located
from jobs.store import Campaign, CampaignJobStore, JobState, Round
from models.errors import InvalidInput, NotFound, TunerError
from models.scenario import PRESET_NAMES
from models.yaml_numbers import dump_yaml, load_yaml

router = APIRouter(include_in_schema=False)
ACTIVE = {JobState.QUEUED, JobState.RUNNING}
DOCUMENT = "document"  # the base select's choice for a scenario document (YAML or JSON)
DEFAULT_TUNING = "# a job-spec fragment merged over the round's defaults, e.g.\n# budget: {max_wall_s: 60}\n"


def _store(request: Request) -> CampaignJobStore:
    """The app's job store, which also holds the campaigns (`jobs.store.CampaignStore`)."""
    try:
        return cs.campaign_store(request.app.state.store)
    except TypeError:
        raise NotFound("campaigns", "this job store holds no campaigns") from None


# ---------------------------------------------------------------- the create form


@dataclass
class CreateForm:
    """The create form's fields as typed (shown again with the error when one is bad)."""

    base: str = "rig-30m"
    base_document: str = ""
    target_deg: str = ""
    move_time_s: str = ""
    holdout: str = ""
    tuning: str = DEFAULT_TUNING
    seed: str = "0"
    errors: list[dict[str, str]] = field(default_factory=list)


def _yaml_object(text: str, name: str) -> dict[str, Any]:
    try:
        doc = load_yaml(text) if text.strip() else {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise InvalidInput(f"body.{name}", f"not valid YAML or JSON{where}") from None
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise InvalidInput(f"body.{name}", "must be a YAML/JSON object")
    return doc


def _number(text: str, name: str) -> float | None:
    if not text.strip():
        return None
    try:
        v = float(text)
    except ValueError:
        raise InvalidInput(f"body.{name}", f"not a number: {text.strip()!r}") from None
    if not math.isfinite(v):
        raise InvalidInput(f"body.{name}", "must be a finite number")
    return v


def campaign_document(f: CreateForm) -> dict[str, Any]:
    """The campaign.yaml fields from the form (errors name ``body.<field>`` as the API does)."""
    doc: dict[str, Any] = {}
    if f.base == DOCUMENT:
        base = _yaml_object(f.base_document, "base")
        if not base:
            raise InvalidInput("body.base", "paste a scenario document (YAML or JSON), or choose a preset")
        doc["base"] = base
    else:
        doc["base"] = f.base
    reference: dict[str, Any] = {}
    target = _number(f.target_deg, "reference.target_deg")
    move = _number(f.move_time_s, "reference.move_time_s")
    if target is not None:
        reference["target_deg"] = target
    if move is not None:
        reference["move_time_s"] = move
    if reference:
        doc["reference"] = reference
    holdout = [h for h in f.holdout.replace(",", " ").split() if h]
    if holdout:
        doc["holdout"] = holdout
    tuning = _yaml_object(f.tuning, "tuning")
    if tuning:
        doc["tuning"] = tuning
    seed = f.seed.strip() or "0"
    try:
        doc["seed"] = int(seed)
    except ValueError:
        raise InvalidInput("body.seed", f"not a whole number: {seed!r}") from None
    return doc


def _error(exc: TunerError) -> dict[str, str]:
    if isinstance(exc, InvalidInput):
        return {"field": exc.field or "body", "message": exc.message}
    return {"field": "request", "message": str(exc)}


# ---------------------------------------------------------------- views of rounds


@dataclass(frozen=True)
class RoundRow:
    n: int
    state: str
    structure: str | None
    verdict: str | None
    rmse: Any
    rmse_range: list[Any] | None
    max_deg: Any
    max_worst: Any
    margin_deg: Any
    measured: list[dict[str, Any]]  # runs logged with this round's gains: their measured tracking
    safe: bool | None
    reason: str | None
    error: str | None
    runs: int
    refuted: list[str]  # the model-error corners the rig refuted (left out of this round's tuning)
    step: float | None  # deployed: this fraction of the way from the proven gains toward the tuned ones
    step_from: int | None  # ... from this round's gains
    unpinned: list[str]  # "(delay, latency)" pairs the runs do not tell from the fitted one, tuned on alike


def round_rows(rounds: list[Round]) -> list[RoundRow]:
    """The rounds table, 0 first; a round's measured tracking is from the rounds after it (each
    sets the runs logged with the last round's gains beside that round's prediction)."""
    statuses = [cs.round_status(r) for r in rounds]
    measured: dict[int, list[dict[str, Any]]] = {}
    for s in statuses:
        for m in s.measured_vs_predicted:
            n = m.get("logged_with_round")
            if isinstance(n, int):
                measured.setdefault(n, []).append({"run": m.get("run"), **(m.get("measured") or {})})
    rows = []
    for s in statuses:
        p = s.predicted or {}
        structure = (s.structure or {}).get("chosen")
        rows.append(
            RoundRow(
                n=s.round, state=s.state.value, structure=structure if isinstance(structure, str) else None,
                verdict=(s.adequacy or {}).get("verdict"), rmse=p.get("rmse_deg"),
                rmse_range=p.get("rmse_deg_range"), max_deg=p.get("max_deg"), max_worst=p.get("max_deg_worst"),
                margin_deg=s.margin_deg, measured=measured.get(s.round, []), safe=s.safe, reason=s.reason,
                error=s.error, runs=len(s.runs),
                refuted=[str(x) for x in (s.corners_refuted or {}).get("refuted") or []],
                step=(s.steps_toward_tuned or {}).get("deployed_fraction"),
                step_from=(s.steps_toward_tuned or {}).get("from_round"),
                unpinned=[f"({u.get('control_delay_samples')}, {u.get('sensors.encoder_latency_samples')})"
                          for u in s.integers_unpinned],
            )  # fmt: skip
        )
    return rows


def _campaign(request: Request, campaign_id: str) -> Campaign:
    return cs.get_campaign(_store(request), campaign_id, principal=principal_of(request))


def _reference_text(spec: dict[str, Any]) -> str:
    ref = spec.get("reference") or {}
    if not ref:
        return "the base's move"
    target, move = ref.get("target_deg", 95.0), ref.get("move_time_s", 6.0)
    return f"{views.fmt(target)} deg in {views.fmt(move)} s"


def _next_round(rounds: list[Round]) -> int | None:
    """The number *Start next round* starts (a failed or cancelled round is started again under
    its number); None while one is queued or running."""
    if not rounds:
        return 0
    state = JobState(rounds[-1].job.state)
    if state in ACTIVE:
        return None
    return rounds[-1].n + 1 if state is JobState.SUCCEEDED else rounds[-1].n


def _context(request: Request, c: Campaign, **extra: Any) -> dict[str, Any]:
    principal = principal_of(request)
    store = _store(request)
    runs = cs.list_runs(store, c.id, principal=principal)
    rounds = cs.list_rounds(store, c.id, principal=principal)
    rows = round_rows(rounds)
    latest = rounds[-1] if rounds else None
    live = None
    if latest is not None and JobState(latest.job.state) in ACTIVE:
        live = cs.round_status(latest)
    done = next((r for r in reversed(rounds) if JobState(r.job.state) is JobState.SUCCEEDED), None)
    shown = None
    if done is not None:
        s = cs.round_status(done)
        shown = {"n": done.n, "safe": bool(s.safe), "reason": s.reason, "gains": s.gains or {},
                 "report": cs.round_report(done), "structure": s.structure or {}}  # fmt: skip
    status = cs.campaign_status(c)
    base = c.spec.get("base")
    return {
        "c": status,
        "base_name": base if isinstance(base, str) else f"scenario {(base or {}).get('name', '(inline)')}",
        "reference_text": _reference_text(c.spec),
        "created": views.fmt_time(c.created_at),
        "runs": [{"r": r, "uploaded": views.fmt_time(r.uploaded_at)} for r in runs],
        "rounds": rows,
        "live": live,
        "shown": shown,
        "next_round": _next_round(rounds),
        "spec_text": dump_yaml(c.spec, sort_keys=False),
        "upload_errors": [],
        "round_errors": [],
        "upload_note": None,
        **extra,
    }


def _render_campaign(request: Request, campaign_id: str, template: str, **extra: Any) -> Response:
    try:
        c = _campaign(request, campaign_id)
    except NotFound:
        return not_found(request, f"campaign {campaign_id} not found")
    return render(request, template, _context(request, c, **extra))


# ---------------------------------------------------------------- routes


def _list_context(request: Request, form: CreateForm, cursor: str | None, limit: int) -> dict[str, Any]:
    with located("query"):
        items, next_cursor = cs.list_campaigns(
            _store(request), principal=principal_of(request), limit=limit, cursor=cursor
        )
    rows = [{"c": cs.campaign_status(c), "created": views.fmt_time(c.created_at),
             "reference": _reference_text(c.spec)} for c in items]  # fmt: skip
    return {
        "rows": rows,
        "form": form,
        "presets": list(PRESET_NAMES),
        "document_choice": DOCUMENT,
        "next_url": f"/campaigns?cursor={next_cursor}" if next_cursor else None,
        "first_url": "/campaigns" if cursor else None,
    }


@router.get("/campaigns", response_class=HTMLResponse)
def campaign_list(
    request: Request,
    cursor: Annotated[str | None, Query(max_length=500)] = None,
    limit: Annotated[int, Query(ge=1, le=200)] = PAGE_SIZE,
) -> Response:
    """The campaigns the key may see, newest first, and the form to create one."""
    try:
        ctx = _list_context(request, CreateForm(), cursor, limit)
    except InvalidInput as exc:
        return render(request, "error.html", {"title": "Bad request", "message": str(exc)}, 422)
    except NotFound as exc:
        return not_found(request, str(exc))
    return render(request, "campaigns.html", ctx)


@router.post("/campaigns", response_class=HTMLResponse)
def create(
    request: Request,
    base: Annotated[str, Form(max_length=200)] = "rig-30m",
    base_document: Annotated[str, Form(max_length=1_000_000)] = "",
    target_deg: Annotated[str, Form(max_length=100)] = "",
    move_time_s: Annotated[str, Form(max_length=100)] = "",
    holdout: Annotated[str, Form(max_length=10_000)] = "",
    tuning: Annotated[str, Form(max_length=1_000_000)] = "",
    seed: Annotated[str, Form(max_length=100)] = "0",
    csrf_token: Annotated[str, Form(max_length=200)] = "",
) -> Response:
    principal = principal_of(request)
    check_csrf(request, csrf_token)
    form = CreateForm(base, base_document, target_deg, move_time_s, holdout, tuning, seed)
    try:
        campaign, _ = cs.create_campaign(_store(request), campaign_document(form), principal=principal)
    except TunerError as exc:
        # 200: the form again with the error naming the field (a 4xx page is a console error in
        # a browser); POST /v1/campaigns answers the same fields with a 422 problem
        form.errors = [_error(exc)]
        return render(request, "campaigns.html", _list_context(request, form, None, PAGE_SIZE))
    return RedirectResponse(f"/campaigns/{campaign.id}", status_code=303)


@router.get("/campaigns/{campaign_id}", response_class=HTMLResponse)
def campaign_page(request: Request, campaign_id: str) -> Response:
    return _render_campaign(request, campaign_id, "campaign.html")


@router.get("/campaigns/{campaign_id}/panel", response_class=HTMLResponse)
def campaign_panel(request: Request, campaign_id: str) -> Response:
    """The page's main section alone (swapped in when a round's event stream says `done`, and
    after an upload or a round started from the page)."""
    return _render_campaign(request, campaign_id, "_campaign.html")


def _fragment(request: Request) -> bool:
    """htmx or the drop zone's fetch: answer with the panel, not a redirect."""
    return request.headers.get("hx-request") == "true"


@router.post("/campaigns/{campaign_id}/runs", response_class=HTMLResponse)
async def upload(request: Request, campaign_id: str) -> Response:
    """Runs from the page (the drop zone, or the file input's form): multipart parts named
    `run`, checked and stored by `api.campaign_services.upload_runs` (all or none)."""
    principal = principal_of(request)
    limit = _settings(request).max_calibration_bytes
    parts: list[cs.RunPart] = []
    token = ""
    async with request.form(max_files=cs.MAX_RUN_PARTS, max_fields=8, max_part_size=limit) as form:
        for name, value in form.multi_items():
            if isinstance(value, UploadFile):
                if value.filename:  # an empty file input sends a part without a file name
                    parts.append(cs.RunPart(value.filename, await value.read(), name))
            elif name == "csrf_token":
                token = value
    check_csrf(request, token)
    template = "_campaign.html" if _fragment(request) else "campaign.html"
    try:
        stored = await run_in_threadpool(cs.upload_runs, _store(request), campaign_id, parts, principal=principal)
    except NotFound:
        return not_found(request, f"campaign {campaign_id} not found")
    except TunerError as exc:
        return _render_campaign(request, campaign_id, template, upload_errors=[_error(exc)])
    if not _fragment(request):
        return RedirectResponse(f"/campaigns/{campaign_id}", status_code=303)
    added = [run.name for run, created in stored if created]
    kept = [run.name for run, created in stored if not created]
    note = (f"uploaded {', '.join(added)}" if added else "") + (
        f"{'; ' if added else ''}already there: {', '.join(kept)}" if kept else ""
    )
    return _render_campaign(request, campaign_id, template, upload_note=note)


@router.post("/campaigns/{campaign_id}/rounds", response_class=HTMLResponse)
def start_round(
    request: Request, campaign_id: str, csrf_token: Annotated[str, Form(max_length=200)] = ""
) -> Response:
    principal = principal_of(request)
    check_csrf(request, csrf_token)
    template = "_campaign.html" if _fragment(request) else "campaign.html"
    try:
        cs.start_round(_store(request), _settings(request), campaign_id, principal=principal)
    except NotFound:
        return not_found(request, f"campaign {campaign_id} not found")
    except TunerError as exc:  # one active already (409), no runs (422), over the quota (429)
        return _render_campaign(request, campaign_id, template, round_errors=[_error(exc)])
    if not _fragment(request):
        return RedirectResponse(f"/campaigns/{campaign_id}", status_code=303)
    return _render_campaign(request, campaign_id, template)


@router.post("/campaigns/{campaign_id}/rounds/{n}/cancel", response_class=HTMLResponse)
def cancel_round(
    request: Request, campaign_id: str, n: int, csrf_token: Annotated[str, Form(max_length=200)] = ""
) -> Response:
    principal = principal_of(request)
    check_csrf(request, csrf_token)
    try:
        cs.cancel_round(_store(request), campaign_id, n, principal=principal)
    except NotFound:
        return not_found(request, f"round {n} of campaign {campaign_id} not found")
    except TunerError as exc:
        return HTMLResponse(f"<span class='note'>{escape(str(exc))}</span>")
    return HTMLResponse("<span class='note'>cancel requested</span>")


@router.get("/campaigns/{campaign_id}/rounds/{n}/gains.json")
def download_gains(request: Request, campaign_id: str, n: int) -> Response:
    """The round's gain set as a download (the API's `.../rounds/{n}/gains`)."""
    try:
        r = cs.get_round(_store(request), campaign_id, n, principal=principal_of(request))
        doc = cs.round_gains(r)
    except NotFound:
        return not_found(request, f"round {n} of campaign {campaign_id} not found")
    except TunerError as exc:
        return render(request, "error.html", {"title": "No gains", "message": str(exc)}, 409)
    return Response(
        json.dumps(doc, indent=2) + "\n",
        media_type="application/json",
        headers={"Content-Disposition": f'attachment; filename="campaign-{campaign_id[:8]}-round-{n}-gains.json"'},
    )

