"""Job documents as JSON or YAML; other content types 415; every tuning job under examples/ is
accepted by a server with default settings."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest
import yaml

from api import create_app
from api.bodies import ACCEPTED_TYPES
from api.settings import Settings
from tests.api.conftest import EXAMPLES, TestClient

PROBLEM = "application/problem+json"
QUICK = (EXAMPLES / "quick.yaml").read_bytes()


def problem(r: Any, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body: dict[str, Any] = r.json()
    assert body["status"] == status
    return body


@pytest.mark.parametrize("ctype", ["application/yaml", "application/x-yaml", "text/yaml",
                                   "application/yaml; charset=utf-8", "Text/YAML"])  # fmt: skip
def test_yaml_bodies_are_accepted(client: TestClient, ctype: str) -> None:
    r = client.post("/v1/jobs", content=QUICK, headers={"content-type": ctype})
    assert r.status_code == 202, r.text
    assert r.json()["name"] == "quick"
    assert r.json()["budget"]["max_simulations"] == 1500


def test_json_and_yaml_give_the_same_job(client: TestClient) -> None:
    doc = yaml.safe_load(QUICK)
    a = client.post("/v1/jobs", json=doc).json()
    b = client.post("/v1/jobs", content=QUICK, headers={"content-type": "application/yaml"}).json()
    assert a["budget"] == b["budget"] and a["name"] == b["name"]


def test_yaml_numbers_with_an_exponent_and_no_dot_are_numbers(client: TestClient) -> None:
    # YAML 1.1 (PyYAML) reads `4e3` as a string, and the job used to be refused for it
    text = QUICK.replace(b"max_simulations: 1500", b"max_simulations: 1.5e3")
    assert text != QUICK
    r = client.post("/v1/jobs", content=text, headers={"content-type": "application/yaml"})
    assert r.status_code == 202, r.text
    assert r.json()["budget"]["max_simulations"] == 1500


@pytest.mark.parametrize("ctype", ["text/plain", "application/xml", "multipart/form-data",
                                   "application/x-www-form-urlencoded"])  # fmt: skip
def test_other_content_types_are_415_naming_the_accepted(client: TestClient, ctype: str) -> None:
    body = problem(client.post("/v1/jobs", content=b"{}", headers={"content-type": ctype}), 415)
    for accepted in ACCEPTED_TYPES:
        assert accepted in body["detail"]


def test_bad_yaml_is_422_with_line_and_column(client: TestClient) -> None:
    text = b"name: x\nbudget:\n  max_simulations: [1, 2\n  oops: 3\n"
    body = problem(
        client.post("/v1/jobs", content=text, headers={"content-type": "application/yaml"}), 422
    )
    assert body["errors"][0]["field"] == "body"
    assert "line 4, column" in body["detail"], body["detail"]


def test_bad_json_is_422_with_line_and_column(client: TestClient) -> None:
    body = problem(
        client.post("/v1/jobs", content=b'{\n  "name": x}', headers={"content-type": "application/json"}),
        422,
    )
    assert "line 2, column 11" in body["detail"], body["detail"]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (b"- a\n- b\n", "must be a mapping"),
        (b"a: &x [1]\nb: *x\n", "aliases"),
        (b"name: 2024-01-01\n", "not a JSON value"),
        (b"budget: {max_wall_s: .nan}\n", "finite"),
        (b"", "required"),
    ],
)
def test_yaml_documents_must_be_plain_mappings(client: TestClient, text: bytes, message: str) -> None:
    body = problem(
        client.post("/v1/jobs", content=text, headers={"content-type": "application/yaml"}), 422
    )
    assert message in body["detail"], body["detail"]


def test_yaml_field_errors_name_the_field(client: TestClient) -> None:
    text = b"budget:\n  max_simulations: -3\n"
    body = problem(
        client.post("/v1/jobs", content=text, headers={"content-type": "application/yaml"}), 422
    )
    assert body["errors"][0]["field"] == "body.budget.max_simulations"


# ---------------------------------------------------------------- examples/


def _tuning_jobs() -> list[Path]:
    """Every document under examples/ whose keys are all tuning-job fields (not calibrations,
    scenario documents or recordings)."""
    from tuner.jobspec import JobSpec

    fields = {f.alias or name for name, f in JobSpec.model_fields.items()}
    found = []
    for path in sorted(EXAMPLES.rglob("*")):
        if path.suffix not in (".yaml", ".yml", ".json"):
            continue
        doc = yaml.safe_load(path.read_text())
        if isinstance(doc, dict) and doc and set(doc) <= fields:
            found.append(path)
    return found


def test_examples_hold_tuning_jobs() -> None:
    names = {p.name for p in _tuning_jobs()}
    assert {"quick.yaml", "paper-30m.yaml", "robust.yaml"} <= names, names


@pytest.mark.parametrize("path", _tuning_jobs(), ids=lambda p: str(p.relative_to(EXAMPLES)))
def test_every_example_job_is_accepted_by_a_default_server(
    store: Any, monkeypatch: pytest.MonkeyPatch, path: Path
) -> None:
    for name in list(os.environ):
        if name.startswith("TUNER_"):
            monkeypatch.delenv(name)
    app = create_app(Settings(), store=store)
    ctype = "application/json" if path.suffix == ".json" else "application/yaml"
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.post("/v1/jobs", content=path.read_bytes(), headers={"content-type": ctype})
    assert r.status_code == 202, f"{path.name}: {r.text}"
    asked = yaml.safe_load(path.read_text()).get("budget", {})
    for key, value in asked.items():
        assert r.json()["budget"][key] == value, (path.name, key)


def test_the_documented_example_body_is_accepted(client: TestClient) -> None:
    """The OpenAPI's example of POST /v1/jobs (shown in /docs, the base of schemathesis' body
    cases) is a job the server takes, in every accepted type."""
    content = client.get("/openapi.json").json()["paths"]["/v1/jobs"]["post"]["requestBody"]
    examples = {media: item["example"] for media, item in content["content"].items()}
    assert set(examples) == set(ACCEPTED_TYPES)
    for media, example in examples.items():
        body = yaml.safe_dump(example) if "yaml" in media else None
        r = (client.post("/v1/jobs", content=body, headers={"content-type": media})
             if body is not None else client.post("/v1/jobs", json=example))  # fmt: skip
        assert r.status_code == 202, (media, r.text)
