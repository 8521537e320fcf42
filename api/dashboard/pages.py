"""The dashboard's HTML routes (all `include_in_schema=False`: the OpenAPI document is the
JSON API's). Data comes from the same `api.services` functions as `/v1`, with the request's
principal, so a tenant sees in the dashboard exactly what its key sees over the API.

Auth: with keys configured, a page without an authenticated request redirects to `/login`,
whose form stores the key in the HttpOnly, SameSite=Strict cookie `tuner_session` (never in a
URL). Every unsafe request of the dashboard carries the CSRF token (cookie `tuner_csrf`, sent
back as the `X-CSRF-Token` header by htmx or as the `csrf_token` form field): double submit.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import urlencode

import yaml
from fastapi import APIRouter, Form, Query, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from markupsafe import escape

from api import calibration_services, services
from api.auth import SESSION_COOKIE
from api.budget import apply_caps
from api.dashboard import views
from api.dashboard.calibration_pages import tuning_spec_text
from api.dashboard.web import (
    HERE,
    PAGE_SIZE,
    _secure,
    _settings,
    _store,
    check_csrf,
    not_found,
    principal_of,
    render,
)
from api.problems import located
from api.settings import Settings
from jobs.store import Job, JobState
from models.errors import InvalidInput, NotFound, TunerError
from models.yaml_numbers import dump_yaml, load_yaml

EXAMPLE_ORDER = ("quick", "paper-30m", "robust", "rig")

router = APIRouter(include_in_schema=False)


# ---------------------------------------------------------------- login


def _safe_next(value: str | None) -> str:
    if value and value.startswith("/") and not value.startswith("//") and "\\" not in value:
        return value
    return "/"


@router.get("/login", response_class=HTMLResponse)
def login_page(request: Request, next: str | None = None) -> Response:
    if not _settings(request).auth_enabled:
        return RedirectResponse("/", status_code=303)
    return render(request, "login.html", {"next": _safe_next(next), "error": None})


@router.post("/login", response_class=HTMLResponse)
def login(
    request: Request,
    api_key: Annotated[str, Form(max_length=500)] = "",
    csrf_token: Annotated[str, Form(max_length=200)] = "",
    next: Annotated[str, Form(max_length=2000)] = "/",
) -> Response:
    settings = _settings(request)
    if not settings.auth_enabled:
        return RedirectResponse("/", status_code=303)
    check_csrf(request, csrf_token)
    key = api_key.strip()
    if not key or settings.keyring.authenticate(key) is None:
        return render(
            request,
            "login.html",
            {"next": _safe_next(next), "error": "api_key: this key is not accepted"},
        )  # 200: the form again with the error (a 4xx page is a console error in a browser)
    response = RedirectResponse(_safe_next(next), status_code=303)
    response.set_cookie(
        SESSION_COOKIE, key, httponly=True, samesite="strict", secure=_secure(request), path="/"
    )
    return response


@router.post("/logout")
def logout(request: Request, csrf_token: Annotated[str, Form(max_length=200)] = "") -> Response:
    check_csrf(request, csrf_token)
    response = RedirectResponse("/login" if _settings(request).auth_enabled else "/", 303)
    response.delete_cookie(SESSION_COOKIE, path="/", samesite="strict", httponly=True)
    return response


# ---------------------------------------------------------------- the job list


def _state(value: str | None) -> JobState | None:
    if not value:
        return None
    try:
        return JobState(value)
    except ValueError:
        raise InvalidInput(
            "query.state", f"must be one of {', '.join(s.value for s in JobState)}"
        ) from None


def _list_context(
    request: Request, state: str | None, cursor: str | None, limit: int
) -> dict[str, Any]:
    principal = principal_of(request)
    chosen = _state(state)
    with located("query"):
        items, next_cursor = services.list_jobs(
            _store(request), principal=principal, state=chosen, limit=limit, cursor=cursor
        )
    params = {"state": chosen.value} if chosen else {}
    return {
        "rows": [views.job_row(j) for j in items],
        "state": chosen.value if chosen else "",
        "states": [s.value for s in JobState],
        "cursor": cursor or "",
        "next_url": ("/?" + urlencode({**params, "cursor": next_cursor})) if next_cursor else None,
        "first_url": ("/?" + urlencode(params)) if cursor else None,
        "rows_url": "/fragments/jobs?"
        + urlencode({**params, **({"cursor": cursor} if cursor else {})}),
    }


Limit = Annotated[int, Query(ge=1, le=200)]


@router.get("/", response_class=HTMLResponse)
def job_list(
    request: Request,
    state: Annotated[str | None, Query(max_length=20)] = None,
    cursor: Annotated[str | None, Query(max_length=500)] = None,
    limit: Limit = PAGE_SIZE,
) -> Response:
    try:
        ctx = _list_context(request, state, cursor, limit)
    except InvalidInput as exc:
        return render(request, "error.html", {"title": "Bad request", "message": str(exc)}, 422)
    except NotFound as exc:
        return not_found(request, str(exc))
    return render(request, "jobs.html", ctx)


@router.get("/fragments/jobs", response_class=HTMLResponse)
def job_rows(
    request: Request,
    state: Annotated[str | None, Query(max_length=20)] = None,
    cursor: Annotated[str | None, Query(max_length=500)] = None,
    limit: Limit = PAGE_SIZE,
) -> Response:
    """The list's rows alone (polled by the list page)."""
    try:
        ctx = _list_context(request, state, cursor, limit)
    except (InvalidInput, NotFound) as exc:
        return HTMLResponse(
            f"<tbody id='rows'><tr><td colspan='7' class='error'>{escape(str(exc))}</td></tr></tbody>",
            status_code=422,
        )
    return render(request, "_rows.html", ctx)


