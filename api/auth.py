"""Tenants: who a request is (`Principal`), from which key, and the middleware that says so.

Keys come from three settings (see `api.settings`):

- `TUNER_API_KEYS`: comma-separated ``name:key`` entries (a bare ``key`` is the tenant
  ``key-<first 8 hex digits of its sha256>``);
- `TUNER_API_KEYS_FILE`: a file of ``name sha256hex`` lines (``#`` comments; an optional third
  word ``admin``), so keys need not be stored in clear;
- `TUNER_ADMIN_KEYS`: ``name:key`` entries of operators, who see every tenant's jobs.

A request's key is looked up by its SHA-256 digest, compared in constant time against every
entry (no early exit). A credential is the `X-API-Key` header, `Authorization: Bearer <key>`, or
the ``tuner_session`` cookie (set by the dashboard's login form; its value is the key).

`AuthMiddleware` puts the result into the ASGI scope's state: ``request.state.principal`` (the
`Principal`, or None when auth is off: no keys configured, everything visible) and
``request.state.authenticated`` (True for a valid credential, and when auth is off). On the API
paths (`/v1/...`, `/openapi.json`, `/docs`, `/redoc`, `/metrics`) a missing or invalid credential
is a 401 problem; other paths (the dashboard's pages) are never refused here: the dashboard
redirects to its login page itself. A request authenticated by the cookie alone with an unsafe
method on an API path must also carry `X-CSRF-Token` equal to the ``tuner_csrf`` cookie (double
submit), else 403.
"""

from __future__ import annotations

import hashlib
import hmac
import re
from collections.abc import Iterable
from dataclasses import dataclass
from http.cookies import SimpleCookie
from pathlib import Path

from starlette.datastructures import Headers
from starlette.types import ASGIApp, Receive, Scope, Send

from api.problems import problem_response
from models.errors import InvalidInput

SESSION_COOKIE = "tuner_session"
CSRF_COOKIE = "tuner_csrf"
CSRF_HEADER = "x-csrf-token"
AUTH_EXEMPT_PATHS = frozenset({"/healthz", "/readyz"})
API_PATHS = frozenset({"/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc", "/metrics"})
UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._@-]{0,99}$")
_HEX64 = re.compile(r"^[0-9a-fA-F]{64}$")


@dataclass(frozen=True)
class Principal:
    """The tenant a request acts for; `admin` sees every tenant's jobs."""

    name: str
    admin: bool


@dataclass(frozen=True)
class KeyEntry:
    """One accepted key: its SHA-256 digest (32 bytes), the tenant name, whether an admin."""

    digest: bytes
    name: str
    admin: bool


def digest(key: str) -> bytes:
    return hashlib.sha256(key.encode()).digest()


def _check_name(name: str, field: str) -> str:
    if not _NAME.match(name):
        raise InvalidInput(
            field, f"tenant name {name!r} must be 1-100 of A-Z a-z 0-9 . _ @ - (first alnum)"
        )
    return name


def parse_key_entries(entries: Iterable[str], *, admin: bool, field: str) -> list[KeyEntry]:
    """``name:key`` (or bare ``key``) entries of `TUNER_API_KEYS` / `TUNER_ADMIN_KEYS`."""
    out = []
    for i, raw in enumerate(entries):
        entry = raw.strip()
        if not entry:
            continue
        name, sep, key = entry.partition(":")
        if not sep:
            key = entry
            name = "key-" + hashlib.sha256(key.encode()).hexdigest()[:8]
        name, key = name.strip(), key.strip()
        if not key:
            raise InvalidInput(f"{field}.{i}", "empty key")
        out.append(KeyEntry(digest(key), _check_name(name, f"{field}.{i}"), admin))
    return out


