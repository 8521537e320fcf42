"""The `JobStore` contract, run over every backend (SQLite file, PostgreSQL, in-memory SQLite)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from datetime import UTC, timedelta
from pathlib import Path

import pytest

from jobs.connect import open_store
from jobs.errors import (
    IdempotencyConflict,
    InvalidCursor,
    JobConflict,
    JobNotFound,
    NoSuchPage,
    QuotaExceeded,
    StoreUnavailable,
)
from jobs.sqlstore import SqlJobStore
from jobs.store import TERMINAL_STATES, Heartbeat, Job, JobState, JobStore
from models.errors import Conflict, InvalidInput, NotFound
from tests.jobs.conftest import FakeClock, backend_url, sqlite_at_revision

ALL_BACKENDS = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres), "memory"]


@pytest.fixture(params=ALL_BACKENDS)
def store(
    request: pytest.FixtureRequest, tmp_path: Path, clock: FakeClock
) -> Iterator[SqlJobStore]:
    s = open_store(backend_url(request.param, request, tmp_path), clock=clock)
    assert isinstance(s, SqlJobStore)
    yield s
    s.close()


def running(store: SqlJobStore, spec: dict | None = None, lease_s: float = 30, **kw: object) -> Job:
    store.submit(spec or {"k": 1}, **kw)  # type: ignore[arg-type]
    job = store.claim("w1", lease_s)
    assert job is not None
    return job


def token(job: Job) -> str:
    assert job.lease_token is not None
    return job.lease_token


# -- submit / get ---------------------------------------------------------------------------------


def test_is_a_jobstore(store: SqlJobStore) -> None:
    assert isinstance(store, JobStore)


def test_submit_creates_a_queued_job(store: SqlJobStore) -> None:
    spec = {"scenario": "nominal", "trials": 20, "nested": {"a": [1, 2.5, None]}}
    job, created = store.submit(spec)
    assert created
    assert len(job.id) == 32 and int(job.id, 16) >= 0
    assert job.state is JobState.QUEUED
    assert job.spec == spec
    assert (job.attempts, job.max_attempts, job.version) == (0, 3, 1)
    assert job.progress == {} and job.result is None and job.error is None
    assert not job.cancel_requested
    assert job.lease_owner is job.lease_token is job.lease_expires_at is None
    assert job.started_at is None and job.finished_at is None
    for t in (job.created_at, job.updated_at):
        assert t.tzinfo is not None and t.utcoffset() == timedelta(0)
    assert store.get(job.id) == job


def test_submit_copies_the_spec(store: SqlJobStore) -> None:
    spec: dict = {"a": [1]}
    job, _ = store.submit(spec)
    spec["a"].append(2)
    assert store.get(job.id).spec == {"a": [1]}


def test_idempotency_key_returns_the_existing_job(store: SqlJobStore) -> None:
    first, created = store.submit({"a": 1}, idempotency_key="key-1")
    again, created_again = store.submit({"a": 1}, idempotency_key="key-1")
    other, created_other = store.submit({"a": 1}, idempotency_key="key-2")
    assert created and not created_again and created_other
    assert again == first
    assert other.id != first.id
    assert store.counts()["queued"] == 2


def test_idempotency_key_with_another_spec_conflicts(store: SqlJobStore) -> None:
    job, _ = store.submit({"a": 1}, idempotency_key="k")
    with pytest.raises(IdempotencyConflict) as e:
        store.submit({"a": 2}, idempotency_key="k")
    assert isinstance(e.value, Conflict) and e.value.job_id == job.id


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"spec": {"x": math.nan}}, "spec"),
        ({"spec": {"x": object()}}, "spec"),
        ({"spec": [1]}, "spec"),
        ({"max_attempts": 0}, "max_attempts"),
        ({"idempotency_key": ""}, "idempotency_key"),
        ({"idempotency_key": "x" * 256}, "idempotency_key"),
    ],
)
def test_submit_rejects_bad_input(store: SqlJobStore, kwargs: dict, field: str) -> None:
    kwargs = dict(kwargs)  # shared between the backends' runs
    spec = kwargs.pop("spec", {"a": 1})
    with pytest.raises(InvalidInput) as e:
        store.submit(spec, **kwargs)
    assert e.value.field == field
    assert store.counts()["queued"] == 0


def test_get_unknown_job(store: SqlJobStore) -> None:
    with pytest.raises(JobNotFound) as e:
        store.get("0" * 32)
    assert isinstance(e.value, NotFound)


# -- list -------------------------------------------------------------------------------------------


def test_list_pages_newest_first(store: SqlJobStore) -> None:
    ids = [store.submit({"n": i})[0].id for i in range(7)]
    seen: list[str] = []
    cursor = None
    pages = 0
    while True:
        page, cursor = store.list(limit=3, cursor=cursor)
        pages += 1
        seen += [j.id for j in page]
        if cursor is None:
            break
    assert seen == ids[::-1]
    assert pages == 3
    page, cursor = store.list(limit=7)
    assert [j.id for j in page] == ids[::-1] and cursor is None
    assert store.list() == (page, None)


def test_list_filters_by_state(store: SqlJobStore) -> None:
    ids = [store.submit({"n": i})[0].id for i in range(5)]
    first = store.claim("w", 30)
    second = store.claim("w", 30)
    assert first is not None and second is not None
    assert store.complete(first.id, token(first), {"ok": True})
    page, cursor = store.list(state=JobState.QUEUED, limit=2)
    assert [j.id for j in page] == [ids[4], ids[3]]
    page2, cursor2 = store.list(state=JobState.QUEUED, limit=2, cursor=cursor)
    assert [j.id for j in page2] == [ids[2]] and cursor2 is None
    assert [j.id for j in store.list(state=JobState.RUNNING)[0]] == [ids[1]]
    assert [j.id for j in store.list(state=JobState("succeeded"))[0]] == [ids[0]]
    assert store.list(state=JobState.CANCELLED) == ([], None)


@pytest.mark.parametrize(
    "cursor", ["", "garbage!", "bm9wZQ", "ajE6LTE", "j1.", "j1.-1", "j1.1a", "j1.1234567890123456789"]
)
def test_list_rejects_bad_cursors(store: SqlJobStore, cursor: str) -> None:
    with pytest.raises(InvalidInput) as e:
        store.list(cursor=cursor)
    assert isinstance(e.value, InvalidCursor)
    assert e.value.field == "cursor"


@pytest.mark.parametrize("limit", [0, -1, 1001])
def test_list_rejects_bad_limits(store: SqlJobStore, limit: int) -> None:
    with pytest.raises(InvalidInput) as e:
        store.list(limit=limit)
    assert e.value.field == "limit"


# -- claim / heartbeat / finish -----------------------------------------------------------------------


def test_claim_is_fifo_and_counts_attempts(store: SqlJobStore, clock: FakeClock) -> None:
    ids = [store.submit({"n": i})[0].id for i in range(3)]
    claimed = []
    for _ in ids:
        job = store.claim("w1", 12.5)
        assert job is not None
        claimed.append(job)
    assert [j.id for j in claimed] == ids
    assert store.claim("w1", 12.5) is None
    job = claimed[0]
    assert job.state is JobState.RUNNING
    assert job.attempts == 1 and job.version == 2
    assert job.lease_owner == "w1" and job.lease_token
    assert job.started_at is not None and job.lease_expires_at is not None
    assert job.lease_expires_at - job.started_at == timedelta(seconds=12.5)
    assert len({token(j) for j in claimed}) == 3


def test_claim_on_an_empty_queue(store: SqlJobStore) -> None:
    assert store.claim("w", 1) is None


@pytest.mark.parametrize("lease", [0, -1, math.inf, math.nan])
def test_claim_rejects_bad_leases(store: SqlJobStore, lease: float) -> None:
    store.submit({})
    with pytest.raises(InvalidInput):
        store.claim("w", lease)
    assert store.counts()["queued"] == 1


def test_heartbeat_renews_and_stores_progress(store: SqlJobStore, clock: FakeClock) -> None:
    job = running(store, lease_s=5)
    clock.advance(3)
    hb = store.heartbeat(job.id, token(job), 5, {"simulations": 40, "best_objective": 0.25})
    assert hb == Heartbeat(lease_ok=True, cancel_requested=False)
    now = store.get(job.id)
    assert now.progress == {"simulations": 40, "best_objective": 0.25}
    assert now.lease_expires_at is not None and job.lease_expires_at is not None
    assert now.lease_expires_at - job.lease_expires_at == pytest.approx(
        timedelta(seconds=3), abs=timedelta(seconds=0.5)
    )
    assert now.heartbeat_at is not None and now.heartbeat_at > (
        job.heartbeat_at or now.heartbeat_at
    )
    assert now.version == job.version + 1
    assert store.heartbeat(job.id, token(job), 5).lease_ok  # no progress: kept as it was
    assert store.get(job.id).progress == now.progress
    assert store.heartbeat(job.id, "not-the-token", 5) == Heartbeat(False, False)


def test_heartbeat_rejects_non_json_progress(store: SqlJobStore) -> None:
    job = running(store)
    with pytest.raises(InvalidInput) as e:
        store.heartbeat(job.id, token(job), 5, {"best_objective": math.inf})
    assert e.value.field == "progress"


def test_complete(store: SqlJobStore) -> None:
    job = running(store)
    result = {"gains": {"k1": 1.5}, "metrics": [1, 2, None]}
    assert store.complete(job.id, token(job), result)
    done = store.get(job.id)
    assert done.state is JobState.SUCCEEDED and done.finished
    assert done.result == result
    assert done.finished_at is not None and done.started_at is not None
    assert done.finished_at >= done.started_at
    assert done.lease_owner is done.lease_token is done.lease_expires_at is None
    assert done.version == job.version + 1
    # a second outcome for the same lease is refused and writes nothing
    assert not store.complete(job.id, token(job), {"other": 1})
    assert not store.fail(job.id, token(job), "late")
    assert store.get(job.id) == done


def test_complete_rejects_non_json_results(store: SqlJobStore) -> None:
    job = running(store)
    with pytest.raises(InvalidInput):
        store.complete(job.id, token(job), {"x": math.nan})
    assert store.get(job.id).state is JobState.RUNNING


def test_fail_is_terminal(store: SqlJobStore) -> None:
    job = running(store)
    assert store.fail(job.id, token(job), "InvalidInput: scenarios.0: bad")
    failed = store.get(job.id)
    assert failed.state is JobState.FAILED and failed.error == "InvalidInput: scenarios.0: bad"
    assert failed.finished_at is not None and failed.lease_token is None
    assert store.claim("w2", 5) is None


def test_requeue_gives_the_attempt_back(store: SqlJobStore) -> None:
    job = running(store, {"a": 1})
    assert store.requeue(job.id, token(job))
    back = store.get(job.id)
    assert back.state is JobState.QUEUED and back.attempts == 0
    assert back.lease_owner is back.lease_token is back.lease_expires_at is None
    assert back.finished_at is None
    assert not store.requeue(job.id, token(job))
    again = store.claim("w2", 5)
    assert again is not None and again.id == job.id and again.attempts == 1
    assert token(again) != token(job)


def test_lease_fencing_after_rescue(store: SqlJobStore, clock: FakeClock) -> None:
    """A worker whose lease expired and was rescued by another worker writes nothing."""
    job = running(store, lease_s=10)
    store.heartbeat(job.id, token(job), 10, {"simulations": 1, "best_objective": None})
    clock.advance(11)
    thief = store.claim("w2", 10)  # rescues the expired lease, then claims the job again
    assert thief is not None and thief.id == job.id
    assert thief.lease_owner == "w2" and thief.attempts == 2 and token(thief) != token(job)
    before = store.get(job.id)
    assert not store.complete(job.id, token(job), {"stale": True})
    assert not store.fail(job.id, token(job), "stale")
    assert not store.requeue(job.id, token(job))
    assert not store.mark_cancelled(job.id, token(job))
    assert store.heartbeat(job.id, token(job), 10, {"simulations": 99}) == Heartbeat(False, False)
    assert store.get(job.id) == before  # not a byte written, version unchanged
    assert store.complete(job.id, token(thief), {"fresh": True})
    assert store.get(job.id).result == {"fresh": True}


def test_unexpired_lease_is_not_rescued(store: SqlJobStore, clock: FakeClock) -> None:
    job = running(store, lease_s=10)
    clock.advance(9)
    assert store.rescue_expired() == 0
    assert store.claim("w2", 10) is None
    assert store.complete(job.id, token(job), {})


def test_max_attempts_then_failed(store: SqlJobStore, clock: FakeClock) -> None:
    job, _ = store.submit({"a": 1}, max_attempts=2)
    first = store.claim("w1", 1)
    assert first is not None and first.attempts == 1
    clock.advance(2)
    assert store.rescue_expired() == 1
    assert store.get(job.id).state is JobState.QUEUED
    second = store.claim("w2", 1)
    assert second is not None and second.attempts == 2
    clock.advance(2)
    assert store.claim("w3", 1) is None  # the claim rescues first: attempts are used up
    failed = store.get(job.id)
    assert failed.state is JobState.FAILED
    assert failed.error == "lease expired 2 times"
    assert failed.finished_at is not None and failed.lease_token is None
    assert store.rescue_expired() == 0


def test_requeue_does_not_use_up_attempts(store: SqlJobStore) -> None:
    job, _ = store.submit({}, max_attempts=1)
    for _ in range(3):
        claimed = store.claim("w", 5)
        assert claimed is not None and claimed.attempts == 1
        assert store.requeue(job.id, token(claimed))
    assert store.get(job.id).state is JobState.QUEUED


# -- cancel ---------------------------------------------------------------------------------------------


def test_cancel_queued_is_immediate(store: SqlJobStore) -> None:
    job, _ = store.submit({})
    cancelled = store.request_cancel(job.id)
    assert cancelled.state is JobState.CANCELLED and cancelled.cancel_requested
    assert cancelled.finished_at is not None and cancelled.version == job.version + 1
    assert store.claim("w", 5) is None


def test_cancel_running_is_requested(store: SqlJobStore) -> None:
    job = running(store)
    requested = store.request_cancel(job.id)
    assert requested.state is JobState.RUNNING and requested.cancel_requested
    assert requested.version == job.version + 1
    assert store.request_cancel(job.id) == requested  # repeated: no change
    assert store.heartbeat(job.id, token(job), 5) == Heartbeat(lease_ok=True, cancel_requested=True)
    assert store.mark_cancelled(job.id, token(job))
    final = store.get(job.id)
    assert final.state is JobState.CANCELLED and final.finished_at is not None
    assert final.lease_token is None


@pytest.mark.parametrize("outcome", ["complete", "fail", "cancel"])
def test_cancel_finished_conflicts(store: SqlJobStore, outcome: str) -> None:
    job = running(store)
    if outcome == "complete":
        store.complete(job.id, token(job), {})
    elif outcome == "fail":
        store.fail(job.id, token(job), "x")
    else:
        store.request_cancel(job.id)
        store.mark_cancelled(job.id, token(job))
    before = store.get(job.id)
    assert before.state in TERMINAL_STATES
    with pytest.raises(JobConflict) as e:
        store.request_cancel(job.id)
    assert isinstance(e.value, Conflict) and e.value.state == before.state.value
    assert store.get(job.id) == before


def test_cancel_unknown_job(store: SqlJobStore) -> None:
    with pytest.raises(JobNotFound):
        store.request_cancel("f" * 32)


def test_requeue_of_a_cancel_requested_job_cancels_it(store: SqlJobStore) -> None:
    job = running(store)
    store.request_cancel(job.id)
    assert store.requeue(job.id, token(job))
    assert store.get(job.id).state is JobState.CANCELLED


def test_expired_lease_with_cancel_requested_is_cancelled(
    store: SqlJobStore, clock: FakeClock
) -> None:
    job = running(store, lease_s=1)
    store.request_cancel(job.id)
    clock.advance(2)
    assert store.rescue_expired() == 1
    assert store.get(job.id).state is JobState.CANCELLED


# -- counts / versions / misc ------------------------------------------------------------------------------


def test_counts(store: SqlJobStore) -> None:
    assert store.counts() == {s.value: 0 for s in JobState}
    for i in range(5):
        store.submit({"n": i})
    a, b, c = (store.claim("w", 5) for _ in range(3))
    assert a and b and c
    store.complete(a.id, token(a), {})
    store.fail(b.id, token(b), "x")
    store.request_cancel(store.list(state=JobState.QUEUED)[0][0].id)
    assert store.counts() == {
        "queued": 1,
        "running": 1,
        "succeeded": 1,
        "failed": 1,
        "cancelled": 1,
    }


def test_version_bumps_on_every_change(store: SqlJobStore) -> None:
    job, _ = store.submit({})
    versions = [job.version]
    claimed = store.claim("w", 5)
    assert claimed is not None
    versions.append(claimed.version)
    store.heartbeat(job.id, token(claimed), 5, {"simulations": 1})
    versions.append(store.get(job.id).version)
    store.request_cancel(job.id)
    versions.append(store.get(job.id).version)
    store.mark_cancelled(job.id, token(claimed))
    versions.append(store.get(job.id).version)
    assert versions == [1, 2, 3, 4, 5]
    assert store.get(job.id).updated_at >= claimed.updated_at


def test_to_dict_is_json_ready(store: SqlJobStore) -> None:
    job = running(store)
    d = job.to_dict()
    assert d["state"] == "running" and "lease_token" not in d
    assert d["created_at"].endswith("+00:00")
    assert job.to_dict(include_lease_token=True)["lease_token"] == job.lease_token


def test_times_are_utc(store: SqlJobStore) -> None:
    job = running(store)
    assert store.complete(job.id, token(job), {})
    done = store.get(job.id)
    for t in (
        done.created_at,
        done.started_at,
        done.finished_at,
        done.updated_at,
        done.heartbeat_at,
    ):
        assert t is not None and t.tzinfo is not None and t.utcoffset() == timedelta(0)
        assert abs(t - job.created_at) < timedelta(minutes=1)
    assert done.created_at.tzinfo == UTC or done.created_at.utcoffset() == timedelta(0)


def test_ping(store: SqlJobStore) -> None:
    store.ping()


def test_ping_unreachable_database() -> None:
    s = open_store("postgresql://postgres@127.0.0.1:1/none", migrate=False)
    with pytest.raises(StoreUnavailable):
        s.ping()
    with pytest.raises(StoreUnavailable):
        s.get("x")
    s.close()


def test_open_store_unreachable_database() -> None:
    with pytest.raises(StoreUnavailable):
        open_store("postgresql://postgres@127.0.0.1:1/none")


# -- concurrency within one process ------------------------------------------------------------------


def test_concurrent_submits_with_one_key_create_one_job(store: SqlJobStore) -> None:
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(8) as pool:
        results = list(
            pool.map(lambda _: store.submit({"a": 1}, idempotency_key="same"), range(16))
        )
    assert sum(created for _, created in results) == 1
    assert len({job.id for job, _ in results}) == 1
    assert store.counts()["queued"] == 1


def test_concurrent_claims_take_each_job_once(store: SqlJobStore) -> None:
    from concurrent.futures import ThreadPoolExecutor

    ids = {store.submit({"n": i})[0].id for i in range(40)}

    def drain(worker: int) -> list[str]:
        got = []
        while (job := store.claim(f"w{worker}", 30)) is not None:
            got.append(job.id)
            assert store.complete(job.id, token(job), {"by": worker})
        return got

    with ThreadPoolExecutor(4) as pool:
        claimed = [i for got in pool.map(drain, range(4)) for i in got]
    assert sorted(claimed) == sorted(ids)
    assert store.counts()["succeeded"] == 40


# -- owners, quotas, peek -----------------------------------------------------------------------


def test_a_well_formed_cursor_never_issued_is_no_such_page(store: SqlJobStore) -> None:
    for i in range(3):
        store.submit({"n": i})
    _, cursor = store.list(limit=1)
    assert cursor is not None and cursor.startswith("j1.")
    with pytest.raises(NoSuchPage) as e:
        store.list(cursor="j1.999999")
    assert isinstance(e.value, NotFound)


def test_owner_is_recorded_and_filters_the_list(store: SqlJobStore) -> None:
    a, _ = store.submit({"n": 1}, owner="alice")
    b, _ = store.submit({"n": 2}, owner="bob")
    none, _ = store.submit({"n": 3})
    assert (store.get(a.id).owner, store.get(b.id).owner, store.get(none.id).owner) == (
        "alice", "bob", None
    )  # fmt: skip
    assert [j.id for j in store.list(owner="alice")[0]] == [a.id]
    assert [j.id for j in store.list()[0]] == [none.id, b.id, a.id]
    # pages of one owner
    more = [store.submit({"m": i}, owner="alice")[0].id for i in range(3)]
    page, cursor = store.list(owner="alice", limit=2)
    page2, cursor2 = store.list(owner="alice", limit=2, cursor=cursor)
    assert [j.id for j in page + page2] == [*more[::-1], a.id] and cursor2 is None


def test_quota_counts_queued_and_running_jobs_of_the_owner(store: SqlJobStore) -> None:
    store.submit({"n": 0}, owner="alice", max_active=2)
    store.submit({"n": 1}, owner="alice", max_active=2)
    with pytest.raises(QuotaExceeded):
        store.submit({"n": 2}, owner="alice", max_active=2)
    assert store.submit({"n": 3}, owner="bob", max_active=2)[1]
    assert store.active_count("alice") == 2
    job = store.claim("w", 30)  # running still counts
    assert job is not None and job.owner == "alice"
    with pytest.raises(QuotaExceeded):
        store.submit({"n": 2}, owner="alice", max_active=2)
    assert store.complete(job.id, token(job), {"ok": True})
    assert store.submit({"n": 2}, owner="alice", max_active=2)[1]


def test_a_replay_is_not_refused_by_the_quota(store: SqlJobStore) -> None:
    first, _ = store.submit({"n": 0}, owner="alice", max_active=1, idempotency_key="k")
    again, created = store.submit({"n": 0}, owner="alice", max_active=1, idempotency_key="k")
    assert again.id == first.id and not created


def test_concurrent_submits_respect_the_quota(store: SqlJobStore) -> None:
    from concurrent.futures import ThreadPoolExecutor

    def submit(i: int) -> bool:
        try:
            store.submit({"n": i}, owner="alice", max_active=5)
        except QuotaExceeded:
            return False
        return True

    with ThreadPoolExecutor(8) as pool:
        ok = list(pool.map(submit, range(16)))
    assert sum(ok) == 5 and store.active_count("alice") == 5


def test_peek_reads_version_and_owner(store: SqlJobStore) -> None:
    job, _ = store.submit({"n": 0}, owner="alice")
    assert store.peek(job.id) == (job.version, "alice")
    assert store.peek("nope") is None
    claimed = store.claim("w", 30)
    assert claimed is not None
    assert store.peek(job.id) == (claimed.version, "alice")


def test_migration_0002_leaves_old_jobs_without_owner(tmp_path: Path) -> None:
    """A database made at revision 0001 (before owners) keeps its jobs, owner NULL."""
    url = sqlite_at_revision(
        tmp_path / "old.db", "0001",
        "INSERT INTO jobs (id, state, spec, attempts, max_attempts, progress, cancel_requested,"
        " created_at, updated_at, version) VALUES ('old1', 'queued', '{}', 0, 3, '{}', 0,"
        " '2026-01-01 00:00:00', '2026-01-01 00:00:00', 1)",
    )
    store = open_store(url)
    try:
        job = store.get("old1")
        assert job.owner is None and job.state is JobState.QUEUED
        assert store.list(owner="alice") == ([], None)
    finally:
        store.close()
