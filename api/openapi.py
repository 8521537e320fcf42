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
    ("only with kind nominal", "aggregation: worst_within and nominal_scenarios only with kind nominal"),
    ("not more than the job's scenarios", "aggregation.nominal_scenarios <= the number of scenarios"),
    ("must lie in [0, 0.2]", "deadband_fraction: 0 <= low <= high <= 0.2"),
    ("integers with 0 <= low <= high", "control_delay_samples as {low, high}: low <= high"),
    ("no friction to scale", "friction_scale needs a base scenario with friction"),
    ("not used with from_calibration", "monte_carlo: base is not used with from_calibration"),
    ("must be below in_place_high_deg", "limits: in_place_low_deg < in_place_high_deg"),
    ("must not be below coulomb_n", "friction: static_n >= coulomb_n"),
    ("must be a whole number of sample_time_s", "duration_s = N * sample_time_s"),
    ("must stay > 0 over the run", "truth_factors' drift rates: 1 + rate * duration_s > 0"),
    ("must not exceed 200000 samples", "duration_s / sample_time_s <= 200000"),
    ("not a path into the scenario", "a calibration result's parameter names a number of its scenario"),
    ("no such field in the scenario", "a calibration result's parameter names a number of its scenario"),
    ("not a numeric field", "a calibration result's parameter names a number of its scenario"),
    ("needs ci95", "a calibration result's ci95: [low, high] with low <= high"),
    ("out of range:", "numbers whose products overflow a float (duration_s / sample_time_s, "
     "gains so large the stability certificate overflows)"),
    # calibrations (docs/calibration.md): what relates a parameter path, its bounds and the
    # base scenario, and a run's CSV text to the base's sample time
    ("must be positive with log: true", "a calibration bound with log: true: 0 < low"),
    ("is named twice", "a calibration's run names: each once over runs and holdout"),
    ("no such run", "every run a calibration spec names has its file"),
    ("not named in the spec's runs or holdout", "every uploaded file is a run the spec names"),
    ("could be any of the runs", "an uploaded file's name picks one run"),
    ("gives an invalid scenario", "a calibration's bounds keep the base scenario valid"),
    ("does not enter the plant", "a calibrated parameter is one the replayed plant depends on"),
    ("in the plant (only their product is seen)", "two calibrated parameters are not one product"),
    ("enters the plant nonlinearly", "a calibrated parameter enters the plant linearly"),
    ("cannot be varied around the reference point", "a calibrated parameter can vary in its bounds"),
    ("no valid scenario within the bounds", "a calibration's bounds hold a valid scenario"),
    ("a replay does not depend on", "an integer calibrated parameter is control_delay_samples"),
    ("must be whole numbers", "control_delay_samples' calibration bounds are integers"),
    ("must lie within 0..", "control_delay_samples' calibration bounds lie in 0..5"),
    ("removes the spool state", "valve.time_constant_s' calibration bounds stay above 0"),
    ("name at least one continuous parameter", "a calibration fits a continuous parameter"),
    (", row ", "a run's CSV text is a recording at the base's sample time: a header naming t_s, "
     "command_m3_per_s, angle_deg; at least 100 numeric rows; t_s = k * sample_time_s from 0"),
    # campaigns (docs/campaign.md)
    ("the tuning fragment merged over the campaign's defaults",
     "a campaign's tuning fragment, merged over the round's defaults, is a valid JobSpec"),
    ("needs a file name", "every uploaded run part has a file name (the run's name)"),
    ("a run's file name is", "an uploaded run's file name: letters, digits, . _ -, ending in .csv"),
    ("needs ?name=", "a text/csv run upload names the run: ?name=NAME.csv"),
    ("is not UTF-8 text", "a run's CSV file is UTF-8 text"),
    ("unexpected part", "a run upload's parts are named run"),
    ("the campaign has no runs yet", "a round needs the campaign's runs uploaded first"),
    ("not uploaded yet", "a round needs the campaign's holdout runs uploaded"),
    ("leaves no run to fit", "a round needs a run that is not held out"),
    ("found no gains it can call safe", "a round's gains exist when it found gains it calls safe"),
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
        # FastAPI leaves out null defaults (and null fields of a default) that pydantic writes.
        if name in target and _without_null_defaults(target[name]) != _without_null_defaults(schema):
            raise RuntimeError(f"two different OpenAPI schemas named {name!r}")
        target[name] = schema


def _without_null_defaults(schema: Any, in_default: bool = False) -> Any:
    """`schema` without `"default": null` and, inside a default value, without null fields."""
    if isinstance(schema, dict):
        return {k: _without_null_defaults(v, in_default or k == "default") for k, v in schema.items()
                if not ((k == "default" or in_default) and v is None)}
    if isinstance(schema, list):
        return [_without_null_defaults(v, in_default) for v in schema]
    return schema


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


