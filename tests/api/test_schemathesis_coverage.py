"""The coverage phase of tests/api/test_schemathesis.py (see its docstring: every check, the
seeded store, the body examples, the coverage repeats), in its own file so that pytest-xdist's
per-file distribution runs it on one worker while the other runs the examples, fuzzing and
stateful phases: one test of ~4 min was the suite's last unit on one worker.

The default run and `-m acceptance` check the same thing here: every coverage case the hooks
keep (`schemathesis_hooks.CoverageRepeats`; `TUNER_TEST_ALL_COVERAGE=1`: all of them) of every
operation, every media type of every document body reaching the server."""

from __future__ import annotations

from typing import Any

import pytest

from jobs.store import JobStore
from tests.api.test_schemathesis import MAX_EXAMPLES, run_phases, seeded, virtual_machine  # noqa: F401

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


def test_coverage_phase(seeded: tuple[JobStore, dict[str, list[Any]]]) -> None:  # noqa: F811
    run_phases(seeded, ("coverage",), MAX_EXAMPLES)
