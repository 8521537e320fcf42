"""What every dashboard page module shares (pages.py, calibration_pages.py,
campaign_pages.py): the templates, the request's settings, store and principal, the login
redirect, the CSRF double submit, and `render` (a template with the security headers and the
CSRF cookie). A module of its own so the page modules import it, not each other."""

from __future__ import annotations

import hmac
import secrets
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

from fastapi import Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.templating import Jinja2Templates

from api.auth import CSRF_COOKIE, Principal
from api.dashboard import views
from api.settings import Settings
from jobs.store import JobStore

HERE = Path(__file__).resolve().parent
templates = Jinja2Templates(directory=str(HERE / "templates"))
templates.env.globals.update(fmt=views.fmt, fmt_duration=views.fmt_duration)
templates.env.trim_blocks = True
templates.env.lstrip_blocks = True

PAGE_SIZE = 20
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; "
    "connect-src 'self'; form-action 'self'; frame-ancestors 'none'; base-uri 'self'"
)


# ---------------------------------------------------------------- request context


class LoginRequired(Exception):
    """Raised by `principal_of` when auth is on and the request carries no valid key."""

    def __init__(self, next_url: str, htmx: bool) -> None:
        super().__init__(next_url)
        self.next_url = next_url
        self.htmx = htmx


def _settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def _store(request: Request) -> JobStore:
    store: JobStore = request.app.state.store
    return store


def principal_of(request: Request) -> Principal | None:
    """The request's principal (None: auth off); `LoginRequired` if auth is on without a key."""
    if _settings(request).auth_enabled and not getattr(request.state, "authenticated", False):
        target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        raise LoginRequired(target, request.headers.get("hx-request") == "true")
    principal: Principal | None = getattr(request.state, "principal", None)
    return principal


def login_redirect(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, LoginRequired)
    url = "/login?" + urlencode({"next": exc.next_url})
    if exc.htmx:
        return Response(status_code=401, headers={"HX-Redirect": url})
    return RedirectResponse(url, status_code=303)


def csrf_token(request: Request) -> str:
    """The session's CSRF token (from its cookie, or a new one `render` will set)."""
    token = request.cookies.get(CSRF_COOKIE)
    if not token or len(token) > 200:
        token = getattr(request.state, "new_csrf", None) or secrets.token_urlsafe(32)
        request.state.new_csrf = token
    return token


def check_csrf(request: Request, form_token: str | None = None) -> None:
    """Double submit: the header or form field must equal the `tuner_csrf` cookie."""
    cookie = request.cookies.get(CSRF_COOKIE, "")
    given = request.headers.get("x-csrf-token") or form_token or ""
    if not (cookie and given and hmac.compare_digest(cookie.encode(), given.encode())):
        raise CsrfFailed()


class CsrfFailed(Exception):
    pass


def csrf_failed(request: Request, exc: Exception) -> Response:
    return HTMLResponse(
        "<p class='error'>403: the form's CSRF token does not match this session; reload the "
        "page and try again.</p>",
        status_code=403,
    )


def _secure(request: Request) -> bool:
    return request.url.scheme == "https"


def render(
    request: Request,
    name: str,
    context: dict[str, Any] | None = None,
    status_code: int = 200,
    headers: dict[str, str] | None = None,
) -> HTMLResponse:
    """A template as a response, with the CSRF cookie set when the session has none yet."""
    ctx = {
        "csrf": csrf_token(request),
        "auth_enabled": _settings(request).auth_enabled,
        "principal": getattr(request.state, "principal", None),
        **(context or {}),
    }
    response = templates.TemplateResponse(request, name, ctx, status_code=status_code)
    response.headers["Content-Security-Policy"] = CSP
    response.headers["X-Content-Type-Options"] = "nosniff"
    response.headers["Referrer-Policy"] = "same-origin"
    for k, v in (headers or {}).items():
        response.headers[k] = v
    new = getattr(request.state, "new_csrf", None)
    if new:
        response.set_cookie(
            CSRF_COOKIE, new, samesite="strict", secure=_secure(request), httponly=False, path="/"
        )
    return response


def not_found(request: Request, message: str) -> HTMLResponse:
    return render(request, "error.html", {"title": "Not found", "message": message}, 404)
