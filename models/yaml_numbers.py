"""YAML read with numbers as engineers write them.

PyYAML implements YAML 1.1, where a float needs a dot: `1e-3`, `5e-4` and `4e3` are strings
there (so `max_simulations: 4e3` failed as "unable to parse string as an integer"). YAML 1.2 and
JSON read them as numbers; `YamlLoader` does too, and is otherwise PyYAML's safe loader (libyaml's
when PyYAML has it). `YamlDumper` quotes the strings that `YamlLoader` would read as numbers
(`name: '1e3'`), which PyYAML's own dumpers leave plain, so what it writes reads back the same."""

from __future__ import annotations

import re
from typing import Any

import yaml

_BASE: type = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_BASE_DUMPER: type = getattr(yaml, "CSafeDumper", yaml.SafeDumper)

# YAML 1.2 core schema floats PyYAML's 1.1 resolver misses: an exponent without a dot
# (`1e-3`, `+4E3`) and a dot without digits after it (`1.e5`).
_FLOAT_WITHOUT_DOT = re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$")


class YamlLoader(_BASE):
    """PyYAML's safe loader reading `1e-3` as the float 0.001 (see the module docstring)."""


class YamlDumper(_BASE_DUMPER):
    """PyYAML's safe dumper quoting the strings `YamlLoader` reads as numbers."""


for _cls in (YamlLoader, YamlDumper):
    _cls.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_WITHOUT_DOT, list("-+0123456789"))


def load_yaml(text: str) -> Any:
    """Parse one YAML document with `YamlLoader`."""
    return yaml.load(text, Loader=YamlLoader)  # noqa: S506 - a safe loader


def dump_yaml(doc: Any, **options: Any) -> str:
    """`doc` as YAML text that `load_yaml` reads back as `doc` (`options` as `yaml.dump`'s)."""
    return yaml.dump(doc, Dumper=YamlDumper, **options)