def calibration_schemas() -> dict[str, Any]:
    """The calibration spec (`tuner.calibrate.CalibrationSpec`, the one definition) as the two
    body forms of POST /v1/calibrations take it: `CalibrationRequest` (runs and holdout inline,
    `{name: CSV text}`) and `CalibrationUpload` (multipart: the spec, `CalibrationSpec`, runs
    named by file, plus one text part per run)."""
    import json

    from tuner.calibrate import CalibrationSpec

    renames = {"Noise": "CalibrationNoise", "ParameterBound": "CalibrationBound"}
    text = json.dumps(CalibrationSpec.model_json_schema(ref_template=REF))
    for old, new in renames.items():
        text = text.replace(f'"{REF.format(model=old)}"', f'"{REF.format(model=new)}"')
    spec = json.loads(text)
    defs = {renames[k]: {**v, "title": renames[k]} for k, v in spec.pop("$defs", {}).items()}
    spec["properties"]["base"] = {
        **scenario_ref_schema(),
        "default": "paper-30m",
        "description": "the model before calibration: a preset name or a scenario document",
    }
    spec["x-cross-field-rules"] = [rule for _, rule in CROSS_FIELD_RULES]
    csv = {"type": "string", "description": "the run's CSV text (docs/calibration.md)"}
    request = json.loads(json.dumps(spec))
    request["title"] = "CalibrationRequest"
    request["description"] = (
        "A calibration job with its recorded runs inline: `runs` (fitted) and `holdout` "
        "(replayed only) map each run's name to its CSV text."
    )
    request["properties"]["runs"] = {
        "type": "object", "additionalProperties": csv, "minProperties": 1,
        "description": "fitted runs: name -> CSV text",
    }  # fmt: skip
    request["properties"]["holdout"] = {
        "type": "object", "additionalProperties": csv, "default": {},
        "description": "held-out runs (replayed with the result, never fitted): name -> CSV text",
    }  # fmt: skip
    upload = {
        "title": "CalibrationUpload",
        "type": "object",
        "required": ["spec"],
        "properties": {"spec": _ref("CalibrationSpec")},
        "additionalProperties": {
            "type": "string",
            "description": "one run's CSV text; the part's name is the run's name in the spec",
        },
        "description": "`spec`: the calibration spec as `tuner calibrate` reads it (JSON or "
        "YAML; runs named by file); every other part is the CSV of one run it names.",
    }
    return {**defs, "CalibrationSpec": spec, "CalibrationRequest": request, "CalibrationUpload": upload}


def campaign_schemas() -> dict[str, Any]:
    """`CampaignRequest` (the campaign.yaml fields, `tuner.campaign.CampaignSpec`, the one
    definition; `base` a preset name or a scenario document) and `CampaignRunUpload` (the
    multipart form of a run upload)."""
    from tuner.campaign import CampaignSpec

    spec = CampaignSpec.model_json_schema(ref_template=REF)
    defs = spec.pop("$defs", {})
    spec["title"] = "CampaignRequest"
    spec["properties"]["base"] = {**scenario_ref_schema(),
                                  "description": "the rig before calibration: a preset name or a scenario document"}
    spec["properties"]["tuning"] = {
        **spec["properties"]["tuning"], "type": "object",
        "description": "a job-spec fragment (JobSpec fields) merged over the round's defaults, "
        "e.g. {constraints: {u_tv_max: 0.2}} or {budget: {max_wall_s: 60}}",
    }  # fmt: skip
    spec["x-cross-field-rules"] = [rule for _, rule in CROSS_FIELD_RULES]
    upload = {
        "title": "CampaignRunUpload",
        "type": "object",
        "required": ["run"],
        "properties": {"run": {"type": "array", "minItems": 1, "items": {"type": "string", "format": "binary"},
                               "description": "one part per run: a CSV file whose file name is the run's"}},
    }  # fmt: skip
    return {**defs, "CampaignRequest": spec, "CampaignRunUpload": upload}


CAMPAIGN_OPERATIONS = {  # link name -> (path, method) of an operation on one campaign
    "GetCampaign": ("/v1/campaigns/{campaign_id}", "get"),
    "ListCampaignRuns": ("/v1/campaigns/{campaign_id}/runs", "get"),
    "UploadCampaignRuns": ("/v1/campaigns/{campaign_id}/runs", "post"),
    "ListRounds": ("/v1/campaigns/{campaign_id}/rounds", "get"),
    "StartRound": ("/v1/campaigns/{campaign_id}/rounds", "post"),
}

ROUND_OPERATIONS = {  # the same for one round (campaign_id and n)
    "GetRound": ("/v1/campaigns/{campaign_id}/rounds/{n}", "get"),
    "GetRoundGains": ("/v1/campaigns/{campaign_id}/rounds/{n}/gains", "get"),
    "GetRoundResult": ("/v1/campaigns/{campaign_id}/rounds/{n}/result", "get"),
    "GetRoundPlot": ("/v1/campaigns/{campaign_id}/rounds/{n}/plot.png", "get"),
    "GetRoundReport": ("/v1/campaigns/{campaign_id}/rounds/{n}/report", "get"),
    "GetRoundEvents": ("/v1/campaigns/{campaign_id}/rounds/{n}/events", "get"),
    "CancelRound": ("/v1/campaigns/{campaign_id}/rounds/{n}/cancel", "post"),
}


