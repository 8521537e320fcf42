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

CROSS_FIELD_RULES: tuple[tuple[str, str], ...] = (
    # (the server's message, what the rule says): relations between two fields that JSON
    # Schema cannot state; a body breaking one is a 422 naming the field although it matches
    # the schema. Listed in the OpenAPI (`x-cross-field-rules`), and the only 422s the
    # schemathesis runs accept for schema-valid bodies (tests/api/schemathesis_hooks.py).
    ("must be below high", "a gain's search bound: low < high"),
    ("must not exceed high", "a variation range: low <= high"),
    ("must lie in [0, 0.2]", "deadband_fraction: 0 <= low <= high <= 0.2"),
    ("integers with 0 <= low <= high", "control_delay_samples as {low, high}: low <= high"),
    ("no friction to scale", "friction_scale needs a base scenario with friction"),
    ("not used with from_calibration", "monte_carlo: base is not used with from_calibration"),
    ("must be below in_place_high_deg", "limits: in_place_low_deg < in_place_high_deg"),
    ("must not be below coulomb_n", "friction: static_n >= coulomb_n"),
    ("must be a whole number of sample_time_s", "duration_s = N * sample_time_s"),
    ("must not exceed 200000 samples", "duration_s / sample_time_s <= 200000"),
    ("not a path into the scenario", "a calibration result's parameter names a number of its scenario"),
    ("no such field in the scenario", "a calibration result's parameter names a number of its scenario"),
    ("not a numeric field", "a calibration result's parameter names a number of its scenario"),
    ("needs ci95", "a calibration result's ci95: [low, high] with low <= high"),
    ("out of range:", "numbers whose products overflow a float (duration_s / sample_time_s, "
     "gains so large the stability certificate overflows)"),
)


CALIBRATION_RESULT_SCHEMA: dict[str, Any] = {
    "title": "CalibrationResult",
    "description": "What a tuning job reads of a `tuner calibrate` result (calibration/v1): the "
    "fitted scenario, and per fitted parameter (its path in the scenario) the 95 % interval.",
    "type": "object",
    "required": ["schema", "scenario", "parameters"],
    "properties": {
        "schema": {"type": "string", "const": "calibration/v1"},
        "scenario": {"$ref": REF.format(model="Scenario")},
        "parameters": {
            "type": "object",
            "additionalProperties": {
                "type": "object",
                "required": ["ci95"],
                "properties": {
                    "ci95": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}
                },
            },
        },
    },
}


def _add_schemas(target: dict[str, Any], schemas: dict[str, Any]) -> None:
    for name, schema in schemas.items():
        if name in target and target[name] != schema:
            raise RuntimeError(f"two different OpenAPI schemas named {name!r}")
        target[name] = schema


def _ref(name: str) -> dict[str, str]:
    return {"$ref": REF.format(model=name)}


def scenario_ref_schema() -> dict[str, Any]:
    """A scenario as a request field: a preset name or a whole scenario document."""
    from models.scenario import PRESET_NAMES

    return {
        "anyOf": [
            {"type": "string", "enum": list(PRESET_NAMES), "description": "a preset name"},
            _ref("Scenario"),
        ]
    }


def scenario_schemas() -> dict[str, Any]:
    """`Scenario` (the document) and the schemas it refers to, from `models.scenario`."""
    from models.scenario import Scenario

    schema = Scenario.model_json_schema(mode="validation", ref_template=REF)
    defs = schema.pop("$defs", {})
    return {**defs, "Scenario": schema}


def gain_names(controller: str) -> tuple[list[str], list[str]]:
    """(required, optional) gain names of `controller` (the controller law's own lists)."""
    from tuner.gains import law

    spec = law(controller)
    optional = [g for g in spec.all_gains if g in spec.optional]
    return [g for g in spec.all_gains if g not in spec.optional], optional


