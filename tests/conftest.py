"""Shared fixtures: a private compile cache so tests never depend on a user's cache (one per test
session, shared by pytest-xdist's workers: the cache's writes are atomic renames)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session", autouse=True)
def _compile_cache(tmp_path_factory: pytest.TempPathFactory) -> None:
    if "TUNER_CACHE_DIR" not in os.environ:
        base = Path(tmp_path_factory.getbasetemp())
        if os.environ.get("PYTEST_XDIST_WORKER"):  # basetemp/popen-gwN: the session's root is its parent
            base = base.parent
        os.environ["TUNER_CACHE_DIR"] = str(base / "casadi-cache")


FIRST = (
    # The costliest files first, heaviest first (seconds on one of two xdist workers, a loaded
    # machine, Dec 2026), so that per-file distribution (`--dist loadfile`, with
    # `--no-loadscope-reorder`: xdist's default reorder runs the files with the most tests
    # first, which put the one-test files of minutes each last, on one worker) ends both
    # workers together. test_campaign_round.py before the campaign page: the page's round 0
    # replays the same runs and finds their compiled models in the session's cache.
    # A scheduling hint only: a file missing here runs after these, in collection order.
    "tests/api/test_schemathesis_coverage.py",  # ~180 s
    "tests/api/test_campaign_round.py",  # ~80 s (cold compile cache)
    "tests/e2e/test_campaign_page_browser.py",  # ~130-250 s
    "tests/tuner/test_calibration.py",  # ~150 s
    "tests/tuner/test_supply_direction_effects.py",  # ~135 s
    "tests/jobs/test_processes.py",  # ~150 s
    "tests/e2e/test_dashboard_browser.py",  # ~100 s
    "tests/tuner/test_acceptance_tuning.py",  # ~75 s
    "tests/api/test_e2e.py",  # ~70 s
    "tests/e2e/test_calibration_page_browser.py",  # ~65 s
    "tests/tuner/test_simulate.py",  # ~60 s
    "tests/tuner/test_export.py",  # ~55-135 s
    "tests/tuner/test_servo_sensor_dynamics.py",  # ~55 s
    "tests/tuner/test_rig_effects.py",  # ~50 s
    "tests/tuner/test_calibration_servo_sensor.py",  # ~50 s
    "tests/test_rigs.py",  # ~50 s
    "tests/api/test_schemathesis.py",  # ~45 s
    "tests/jobs/test_worker.py",  # ~45 s
    "tests/tuner/test_simd.py",  # ~35 s
    "tests/tuner/test_search_reliability.py",  # ~30 s
    "tests/tuner/test_tuning.py",  # ~30 s
    "tests/tuner/test_gradients.py",  # ~30 s
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The files of `FIRST` first, in its order; every file's tests keep their order (stable)."""
    rank = {path: i for i, path in enumerate(FIRST)}
    root = Path(config.rootpath)

    def key(item: pytest.Item) -> int:
        try:
            rel = Path(item.path).relative_to(root).as_posix()
        except ValueError:
            return len(FIRST)
        return rank.get(rel, len(FIRST))

    items.sort(key=key)