def _add_campaign_links(doc: dict[str, Any]) -> None:
    """Links from the operations that return a campaign (a round) to those on it."""
    paths = doc.get("paths", {})

    def links(targets: dict[str, tuple[str, str]], params: dict[str, str]) -> dict[str, Any]:
        out = {}
        for name, (path, method) in targets.items():
            operation = paths.get(path, {}).get(method)
            if operation is not None and "operationId" in operation:
                out[name] = {"operationId": operation["operationId"], "parameters": dict(params),
                             "description": f"{method.upper()} {path}"}  # fmt: skip
        return out

    campaign = links(CAMPAIGN_OPERATIONS, {"campaign_id": "$response.body#/id"})
    rnd = links(ROUND_OPERATIONS, {"campaign_id": "$response.body#/campaign_id", "n": "$response.body#/round"})
    sources = [
        ("/v1/campaigns", "post", ("200", "201"), campaign),
        ("/v1/campaigns/{campaign_id}", "get", ("200",), campaign),
        ("/v1/campaigns/{campaign_id}/rounds", "post", ("200", "202"), rnd),
        ("/v1/campaigns/{campaign_id}/rounds/{n}", "get", ("200",), rnd),
        ("/v1/campaigns/{campaign_id}/rounds/{n}/cancel", "post", ("200", "202"), rnd),
    ]
    for path, method, codes, found in sources:
        operation = paths.get(path, {}).get(method)
        for code in codes:
            response = (operation or {}).get("responses", {}).get(code)
            if response is not None:
                response["links"] = found


JOB_OPERATIONS = {  # link name -> (path, method) of an operation on one job
    "GetJob": ("/v1/jobs/{job_id}", "get"),
    "GetResult": ("/v1/jobs/{job_id}/result", "get"),
    "GetPlot": ("/v1/jobs/{job_id}/plot.png", "get"),
    "GetEvents": ("/v1/jobs/{job_id}/events", "get"),
    "CancelJob": ("/v1/jobs/{job_id}/cancel", "post"),
}


CALIBRATION_OPERATIONS = {  # the same for one calibration
    "GetCalibration": ("/v1/calibrations/{calibration_id}", "get"),
    "GetCalibrationResult": ("/v1/calibrations/{calibration_id}/result", "get"),
    "GetCalibrationPlot": ("/v1/calibrations/{calibration_id}/plot.png", "get"),
    "GetCalibrationEvents": ("/v1/calibrations/{calibration_id}/events", "get"),
    "CancelCalibration": ("/v1/calibrations/{calibration_id}/cancel", "post"),
}


def _add_links(doc: dict[str, Any]) -> None:
    """OpenAPI links from the operations that return job (calibration) ids to the operations
    on one job (calibration), so clients (and schemathesis' stateful phase) follow real ids."""
    paths = doc.get("paths", {})

    def links(pointer: str, targets: dict[str, tuple[str, str]], param: str) -> dict[str, Any]:
        out = {}
        for name, (path, method) in targets.items():
            operation = paths.get(path, {}).get(method)
            if operation is not None and "operationId" in operation:
                out[name] = {
                    "operationId": operation["operationId"],
                    "parameters": {param: f"$response.body#{pointer}"},
                    "description": f"{method.upper()} {path} of this {param.removesuffix('_id')}",
                }
        return out

    job, calibration = (JOB_OPERATIONS, "job_id"), (CALIBRATION_OPERATIONS, "calibration_id")
    sources = [
        ("/v1/jobs", "post", ("200", "202"), "/id", job),
        ("/v1/jobs/{job_id}", "get", ("200",), "/id", job),
        ("/v1/jobs/{job_id}/cancel", "post", ("200", "202"), "/id", job),
        ("/v1/calibrations", "post", ("200", "202"), "/id", calibration),
        ("/v1/calibrations/{calibration_id}", "get", ("200",), "/id", calibration),
        ("/v1/calibrations/{calibration_id}/cancel", "post", ("200", "202"), "/id", calibration),
    ]
    for path, method, codes, pointer, (targets, param) in sources:
        operation = paths.get(path, {}).get(method)
        if operation is None:
            continue
        for code in codes:
            response = operation.get("responses", {}).get(code)
            if response is not None:
                response["links"] = links(pointer, targets, param)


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
    _add_campaign_links(doc)
    components = doc.setdefault("components", {})
    schemas = components.setdefault("schemas", {})
    _add_schemas(schemas, job_spec_schemas(settings))
    _add_schemas(schemas, calibration_schemas())
    _add_schemas(schemas, campaign_schemas())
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
