"""RFC 9457 problem details: the one error body of the HTTP API, and the mapping of the
project's error hierarchy (`models.errors`) to HTTP statuses.

    InvalidInput -> 422    NotFound -> 404    Conflict -> 409
    jobs.errors.QuotaExceeded -> 429 (Retry-After)
    jobs.errors.StoreUnavailable -> 503 (Retry-After)    any other error -> 500

Field names in `errors[].field` are dotted paths prefixed with the request part they sit in
(`body.scenarios.0.load.1.force_n`, `query.limit`, `header.idempotency-key`), the same for
FastAPI's own request validation and for the tuner's `InvalidInput`; body errors also carry an
RFC 6901 JSON `pointer` into the request body (`/scenarios/0/load/1/force_n`).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from jobs.errors import QuotaExceeded, StoreUnavailable
from models.errors import Conflict, InvalidInput, NotFound, TunerError

log = logging.getLogger("api")

PROBLEM_MEDIA_TYPE = "application/problem+json"
_TYPE_PREFIX = "tag:barrel-tuner,2024:problem:"


def problem_type(slug: str) -> str:
    return _TYPE_PREFIX + slug


class FieldError(BaseModel):
    field: str = Field(description="dotted path of the offending field, e.g. body.scenarios.0")
    message: str
    pointer: str | None = Field(
        default=None, description="RFC 6901 JSON pointer into the request body (body errors)"
    )


class Problem(BaseModel):
    """RFC 9457 problem details."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None
    errors: list[FieldError] = Field(default_factory=list)


class ProblemResponse(JSONResponse):
    media_type = PROBLEM_MEDIA_TYPE