# ---------------------------------------------------------------- one job


def _job(request: Request, job_id: str) -> Job:
    return services.get_job(_store(request), job_id, principal=principal_of(request))


def _memo(request: Request) -> views.Memo:
    memo: views.Memo = request.app.state.dashboard_memo
    return memo


def _trajectory(request: Request, job: Job, index: int) -> str:
    """The result's trajectory JSON on tuning scenario `index`, simulated once per job (at most
    `TUNER_MAX_CONCURRENT_SIMULATIONS` simulating at a time), then from the memo."""

    def compute() -> str:
        with request.app.state.dashboard_sim_slots:
            return views.trajectory_json(job.result, index)

    text: str = _memo(request).get(("trajectory", job.id, job.version, index), compute)
    return text


def _job_context(request: Request, job: Job) -> dict[str, Any]:
    row = views.job_row(job)
    progress = job.progress or {}
    ctx: dict[str, Any] = {"job": job, "row": row, "status": None, "result": None}
    # the run so far from its study of record, then the latest progress report
    live: list[list[float]] = []
    if job.attempts > 0 and JobState(job.state) is not JobState.SUCCEEDED:
        live = request.app.state.dashboard_history.get(str(job.id))
    best = row.best_rmse_deg
    if best is not None and best > 0 and (not live or row.simulations > live[-1][0]):
        live.append([row.simulations, best])
    ctx["live_history"] = live
    ctx["phase"] = progress.get("phase")
    ctx["attempts"] = f"{job.attempts}/{job.max_attempts}"
    ctx["spec_text"] = _memo(request).get(
        ("spec", job.id), functools.partial(dump_yaml, job.spec, sort_keys=False)
    )
    if JobState(job.state) is JobState.SUCCEEDED and job.result is not None:
        memo = _memo(request)
        result = memo.get(("result", job.id, job.version), lambda: views.result_view(job))
        ctx["result"] = result
        ctx["trajectory_json"] = _trajectory(request, job, 0)
        ctx["history_json"] = memo.get(
            ("history", job.id, job.version), lambda: views.script_json(result.history)
        )
    else:
        ctx["history_json"] = views.script_json(ctx["live_history"])
    return ctx


@router.get("/jobs/{job_id}", response_class=HTMLResponse)
def job_page(request: Request, job_id: str) -> Response:
    try:
        job = _job(request, job_id)
    except NotFound:
        return not_found(request, f"job {job_id} not found")
    return render(request, "job.html", _job_context(request, job))


@router.get("/jobs/{job_id}/panel", response_class=HTMLResponse)
def job_panel(request: Request, job_id: str) -> Response:
    """The job page's main section alone (swapped in when its event stream says `done`)."""
    try:
        job = _job(request, job_id)
    except NotFound:
        return HTMLResponse("<p class='error'>job not found</p>", status_code=404)
    return render(request, "_job.html", _job_context(request, job))


@router.get("/jobs/{job_id}/trajectory/{index}")
def job_trajectory(request: Request, job_id: str, index: int) -> Response:
    """The result simulated on tuning scenario `index` (decimated JSON, for the chart)."""
    try:
        job = _job(request, job_id)
        services.require_result(job)
        n = len(views.scenario_entries(job.result or {}))
        if not 0 <= index < max(1, n):
            raise NotFound("scenario", f"job {job_id} has no tuning scenario {index}")
        text = _trajectory(request, job, index)
    except NotFound as exc:
        return JSONResponse({"detail": str(exc)}, status_code=404)
    except TunerError as exc:
        return JSONResponse({"detail": str(exc)}, status_code=409)
    return Response(text, media_type="application/json")


