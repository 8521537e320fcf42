"""The gain-set document (spec section 11), the product's output."""

from __future__ import annotations

import hashlib
import json
import platform
import sys
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from importlib import metadata
from typing import Any

from models.certificate import certify
from models.design import DesignModel
from models.scenario import Scenario
from tuner.compile import code_flavour

SCHEMA = "gainset/v1"
UNITS = {"position": "m", "velocity": "m/s", "pressure": "MPa", "flow": "m^3/s", "angle": "deg", "time": "s"}


def scenario_hash(sc: Scenario) -> str:
    return hashlib.sha256(json.dumps(sc.document(), sort_keys=True).encode()).hexdigest()


def software_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("barrel-tuner", "casadi", "optuna", "numpy", "scipy", "pydantic"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    out["model_code"] = code_flavour()
    return out


def unique_names(scenarios: Sequence[Scenario]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for sc in scenarios:
        n = seen.get(sc.name, 0)
        seen[sc.name] = n + 1
        out.append(sc.name if n == 0 else f"{sc.name}#{n}")
    return out


def certificate_doc(controller: str, gains: Mapping[str, float], sc: Scenario) -> dict[str, Any]:
    return certify(controller, gains, DesignModel.from_nominal(sc.nominal).th1).document()


def build_gainset(
    *,
    controller: str,
    gains: Mapping[str, float],
    tuning: Sequence[Scenario],
    tuning_metrics: Sequence[Mapping[str, Any]],
    extra: Mapping[str, Any] | None = None,
    provenance: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    names = unique_names(tuning)
    doc: dict[str, Any] = {
        "schema": SCHEMA,
        "controller": controller,
        "gains": dict(gains),
        "units": UNITS,
        "certificate": certificate_doc(controller, gains, tuning[0]),
        "metrics": dict(zip(names, tuning_metrics, strict=True)),
    }
    doc.update(extra or {})
    doc["provenance"] = {
        "scenarios": [{"name": n, "sha256": scenario_hash(sc), "document": sc.document()} for n, sc in zip(names, tuning, strict=True)],
        "software": software_versions(),
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "argv": sys.argv[1:],
        **(provenance or {}),
    }
    return doc