def bare_gains_schema(controller: str, *, all_required: bool) -> dict[str, Any]:
    """`{name: number}` with exactly `controller`'s gain names (`phi_b` > 0)."""
    required, optional = gain_names(controller)
    props: dict[str, Any] = {}
    for g in required + optional:
        props[g] = {"type": "number", "exclusiveMinimum": 0} if g == "phi_b" else {"type": "number"}
    out: dict[str, Any] = {
        "type": "object",
        "title": f"Gains_{controller}",
        "properties": props,
        "additionalProperties": False,
    }
    if all_required:
        out["required"] = required
    return out


def _controllers() -> list[str]:
    from typing import get_args

    from api.schemas import ControllerName

    return list(get_args(ControllerName))


def job_spec_schemas(settings: Settings) -> dict[str, Any]:
    """`JobSpec` (from `tuner.jobspec`, the one definition) made exact for this server: one
    variant per controller with that controller's gain names in `bounds`, `fixed` and
    `warm_start`; scenarios are preset names or scenario documents; the budget's maxima are
    the server's caps (policy `reject`)."""
    import copy

    from tuner.jobspec import JobSpec

    base = JobSpec.model_json_schema(by_alias=True, ref_template=REF)
    defs = base.pop("$defs", {})
    scenario = scenario_ref_schema()
    props = base["properties"]
    props["scenarios"]["items"] = scenario
    defs["Validation"]["properties"]["scenarios"]["items"] = scenario
    mc = defs["MonteCarlo"]["properties"]
    mc["base"] = {**scenario, "default": mc["base"].get("default")}
    mc["from_calibration"] = {
        "anyOf": [_ref("CalibrationResult"), {"type": "null"}],
        "default": None,
        "description": "a calibration result (calibration/v1) given inline: the service reads no files",
    }
    defs["CalibrationResult"] = CALIBRATION_RESULT_SCHEMA
    if settings.budget_policy == "reject":
        budget = defs["Budget"]["properties"]
        budget["max_simulations"]["maximum"] = min(
            budget["max_simulations"].get("maximum", settings.max_simulations),
            settings.max_simulations,
        )
        budget["max_wall_s"]["maximum"] = min(
            budget["max_wall_s"].get("maximum", settings.max_wall_s), settings.max_wall_s
        )
    variants = []
    out: dict[str, Any] = {**defs}
    for c in _controllers():
        v = copy.deepcopy(base)
        v["title"] = f"JobSpec_{c}"
        vp = v["properties"]
        vp["controller"] = {"type": "string", "const": c, **({"default": c} if c == "absmc" else {})}
        names = bare_gains_schema(c, all_required=False)
        vp["bounds"] = {
            "type": "object",
            "properties": {g: _ref("Bound") for g in names["properties"]},
            "additionalProperties": False,
        }
        vp["fixed"] = {**names, "title": f"Fixed_{c}"}
        vp["warm_start"] = {"type": "array", "items": {**names, "title": f"WarmStart_{c}"}}
        if c != "absmc":
            v["required"] = sorted({*v.get("required", []), "controller"})
        out[f"JobSpec_{c}"] = v
        variants.append(_ref(f"JobSpec_{c}"))
    out["JobSpec"] = {
        "title": "JobSpec",
        "x-cross-field-rules": [rule for _, rule in CROSS_FIELD_RULES],
        "description": base.get("description")
        or "A tuning job: what to tune, on what, within which budget (every field has a default).",
        "oneOf": variants,
    }
    return {**scenario_schemas(), **out}


