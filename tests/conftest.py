"""Shared fixtures: a private compile cache so tests never depend on a user's cache."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session", autouse=True)
def _compile_cache(tmp_path_factory: pytest.TempPathFactory) -> None:
    if "TUNER_CACHE_DIR" not in os.environ:
        os.environ["TUNER_CACHE_DIR"] = str(Path(tmp_path_factory.getbasetemp()) / "casadi-cache")
