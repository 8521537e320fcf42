"""Gain sets as user input: bare `{name: value}` objects or whole gain-set documents."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.controllers import CONTROLLERS, ControllerLaw
from models.errors import InvalidInput

PAPER_SIMULATION_GAINS = {"k1": 400.0, "k2": 250.0, "k3": 200.0, "c1": 120.0, "c2": 100.0,
                          "tau2": 0.0, "tau3": 0.0, "tau4": 0.0, "b": 800.0}
PAPER_EXPERIMENT_GAINS = {"k1": 240.0, "k2": 150.0, "k3": 60.0, "c1": 40.0, "c2": 80.0,
                          "tau2": 0.0, "tau3": 0.0, "tau4": 0.0, "b": 500.0}

# Hand-tuned starting points for the baselines (documented defaults, not tuned results).
DEFAULT_GAINS: dict[str, dict[str, float]] = {
    "absmc": PAPER_EXPERIMENT_GAINS,
    "smc_dob": {"c1": 2500.0, "c2": 100.0, "k": 100.0, "b": 200.0},
    "smc": {"c1": 2500.0, "c2": 100.0, "k": 100.0},
    "pi": {"kp": 0.04, "ki": 0.04},
}


def law(controller: str) -> ControllerLaw:
    try:
        return CONTROLLERS[controller]
    except KeyError:
        raise InvalidInput("controller", f"unknown controller {controller!r} (one of {', '.join(CONTROLLERS)})") from None


def parse_gains(controller: str, doc: Mapping[str, Any], field: str = "gains") -> dict[str, float]:
    """Validated gains in `law.all_gains` order: every tuned gain present and finite, optional
    gains defaulted, unknown names rejected. A gain-set document's `gains` object is used."""
    if "schema" in doc and "gains" in doc:
        doc = doc["gains"]
    if not isinstance(doc, Mapping):
        raise InvalidInput(field, "must be an object of gain name -> number")
    spec = law(controller)
    unknown = sorted(set(doc) - set(spec.all_gains))
    if unknown:
        raise InvalidInput(f"{field}.{unknown[0]}", f"unknown gain for {controller} (gains: {', '.join(spec.all_gains)})")
    out: dict[str, float] = {}
    for name in spec.all_gains:
        if name not in doc:
            if name in spec.optional:
                out[name] = spec.optional[name]
                continue
            raise InvalidInput(f"{field}.{name}", "missing")
        value = doc[name]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise InvalidInput(f"{field}.{name}", f"must be a number, got {value!r}")
        if not math.isfinite(value):
            raise InvalidInput(f"{field}.{name}", "must be finite")
        out[name] = float(value)
    if "phi_b" in out and not out["phi_b"] > 0:
        raise InvalidInput(f"{field}.phi_b", "must be > 0")
    return out


def gain_vector(controller: str, gains: Mapping[str, float]) -> NDArray[np.float64]:
    return np.array([gains[n] for n in law(controller).all_gains], dtype=float)


def parse_gain_string(text: str) -> dict[str, Any]:
    """`k1=240,k2=150,...` -> dict (values as floats; a bad number names the gain)."""
    out: dict[str, Any] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, sep, value = part.partition("=")
        if not sep:
            raise InvalidInput("gains", f"expected name=value, got {part!r}")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise InvalidInput(f"gains.{name.strip()}", f"not a number: {value!r}") from None
    return out


def read_gains_option(text: str) -> dict[str, Any]:
    """A `--gains` option: a JSON/YAML file holding an object (a gain set, or gains by name), or
    `k1=240,k2=150,...` (`parse_gain_string`). Raises `InvalidInput` naming `--gains`."""
    from models.scenario import read_document

    path = Path(text)
    if path.suffix.lower() in (".json", ".yaml", ".yml") or path.exists():
        if not path.exists():
            raise InvalidInput("--gains", f"file not found: {text}")
        doc = read_document(path)
        if not isinstance(doc, dict):
            raise InvalidInput("--gains", "the gains file must hold an object")
        return doc
    return parse_gain_string(text)