def simulate_request_schemas() -> dict[str, Any]:
    """`SimulateRequest` with the controller -> gains relation: one variant per controller
    (bare gains or a gain-set document with that controller's gain names), and one without
    `controller`, where a gain-set document's own controller (else absmc) decides."""
    from api.schemas import SimulateRequest

    base = SimulateRequest.model_json_schema(ref_template=REF)
    base.pop("$defs", None)
    props = base["properties"]
    props["scenario"] = {**scenario_ref_schema(), "description": props["scenario"].get("description")}

    def document(c: str, controller: dict[str, Any] | None) -> dict[str, Any]:
        doc: dict[str, Any] = {
            "type": "object",
            "title": f"GainSetDocument_{c}",
            "properties": {
                "schema": {"enum": ["gainset/v1", None]},
                "gains": bare_gains_schema(c, all_required=True),
            },
            "required": ["gains"],
            "additionalProperties": True,
        }
        if controller is not None:  # else any value: the request's controller decides
            doc["properties"]["controller"] = controller
            if "const" in controller:
                doc["required"] = ["gains", "controller"]
            else:  # null or absent
                doc["properties"]["controller"] = {"type": "null"}
        return doc

    variants: dict[str, Any] = {}
    for c in _controllers():
        v = {**base, "title": f"SimulateRequest_{c}", "properties": dict(props)}
        v["properties"]["controller"] = {"type": "string", "const": c}
        v["properties"]["gains"] = {
            "anyOf": [bare_gains_schema(c, all_required=True), document(c, None)]
        }
        v["required"] = sorted({*base.get("required", []), "controller"})
        variants[f"SimulateRequest_{c}"] = v
    implicit = {**base, "title": "SimulateRequest_from_gains", "properties": dict(props)}
    implicit["properties"]["controller"] = {"type": "null"}
    implicit["properties"]["gains"] = {
        "anyOf": [
            bare_gains_schema("absmc", all_required=True),
            document("absmc", {"type": "null"}),  # a document without controller: absmc
            *(document(c, {"type": "string", "const": c}) for c in _controllers()),
        ]
    }
    variants["SimulateRequest_from_gains"] = implicit
    # the last variant also covers a request without `controller` (absent, not only null)
    return {
        **variants,
        "SimulateRequest": {
            "title": "SimulateRequest",
            "x-cross-field-rules": [rule for _, rule in CROSS_FIELD_RULES],
            "description": "Simulate one gain set on one scenario.",
            "oneOf": [_ref(name) for name in variants],
            "examples": base.get("examples", []),
        },
    }


JOB_OPERATIONS = {  # link name -> (path, method) of an operation on one job
    "GetJob": ("/v1/jobs/{job_id}", "get"),
    "GetResult": ("/v1/jobs/{job_id}/result", "get"),
    "GetPlot": ("/v1/jobs/{job_id}/plot.png", "get"),
    "GetEvents": ("/v1/jobs/{job_id}/events", "get"),
    "CancelJob": ("/v1/jobs/{job_id}/cancel", "post"),
}


def _add_links(doc: dict[str, Any]) -> None:
    """OpenAPI links from the operations that return job ids to the operations on one job, so
    clients (and schemathesis' stateful phase) follow real ids."""
    paths = doc.get("paths", {})

    def links(pointer: str) -> dict[str, Any]:
        out = {}
        for name, (path, method) in JOB_OPERATIONS.items():
            operation = paths.get(path, {}).get(method)
            if operation is not None and "operationId" in operation:
                out[name] = {
                    "operationId": operation["operationId"],
                    "parameters": {"job_id": f"$response.body#{pointer}"},
                    "description": f"{method.upper()} {path} of this job",
                }
        return out

    sources = [
        ("/v1/jobs", "post", ("200", "202"), "/id"),
        ("/v1/jobs/{job_id}", "get", ("200",), "/id"),
        ("/v1/jobs/{job_id}/cancel", "post", ("200", "202"), "/id"),
    ]
    for path, method, codes, pointer in sources:
        operation = paths.get(path, {}).get(method)
        if operation is None:
            continue
        for code in codes:
            response = operation.get("responses", {}).get(code)
            if response is not None:
                response["links"] = links(pointer)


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
    _add_links(doc)
    components = doc.setdefault("components", {})
    schemas = components.setdefault("schemas", {})
    _add_schemas(schemas, job_spec_schemas(settings))
    schemas.update(simulate_request_schemas())  # replaces FastAPI's looser one
    if settings.auth_enabled:
        components.setdefault("securitySchemes", {}).update(
            {
                "ApiKeyAuth": {"type": "apiKey", "in": "header", "name": "X-API-Key"},
                "BearerAuth": {"type": "http", "scheme": "bearer"},
            }
        )
        doc["security"] = [{"ApiKeyAuth": []}, {"BearerAuth": []}]
    return doc
