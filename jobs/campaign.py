"""The runner of campaign rounds: `tuner.campaign.run_round` in the job queue (one
implementation of the round: the CLI's).

A round job's spec is ``{"campaign_id", "round": n, "runs": {name: sha256}}`` and its inputs
(`JobStore.inputs`, ``ctx.inputs``) snapshot what the round uses: ``{"campaign": <the
campaign.yaml fields>, "runs": {name: CSV text}, "rounds": [round.json of each earlier
round]}``. The runner writes them as a campaign folder in a temporary directory (campaign.yaml,
runs/*.csv, rounds/K/round.json), runs the round there and returns the round folder as the
job's result (`round_result`): ``round``, ``safe``, ``reason``, ``record`` (round.json),
``gainset`` (gains.json, also when not safe), ``calibrated`` (calibrated.json), ``report``
(report.md) and ``fit_png`` (fit.png, base64). A round that finds no safe gains succeeds with
``safe: false``. Progress: ``phase`` (structure, calibration, tuning, validation, comparing: with
the gains a logged run proved) and ``message`` (the
CLI's progress line); a stop request raises `tuner.service.JobStopped`.
"""

from __future__ import annotations

import base64
import json
import re
import tempfile
import time
from pathlib import Path
from typing import Any, Protocol

from models.errors import InvalidInput

INPUT_CAMPAIGN, INPUT_RUNS, INPUT_ROUNDS = "campaign", "runs", "rounds"
RUN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,95}\.csv$")
"""A run's name: a plain file name ending in .csv (it is written as DIR/runs/NAME)."""
ROUND_FILES = ("calibrated.json", "gains.json", "round.json", "report.md", "fit.png")
_SIMULATIONS = re.compile(r"tuning, (\d+) simulations, best ([0-9.eE+-]+|None)")


class RoundContext(Protocol):
    inputs: dict[str, Any]

    def progress(self, simulations: int, best_objective: float | None, **extra: Any) -> None: ...

    def should_stop(self) -> bool: ...


def write_folder(directory: Path, campaign: dict[str, Any], runs: dict[str, str],
                 rounds: list[dict[str, Any]]) -> None:
    """A campaign folder as `tuner campaign` reads it (JSON is YAML: campaign.yaml)."""
    (directory / "runs").mkdir(parents=True, exist_ok=True)
    (directory / "campaign.yaml").write_text(json.dumps(campaign, indent=1) + "\n")
    for name, text in runs.items():
        if not RUN_NAME.match(name):
            raise InvalidInput(f"runs.{name}", "not a run file name (letters, digits, . _ -, ending .csv)")
        (directory / "runs" / name).write_text(text)
    for k, record in enumerate(rounds):
        (directory / "rounds" / str(k)).mkdir(parents=True)
        (directory / "rounds" / str(k) / "round.json").write_text(json.dumps(record, indent=2) + "\n")


def round_result(folder: Path, safe: bool, reason: str) -> dict[str, Any]:
    """The job's result from a written round folder (see the module docstring)."""
    return {
        "round": int(folder.name), "safe": safe, "reason": reason,
        "record": json.loads((folder / "round.json").read_text()),
        "gainset": json.loads((folder / "gains.json").read_text()),
        "calibrated": json.loads((folder / "calibrated.json").read_text()),
        "report": (folder / "report.md").read_text(),
        "fit_png": base64.b64encode((folder / "fit.png").read_bytes()).decode("ascii"),
    }  # fmt: skip


def write_round(result: dict[str, Any], directory: Path) -> Path:
    """A round job's result written back as DIR/rounds/N/ (what `tuner campaign` writes),
    through a temporary folder renamed into place."""
    import os
    import shutil

    rounds = directory / "rounds"
    rounds.mkdir(parents=True, exist_ok=True)
    final = rounds / str(result["round"])
    tmp = Path(tempfile.mkdtemp(prefix=f".round-{result['round']}-", dir=rounds))
    try:
        (tmp / "calibrated.json").write_text(json.dumps(result["calibrated"], indent=2) + "\n")
        (tmp / "gains.json").write_text(json.dumps(result["gainset"], indent=2) + "\n")
        (tmp / "round.json").write_text(json.dumps(result["record"], indent=2) + "\n")
        (tmp / "report.md").write_text(result["report"])
        (tmp / "fit.png").write_bytes(base64.b64decode(result["fit_png"]))
        if final.exists():
            raise InvalidInput(str(final), "exists already: a round with this number was written here")
        os.rename(tmp, final)
        return final
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def run_round_job(spec: dict[str, Any], ctx: RoundContext) -> dict[str, Any]:
    """Run the round the job's inputs describe; the job's result (see the module docstring)."""
    from tuner.calibrate import Stopped
    from tuner.campaign import run_round
    from tuner.service import JobStopped

    campaign, runs = ctx.inputs.get(INPUT_CAMPAIGN), ctx.inputs.get(INPUT_RUNS)
    rounds = ctx.inputs.get(INPUT_ROUNDS) or []
    if not isinstance(campaign, dict) or not isinstance(runs, dict):
        raise ValueError("a campaign round needs its inputs (campaign, runs)")
    t0 = time.monotonic()
    state: dict[str, Any] = {"simulations": 0, "best": None}

    def progress(message: str) -> None:
        phase = ("structure" if message.startswith("structure") or "choosing" in message
                 else "validation" if ": validation" in message
                 else "comparing" if "ran safely on the rig" in message
                 else "tuning" if "tuning" in message else "calibration")  # fmt: skip
        m = _SIMULATIONS.search(message)
        if m:
            state["simulations"] = int(m.group(1))
            state["best"] = None if m.group(2) == "None" else float(m.group(2))
        ctx.progress(state["simulations"], state["best"], phase=phase, message=message,
                     elapsed_s=round(time.monotonic() - t0, 1))  # fmt: skip

    with tempfile.TemporaryDirectory(prefix="campaign-round-") as tmp:
        folder = Path(tmp)
        write_folder(folder, campaign, {str(k): str(v) for k, v in runs.items()}, list(rounds))
        expected = len(rounds)
        if spec.get("round", expected) != expected:
            raise ValueError(f"round {spec.get('round')} with {expected} earlier rounds")
        try:
            result = run_round(folder, progress, ctx.should_stop)
        except Stopped as exc:
            raise JobStopped(str(exc)) from exc
        ctx.progress(state["simulations"], state["best"], phase="done", message=result.reason,
                     elapsed_s=round(time.monotonic() - t0, 1))  # fmt: skip
        return round_result(result.directory, result.safe, result.reason)


