"""Server-Sent Events of one job: a `progress` event whenever the job's version changes (polled
from the store), then one `done` event when it finished; each event's data is the job's status
document and its id the job's version. Comment lines keep idle connections alive.

All streams of one job share one poller (`JobFeed`): the store is read once per
`TUNER_SSE_POLL_S` per watched job, whatever the number of subscribers."""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

import anyio
from anyio import to_thread
from starlette.requests import Request
from starlette.responses import StreamingResponse

from api.services import job_status
from jobs.store import Job

log = logging.getLogger("api.sse")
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


class _Watch:
    """The shared state of one watched job: its latest snapshot and a wake-up for waiters."""

    def __init__(self, job: Job) -> None:
        self.job = job
        self.subscribers = 0
        self.changed = anyio.Event()
        self.task: asyncio.Task[None] | None = None


class JobFeed:
    """One store poll per watched job per `poll_s`, shared by all of its subscribers (fan-out in
    the process): N watchers of a job cost one read per interval, not N."""

    def __init__(self, get: Callable[[str], Job], poll_s: float) -> None:
        self._get = get
        self.poll_s = poll_s
        self._watches: dict[str, _Watch] = {}

    def watching(self, job_id: str) -> int:
        """How many subscribers the job has now."""
        watch = self._watches.get(job_id)
        return 0 if watch is None else watch.subscribers

    @asynccontextmanager
    async def subscribe(self, job: Job) -> AsyncIterator[_Watch]:
        watch = self._watches.get(job.id)
        if watch is None:
            watch = self._watches[job.id] = _Watch(job)
        elif job.version > watch.job.version:
            self._publish(watch, job)
        watch.subscribers += 1
        if watch.task is None and not watch.job.finished:
            watch.task = asyncio.get_running_loop().create_task(self._poll(watch))
        try:
            yield watch
        finally:
            watch.subscribers -= 1
            if watch.subscribers == 0:
                self._watches.pop(job.id, None)
                if watch.task is not None:
                    watch.task.cancel()

    @staticmethod
    def _publish(watch: _Watch, job: Job) -> None:
        watch.job = job
        changed, watch.changed = watch.changed, anyio.Event()
        changed.set()

    async def _poll(self, watch: _Watch) -> None:
        while watch.subscribers and not watch.job.finished:
            await anyio.sleep(self.poll_s)
            try:
                job = await to_thread.run_sync(self._get, watch.job.id)
            except Exception as exc:  # a store hiccup: keep the streams, try again
                log.warning("event feed of job %s: %s", watch.job.id, exc)
                continue
            if job.version != watch.job.version or job.finished:
                self._publish(watch, job)


def _job_document(job: Job) -> dict[str, Any]:
    return job_status(job).model_dump(mode="json")


def event_schema(status_model: str) -> dict[str, Any]:
    """`EVENT_SCHEMA` with the events' documents of `status_model` (a components schema)."""
    data = {**EVENT_SCHEMA["properties"]["data"], "contentSchema": {"$ref": f"#/components/schemas/{status_model}"}}
    return {**EVENT_SCHEMA, "properties": {**EVENT_SCHEMA["properties"], "data": data}}


async def job_events(
    request: Request,
    job: Job,
    feed: JobFeed,
    *,
    max_s: float,
    last_version: int | None = None,
    render: Callable[[Job], dict[str, Any]] | None = None,
) -> AsyncIterator[bytes]:
    """The stream; ends after `done`, after `max_s` (clients reconnect with Last-Event-ID and
    miss nothing), or when the client went away. Job snapshots come from `feed`; `render`
    makes an event's document (default: the tuning job's `JobStatus`)."""
    if render is None:
        render = _job_document
    deadline = anyio.current_time() + max_s
    last_sent = anyio.current_time()
    retry: int | None = RETRY_MS  # sent once, with the first event
    async with feed.subscribe(job) as watch:
        current = watch.job
        while True:
            changed = last_version is None or current.version > last_version
            # the document only when an event carries it
            doc = render(current) if changed or current.finished else {}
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
            waiter = watch.changed
            wait_s = min(deadline - now, KEEPALIVE_S - (now - last_sent), max(feed.poll_s, 0.5))
            with anyio.move_on_after(max(wait_s, 0.0)):
                await waiter.wait()
            current = watch.job


def events_response(
    request: Request,
    job: Job,
    *,
    max_s: float,
    last_event_id: str | None,
    render: Callable[[Job], dict[str, Any]] | None = None,
) -> StreamingResponse:
    """`job_events` of `job` from the app's feed as a `text/event-stream` response (neither
    cached nor buffered by proxies); `last_event_id` is the client's `Last-Event-ID` header."""
    stream = job_events(
        request, job, request.app.state.job_feed, max_s=max_s,
        last_version=parse_last_event_id(last_event_id), render=render,
    )
    return StreamingResponse(
        stream, media_type="text/event-stream", headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
    )


def events_openapi(schema: dict[str, Any]) -> dict[int | str, dict[str, Any]]:
    """The OpenAPI 200 response of an events route whose events follow `schema`."""
    return {
        200: {
            "content": {"text/event-stream": {"schema": schema}},
            "description": "text/event-stream of `progress` and `done` events",
        }
    }
