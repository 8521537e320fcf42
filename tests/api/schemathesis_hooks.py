"""Schemathesis hooks of this API (in-process test, and the CLI: `SCHEMATHESIS_HOOKS=
tests.api.schemathesis_hooks schemathesis run ...` from the repository root).

One hook: a schema-valid body refused with 422 is a failure, unless the server's reason is one
of the documented cross-field rules (`api.openapi.CROSS_FIELD_RULES`, in the OpenAPI as
`x-cross-field-rules`): relations between two fields that JSON Schema cannot state. Any other
422 for schema-valid data still fails the run."""

from __future__ import annotations

import json
from typing import Any

import schemathesis

from api.openapi import CROSS_FIELD_RULES

accepted_reasons: list[str] = []
"""The cross-field 422s let through (the in-process test checks they stay a minority)."""


def cross_field_reason(status: int, text: str) -> str | None:
    """The documented rule a 422 problem body names, if any."""
    if status != 422:
        return None
    try:
        errors = json.loads(text).get("errors") or []
    except (ValueError, AttributeError):
        return None
    for error in errors:
        message = str(error.get("message", ""))
        for needle, rule in CROSS_FIELD_RULES:
            if needle in message:
                return rule
    return None


@schemathesis.hook
def filter_failure(ctx: Any, failure: Any, case: Any, response: Any) -> bool:
    if type(failure).__name__ != "RejectedPositiveData":
        return True
    reason = cross_field_reason(response.status_code, response.text)
    if reason is None:
        return True
    accepted_reasons.append(reason)
    return False
