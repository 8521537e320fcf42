"""The suite's own compile cache (tests/conftest.py): kept between sessions, pruned of what no
session used for `PRUNE_DAYS`."""

from __future__ import annotations

import os
import time
from pathlib import Path

from tests.conftest import PRUNE_DAYS, prune


def test_prune_removes_only_what_was_not_used_for_the_days(tmp_path: Path) -> None:
    old, recent, read = tmp_path / "old.so", tmp_path / "index" / "recent", tmp_path / "read.so"
    recent.parent.mkdir()
    for f in (old, recent, read):
        f.write_text("x")
    past = time.time() - (PRUNE_DAYS + 1) * 86400
    os.utime(old, (past, past))
    os.utime(read, (time.time(), past))  # written long ago, read lately: kept
    assert prune(tmp_path) == 1
    assert not old.exists() and recent.exists() and read.exists()
    assert prune(tmp_path / "missing") == 0