@router.get("/jobs/{job_id}/gainset.json")
def download_gainset(request: Request, job_id: str) -> Response:
    try:
        job = _job(request, job_id)
        doc = services.gainset_document(job)
    except NotFound:
        return not_found(request, f"job {job_id} not found")
    except TunerError as exc:
        return render(request, "error.html", {"title": "No gain set", "message": str(exc)}, 409)
    name = views.gainset_filename(job)
    return Response(
        json.dumps(doc, indent=2) + "\n",
        media_type="application/json",
        headers={"Content-Disposition": f'attachment; filename="{name}"'},
    )


@router.get("/jobs/{job_id}/scenario/{index}.json")
def download_scenario(request: Request, job_id: str, index: int) -> Response:
    """A tuning scenario's full document (for `tuner simulate --scenario FILE`)."""
    try:
        job = _job(request, job_id)
        entries = views.scenario_entries(services.require_result(job))
        if not 0 <= index < len(entries):
            raise NotFound("scenario", f"job {job_id} has no tuning scenario {index}")
        entry = entries[index]
        doc = views.scenario_document(entry)
    except NotFound as exc:
        return not_found(request, str(exc))
    except TunerError as exc:
        return render(request, "error.html", {"title": "No result", "message": str(exc)}, 409)
    return Response(
        json.dumps(doc, indent=2) + "\n",
        media_type="application/json",
        headers={"Content-Disposition": f'attachment; filename="{entry["name"]}.json"'},
    )


@router.post("/jobs/{job_id}/cancel")
def cancel(
    request: Request, job_id: str, csrf_token: Annotated[str, Form(max_length=200)] = ""
) -> Response:
    check_csrf(request, csrf_token)
    htmx = request.headers.get("hx-request") == "true"
    try:
        services.cancel_job(_store(request), job_id, principal=principal_of(request))
    except NotFound:
        return not_found(request, f"job {job_id} not found")
    except TunerError as exc:  # already finished
        if htmx:
            return HTMLResponse(f"<span class='error'>{escape(str(exc))}</span>", status_code=409)
        return render(request, "error.html", {"title": "Cannot cancel", "message": str(exc)}, 409)
    if htmx:  # the page follows the job's event stream: its next event shows the cancel
        return HTMLResponse("<span class='note'>cancel requested</span>")
    return RedirectResponse(f"/jobs/{job_id}", status_code=303)


# ---------------------------------------------------------------- submit


def examples_dir() -> Path:
    """The repository's `examples/` when there is one, else the copies in this package."""
    repo = HERE.parents[1] / "examples"
    return repo if repo.is_dir() else HERE / "examples"


def examples() -> dict[str, str]:
    """The example job specs by name (file stem): quick, paper-30m, robust and the rig ones
    (other files of the folder, e.g. calibration specs, are not tuning jobs)."""
    folder = examples_dir()
    found = {p.stem: p for p in sorted(folder.glob("*.yaml"))}
    ordered = [n for n in EXAMPLE_ORDER if n in found]
    ordered += [n for n in found if n.startswith("rig") and n not in ordered]
    return {n: found[n].read_text() for n in ordered}


