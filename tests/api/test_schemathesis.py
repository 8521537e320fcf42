"""The whole HTTP API against its own OpenAPI document, as `schemathesis run --checks all` does
it: every check (server errors, status codes, content types, headers, response schemas,
negative data rejected, positive data accepted, Allow headers, missing required headers, auth,
use after free, resource availability, ...) over every phase (examples, coverage, fuzzing,
stateful: links from POST /v1/jobs to its result, plot, events and cancel), in process through
schemathesis' engine on the ASGI app. Any failure fails the test, not only 5xx.

The store is a real SQLite database seeded with jobs in every state; their ids are the
`job_id` examples, so the examples and coverage phases hit existing jobs too. The only 422s
accepted for schema-valid bodies are the documented cross-field rules
(tests/api/schemathesis_hooks.py). Event streams are short (`sse_max_s`), so they are tested
too."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from schemathesis.checks import CHECKS
from schemathesis.engine import Status, events, from_schema

from api import create_app
from jobs.store import JobStore, open_store
from tests.api import schemathesis_hooks
from tests.api.conftest import gainset_doc, make_settings

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

MAX_EXAMPLES = 10  # per operation and phase
SIMULATE_EXAMPLES = 5  # each new scenario structure builds a model
SEED = 20261216


def _seed(store: JobStore) -> list[str]:
    """Jobs in every state: succeeded, failed, running, queued, cancelled."""
    ids = []
    for i in range(5):
        job, _ = store.submit({"seeded": i})
        ids.append(job.id)
    for i in range(3):  # claims the three oldest
        claimed = store.claim("schemathesis", 3600.0)
        assert claimed is not None and claimed.lease_token is not None
        if i == 0:
            store.complete(claimed.id, claimed.lease_token, gainset_doc())
        elif i == 1:
            store.fail(claimed.id, claimed.lease_token, "RuntimeError: seeded failure")
    store.request_cancel(ids[4])
    return ids


@pytest.fixture(scope="module")
def seeded() -> Iterator[tuple[JobStore, list[str]]]:
    tmp = Path(tempfile.mkdtemp(prefix="tuner-schemathesis-"))
    store = open_store(f"sqlite:///{tmp / 'jobs.db'}")
    try:
        yield store, _seed(store)
    finally:
        store.close()
        shutil.rmtree(tmp, ignore_errors=True)


def _with_job_examples(doc: dict[str, Any], ids: list[str]) -> None:
    """The seeded job ids as examples of every `job_id` path parameter."""
    for item in doc["paths"].values():
        for operation in item.values():
            for param in operation.get("parameters", []):
                if param.get("name") == "job_id" and param.get("in") == "path":
                    param["examples"] = {f"job{i}": {"value": v} for i, v in enumerate(ids)}


def test_every_check_every_phase(seeded: tuple[JobStore, list[str]]) -> None:
    store, ids = seeded
    app = create_app(make_settings(sse_poll_s=0.01, sse_max_s=0.05), store=store)
    _with_job_examples(app.openapi(), ids)
    paths = set(app.openapi()["paths"])
    not_ours = sorted(p for p in paths if not (p.startswith("/v1/") or p in {
        "/healthz", "/readyz", "/metrics"}))  # fmt: skip
    assert not not_ours, f"routes in the OpenAPI that no schemathesis test knows: {not_ours}"
    config = schemathesis.Config.from_dict(
        {
            "seed": SEED,
            "checks": {name: {"enabled": True} for name in CHECKS.get_all_names()
                       if name != "max_response_time"},  # fmt: skip
            "phases": {name: {"enabled": True}
                       for name in ("examples", "coverage", "fuzzing", "stateful")},  # fmt: skip
            "generation": {"max-examples": MAX_EXAMPLES, "mode": "all"},
            "operations": [
                {"include-path": "/v1/simulate", "generation": {"max-examples": SIMULATE_EXAMPLES}},
                # the coverage phase of the two document bodies (thousands of boundary cases of
                # JobSpec / SimulateRequest, minutes here) runs in the live acceptance run,
                # `python -m tests.api.live_schemathesis`; their other phases run here
                {"include-path": "/v1/simulate", "phases": {"coverage": {"enabled": False}}},
                {"include-name": "POST /v1/jobs", "phases": {"coverage": {"enabled": False}}},
            ],
        }
    )
    schema = schemathesis.openapi.from_asgi("/openapi.json", app, config=config)
    schemathesis_hooks.accepted_reasons.clear()
    failures: list[str] = []
    errors: list[str] = []
    tested: dict[str, set[str]] = {}
    for event in from_schema(schema).execute():
        if isinstance(event, events.ScenarioFinished):
            if event.status is not Status.SKIP:
                tested.setdefault(event.phase.value, set()).add(event.label or "")
            if event.status in (Status.FAILURE, Status.ERROR):
                for checks in event.recorder.checks.values():
                    for check in checks:
                        if check.failure_info is not None:
                            failures.append(
                                f"{event.phase.value} {event.label}: {check.name}: "
                                f"{check.failure_info.failure.title} "
                                f"({check.failure_info.failure.message[:300]})\n"
                                f"{check.failure_info.code_sample[:1500]}"
                            )
                if event.status is Status.ERROR:
                    errors.append(f"{event.phase.value} {event.label}: error")
        elif isinstance(event, events.NonFatalError | events.FatalError):
            errors.append(str(getattr(event, "info", event))[:500])
    assert not errors, "\n".join(errors)
    assert not failures, "\n".join(sorted(set(failures)))
    operations = {f"{m.upper()} {p}" for p, item in app.openapi()["paths"].items() for m in item}
    documents = {"POST /v1/jobs", "POST /v1/simulate"}
    assert tested.get("fuzzing", set()) >= operations, operations - tested.get("fuzzing", set())
    assert tested.get("coverage", set()) >= operations - documents, tested.get("coverage")
    assert "stateful" in tested, tested
