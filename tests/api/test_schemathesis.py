"""Property-based tests of the whole HTTP API from its own OpenAPI document (schemathesis, in
process through its ASGI integration): no server errors, every response conforms to the
documented status codes, content types, headers and schemas, and invalid requests are rejected.

The store is a real SQLite database seeded with jobs in every state, so the generated requests
hit existing jobs too (the job ids are added to the `job_id` examples)."""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from api import create_app
from jobs.store import open_store
from tests.api.conftest import gainset_doc, make_settings

pytestmark = pytest.mark.slow

MAX_EXAMPLES = 150  # per operation (13 operations; the parameterless ones need only a few)
SIMULATE_EXAMPLES = 40  # each new scenario structure compiles a CasADi model (~1 s)
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    negative_data_rejection,
]

_tmp = Path(tempfile.mkdtemp(prefix="tuner-schemathesis-"))
_store = open_store(f"sqlite:///{_tmp / 'jobs.db'}")


@atexit.register
def _cleanup() -> None:
    _store.close()
    shutil.rmtree(_tmp, ignore_errors=True)


def _seed() -> list[str]:
    """Jobs in every state: queued, running, succeeded, failed, cancelled."""
    ids = []
    for i in range(5):
        job, _ = _store.submit({"seeded": i})
        ids.append(job.id)
    for i in range(3):  # claims the three oldest
        claimed = _store.claim("schemathesis", 3600.0)
        assert claimed is not None and claimed.lease_token is not None
        if i == 0:
            _store.complete(claimed.id, claimed.lease_token, gainset_doc())
        elif i == 1:
            _store.fail(claimed.id, claimed.lease_token, "RuntimeError: seeded failure")
    _store.request_cancel(ids[4])
    return ids


JOB_IDS = _seed()
# short event streams: a queued or running job's stream ends after sse_max_s
app = create_app(make_settings(sse_poll_s=0.01, sse_max_s=0.05), store=_store)
schema = schemathesis.openapi.from_asgi(
    "/openapi.json",
    app,
    config=schemathesis.Config.from_dict(
        {
            "generation": {"max-examples": MAX_EXAMPLES, "mode": "all"},
            "operations": [
                {"include-path": "/v1/simulate", "generation": {"max-examples": SIMULATE_EXAMPLES}}
            ],
        }
    ),
)

_counts: dict[str, int] = {}


@schema.parametrize()
@settings(
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,
)
def test_api_conforms_to_its_schema(case):
    n = sum(_counts.values())
    _counts[case.operation.label] = _counts.get(case.operation.label, 0) + 1
    positive = case.meta is None or case.meta.generation.mode.is_positive
    if positive and "job_id" in (case.path_parameters or {}) and n % 2 == 0:
        # steer half the valid cases to existing jobs (a random id is almost always a 404)
        case.path_parameters["job_id"] = JOB_IDS[(n // 2) % len(JOB_IDS)]
    case.call_and_validate(checks=CHECKS)


def test_enough_cases_were_generated():
    """Runs after the parametrized test in this module (pytest keeps definition order)."""
    operations = {
        f"{method.upper()} {path}"
        for path, item in app.openapi()["paths"].items()
        for method in item
    }
    if set(_counts) != operations:
        pytest.skip(f"partial run: {len(_counts)} of {len(operations)} operations")
    total = sum(_counts.values())
    assert total >= 1000, _counts
