"""Status polls of a running job: when its version moves, the concurrent polls that all miss the
rendered-status cache share one full read of the job (single flight), instead of one each.

Real uvicorn on a loopback port, a real SQLite store wrapped to count its full reads, 100
concurrent HTTP polls after each progress write."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import httpx

from api import create_app
from jobs.connect import open_store
from tests.api.conftest import LiveServer, make_settings
from tests.api.test_sse_fanout import CountingStore

POLLS = 100
ROUNDS = 5


async def _poll_all(url: str, job_id: str) -> list[dict[str, Any]]:
    limits = httpx.Limits(max_connections=POLLS)
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=30) as client:
        answers = await asyncio.gather(*[client.get(f"/v1/jobs/{job_id}") for _ in range(POLLS)])
    assert all(r.status_code == 200 for r in answers)
    return [r.json() for r in answers]


def test_polls_of_a_new_version_share_one_read(tmp_path: Path) -> None:
    real = open_store(f"sqlite:///{tmp_path / 'jobs.db'}")
    store = CountingStore(real)
    try:
        job, _ = real.submit({"name": "polled"})
        claimed = real.claim("test", 3600.0)
        assert claimed is not None and claimed.lease_token is not None
        app = create_app(make_settings(), store=store)
        reads = []
        with LiveServer(app) as live:
            for i in range(ROUNDS):
                real.heartbeat(job.id, claimed.lease_token, 3600.0, {"simulations": 10 * (i + 1)})
                version = real.get(job.id).version
                before = store.gets
                answers = asyncio.run(_poll_all(live.url, job.id))
                reads.append(store.gets - before)
                # every poll saw this round's progress: none was served a stale render
                assert {a["progress"]["simulations"] for a in answers} == {10 * (i + 1)}, answers[0]
                assert real.get(job.id).version == version
        # one full read per new version (a poll arriving after the render is a cache hit)
        assert reads == [1] * ROUNDS, reads
    finally:
        real.close()
