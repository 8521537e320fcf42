"""Server-Sent Events of one job: a `progress` event whenever the job's version changes (polled
from the store), then one `done` event when it finished; each event's data is the job's status
document and its id the job's version. Comment lines keep idle connections alive."""

from __future__ import annotations

import json
from collections.abc import AsyncIterator, Callable
from typing import Any

import anyio
from anyio import to_thread
from starlette.requests import Request

from api.services import job_status
from jobs.store import Job

KEEPALIVE_S = 15.0


RETRY_MS = 2000

# OpenAPI 3.1: for text/event-stream, `schema` describes one event
EVENT_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["event", "data"],
    "properties": {
        "event": {"type": "string", "enum": ["progress", "done"]},
        "data": {
            "type": "string",
            "contentMediaType": "application/json",
            "contentSchema": {"$ref": "#/components/schemas/JobStatus"},
        },
        "id": {"type": "string", "description": "the job's version"},
        "retry": {"type": "integer", "minimum": 0},
    },
}


def format_event(
    event: str | None, data: Any, event_id: str | None = None, retry_ms: int | None = None
) -> bytes:
    lines = []
    if event is not None:
        lines.append(f"event: {event}")
    lines += [f"data: {line}" for line in json.dumps(data, separators=(",", ":")).splitlines()]
    if event_id is not None:
        lines.append(f"id: {event_id}")
    if retry_ms is not None:
        lines.append(f"retry: {retry_ms}")
    return ("\n".join(lines) + "\n\n").encode()


def parse_last_event_id(value: str | None) -> int | None:
    if value is not None and value.strip().isdigit():
        return int(value.strip())
    return None


async def job_events(
    request: Request,
    job: Job,
    get: Callable[[str], Job],
    *,
    poll_s: float,
    max_s: float,
    last_version: int | None = None,
) -> AsyncIterator[bytes]:
    """The stream; ends after `done`, after `max_s` (clients reconnect with Last-Event-ID and
    miss nothing), or when the client went away."""
    deadline = anyio.current_time() + max_s
    last_sent = anyio.current_time()
    current = job
    retry: int | None = RETRY_MS  # sent once, with the first event
    while True:
        changed = last_version is None or current.version > last_version
        # the document only when an event carries it (not on every poll of an unchanged job)
        doc = job_status(current).model_dump(mode="json") if changed or current.finished else {}
        if changed:
            last_version = current.version
            last_sent = anyio.current_time()
            yield format_event("progress", doc, str(current.version), retry)
            retry = None
        if current.finished:
            yield format_event("done", doc, str(current.version), retry)
            return
        now = anyio.current_time()
        if now >= deadline or await request.is_disconnected():
            return
        if now - last_sent >= KEEPALIVE_S:
            last_sent = now
            yield b": keep-alive\n\n"
        await anyio.sleep(poll_s)
        current = await to_thread.run_sync(get, str(current.id))
