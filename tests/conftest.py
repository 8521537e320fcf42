"""Shared fixtures: the tests' own compile cache, so tests never depend on a user's cache.

`TEST_CACHE` (`$TUNER_TEST_CACHE_DIR`, else `$XDG_CACHE_HOME/barrel-tuner-tests`, else
`~/.cache/barrel-tuner-tests`) is kept between test sessions, as pip keeps its wheels: a library
is found by the hash of its C source, its flags and CasADi's version (`tuner.compile`), so a
change of the code compiles anew and nothing stale is loaded. Compiling is most of a cold run
(tests/tuner/test_servo_sensor_dynamics.py and test_supply_direction_effects.py: 158 s cold,
45 s warm, 2026-12-23); the first session on a machine compiles everything, later ones only what
changed. pytest-xdist's workers share it (the cache's writes are atomic renames). Files unused
for `PRUNE_DAYS` are removed at the start of a session. `TUNER_CACHE_DIR` set: that one is used."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

PRUNE_DAYS = 14  # a compiled library the suite has not written or read for this long is removed
TEST_CACHE = Path(os.environ.get("TUNER_TEST_CACHE_DIR")
                  or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "barrel-tuner-tests")


def prune(directory: Path, days: float = PRUNE_DAYS) -> int:
    """Remove the files under `directory` last used (read or written) more than `days` ago; the
    number removed. A removed library is compiled again when a test needs it."""
    cutoff = time.time() - days * 86400
    removed = 0
    for f in directory.rglob("*") if directory.is_dir() else []:
        try:
            st = f.stat()
            if f.is_file() and max(st.st_mtime, st.st_atime) < cutoff:
                f.unlink()
                removed += 1
        except OSError:
            pass
    return removed


def pytest_sessionstart(session: pytest.Session) -> None:
    if "TUNER_CACHE_DIR" not in os.environ:
        if not os.environ.get("PYTEST_XDIST_WORKER"):  # once, in the controlling process
            prune(TEST_CACHE)
        os.environ["TUNER_CACHE_DIR"] = str(TEST_CACHE / "casadi-cache")


FIRST = (
    # The costliest files first, heaviest first (seconds on one of two xdist workers, a loaded
    # machine, Dec 2026), so that per-file distribution (`--dist loadfile`, with
    # `--no-loadscope-reorder`: xdist's default reorder runs the files with the most tests
    # first, which put the one-test files of minutes each last, on one worker) ends both
    # workers together. test_campaign_round.py before the campaign page, on the other worker
    # while the first runs test_supply_direction_effects.py: the page's round 0 replays the same
    # runs and finds their compiled models in the cache (cold, 135-154 s after starting beside
    # it, 70 s after it).
    # A scheduling hint only: a file missing here runs after these, in collection order.
    "tests/api/test_schemathesis_coverage.py",  # ~180 s
    "tests/api/test_campaign_round.py",  # ~80 s (cold compile cache)
    "tests/tuner/test_supply_direction_effects.py",  # ~95-135 s
    "tests/e2e/test_campaign_page_browser.py",  # ~70-250 s
    "tests/tuner/test_calibration.py",  # ~150 s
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
