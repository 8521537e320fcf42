"""YAML numbers read as YAML 1.2 and JSON read them, everything else as PyYAML's safe loader."""

from __future__ import annotations

import pytest
import yaml

from models.scenario import load_scenario, read_document
from models.yaml_numbers import dump_yaml, load_yaml


@pytest.mark.parametrize(
    ("text", "value"),
    [("1e-3", 1e-3), ("4e3", 4000.0), ("+4E3", 4000.0), ("-25e-5", -25e-5), ("1.e5", 1e5), ("1_0e2", 1000.0)],
)
def test_exponents_without_a_dot_are_floats(text: str, value: float) -> None:
    assert yaml.safe_load(f"x: {text}")["x"] != value  # the YAML 1.1 reading this module fixes
    got = load_yaml(f"x: {text}")["x"]
    assert isinstance(got, float) and got == value


@pytest.mark.parametrize("text", ["1.5", "12", "0x10", ".inf", "true", "null", "'1e3'", "1e", "e5", "1e3x", "2026-12-16"])
def test_everything_else_is_read_as_the_safe_loader_reads_it(text: str) -> None:
    assert load_yaml(f"x: {text}") == yaml.safe_load(f"x: {text}")


def test_pyyaml_itself_is_left_as_it_is() -> None:
    load_yaml("x: 1e-3")
    assert yaml.safe_load("x: 1e-3") == {"x": "1e-3"}
    assert yaml.load("x: 1e-3", Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader)) == {"x": "1e-3"}


def test_a_scenario_file_with_exponents_reads_as_numbers(tmp_path) -> None:
    doc = load_scenario("paper-30m").model_dump(mode="json", exclude_none=True)
    doc.pop("friction", None)
    path = tmp_path / "rig.yaml"
    path.write_text(yaml.safe_dump(doc) + "friction: {coulomb_n: 4e2, static_n: 6e2, smoothing_velocity_m_per_s: 5e-4}\n")
    assert read_document(path)["friction"] == {"coulomb_n": 400.0, "static_n": 600.0, "smoothing_velocity_m_per_s": 5e-4}
    fr = load_scenario(path).friction
    assert (fr.coulomb_n, fr.static_n, fr.smoothing_velocity_m_per_s) == (400.0, 600.0, 5e-4)


def test_what_the_dumper_writes_reads_back_the_same() -> None:
    doc = {"name": "1e5", "also": "-2E3", "gain": 1e-3, "n": 4000.0, "text": "12", "plain": "hello"}
    text = dump_yaml(doc)
    assert "'1e5'" in text and "'-2E3'" in text  # PyYAML's own dumper leaves them plain
    assert load_yaml(text) == doc
    assert "'1e5'" not in yaml.safe_dump(doc)
