"""The OpenAPI document: FastAPI's, plus what FastAPI cannot infer (problem+json errors, the
security schemes, the job spec's schema with the server's caps, links between operations)."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from api.auth import AUTH_EXEMPT_PATHS
from api.problems import PROBLEM_MEDIA_TYPE
from api.settings import Settings

REF = "#/components/schemas/{model}"


def _add_schemas(target: dict[str, Any], schemas: dict[str, Any]) -> None:
    for name, schema in schemas.items():
        if name in target and target[name] != schema:
            raise RuntimeError(f"two different OpenAPI schemas named {name!r}")
        target[name] = schema


def job_spec_schemas(settings: Settings) -> dict[str, Any]:
    """`JobSpec` and the schemas it refers to, from `tuner.jobspec` (the one definition)."""
    from tuner.jobspec import JobSpec

    schema = JobSpec.model_json_schema(by_alias=True, ref_template=REF)
    defs = schema.pop("$defs", {})
    return {**defs, "JobSpec": schema}


def build_openapi(app: FastAPI, settings: Settings) -> dict[str, Any]:
    """The app's OpenAPI document, made to say exactly what the server does."""
    doc = get_openapi(
        title=app.title, version=app.version, description=app.description, routes=app.routes
    )
    problem_ref = {"$ref": "#/components/schemas/Problem"}
    for path, item in doc.get("paths", {}).items():
        for operation in item.values():
            responses = operation.setdefault("responses", {})
            for code, response in responses.items():
                if code.isdigit() and int(code) >= 400:
                    response["content"] = {PROBLEM_MEDIA_TYPE: {"schema": problem_ref}}
            if settings.auth_enabled:
                if path in AUTH_EXEMPT_PATHS:
                    operation["security"] = []
                else:
                    responses.setdefault(
                        "401",
                        {
                            "description": "Unauthorized",
                            "content": {PROBLEM_MEDIA_TYPE: {"schema": problem_ref}},
                        },
                    )
    components = doc.setdefault("components", {})
    _add_schemas(components.setdefault("schemas", {}), job_spec_schemas(settings))
    if settings.auth_enabled:
        components.setdefault("securitySchemes", {}).update(
            {
                "ApiKeyAuth": {"type": "apiKey", "in": "header", "name": "X-API-Key"},
                "BearerAuth": {"type": "http", "scheme": "bearer"},
            }
        )
        doc["security"] = [{"ApiKeyAuth": []}, {"BearerAuth": []}]
    return doc
