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