# -- checking what a round will read, before it is stored -----------------------------------------


def check_campaign(doc: dict[str, Any]) -> dict[str, Any]:
    """The campaign.yaml fields `doc`, checked as `tuner.campaign.load_campaign` checks them
    (the base a preset or a scenario document: a server reads no files; the `tuning` fragment
    merged over the defaults a valid job); the normalised document. `InvalidInput` naming the
    field (``tuning.`` fields say they are in the fragment)."""
    from pydantic import ValidationError

    from models.scenario import first_error
    from tuner.campaign import MARGIN_DEG, CampaignSpec, default_tuning, merge_tuning
    from tuner.jobspec import parse_job

    try:
        spec = CampaignSpec.model_validate(doc, strict=True)
    except ValidationError as exc:
        raise first_error(exc) from None
    base = base_scenario(spec.model_dump(mode="json"))
    try:
        parse_job(merge_tuning(default_tuning(base, [base], None, MARGIN_DEG["adequate"], spec.seed), spec.tuning))
    except InvalidInput as exc:
        raise InvalidInput(f"tuning.{exc.field}", f"{exc.message} (the tuning fragment merged over the "
                           "campaign's defaults)") from None
    except OverflowError as exc:
        raise InvalidInput("tuning", f"a number is out of range: {exc}") from None
    out: dict[str, Any] = spec.model_dump(mode="json", exclude_none=True)
    return out


def base_scenario(doc: dict[str, Any]) -> Any:
    """The campaign's base `Scenario` (with its `reference`, when given)."""
    from models.scenario import (
        PRESET_NAMES,
        QuinticReference,
        load_scenario,
        scenario_from_document,
    )

    base = doc.get("base")
    if isinstance(base, dict):
        sc = scenario_from_document(base, prefix="base")
    elif isinstance(base, str) and base in PRESET_NAMES:
        sc = load_scenario(base)
    else:
        raise InvalidInput("base", f"not a preset ({', '.join(PRESET_NAMES)}) nor a scenario document "
                           "(the service reads no files: send the scenario inline)")
    if doc.get("reference") is not None:
        sc = sc.model_copy(update={"reference": QuinticReference.model_validate(doc["reference"])})
    return sc


def check_run(name: str, text: str, sample_time_s: float) -> tuple[str, int]:
    """(sha256, rows) of a run's CSV text, checked as a round reads it; `InvalidInput` whose
    field is the run's name and whose message names the file, row and column."""
    from tuner.recordings import parse_recording

    if not RUN_NAME.match(name):
        raise InvalidInput(name, "a run's file name is letters, digits, '.', '_' or '-', ending in .csv "
                           "(at most 100 characters)")
    try:
        rec = parse_recording(text, name, sample_time_s)
    except InvalidInput as exc:
        raise InvalidInput(name, f"{exc.field}: {exc.message}" if exc.field else exc.message) from None
    return rec.sha256, len(rec.t_s)


def round_inputs(campaign: dict[str, Any], runs: dict[str, str],
                 earlier: list[dict[str, Any] | None]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(spec, inputs) of the next round's job, from the campaign, its runs and the earlier
    rounds' results; `InvalidInput` when no round can run (no runs; a holdout run missing, or
    none left to fit)."""
    import hashlib

    if not runs:
        raise InvalidInput("runs", "the campaign has no runs yet: upload the logged runs first "
                           "(POST /v1/campaigns/{id}/runs)")
    holdout = list(campaign.get("holdout") or [])
    for i, name in enumerate(holdout):
        if name not in runs:
            raise InvalidInput(f"holdout.{i}", f"the campaign's holdout names run {name!r}, not uploaded yet")
    if len(runs) - len(holdout) < 1:
        raise InvalidInput("holdout", "leaves no run to fit: upload another run")
    records = []
    for k, result in enumerate(earlier):
        if not isinstance(result, dict) or not isinstance(result.get("record"), dict):
            raise ValueError(f"round {k} has no record")
        records.append(result["record"])
    spec = {"runs": {n: hashlib.sha256(t.encode()).hexdigest() for n, t in sorted(runs.items())}}
    inputs = {INPUT_CAMPAIGN: campaign, INPUT_RUNS: dict(sorted(runs.items())), INPUT_ROUNDS: records}
    return spec, inputs
