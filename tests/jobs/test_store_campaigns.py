"""The `CampaignStore` contract (migration 0004), over every backend like the store contract:
campaigns with idempotency keys, owners and pages; runs stored all or none, never replaced;
rounds as ``campaign-round`` jobs of the one queue, one at a time per campaign, a failed round
started again under its number, quota and idempotency as jobs."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from jobs.connect import open_store
from jobs.errors import (
    CampaignNotFound,
    IdempotencyConflict,
    NoSuchPage,
    QuotaExceeded,
    RoundConflict,
    RoundNotFound,
    RunConflict,
    RunNotFound,
)
from jobs.sqlstore import SqlJobStore
from jobs.store import (
    CAMPAIGN_ROUND_KIND,
    CampaignJobStore,
    CampaignStore,
    JobState,
    Round,
)
from models.errors import InvalidInput
from tests.jobs.conftest import FakeClock, backend_url

ALL_BACKENDS = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres), "memory"]
RUN = ("t_s,command_m3_per_s,angle_deg\n0,0,0\n", "a" * 64, 1)
OTHER = ("t_s,command_m3_per_s,angle_deg\n0,0,1\n", "b" * 64, 1)


@pytest.fixture(params=ALL_BACKENDS)
def store(request: pytest.FixtureRequest, tmp_path: Path, clock: FakeClock) -> Iterator[SqlJobStore]:
    s = open_store(backend_url(request.param, request, tmp_path), clock=clock)
    assert isinstance(s, SqlJobStore)
    yield s
    s.close()


def build(runs: dict[str, str], earlier: list[Round]) -> tuple[dict[str, Any], dict[str, Any]]:
    if not runs:
        raise InvalidInput("runs", "no runs")
    return {"runs": sorted(runs)}, {"runs": runs, "rounds": [r.n for r in earlier]}


def finish(store: SqlJobStore, outcome: str = "complete") -> None:
    job = store.claim("w", 30)
    assert job is not None and job.kind == CAMPAIGN_ROUND_KIND and job.lease_token
    if outcome == "complete":
        assert store.complete(job.id, job.lease_token, {"record": {"round": job.spec["round"]}})
    else:
        assert store.fail(job.id, job.lease_token, "boom")


def test_is_a_campaign_store(store: SqlJobStore) -> None:
    assert isinstance(store, CampaignStore) and isinstance(store, CampaignJobStore)


def test_campaigns_idempotency_owners_and_pages(store: SqlJobStore) -> None:
    a, created = store.create_campaign({"base": "rig-30m"}, owner="alice", idempotency_key="k1")
    assert created and a.version == 1 and (a.runs, a.rounds) == (0, 0) and a.spec == {"base": "rig-30m"}
    again, created = store.create_campaign({"base": "rig-30m"}, owner="alice", idempotency_key="k1")
    assert not created and again.id == a.id
    with pytest.raises(IdempotencyConflict):
        store.create_campaign({"base": "paper-30m"}, owner="alice", idempotency_key="k1")
    ids = [store.create_campaign({"n": i}, owner="bob")[0].id for i in range(3)]
    page, cursor = store.list_campaigns(limit=2)
    rest, end = store.list_campaigns(limit=2, cursor=cursor)
    assert [c.id for c in page + rest] == [*ids[::-1], a.id] and end is None
    assert [c.id for c in store.list_campaigns(owner="alice")[0]] == [a.id]
    assert store.get_campaign(a.id) == a
    with pytest.raises(CampaignNotFound):
        store.get_campaign("nope")
    with pytest.raises(NoSuchPage):
        store.list_campaigns(cursor="j1.999999")
    with pytest.raises(InvalidInput, match="spec"):
        store.create_campaign({"x": float("nan")})


def test_runs_are_stored_all_or_none_and_never_replaced(store: SqlJobStore) -> None:
    c, _ = store.create_campaign({"base": "rig-30m"})
    out = store.add_runs(c.id, {"a.csv": RUN, "b.csv": OTHER})
    assert [(r.name, r.rows, created) for r, created in out] == [("a.csv", 1, True), ("b.csv", 1, True)]
    assert store.get_campaign(c.id).version == 2
    kept = store.add_runs(c.id, {"a.csv": RUN})
    assert [created for _, created in kept] == [False] and store.get_campaign(c.id).version == 2
    with pytest.raises(RunConflict):
        store.add_runs(c.id, {"c.csv": RUN, "a.csv": OTHER})  # c.csv is not stored either
    assert [r.name for r in store.list_runs(c.id)] == ["a.csv", "b.csv"]
    run, text = store.run_text(c.id, "a.csv")
    assert text == RUN[0] and run.sha256 == RUN[1] and run.uploaded_at.tzinfo is not None
    with pytest.raises(RunNotFound):
        store.run_text(c.id, "c.csv")
    with pytest.raises(CampaignNotFound):
        store.add_runs("nope", {"a.csv": RUN})
    assert store.get_campaign(c.id).runs == 2


def test_rounds_one_at_a_time_retried_under_their_number(store: SqlJobStore) -> None:
    c, _ = store.create_campaign({"base": "rig-30m"}, owner="alice")
    with pytest.raises(InvalidInput, match="no runs"):
        store.start_round(c.id, build)
    assert store.list_rounds(c.id) == [] and store.counts()["queued"] == 0
    store.add_runs(c.id, {"a.csv": RUN})
    r0, created = store.start_round(c.id, build, owner="alice")
    assert created and r0.n == 0 and r0.job.kind == CAMPAIGN_ROUND_KIND and r0.job.owner == "alice"
    assert r0.job.spec == {"runs": ["a.csv"], "campaign_id": c.id, "round": 0}
    assert store.inputs(r0.job.id) == {"runs": {"a.csv": RUN[0]}, "rounds": []}
    with pytest.raises(RoundConflict):
        store.start_round(c.id, build)
    finish(store, "fail")
    retry, _ = store.start_round(c.id, build)
    assert retry.n == 0 and retry.job.id != r0.job.id  # a failed round is started again
    assert [r.job.id for r in store.list_rounds(c.id)] == [retry.job.id]
    finish(store)
    store.add_runs(c.id, {"b.csv": OTHER})
    r1, _ = store.start_round(c.id, build)
    assert r1.n == 1 and store.inputs(r1.job.id)["rounds"] == [0]
    assert store.get_round(c.id, 1) == r1 and [r.n for r in store.list_rounds(c.id)] == [0, 1]
    store.request_cancel(r1.job.id)  # queued -> cancelled at once
    assert store.get_round(c.id, 1).job.state is JobState.CANCELLED
    assert store.start_round(c.id, build)[0].n == 1
    with pytest.raises(RoundNotFound):
        store.get_round(c.id, 5)
    assert store.get_campaign(c.id).rounds == 2


def test_round_quota_and_idempotency(store: SqlJobStore) -> None:
    c, _ = store.create_campaign({"base": "rig-30m"}, owner="alice")
    d, _ = store.create_campaign({"base": "rig-30m"}, owner="alice")
    for x in (c, d):
        store.add_runs(x.id, {"a.csv": RUN})
    store.submit({"tuning": 1}, owner="alice")
    with pytest.raises(QuotaExceeded):
        store.start_round(c.id, build, owner="alice", max_active=1)
    assert store.list_rounds(c.id) == []
    r, created = store.start_round(c.id, build, owner="alice", max_active=2, idempotency_key="rk")
    again, created_again = store.start_round(c.id, build, owner="alice", max_active=2, idempotency_key="rk")
    assert created and not created_again and again.job.id == r.job.id  # a replay is not refused
    with pytest.raises(IdempotencyConflict):
        store.start_round(d.id, build, owner="alice", idempotency_key="rk")


def test_concurrent_round_starts_make_one_round(store: SqlJobStore) -> None:
    if store.url == "sqlite://":
        pytest.skip("one shared in-memory connection: no concurrency to test")
    c, _ = store.create_campaign({"base": "rig-30m"})
    store.add_runs(c.id, {"a.csv": RUN})
    outcomes: list[str] = []

    def start() -> None:
        try:
            store.start_round(c.id, build)
            outcomes.append("started")
        except RoundConflict:
            outcomes.append("conflict")

    threads = [threading.Thread(target=start) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(outcomes) == ["conflict"] * 5 + ["started"]
    assert len(store.list_rounds(c.id)) == 1 and store.counts()["queued"] == 1
