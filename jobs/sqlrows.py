"""What the SQL stores (`jobs.sqlstore`, `jobs.campaignstore`) share: JSON documents as stored,
page cursors, the job columns read without the large `inputs`."""

from __future__ import annotations

import json
import re
from typing import Any

from jobs.errors import InvalidCursor
from jobs.schema import jobs
from models.errors import InvalidInput

_CURSOR_PREFIX = "j1."
CURSOR_PATTERN = r"^j1\.[0-9]{1,18}$"
"""The form of a page cursor: ``j1.`` and the sequence number of the previous page's last row."""

JOB_COLUMNS = [c for c in jobs.c if c.name != "inputs"]
"""Every column of `jobs` but `inputs` (large; read by `SqlJobStore.inputs` only)."""


def dumps(obj: Any) -> str:
    """Compact JSON, NaN refused."""
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


def json_doc(value: Any, field: str) -> Any:
    """A JSON-normalised copy of `value`; `InvalidInput(field)` if it is not JSON (NaN included)."""
    try:
        return json.loads(dumps(value))
    except (TypeError, ValueError) as e:
        raise InvalidInput(field, f"not JSON-serialisable: {e}") from None


def encode_cursor(seq: int) -> str:
    return f"{_CURSOR_PREFIX}{seq}"


def decode_cursor(cursor: str) -> int:
    if not isinstance(cursor, str) or not re.fullmatch(CURSOR_PATTERN, cursor):
        raise InvalidCursor()
    return int(cursor.removeprefix(_CURSOR_PREFIX))
