"""A small synchronous HTTP client of the API (httpx), used by the CLI commands and the tests."""

from __future__ import annotations

import json
import os
import posixpath
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx

DEFAULT_URL = "http://127.0.0.1:8000"


def default_url() -> str:
    return os.environ.get("TUNER_URL", DEFAULT_URL)


class ClientError(Exception):
    """The request was refused (4xx) or could not be made from our side: exit code 2."""


class ServerError(Exception):
    """The server failed (5xx), or could not be reached: exit code 1."""


def describe_problem(response: httpx.Response) -> str:
    """One line from a problem+json (or any) error response."""
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and ("title" in body or "detail" in body):
        title = body.get("title") or response.reason_phrase
        detail = body.get("detail") or ""
        text = f"{response.status_code} {title}" + (f": {detail}" if detail else "")
    else:
        text = f"{response.status_code} {response.reason_phrase}"
    return " ".join(text.split())


@dataclass(frozen=True)
class Event:
    event: str
    data: Any
    id: str | None = None


def parse_sse(lines: Iterator[str]) -> Iterator[Event]:
    """Events of a text/event-stream (data lines joined; JSON data decoded)."""
    event: str = "message"
    data: list[str] = []
    last_id: str | None = None
    for raw in lines:
        line = raw.rstrip("\r")
        if not line:
            if data:
                text = "\n".join(data)
                try:
                    payload: Any = json.loads(text)
                except ValueError:
                    payload = text
                yield Event(event, payload, last_id)
            event, data = "message", []
            continue
        if line.startswith(":"):
            continue
        name, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if name == "event":
            event = value
        elif name == "data":
            data.append(value)
        elif name == "id":
            last_id = value


class ApiClient:
    def __init__(self, url: str | None = None, api_key: str | None = None, timeout: float = 30.0):
        self.url = (url or default_url()).rstrip("/")
        key = api_key if api_key is not None else os.environ.get("TUNER_API_KEY")
        headers = {"X-API-Key": key} if key else {}
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> ApiClient:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.HTTPError as exc:
            raise ServerError(f"cannot reach {self.url}: {exc}") from exc
        self._check(response)
        return response

    @staticmethod
    def _check(response: httpx.Response) -> None:
        if 400 <= response.status_code < 500:
            raise ClientError(describe_problem(response))
        if response.status_code >= 500:
            raise ServerError(describe_problem(response))

    def submit_calibration(
        self,
        spec: dict[str, Any],
        runs: dict[str, str],
        idempotency_key: str | None = None,
    ) -> dict[str, Any]:
        """POST /v1/calibrations as multipart: the spec (JSON) and one part per run, named
        after it (`runs`: CSV text by the run's name in the spec)."""
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        files: list[tuple[str, tuple[str | None, bytes, str]]] = [
            ("spec", ("spec.json", json.dumps(spec).encode(), "application/json"))
        ]
        for name, text in runs.items():
            files.append((name, (posixpath.basename(name) or name, text.encode(), "text/csv")))
        body: dict[str, Any] = self._request(
            "POST", "/v1/calibrations", files=files, headers=headers
        ).json()
        return body

    def get_json(self, path: str) -> Any:
        """GET `path` (a link the API gave); its JSON body."""
        return self._request("GET", path).json()

    def get_text(self, path: str) -> str:
        return self._request("GET", path).text

    def post_json(self, path: str, **kwargs: Any) -> Any:
        """POST to `path` (``json=``, ``files=``, ``headers=`` as httpx takes them); the JSON answer."""
        return self._request("POST", path, **kwargs).json()

    def _either(self, job_id: str, suffix: str = "") -> httpx.Response:
        """GET a tuning job's resource, else (404) the calibration's of that id."""
        try:
            response = self._http.get(f"/v1/jobs/{job_id}{suffix}")
            if response.status_code == 404:
                response = self._http.get(f"/v1/calibrations/{job_id}{suffix}")
        except httpx.HTTPError as exc:
            raise ServerError(f"cannot reach {self.url}: {exc}") from exc
        self._check(response)
        return response

    def submit(self, spec: dict[str, Any], idempotency_key: str | None = None) -> dict[str, Any]:
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        body: dict[str, Any] = self._request("POST", "/v1/jobs", json=spec, headers=headers).json()
        return body

    def status(self, job_id: str) -> dict[str, Any]:
        """The status of a tuning job, or of a calibration of that id."""
        body: dict[str, Any] = self._either(job_id).json()
        return body

    def result(self, job_id: str) -> dict[str, Any]:
        """A tuning job's gain set, or a calibration's calibration/v1 document."""
        body: dict[str, Any] = self._either(job_id, "/result").json()
        return body

    def cancel(self, job_id: str) -> dict[str, Any]:
        body: dict[str, Any] = self._request("POST", f"/v1/jobs/{job_id}/cancel").json()
        return body

    def wait_healthy(self, timeout: float = 60.0, alive: Any = None) -> None:
        """Poll /healthz until it answers; `alive()` False aborts early (the server died)."""
        deadline = time.monotonic() + timeout
        while True:
            if alive is not None and not alive():
                raise ServerError("the server exited before it became healthy")
            try:
                if self._http.get("/healthz", timeout=2.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise ServerError(f"{self.url} did not become healthy within {timeout:.0f} s")
            time.sleep(0.1)

    def events(
        self, job_id: str, reconnects: int = 5, collection: str = "jobs"
    ) -> Iterator[Event]:
        """Follow /v1/jobs/{id}/events (`collection` "calibrations": /v1/calibrations/...)
        until the `done` event (reconnecting with Last-Event-ID if the stream breaks)."""
        return self.events_at(f"/v1/{collection}/{job_id}/events", reconnects)

    def events_at(self, path: str, reconnects: int = 5) -> Iterator[Event]:
        """Follow the event stream at `path` (a job's, a calibration's, a round's `events` link)
        until its `done` event, reconnecting with Last-Event-ID if the stream breaks."""
        last_id: str | None = None
        failures = 0
        while True:
            headers = {"Accept": "text/event-stream"}
            if last_id is not None:
                headers["Last-Event-ID"] = last_id
            try:
                with self._http.stream(
                    "GET",
                    path,
                    headers=headers,
                    timeout=httpx.Timeout(30.0, read=60.0),
                ) as response:
                    if response.status_code >= 400:
                        response.read()
                        self._check(response)
                    for event in parse_sse(response.iter_lines()):
                        failures = 0
                        if event.id is not None:
                            last_id = event.id
                        yield event
                        if event.event == "done":
                            return
            except httpx.HTTPError as exc:
                failures += 1
                if failures > reconnects:
                    raise ServerError(f"event stream {path} broke: {exc}") from exc
                time.sleep(min(5.0, 0.5 * failures))
                continue
            # the server closed the stream without `done`: reconnect
            failures += 1
            if failures > reconnects:
                raise ServerError(f"event stream {path} ended without a done event")
            time.sleep(min(5.0, 0.5 * failures))
