"""Schemathesis hooks of this API (in-process test, and the CLI: `SCHEMATHESIS_HOOKS=
tests.api.schemathesis_hooks schemathesis run ...` from the repository root).

A YAML serializer: the server reads YAML numbers as YAML 1.2 does (`1e5` is a number), while
schemathesis' stock serializer (PyYAML, YAML 1.1) leaves a generated string `1e5` plain; bodies
are written with `models.yaml_numbers.dump_yaml`, which quotes it.

One hook: a schema-valid body refused with 422 is a failure, unless the server's reason is one
of the documented cross-field rules (`api.openapi.CROSS_FIELD_RULES`, in the OpenAPI as
`x-cross-field-rules`): relations between two fields that JSON Schema cannot state. Any other
422 for schema-valid data still fails the run."""

from __future__ import annotations

import hashlib
import json
import re
from collections import Counter
from typing import Any

import schemathesis

from api.bodies import YAML_TYPES
from api.openapi import CROSS_FIELD_RULES
from models.yaml_numbers import dump_yaml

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


@schemathesis.serializer(*YAML_TYPES)
def yaml_body(ctx: Any, value: Any) -> bytes:
    return value if isinstance(value, bytes) else dump_yaml(value).encode()


@schemathesis.hook
def filter_failure(ctx: Any, failure: Any, case: Any, response: Any) -> bool:
    if type(failure).__name__ != "RejectedPositiveData":
        return True
    reason = cross_field_reason(response.status_code, response.text)
    if reason is None:
        return True
    accepted_reasons.append(reason)
    return False


# ---------------------------------------------------------------- the coverage phase's repeats

CONTROLLER_FIELDS = frozenset({"controller", "bounds", "fixed", "warm_start", "gains"})
"""Top-level body fields whose schema differs between the per-controller variants (the `oneOf`
of JobSpec and SimulateRequest); every other field has the same schema in every variant."""

FULL_MEDIA_TYPES = frozenset({None, "application/json", "multipart/form-data"})
"""Media types whose coverage cases are all sent. The YAML types (`application/yaml` and its two
aliases, one parser: `api.bodies.YAML_TYPES`) carry the same documents; each gets one case per
coverage scenario and generation mode (about 30 per operation), as long as the server parses
YAML in pure Python (~13 ms a 2.5 KB body here: 54 000 of the 72 000 coverage cases of
POST /v1/jobs are YAML, ~8 min of the in-process run)."""

_VARIANT = re.compile(r"^/oneOf/\d+")
_TOP_FIELD = re.compile(r"^/oneOf/\d+/properties/([^/]+)")
_DESCRIBED_FIELD = re.compile(r"^Object with valid '([^']+)' value")


class CoverageRepeats:
    """A `filter_case` hook (register it on one schema: `schema.hook("filter_case")(CoverageRepeats())`) that
    sends each distinct coverage case of a document body once. Two repeats are dropped:

    - the same mutation of a controller-independent field (a scenario, `variations`,
      `validation`, `budget`, ...) under each per-controller variant of JobSpec (4 variants) and
      SimulateRequest (5): it is sent in the first variant that generates it; mutations of the
      controller-dependent fields (`CONTROLLER_FIELDS`) are sent in every variant;
    - the same document again under another media type than JSON (`FULL_MEDIA_TYPES`).

    Counts what the coverage phase generated and what it sent, per operation and media type
    (`send_all`: counts only, every case is sent). Other phases are not touched."""

    def __init__(self, *, send_all: bool = False) -> None:
        self.send_all = send_all
        self.seen: set[tuple[Any, ...]] = set()
        self.generated: Counter[tuple[str, str | None]] = Counter()
        self.sent: Counter[tuple[str, str | None]] = Counter()

    def _mutated_field(self, location: str, description: str) -> str | None:
        if m := _TOP_FIELD.match(location):
            return m.group(1)
        if location == "" and (m := _DESCRIBED_FIELD.match(description)):
            return m.group(1)
        return None

    def key(self, case: Any) -> tuple[Any, ...]:
        data = case.meta.phase.data
        location, description = data.location or "", data.description
        body = case.body
        field = self._mutated_field(location, description)
        variant_free = field is not None and field not in CONTROLLER_FIELDS
        if variant_free and isinstance(body, dict):
            body = {k: v for k, v in body.items() if k not in CONTROLLER_FIELDS}
            location = _VARIANT.sub("", location)
        else:  # sent in every variant: the key keeps the variant
            variant_free = False
        return (
            case.operation.label,
            case.media_type if case.media_type in FULL_MEDIA_TYPES else "document",
            location,
            description,
            str(data.scenario),
            case.meta.generation.mode.value,
            case.method,
            json.dumps(body, sort_keys=True, default=repr) if variant_free else id(case),
        )

    def __call__(self, ctx: Any, case: Any) -> bool:
        meta = getattr(case, "meta", None)
        if meta is None or meta.phase.name.value != "coverage":
            return True
        where = (case.operation.label, case.media_type)
        self.generated[where] += 1
        if self.send_all:
            pass
        elif case.media_type not in FULL_MEDIA_TYPES:
            sample = ("sample", *where, str(meta.phase.data.scenario), meta.generation.mode.value)
            if sample in self.seen:
                return False
            self.seen.add(sample)
        else:
            key = self.key(case)
            if key in self.seen:
                return False
            self.seen.add(key)
        self.sent[where] += 1
        return True


def unique_idempotency_key(ctx: Any, case: Any) -> Any:
    """A `map_case` hook (register it on one schema: `schema.hook("map_case")(...)`): a coverage
    case that sends an `Idempotency-Key` gets one derived from its own body. The coverage phase
    builds every body mutation on one template, headers included; with the template's one key,
    every accepted body after the first is a replay with another body, refused by design (409),
    so the body would never be judged. The header is still sent, and its own mutations (missing,
    wrong type, too long, ...) are left as generated."""
    meta = getattr(case, "meta", None)
    headers = case.headers
    if meta is None or meta.phase.name.value != "coverage" or not headers:
        return case
    key = next((k for k in headers if k.lower() == "idempotency-key"), None)
    data = meta.phase.data
    if key is None or data.parameter_location is not None and data.parameter_location.value == "header":
        return case
    body = json.dumps(case.body, sort_keys=True, default=repr)
    digest = hashlib.sha256(f"{case.media_type}\0{body}".encode()).hexdigest()[:32]
    headers[key] = f"{headers[key]}-{digest}"[:200]
    return case