def parse_spec(text: str) -> dict[str, Any]:
    """The editor's text (YAML or JSON) as a spec object; `InvalidInput` on field `body`."""
    try:
        doc = load_yaml(text) if text.strip() else {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise InvalidInput("body", f"not valid YAML or JSON{where}: {problem}") from None
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise InvalidInput("body", "a job spec must be a JSON/YAML object")
    return doc


def validate_spec(settings: Settings, raw: dict[str, Any]) -> dict[str, Any]:
    """What `services.submit_job` checks before it enqueues (field errors named `body.*`)."""
    from tuner.service import validate_job

    with located("body"):
        spec = validate_job(raw)
        return apply_caps(raw, spec, settings)


def _error(exc: Exception) -> dict[str, Any]:
    if isinstance(exc, InvalidInput):
        field = exc.field or "body"
        parts = field.split(".")
        pointer = "/" + "/".join(parts[1:]) if parts[0] == "body" and len(parts) > 1 else None
        return {"field": field, "message": exc.message, "pointer": pointer}
    return {"field": "request", "message": str(exc), "pointer": None}


def _new_context(text: str, chosen: str | None) -> dict[str, Any]:
    return {"examples": list(examples()), "spec_text": text, "chosen": chosen, "errors": []}


@router.get("/new", response_class=HTMLResponse)
def new_page(
    request: Request,
    example: Annotated[str | None, Query(max_length=100)] = None,
    calibration: Annotated[str | None, Query(max_length=200)] = None,
) -> Response:
    """The spec editor, prefilled from an example, or (`?calibration=ID`) with a tuning job
    over that calibration's result."""
    principal = principal_of(request)
    ex = examples()
    if calibration is not None:
        try:
            job = calibration_services.get_calibration(
                _store(request), calibration, principal=principal
            )
            result = calibration_services.require_result(job)
        except NotFound:
            return not_found(request, f"calibration {calibration} not found")
        except TunerError as exc:
            return render(request, "error.html", {"title": "No result", "message": str(exc)}, 409)
        text = tuning_spec_text(result, calibration_services.calibration_status(job).name)
        return render(request, "new.html", _new_context(text, None))
    chosen = example if example in ex else next(iter(ex), None)
    return render(request, "new.html", _new_context(ex.get(chosen or "", "{}\n"), chosen))


@router.post("/new/validate", response_class=HTMLResponse)
def validate(
    request: Request,
    spec: Annotated[str, Form(max_length=1_000_000)] = "",
    csrf_token: Annotated[str, Form(max_length=200)] = "",
) -> Response:
    """The validation result as a fragment (the errors next to the editor)."""
    principal_of(request)
    check_csrf(request, csrf_token)
    try:
        validate_spec(_settings(request), parse_spec(spec))
    except TunerError as exc:
        return render(request, "_errors.html", {"errors": [_error(exc)], "ok": False})
    return render(request, "_errors.html", {"errors": [], "ok": True})


@router.post("/new", response_class=HTMLResponse)
def submit(
    request: Request,
    spec: Annotated[str, Form(max_length=1_000_000)] = "",
    csrf_token: Annotated[str, Form(max_length=200)] = "",
) -> Response:
    principal = principal_of(request)
    check_csrf(request, csrf_token)
    try:
        job, _ = services.submit_job(
            _store(request), _settings(request), parse_spec(spec), None, principal=principal
        )
    except TunerError as exc:
        # 200: the form again with the error beside it (a 4xx page is a console error in a
        # browser); the API's POST /v1/jobs answers the same spec with a 422 problem
        ctx = _new_context(spec, None) | {"errors": [_error(exc)]}
        return render(request, "new.html", ctx)
    return RedirectResponse(f"/jobs/{job.id}", status_code=303)


# ---------------------------------------------------------------- compare


@router.get("/compare", response_class=HTMLResponse)
def compare(request: Request, ids: Annotated[str, Query(max_length=1000)] = "") -> Response:
    """`ids=a,b` (or `ids=a&ids=b`, as the list's checkboxes send it)."""
    principal = principal_of(request)
    given = request.query_params.getlist("ids") or [ids]
    wanted = list(dict.fromkeys(i.strip() for v in given for i in v.split(",") if i.strip()))
    if not 2 <= len(wanted) <= 4:
        return render(
            request,
            "error.html",
            {
                "title": "Compare",
                "message": "ids: give 2 to 4 job ids, comma-separated (/compare?ids=a,b)",
            },  # fmt: skip
            422,
        )
    store, memo = _store(request), _memo(request)
    jobs: list[dict[str, Any]] = []
    for job_id in wanted:
        try:
            job = services.get_job(store, job_id, principal=principal)
        except NotFound:
            return not_found(request, f"job {job_id} not found")
        entry: dict[str, Any] = {"job": job, "row": views.job_row(job), "result": None}
        if JobState(job.state) is JobState.SUCCEEDED and job.result is not None:
            entry["result"] = memo.get(
                ("result", job.id, job.version), functools.partial(views.result_view, job)
            )
            entry["trajectory"] = json.loads(_trajectory(request, job, 0))
        jobs.append(entry)
    with_result = [j for j in jobs if j["result"] is not None]
    gain_names: list[str] = []
    for j in with_result:
        gain_names += [g for g in j["result"].gains if g not in gain_names]
    overlay = views.overlay(
        [(j["row"].name + " " + j["row"].id[:8], j["trajectory"]) for j in with_result]
    )
    return render(
        request,
        "compare.html",
        {
            "jobs": jobs,
            "gain_names": gain_names,
            "metric_names": views.COMPARE_METRICS,
            "overlay_json": views.script_json(overlay),
            "finite": math.isfinite,
        },
    )
