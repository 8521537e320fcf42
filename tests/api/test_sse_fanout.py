"""Server-Sent Events fan-out: all subscribers of one job share one store poll.

Real uvicorn on a loopback port, a real SQLite store wrapped to count its reads, 200 concurrent
HTTP streams of one running job."""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path
from typing import Any

import httpx

from api import create_app
from jobs.connect import open_store
from jobs.store import Job, JobStore
from tests.api.conftest import LiveServer, gainset_doc, make_settings

POLL_S = 0.05
SUBSCRIBERS = 200


class CountingStore:
    """The real store, with its `get` calls counted (the SSE poller's only read)."""

    def __init__(self, store: JobStore) -> None:
        self._store = store
        self._lock = threading.Lock()
        self.gets = 0

    def get(self, job_id: str) -> Job:
        with self._lock:
            self.gets += 1
        return self._store.get(job_id)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._store, name)


async def _subscribe(client: httpx.AsyncClient, job_id: str, first: asyncio.Queue[int],
                     done_at: list[float]) -> None:  # fmt: skip
    got_first = False
    async with client.stream("GET", f"/v1/jobs/{job_id}/events") as r:
        assert r.status_code == 200
        async for line in r.aiter_lines():
            if line.startswith("event: ") and not got_first:
                got_first = True
                first.put_nowait(1)
            if line == "event: done":
                done_at.append(time.monotonic())
                return


async def _reads_per_s(store: CountingStore, seconds: float) -> float:
    before = store.gets
    await asyncio.sleep(seconds)
    return (store.gets - before) / seconds


async def _scenario(url: str, store: CountingStore, raw: JobStore, job: Job) -> dict[str, Any]:
    limits = httpx.Limits(max_connections=SUBSCRIBERS + 10, max_keepalive_connections=0)
    out: dict[str, Any] = {}
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=60) as client:
        first: asyncio.Queue[int] = asyncio.Queue()
        done_at: list[float] = []
        # one subscriber: the poller's read rate
        one = asyncio.create_task(_subscribe(client, job.id, first, done_at))
        await asyncio.wait_for(first.get(), 30)
        out["reads_1"] = await _reads_per_s(store, 1.0)
        # 199 more
        tasks = [one] + [
            asyncio.create_task(_subscribe(client, job.id, first, done_at))
            for _ in range(SUBSCRIBERS - 1)
        ]
        for _ in range(SUBSCRIBERS - 1):
            await asyncio.wait_for(first.get(), 60)
        out["reads_200"] = await _reads_per_s(store, 1.0)
        # the job finishes: every stream gets `done`
        claimed = raw.get(job.id)
        assert claimed.lease_token is not None
        finished_at = time.monotonic()
        assert await asyncio.to_thread(raw.complete, job.id, claimed.lease_token, gainset_doc())
        await asyncio.wait_for(asyncio.gather(*tasks), 30)
        out["done"] = len(done_at)
        out["last_done_after_s"] = max(done_at) - finished_at
    return out


def test_200_subscribers_share_one_store_poll(tmp_path: Path) -> None:
    raw = open_store(f"sqlite:///{tmp_path / 'jobs.db'}")
    try:
        job, _ = raw.submit({"fan-out": True})
        assert raw.claim("test-worker", 600.0) is not None
        store = CountingStore(raw)
        app = create_app(make_settings(sse_poll_s=POLL_S, sse_max_s=120), store=store)  # type: ignore[arg-type]
        with LiveServer(app) as server:
            out = asyncio.run(_scenario(server.url, store, raw, job))
    finally:
        raw.close()
    assert out["done"] == SUBSCRIBERS, out
    assert out["last_done_after_s"] <= 2.0, out
    # one poll per interval whatever the subscriber count (1 / POLL_S = 20 reads/s at most)
    assert out["reads_1"] <= 1.0 / POLL_S + 1, out
    assert out["reads_200"] <= 1.0 / POLL_S + 1, out
    assert out["reads_200"] <= 1.5 * out["reads_1"] + 2, out
    assert out["reads_1"] >= 1.0, out  # the poller does poll
