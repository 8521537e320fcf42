"""Checks shared by the tests of the model's optional effects (section 14, supply and direction):
a scenario with fields set, and `tuner simulate --json` against the tests' independent reference."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

import tuner
from models.scenario import preset
from tests.reference_model import simulate_reference
from tuner.cli import main


def with_fields(base: str, name: str, fields: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The preset `base`'s document with each block's `fields` set, named `base-name`."""
    doc = preset(base).document()
    for block, values in fields.items():
        doc[block] = {**doc[block], **values}
    doc["name"] = f"{base}-{name}"
    return doc


def assert_cli_matches_reference(doc: dict[str, Any], gains: dict[str, float], tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str], base: str = "rig-30m") -> None:
    """`tuner simulate --json` on `doc` (the user's command, converged substeps) agrees with the
    reference at 8 substeps (rmse within 0.5 %, max within 0.002 deg), and differs measurably
    (> 2 % rmse) from `base` without the fields: each field really acts."""
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(doc))
    assert main(["simulate", "--scenario", str(path), "--json"]) == 0
    ours = json.loads(capsys.readouterr().out)["metrics"]
    ref = simulate_reference(doc, gains, substeps=8)["metrics"]  # converged
    assert not ours["diverged"] and not ref["diverged"]
    assert ours["rmse_deg"] == pytest.approx(ref["rmse_deg"], rel=5e-3)
    assert abs(ours["max_deg"] - ref["max_deg"]) <= 0.002
    plain = tuner.simulate(base, gains, substeps=8).metrics["rmse_deg"]
    assert abs(ours["rmse_deg"] / plain - 1) > 0.02


def assert_bad_field_refused(block: str, field: str, value: Any, tmp_path: Path,
                             capsys: pytest.CaptureFixture[str]) -> None:
    """paper-30m with `block.field = value` is refused naming the field, by the scenario model
    (InvalidInput) and by `tuner simulate` (exit 2, one line)."""
    from models.errors import InvalidInput
    from models.scenario import scenario_from_document

    doc = preset("paper-30m").document()
    doc[block] = {**doc[block], field: value}
    with pytest.raises(InvalidInput, match=f"{block}.{field}"):
        scenario_from_document(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    assert main(["simulate", "--scenario", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{block}.{field}" in err
