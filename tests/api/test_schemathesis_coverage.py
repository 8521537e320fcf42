"""The coverage phase of tests/api/test_schemathesis.py (see its docstring: every check, the
seeded store, the body examples, the coverage repeats), in its own file so that pytest-xdist's
per-file distribution runs it on one worker while the other runs the examples, fuzzing and
stateful phases: one test of ~4 min was the suite's last unit on one worker.

It runs with `-m acceptance` (not in the default run, for CI's 15 min) and checks: every coverage case the hooks
keep (`schemathesis_hooks.CoverageRepeats`; `TUNER_TEST_ALL_COVERAGE=1`: all of them) of every
operation, every media type of every document body reaching the server."""

from __future__ import annotations

from typing import Any

import pytest

from jobs.store import JobStore
from tests.api.test_schemathesis import MAX_EXAMPLES, run_phases, seeded, virtual_machine  # noqa: F401

# In the acceptance run only (`bash scripts/test -m acceptance`): ~3.7 min of one worker, and on
# this 2-core machine (Dec 22 2026) the default run reached 15 min with it. The default run keeps
# the examples, fuzzing and stateful phases (tests/api/test_schemathesis.py) on every operation.
pytestmark = [pytest.mark.slow, pytest.mark.acceptance, pytest.mark.timeout(900)]


def test_coverage_phase(seeded: tuple[JobStore, dict[str, list[Any]]]) -> None:  # noqa: F811
    run_phases(seeded, ("coverage",), MAX_EXAMPLES)