class ApiProblem(Exception):
    """An HTTP-level problem raised by the API itself (401, 413, 503, ...)."""

    def __init__(
        self,
        status: int,
        detail: str,
        *,
        slug: str | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.slug = slug
        self.headers = headers or {}


def problem_response(
    status: int,
    detail: str | None = None,
    *,
    slug: str | None = None,
    errors: Sequence[FieldError] = (),
    instance: str | None = None,
    headers: dict[str, str] | None = None,
) -> ProblemResponse:
    body = Problem(
        type=problem_type(slug) if slug else "about:blank",
        title=_title(status),
        status=status,
        detail=detail,
        instance=instance,
        errors=list(errors),
    )
    return ProblemResponse(body.model_dump(mode="json"), status_code=status, headers=headers)


_TITLES = {413: "Content Too Large", 422: "Unprocessable Content"}  # RFC 9110 names


def _title(status: int) -> str:
    if status in _TITLES:
        return _TITLES[status]
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def _pointer(field: str) -> str | None:
    parts = field.split(".")
    if not parts or parts[0] != "body":
        return None
    rest = [p.replace("~", "~0").replace("/", "~1") for p in parts[1:]]
    return "/" + "/".join(rest) if rest else ""


def field_error(field: str, message: str) -> FieldError:
    return FieldError(field=field, message=message, pointer=_pointer(field))


class PointedInput(InvalidInput):
    """An `InvalidInput` whose JSON pointer is known exactly (document keys with dots in them,
    such as a calibration's run names and parameter paths, defeat `_pointer`'s guess)."""

    def __init__(self, field: str, message: str, pointer: str | None) -> None:
        super().__init__(field, message)
        self.pointer = pointer

    def __reduce__(self) -> tuple[type, tuple[str, str, str | None]]:  # type: ignore[override]
        return (type(self), (self.field, self.message, self.pointer))


@contextmanager
def located(prefix: str) -> Iterator[None]:
    """Re-raise `InvalidInput` from the block with its field prefixed (e.g. ``body``), so every
    field name the API reports says which part of the request it is in."""
    try:
        yield
    except InvalidInput as exc:
        field = f"{prefix}.{exc.field}" if exc.field else prefix
        raise InvalidInput(field, exc.message) from exc


def _loc_to_field(loc: Sequence[Any]) -> str:
    return ".".join(str(p) for p in loc) or "request"


async def _invalid_input(request: Request, exc: Exception) -> ProblemResponse:
    assert isinstance(exc, InvalidInput)
    field = exc.field or "request"
    error = field_error(field, exc.message)
    if isinstance(exc, PointedInput):
        error = FieldError(field=field, message=exc.message, pointer=exc.pointer)
    log.debug("422 on %s %s: %s", request.method, request.url.path, exc)
    return problem_response(
        422,
        str(exc),
        slug="invalid-input",
        errors=[error],
        instance=request.url.path,
    )


async def _not_found(request: Request, exc: Exception) -> ProblemResponse:
    return problem_response(404, str(exc), slug="not-found", instance=request.url.path)


async def _conflict(request: Request, exc: Exception) -> ProblemResponse:
    return problem_response(409, str(exc), slug="conflict", instance=request.url.path)


async def _tuner_error(request: Request, exc: Exception) -> ProblemResponse:
    log.error("unhandled %s on %s: %s", type(exc).__name__, request.url.path, exc)
    return problem_response(
        500, f"{type(exc).__name__}: {exc}", slug="internal", instance=request.url.path
    )


async def _unavailable(request: Request, exc: Exception) -> ProblemResponse:
    log.warning("store unavailable on %s: %s", request.url.path, exc)
    return problem_response(
        503,
        f"job store unavailable: {exc}",
        slug="unavailable",
        instance=request.url.path,
        headers={"Retry-After": "5"},
    )


QUOTA_RETRY_AFTER_S = 30


async def _quota(request: Request, exc: Exception) -> ProblemResponse:
    return problem_response(
        429,
        str(exc),
        slug="quota-exceeded",
        instance=request.url.path,
        headers={"Retry-After": str(QUOTA_RETRY_AFTER_S)},
    )


async def _api_problem(request: Request, exc: Exception) -> ProblemResponse:
    assert isinstance(exc, ApiProblem)
    return problem_response(
        exc.status, exc.detail, slug=exc.slug, headers=exc.headers, instance=request.url.path
    )


async def _request_validation(request: Request, exc: Exception) -> ProblemResponse:
    assert isinstance(exc, RequestValidationError)
    errors = []
    for err in exc.errors():
        loc = list(err.get("loc", ()))
        if loc and loc[0] == "body" and err.get("type") == "json_invalid":
            loc = ["body"]  # the position of a JSON syntax error is not a field
            msg = f"invalid JSON: {err.get('ctx', {}).get('error', err.get('msg'))}"
        else:
            msg = str(err.get("msg", "invalid"))
        if loc and loc[0] == "header" and len(loc) > 1:
            loc[1] = str(loc[1]).replace("_", "-").lower()
        errors.append(field_error(_loc_to_field(loc), msg))
    detail = "; ".join(f"{e.field}: {e.message}" for e in errors) or "invalid request"
    return problem_response(
        422, detail, slug="invalid-input", errors=errors, instance=request.url.path
    )


_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


def allowed_methods(request: Request) -> list[str]:
    """Every method some route fully matches at the request's path (a 405's `Allow`)."""
    from starlette.routing import Match

    allowed = []
    for method in _METHODS:
        scope = {**request.scope, "method": method}
        if any(route.matches(scope)[0] is Match.FULL for route in request.app.router.routes):
            allowed.append(method)
    return allowed


async def _http_exception(request: Request, exc: Exception) -> ProblemResponse:
    assert isinstance(exc, StarletteHTTPException)
    slug = "content-too-large" if exc.status_code == 413 else None
    headers = dict(exc.headers or {})
    if exc.status_code == 405:
        slug = "method-not-allowed"
        headers["Allow"] = ", ".join(allowed_methods(request))
    detail = exc.detail if isinstance(exc.detail, str) else _title(exc.status_code)
    if exc.status_code == 400 and detail == "There was an error parsing the body":
        slug, detail = "malformed-body", "the request body could not be read (not UTF-8 JSON?)"
    return problem_response(
        exc.status_code, detail, slug=slug, headers=headers, instance=request.url.path
    )


async def _unhandled(request: Request, exc: Exception) -> ProblemResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return problem_response(
        500, "internal server error", slug="internal", instance=request.url.path
    )


def install_handlers(app: FastAPI) -> None:
    app.add_exception_handler(InvalidInput, _invalid_input)
    app.add_exception_handler(NotFound, _not_found)
    app.add_exception_handler(Conflict, _conflict)
    app.add_exception_handler(StoreUnavailable, _unavailable)
    app.add_exception_handler(QuotaExceeded, _quota)
    app.add_exception_handler(TunerError, _tuner_error)
    app.add_exception_handler(ApiProblem, _api_problem)
    app.add_exception_handler(RequestValidationError, _request_validation)
    app.add_exception_handler(StarletteHTTPException, _http_exception)
    app.add_exception_handler(Exception, _unhandled)


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses=` entries for problem+json errors (the media type is fixed up in
    `api.openapi`)."""
    return {s: {"model": Problem, "description": _title(s)} for s in statuses}
