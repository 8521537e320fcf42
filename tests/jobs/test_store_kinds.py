"""Job kinds in the one queue (migration 0003): tuning and calibration jobs share leases,
fencing, cancel and quotas; lists filter by kind; a job's inputs are stored with it, atomically,
and are not part of its snapshot. Run over every backend, like the store contract."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from jobs.connect import open_store
from jobs.errors import IdempotencyConflict, JobNotFound, QuotaExceeded
from jobs.sqlstore import SqlJobStore
from jobs.store import CALIBRATION_KIND, DEFAULT_KIND, JobState
from models.errors import InvalidInput
from tests.jobs.conftest import FakeClock, backend_url, sqlite_at_revision

ALL_BACKENDS = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres), "memory"]
RUNS = {"runs": {"fit-a.csv": "t_s,command_m3_per_s,angle_deg\n0,0,0\n"}}


@pytest.fixture(params=ALL_BACKENDS)
def store(
    request: pytest.FixtureRequest, tmp_path: Path, clock: FakeClock
) -> Iterator[SqlJobStore]:
    s = open_store(backend_url(request.param, request, tmp_path), clock=clock)
    assert isinstance(s, SqlJobStore)
    yield s
    s.close()


def test_kind_and_inputs_are_stored_and_inputs_read_apart(store: SqlJobStore) -> None:
    tuning, _ = store.submit({"n": 1})
    cal, created = store.submit({"runs": ["fit-a.csv"]}, kind=CALIBRATION_KIND, inputs=RUNS)
    assert created and cal.kind == CALIBRATION_KIND and tuning.kind == DEFAULT_KIND
    assert store.get(cal.id).kind == CALIBRATION_KIND
    assert "inputs" not in cal.to_dict()  # the snapshot never carries them
    assert store.inputs(cal.id) == RUNS
    assert store.inputs(tuning.id) == {}
    with pytest.raises(JobNotFound):
        store.inputs("nope")
    with pytest.raises(InvalidInput, match="kind"):
        store.submit({"n": 2}, kind="nonsense")
    with pytest.raises(InvalidInput, match="inputs"):
        store.submit({"n": 2}, kind=CALIBRATION_KIND, inputs={"bad": float("nan")})
    assert [j.id for j in store.list()[0]] == [cal.id, tuning.id]  # nothing stored by the refusals


def test_lists_and_peeks_filter_by_kind(store: SqlJobStore) -> None:
    ids: dict[str, list[str]] = {DEFAULT_KIND: [], CALIBRATION_KIND: []}
    for i in range(6):
        kind = CALIBRATION_KIND if i % 2 else DEFAULT_KIND
        ids[kind].append(store.submit({"n": i}, kind=kind, owner="alice")[0].id)
    page, cursor = store.list(kind=CALIBRATION_KIND, limit=2)
    rest, end = store.list(kind=CALIBRATION_KIND, limit=2, cursor=cursor)
    assert [j.id for j in page + rest] == ids[CALIBRATION_KIND][::-1] and end is None
    assert [j.id for j in store.list(kind=DEFAULT_KIND)[0]] == ids[DEFAULT_KIND][::-1]
    assert len(store.list()[0]) == 6
    cal = ids[CALIBRATION_KIND][0]
    assert store.peek(cal, kind=CALIBRATION_KIND) == (1, "alice")
    assert store.peek(cal, kind=DEFAULT_KIND) is None
    assert store.peek(cal) == (1, "alice")


def test_one_queue_leases_cancels_and_quotas_across_kinds(store: SqlJobStore) -> None:
    a, _ = store.submit({"n": 0}, kind=CALIBRATION_KIND, owner="alice", max_active=2)
    store.submit({"n": 1}, owner="alice", max_active=2)
    with pytest.raises(QuotaExceeded):  # the quota counts both kinds
        store.submit({"n": 2}, kind=CALIBRATION_KIND, owner="alice", max_active=2)
    claimed = store.claim("w", 30)  # FIFO over kinds
    assert claimed is not None and claimed.id == a.id and claimed.kind == CALIBRATION_KIND
    assert claimed.lease_token is not None
    assert store.request_cancel(a.id).cancel_requested
    assert store.heartbeat(a.id, claimed.lease_token, 30).cancel_requested
    assert store.mark_cancelled(a.id, claimed.lease_token)
    assert store.get(a.id).state is JobState.CANCELLED
    assert not store.complete(a.id, claimed.lease_token, {"late": True})  # fenced


def test_an_idempotency_key_is_bound_to_its_kind(store: SqlJobStore) -> None:
    job, _ = store.submit({"n": 0}, idempotency_key="k")
    with pytest.raises(IdempotencyConflict):
        store.submit({"n": 0}, idempotency_key="k", kind=CALIBRATION_KIND)
    again, created = store.submit({"n": 0}, idempotency_key="k")
    assert again.id == job.id and not created


def test_migration_0003_makes_old_jobs_tuning_jobs(tmp_path: Path) -> None:
    """A database at revision 0002 keeps its jobs; they become tuning jobs without inputs."""
    url = sqlite_at_revision(
        tmp_path / "old.db", "0002",
        "INSERT INTO jobs (id, state, spec, attempts, max_attempts, progress, cancel_requested,"
        " created_at, updated_at, version, owner) VALUES ('old1', 'queued', '{}', 0, 3, '{}',"
        " 0, '2026-01-01 00:00:00', '2026-01-01 00:00:00', 1, 'alice')",
    )
    store = open_store(url)
    try:
        job = store.get("old1")
        assert job.kind == DEFAULT_KIND and job.owner == "alice"
        assert store.inputs("old1") == {}
        assert [j.id for j in store.list(kind=DEFAULT_KIND)[0]] == ["old1"]
        assert store.list(kind=CALIBRATION_KIND) == ([], None)
    finally:
        store.close()
