"""The dashboard's calibration page, `/calibrations/{id}`: state and live progress (htmx SSE on
`/v1/calibrations/{id}/events`), then the fitted parameters with their 95 % intervals, the
fit and holdout RMSEs, the warnings, the fit plot (`/v1/calibrations/{id}/plot.png`), the
result's download and a link to `/new` prefilled with a tuning job over the result. Data comes
from `api.calibration_services` with the request's principal (same isolation as the API)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any
from urllib.parse import urlencode

from fastapi import APIRouter, Form, Query, Request
from fastapi.responses import HTMLResponse, JSONResponse, Response
from markupsafe import escape

from api import calibration_services as cal
from api.dashboard import views
from api.dashboard.web import PAGE_SIZE, _store, check_csrf, not_found, principal_of, render
from api.problems import located
from jobs.store import Job, JobState
from models.errors import InvalidInput, NotFound, TunerError
from models.yaml_numbers import dump_yaml

router = APIRouter(include_in_schema=False)
ACTIVE = {JobState.QUEUED, JobState.RUNNING}


@dataclass(frozen=True)
class ParameterRow:
    path: str
    initial: Any
    estimate: Any
    std_error: Any
    low: Any
    high: Any
    bounds: list[Any]
    at_bound: bool
    width_pct: float | None  # the interval's width in % of the estimate


def _number(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and math.isfinite(v) else None


def parameter_rows(result: dict[str, Any]) -> list[ParameterRow]:
    rows = []
    for path, p in (result.get("parameters") or {}).items():
        ci = p.get("ci95") or [None, None]
        est = _number(p.get("estimate"))
        lo, hi = _number(ci[0]), _number(ci[1])
        width = None
        if est and lo is not None and hi is not None:
            width = 100 * (hi - lo) / 2 / abs(est)
        rows.append(
            ParameterRow(
                path=str(path),
                initial=p.get("initial"),
                estimate=p.get("estimate"),
                std_error=p.get("std_error"),
                low=lo,
                high=hi,
                bounds=list(p.get("bounds") or []),
                at_bound=bool(p.get("at_bound")),
                width_pct=width,
            )
        )
    return rows


def tuning_spec_text(result: dict[str, Any], name: str) -> str:
    """A tuning job over a calibration result (YAML for the /new editor): tuned on the fitted
    scenario and on draws from the fitted 95 % intervals, worst case, with the README's
    constraints. The result is cut to what a tuning job reads (scenario, intervals, bounds)."""
    parameters = {
        path: {k: p[k] for k in ("estimate", "ci95", "bounds") if k in p}
        for path, p in (result.get("parameters") or {}).items()
    }
    compact = {"schema": result.get("schema"), "scenario": result.get("scenario"),
               "parameters": parameters}  # fmt: skip
    spec = {
        "name": f"tuned-on-{name}",
        "scenarios": [{"calibration": compact}],
        "variations": {"from_calibration": compact, "draws": 6, "seed": 1},
        "aggregation": {"kind": "worst"},
        "constraints": {"u_tv_max": 0.3, "angle_margin_deg": 0.02},
        "budget": {"max_simulations": 4000, "max_wall_s": 300},
    }
    head = (
        f"# A tuning job over calibration {name}: its fitted scenario and 6 draws from the\n"
        "# fitted 95 % intervals, worst case (README: Calibrating from recorded runs).\n"
    )
    return head + dump_yaml(spec, sort_keys=False, width=100)


def _calibration(request: Request, calibration_id: str) -> Job:
    return cal.get_calibration(_store(request), calibration_id, principal=principal_of(request))


def _context(job: Job) -> dict[str, Any]:
    status = cal.calibration_status(job)
    state = JobState(job.state)
    ctx: dict[str, Any] = {
        "c": status,
        "active": state in ACTIVE,
        "created": views.fmt_time(job.created_at),
        "wall": views.fmt_duration(views.wall_s(job)),
        "result": None,
        "spec_text": dump_yaml((job.spec or {}).get("calibration"), sort_keys=False),
    }
    if state is JobState.SUCCEEDED and isinstance(job.result, dict):
        r = job.result
        ctx["result"] = {
            "parameters": parameter_rows(r),
            "fit": r.get("fit") or {},
            "holdout": r.get("holdout") or {},
            "warnings": r.get("warnings") or [],
            "statistics": r.get("statistics") or {},
            "search": r.get("search") or {},
        }
    return ctx


@router.get("/calibrations", response_class=HTMLResponse)
def calibration_list(
    request: Request,
    state: Annotated[str | None, Query(max_length=20)] = None,
    cursor: Annotated[str | None, Query(max_length=500)] = None,
    limit: Annotated[int, Query(ge=1, le=200)] = PAGE_SIZE,
) -> Response:
    """The calibrations the key may see, newest first, by state, in pages."""
    principal = principal_of(request)
    try:
        chosen = JobState(state) if state else None
    except ValueError:
        message = f"query.state: must be one of {', '.join(s.value for s in JobState)}"
        return render(request, "error.html", {"title": "Bad request", "message": message}, 422)
    try:
        with located("query"):
            items, next_cursor = cal.list_calibrations(
                _store(request), principal=principal, state=chosen, limit=limit, cursor=cursor
            )
    except InvalidInput as exc:
        return render(request, "error.html", {"title": "Bad request", "message": str(exc)}, 422)
    except NotFound as exc:
        return not_found(request, str(exc))
    params = {"state": chosen.value} if chosen else {}
    rows = [
        {"c": cal.calibration_status(j), "created": views.fmt_time(j.created_at),
         "wall": views.fmt_duration(views.wall_s(j))}
        for j in items
    ]  # fmt: skip
    nxt = f"/calibrations?{urlencode({**params, 'cursor': next_cursor})}" if next_cursor else None
    ctx = {
        "rows": rows,
        "state": chosen.value if chosen else "",
        "states": [s.value for s in JobState],
        "next_url": nxt,
        "first_url": f"/calibrations?{urlencode(params)}" if cursor else None,
    }
    return render(request, "calibrations.html", ctx)


def _render_calibration(request: Request, calibration_id: str, template: str) -> Response:
    try:
        job = _calibration(request, calibration_id)
    except NotFound:
        return not_found(request, f"calibration {calibration_id} not found")
    return render(request, template, _context(job))


@router.get("/calibrations/{calibration_id}", response_class=HTMLResponse)
def calibration_page(request: Request, calibration_id: str) -> Response:
    return _render_calibration(request, calibration_id, "calibration.html")


@router.get("/calibrations/{calibration_id}/panel", response_class=HTMLResponse)
def calibration_panel(request: Request, calibration_id: str) -> Response:
    """The page's main section alone (swapped in when its event stream says `done`)."""
    return _render_calibration(request, calibration_id, "_calibration.html")