def parse_keys_file(path: Path, *, field: str = "TUNER_API_KEYS_FILE") -> list[KeyEntry]:
    """``name sha256hex [admin]`` lines; blank lines and ``#`` comments are skipped."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise InvalidInput(field, f"cannot read {path}: {exc.strerror or exc}") from None
    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        where = f"{field} line {n}"
        if len(words) not in (2, 3) or (len(words) == 3 and words[2] != "admin"):
            raise InvalidInput(where, "expected 'name sha256hex' (optionally followed by 'admin')")
        name, hexdigest = words[0], words[1]
        if not _HEX64.match(hexdigest):
            raise InvalidInput(where, "the key's sha256 must be 64 hex digits")
        out.append(KeyEntry(bytes.fromhex(hexdigest), _check_name(name, where), len(words) == 3))
    return out


class Keyring:
    """The accepted keys; `authenticate` is constant-time in the key and over the entries."""

    def __init__(self, entries: Iterable[KeyEntry]) -> None:
        self.entries = tuple(entries)
        seen: dict[bytes, KeyEntry] = {}
        for e in self.entries:
            other = seen.setdefault(e.digest, e)
            if (other.name, other.admin) != (e.name, e.admin):
                raise InvalidInput(
                    "TUNER_API_KEYS", f"one key is given to both {other.name!r} and {e.name!r}"
                )

    def __bool__(self) -> bool:
        return bool(self.entries)

    def authenticate(self, key: str | None) -> Principal | None:
        if key is None:
            return None
        given = digest(key)
        found: KeyEntry | None = None
        for e in self.entries:  # every entry, no early exit
            if hmac.compare_digest(given, e.digest):
                found = e
        return None if found is None else Principal(found.name, found.admin)


def header_key(headers: Headers) -> str | None:
    """The key of `X-API-Key` or `Authorization: Bearer`, if either is sent."""
    key = headers.get("x-api-key")
    if key:
        return key
    scheme, _, token = headers.get("authorization", "").partition(" ")
    if scheme.lower() == "bearer" and token.strip():
        return token.strip()
    return None


def cookies(headers: Headers) -> dict[str, str]:
    jar: SimpleCookie = SimpleCookie()
    for raw in headers.getlist("cookie"):
        try:
            jar.load(raw)
        except Exception:  # a malformed Cookie header is no credential
            continue
    return {k: m.value for k, m in jar.items()}


def is_api_path(path: str) -> bool:
    return path == "/v1" or path.startswith("/v1/") or path in API_PATHS


class AuthMiddleware:
    """Sets ``state.principal`` / ``state.authenticated``; 401 / 403 problems on API paths."""

    def __init__(self, app: ASGIApp, keyring: Keyring) -> None:
        self.app = app
        self.keyring = keyring

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        state = scope.setdefault("state", {})
        path = scope["path"]
        if not self.keyring:
            state["principal"], state["authenticated"] = None, True
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        key = header_key(headers)
        jar: dict[str, str] = {}
        by_cookie = False
        if key is None:
            jar = cookies(headers)
            key = jar.get(SESSION_COOKIE) or None
            by_cookie = key is not None
        principal = self.keyring.authenticate(key)
        state["principal"], state["authenticated"] = principal, principal is not None
        if path in AUTH_EXEMPT_PATHS or not is_api_path(path):
            await self.app(scope, receive, send)
            return
        if principal is None:
            detail = "missing API key" if key is None else "invalid API key"
            response = problem_response(
                401,
                f"{detail}: send it in the X-API-Key header or as Authorization: Bearer <key>",
                slug="unauthorized",
                instance=path,
                headers={"WWW-Authenticate": 'Bearer realm="tuner"'},
            )
            await response(scope, receive, send)
            return
        if by_cookie and scope.get("method", "GET") in UNSAFE_METHODS:
            token = headers.get(CSRF_HEADER, "")
            expected = jar.get(CSRF_COOKIE, "")
            if not (token and expected and hmac.compare_digest(token.encode(), expected.encode())):
                response = problem_response(
                    403,
                    f"a request authenticated by the {SESSION_COOKIE} cookie must send the "
                    f"X-CSRF-Token header equal to the {CSRF_COOKIE} cookie",
                    slug="csrf",
                    instance=path,
                )
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)
