"""Request bodies that are documents (tuning jobs, calibrations): JSON or YAML.

Accepted content types: `application/json` (also when none is sent) and `application/yaml`,
`application/x-yaml`, `text/yaml`; any other -> 415 problem naming these. A body that does not
parse -> 422 naming the line and column; YAML aliases (``*name``) are refused, so a small body
cannot expand into a huge document; a document must be a mapping with string keys.
"""

from __future__ import annotations

import json
import math
from typing import Any

import yaml
from anyio import to_thread
from starlette.requests import Request

from api.problems import ApiProblem
from models.errors import InvalidInput
from models.yaml_numbers import YamlLoader

JSON_TYPES = ("application/json",)
YAML_TYPES = ("application/yaml", "application/x-yaml", "text/yaml")
ACCEPTED_TYPES = JSON_TYPES + YAML_TYPES


_FAST_LOADER = YamlLoader  # libyaml when PyYAML has it; `1e-3` is a number (YAML 1.2)


def _load_yaml(text: str) -> Any:
    """`yaml.safe_load` through libyaml (~6x faster than pure Python), aliases refused: an alias
    needs a `*`, so only a document with one is scanned for alias events first."""
    if "*" in text:
        for event in yaml.parse(text, Loader=_FAST_LOADER):
            if isinstance(event, yaml.AliasEvent):
                raise yaml.composer.ComposerError(
                    None, None, "YAML aliases (*name) are not accepted", event.start_mark  # type: ignore[arg-type]
                )
    return yaml.load(text, Loader=_FAST_LOADER)  # noqa: S506 - a SafeLoader


def media_type(request: Request) -> str:
    """The request's media type, lower case, without parameters ('' when none is sent)."""
    return request.headers.get("content-type", "").split(";", 1)[0].strip().lower()


def json_numbers(value: Any) -> Any:
    """A copy with integral floats as ints: JSON has one number type and JSON Schema counts
    `2.0` as an integer, so an integer field takes it (the models parse ints strictly)."""
    if isinstance(value, dict):
        return {k: json_numbers(v) for k, v in value.items()}
    if isinstance(value, list):
        return [json_numbers(v) for v in value]
    if isinstance(value, float) and value.is_integer() and abs(value) < 2**63:
        return int(value)
    return value


def _plain(value: Any, path: str) -> Any:
    """Check that a parsed document holds JSON types only (YAML also has dates, bytes, ...)."""
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise InvalidInput(f"{path}.{k}", "mapping keys must be strings")
            _plain(v, f"{path}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _plain(v, f"{path}.{i}")
    elif isinstance(value, float):
        if not math.isfinite(value):
            raise InvalidInput(path, "must be a finite number")
    elif value is not None and not isinstance(value, str | int | bool):
        raise InvalidInput(path, f"{type(value).__name__} is not a JSON value (quote it)")
    return value


def parse_document(raw: bytes, kind: str) -> dict[str, Any]:
    """A JSON or YAML (`kind` 'json' / 'yaml') mapping; `InvalidInput` on field ``body``."""
    if not raw.strip():
        raise InvalidInput("body", "a document is required")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ApiProblem(400, f"the body is not UTF-8: {exc}", slug="malformed-body") from None
    if kind == "json":
        try:
            doc = json.loads(text, parse_constant=_no_constant)
        except json.JSONDecodeError as exc:
            raise InvalidInput(
                "body", f"invalid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}"
            ) from None
    else:
        try:
            doc = _load_yaml(text)
        except yaml.MarkedYAMLError as exc:
            mark = exc.problem_mark or exc.context_mark
            where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
            raise InvalidInput(
                "body", f"invalid YAML{where}: {exc.problem or exc.context or 'syntax error'}"
            ) from None
        except yaml.YAMLError as exc:
            raise InvalidInput("body", f"invalid YAML: {exc}") from None
    if not isinstance(doc, dict):
        raise InvalidInput("body", "must be a mapping (a JSON object)")
    _plain(doc, "body")
    result: dict[str, Any] = json_numbers(doc)
    return result


def _no_constant(name: str) -> Any:
    raise InvalidInput("body", f"invalid JSON: {name} is not a JSON number")


async def read_document(request: Request) -> dict[str, Any]:
    """The request's body as a document (see the module docstring)."""
    kind = media_type(request)
    if kind in ("", *JSON_TYPES):
        parser = "json"
    elif kind in YAML_TYPES:
        parser = "yaml"
    else:
        raise ApiProblem(
            415,
            f"unsupported content type {kind!r}: send one of {', '.join(ACCEPTED_TYPES)}",
            slug="unsupported-media-type",
            headers={"Accept-Post": ", ".join(ACCEPTED_TYPES)},
        )
    raw = await request.body()
    if len(raw) < 4096:  # small documents parse faster than a hop to the thread pool
        return parse_document(raw, parser)
    return await to_thread.run_sync(parse_document, raw, parser)  # keep the event loop free


def document_request_body(
    schema: dict[str, Any], description: str, example: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The OpenAPI `requestBody` of a document route: the same schema (and example, a valid
    document: clients and schemathesis build on it) in every accepted type."""
    media: dict[str, Any] = {"schema": schema}
    if example is not None:
        media["example"] = example
    return {
        "required": True,
        "description": description,
        "content": {t: dict(media) for t in ACCEPTED_TYPES},
    }