@router.get("/calibrations/{calibration_id}/calibrated.json")
def download_result(request: Request, calibration_id: str) -> Response:
    try:
        job = _calibration(request, calibration_id)
        doc = cal.require_result(job)
    except NotFound:
        return not_found(request, f"calibration {calibration_id} not found")
    except TunerError as exc:
        return render(request, "error.html", {"title": "No result", "message": str(exc)}, 409)
    name = "".join(ch for ch in cal.calibration_status(job).name if ch.isalnum() or ch in "-_.")
    return JSONResponse(
        doc, headers={"Content-Disposition": f'attachment; filename="{name or "calibrated"}.json"'}
    )


@router.post("/calibrations/{calibration_id}/cancel", response_class=HTMLResponse)
def cancel(
    request: Request,
    calibration_id: str,
    csrf_token: Annotated[str, Form(max_length=200)] = "",
) -> Response:
    principal = principal_of(request)
    check_csrf(request, csrf_token)
    try:
        cal.cancel_calibration(_store(request), calibration_id, principal=principal)
    except NotFound:
        return not_found(request, f"calibration {calibration_id} not found")
    except TunerError as exc:
        return HTMLResponse(f"<span class='note'>{escape(str(exc))}</span>")
    return HTMLResponse("<span class='note'>cancel requested</span>")
