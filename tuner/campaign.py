"""Rig campaigns: logged runs -> calibration with model adequacy -> gains safe on the rig, one
round per call (`run_round`; the CLI, and later the worker and the API, call it).

A campaign folder holds `campaign.yaml` (`CampaignSpec`) and `runs/*.csv` (every run logged so
far, spec section 13 format). A round:

1. reads and checks every run (bad input names the file, row and column; nothing is written);
2. chooses the model structure on data it did not fit (`tuner.structure`: first- or
   second-order spool, pressure lag, friction and dead band on or off; delay and encoder latency
   searched once per candidate) and calibrates it on all runs from that
   structure's fold fit, with its adequacy (`tuner.adequacy`);
3. tunes robustly (`tuner.tune.run_tuning`) over the calibrated scenario, draws from its
   intervals (widened where the model does not explain the runs) and corners of what the data
   cannot pin down, sized by the adequacy (`model_error_corners`), with a margin to the angle
   limit that grows as the adequacy falls (`MARGIN_DEG`), the valve-wear bound `u_tv <= 0.3` and
   the switching term searched where friction or a dead band is present;
4. validates on fresh draws and decides: exit 0 when every hard constraint holds with its margin
   on every tuning scenario and with half of it on the fresh validation draws
   (`DRAW_MARGIN_FRACTION`), 1 when no gains can be called safe;
5. writes `DIR/rounds/N/` (calibrated.json, gains.json, report.md, fit.png) atomically (a
   folder renamed into place) and, if safe, the gain set to deploy (`gainset/v1` with a
   `campaign` block).

Runs added since the last round are taken as logged with that round's gains (the campaign's
working rule: deploy the round's gains, log, run the next round); the report sets their measured
tracking (logged angle against the reference) beside what that round predicted.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from models.errors import InvalidInput
from models.reference import quintic_deg
from models.scenario import (
    MAX_DELAY_SAMPLES,
    PRESET_NAMES,
    QuinticReference,
    Scenario,
    first_error,
    load_scenario,
    read_document,
    scenario_from_document,
)
from tuner.calibrate import (
    DELAY_PATH,
    LATENCY_PATH,
    POLISH_RATIO,
    STATIC_EXCESS_PATH,
    StopFn,
    Stopped,
    prefetch_fits,
    run_calibration,
    set_path,
)
from tuner.gains import PAPER_EXPERIMENT_GAINS
from tuner.jobspec import Constraints, JobSpec, parse_job
from tuner.objective import aggregate
from tuner.recordings import Recording, parse_recording
from tuner.refutation import refute_corners
from tuner.rollout import DEFAULT_SUBSTEPS, ModelKey, model_key, prefetch_models
from tuner.search import FINE_FACTOR
from tuner.structure import SIMPLER_WITHIN, Candidate, choose_structure, reduce_structure
from tuner.trust_step import Judged, step_toward

SPEC_FILE = "campaign.yaml"
U_TV_MAX = 0.3  # [m^3/s] valve-wear bound of every campaign's tuning
MARGIN_DEG = {"adequate": 0.03, "marginal": 0.06, "inadequate": 0.10}  # kept to the angle limit
SCREEN_SUBSTEPS = 4  # RK4 substeps of the structure candidates' fits
SCREEN_EVALUATIONS = 30  # least-squares evaluations of each candidate's fit (per continuation stage)
FINAL_EVALUATIONS = 60  # ... of the final fit (it starts from the chosen structure's fold fit) ...
POLISH_EVALUATIONS = 15  # ... at the screening substeps, then these at the substeps its replays need
TUNING_WALL_S = 100  # [s] the search's wall budget (validation and converged metrics come on top)
ROUND_WALL_S = 280  # [s] a round's target wall: the searches (`first_tuning_wall_s`, `retune_wall_s`) get what is left
MIN_RETUNE_WALL_S = 15  # [s] ... and is not started with less search wall than this (30 left
# spool55-latency-sag-drift round 0 without one on a slower machine, 2026-12-24: 21 s were left; of two
# 20 s searches from the failed gains, one found gains the model calls safe, which held on the rig)
FIRST_TUNING_OVERHEAD_S = 30  # [s] set aside for the first tuning's work after its search (compile,
# the converged metrics, validation: 30 s measured with a cold compile cache, `first_tuning_wall_s`)
MIN_TUNING_WALL_S = 60  # [s] the first search's wall is never cut below this
ProgressFn = Callable[[str], None]


KnownPath = Literal["control_delay_samples", "sensors.encoder_latency_samples"]  # `CampaignSpec.known`


class CampaignSpec(BaseModel):
    """`DIR/campaign.yaml`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    base: str | dict[str, Any] = Field(description="the rig before calibration: a preset, a scenario file "
                                                   "(relative to DIR) or a scenario document")
    reference: QuinticReference | None = Field(None, description="the move the gains are tuned for "
                                                                 "(default: the base's)")
    holdout: list[str] = Field(default_factory=list, description="run file names scored, never fitted")
    tuning: dict[str, Any] = Field(default_factory=dict, description="a job-spec fragment merged over the "
                                                                     "campaign's defaults")
    known: dict[KnownPath, Annotated[int, Field(strict=True, ge=0, le=MAX_DELAY_SAMPLES)]] = Field(
        default_factory=dict, description="the rig's control delay and encoder latency [samples] where its "
                                          "datasheet or a timing test says: held, not searched, and no corner "
                                          "adds a sample of them")
    seed: Annotated[int, Field(ge=0)] = 0


@dataclass(frozen=True)
class Campaign:
    directory: Path
    spec: CampaignSpec
    base: Scenario
    runs: dict[str, Recording]  # file name -> run, sorted by name
    texts: dict[str, str]
    rounds: list[dict[str, Any]]  # the earlier rounds' round.json, in order


def load_campaign(directory: str | Path) -> Campaign:
    """Read and check a campaign folder; `InvalidInput` names the file, field, row or column."""
    d = Path(directory)
    spec_path = d / SPEC_FILE
    if not d.is_dir():
        raise InvalidInput(str(d), "not a campaign folder (no such directory)")
    if not spec_path.is_file():
        raise InvalidInput(str(spec_path), f"missing: a campaign folder holds {SPEC_FILE} and runs/*.csv")
    doc = read_document(spec_path)
    if not isinstance(doc, dict):
        raise InvalidInput(str(spec_path), "must be a YAML/JSON object")
    try:
        spec = CampaignSpec.model_validate(doc)
    except ValidationError as exc:
        err = first_error(exc)
        raise InvalidInput(f"{spec_path}: {err.field}", err.message) from None
    base = _resolve_base(spec.base, d, spec_path)
    if spec.known:
        doc_known = base.model_dump(mode="json")
        for path, value in spec.known.items():
            doc_known = set_path(doc_known, path, value)
        base = scenario_from_document(doc_known, prefix="known")
    if spec.reference is not None:
        base = base.model_copy(update={"reference": spec.reference})
    run_dir = d / "runs"
    files = sorted(run_dir.glob("*.csv")) if run_dir.is_dir() else []
    if not files:
        raise InvalidInput(str(run_dir), "no runs: put the logged runs there as CSV files (t_s, command_m3_per_s, "
                           "angle_deg[, load_pressure_mpa])")
    texts, runs = {}, {}
    for f in files:
        try:
            texts[f.name] = f.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise InvalidInput(str(f), f"cannot read: {exc}") from None
        runs[f.name] = parse_recording(texts[f.name], str(f), base.sample_time_s)
    for i, name in enumerate(spec.holdout):
        if name not in runs:
            raise InvalidInput(f"{spec_path}: holdout.{i}", f"no run {name!r} in {run_dir}")
    if len(runs) - len(spec.holdout) < 1:
        raise InvalidInput(f"{spec_path}: holdout", "leaves no run to fit")
    _check_tuning(spec, base, spec_path)
    rounds = []
    for k in range(1000):
        f = d / "rounds" / str(k) / "round.json"
        if not f.is_file():
            break
        rounds.append(json.loads(f.read_text()))
    return Campaign(d, spec, base, {n: runs[n] for n in sorted(runs)}, texts, rounds)


def _resolve_base(base: str | dict[str, Any], d: Path, spec_path: Path) -> Scenario:
    try:
        if isinstance(base, dict):
            return scenario_from_document(base, prefix="base")
        if base in PRESET_NAMES:
            return load_scenario(base)
        path = Path(base) if Path(base).is_absolute() else d / base
        if not path.is_file():
            raise InvalidInput("base", f"neither a preset ({', '.join(PRESET_NAMES)}) nor a file: {base}")
        return load_scenario(path)
    except InvalidInput as exc:
        raise InvalidInput(f"{spec_path}: {exc.field}", exc.message) from None


def _check_tuning(spec: CampaignSpec, base: Scenario, spec_path: Path) -> None:
    """The `tuning` fragment merged over the defaults must be a valid job (checked up front)."""
    try:
        parse_job(merge_tuning(default_tuning(base, [base], None, MARGIN_DEG["adequate"], spec.seed), spec.tuning))
    except InvalidInput as exc:
        raise InvalidInput(f"{spec_path}: tuning.{exc.field}", exc.message) from None


def merge_tuning(default: Mapping[str, Any], fragment: Mapping[str, Any]) -> dict[str, Any]:
    """The campaign's job: the user's `tuning` fragment merged over the defaults, except that an
    `aggregation` in it replaces the default one whole (it is one choice: `{kind: worst}` over
    the default `{kind: nominal, worst_within: 3}` means the worst case, not an invalid mix)."""
    base = {k: v for k, v in default.items() if not (k == "aggregation" and "aggregation" in fragment)}
    return merge(base, fragment)


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """`over` merged into `base`, objects recursively, everything else replaced."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


# -- calibration --------------------------------------------------------------------------------

# The supply and direction effects (docs/model.md) every candidate fits: what moves a rig's
# open-loop replay furthest from the model of spec sections 3-14 (a flow gain 10 % off in one
# direction drifts a replay by degrees; so does a supply that sags with the flow).
SUPPLY_DIRECTION_PARAMETERS: dict[str, dict[str, Any]] = {
    "valve.opening_flow_factor": {"low": 0.5, "high": 1.6},
    "valve.closing_flow_factor": {"low": 0.5, "high": 1.6},
    "valve.supply_sag_fraction": {"low": 0.0, "high": 0.6},
    "truth_factors.viscous_damping_rate_per_s": {"low": -0.08, "high": 0.1},
    "truth_factors.leakage_rate_per_s": {"low": -0.08, "high": 0.25},
}
# Linkage play (docs/model.md), fitted by every candidate too: a few hundredths of a degree of it
# make a high-gain loop limit-cycle across the gap (on unseen-play-latency, 0.02 deg: gains the
# model without it predicted at 95.01 deg reached 95.21 deg on the rig); the runs pin it where
# the load turns over (0.0205 deg fitted there).
LINKAGE_PLAY_PARAMETERS: dict[str, dict[str, Any]] = {
    "kinematics.linkage_play_deg": {"low": 0.0, "high": 0.1},
    "kinematics.linkage_play_smoothing_force_n": {"low": 20.0, "high": 2000.0, "log": True},
}


# The friction box of `common_parameters`: the Coulomb force and the static force's excess over it,
# each in [0, FRICTION_BOX x the base's static force]. Until 2026-12-25 the box was Fc in [0, Fs]
# and Fs in [Fs, 3 Fs] of the base's Fs: a rig with less stiction than the base (unseen-50m-sag-asym,
# 500 N against 600) fitted at that bound with an interval of +-2 N, the draws varied nothing, and
# round 0's gains chattered on the rig.
FRICTION_BOX = 2.0


def common_parameters(base: Scenario) -> dict[str, dict[str, Any]]:
    """What every candidate structure fits: the truth factors the runs can see, friction, the dead
    band, the time-varying loads' amplitudes, the supply and direction effects
    (`SUPPLY_DIRECTION_PARAMETERS`), the linkage play (`LINKAGE_PLAY_PARAMETERS`), the control
    delay and the encoder latency."""
    out: dict[str, dict[str, Any]] = {
        "truth_factors.bulk_modulus": {"low": 0.3, "high": 3.0, "log": True},
        "truth_factors.viscous_damping": {"low": 0.3, "high": 3.0, "log": True},
        "valve.deadband_fraction": {"low": 0.0, "high": 0.06},
        "control_delay_samples": {"low": 0, "high": 3},
        "sensors.encoder_latency_samples": {"low": 0, "high": 2},
    }
    out |= SUPPLY_DIRECTION_PARAMETERS | LINKAGE_PLAY_PARAMETERS
    fr = base.friction
    if fr.active:  # Fc and Fs - Fc, each up to twice the base's static force: Fs >= Fc, either way from the base's
        out["friction.coulomb_n"] = {"low": 0.0, "high": max(FRICTION_BOX * fr.static_n, 1.0)}
        out[STATIC_EXCESS_PATH] = {"low": 0.0, "high": max(FRICTION_BOX * fr.static_n, 1.0)}
    else:
        out["friction.static_n"] = {"low": 0.0, "high": 3000.0}
    for i, term in enumerate(base.load):
        if term.kind == "decaying":
            out[f"load[{i}].force_n"] = {"low": 0.0, "high": max(3.0 * term.force_n, 1000.0)}
        if term.kind == "sine":
            out[f"load[{i}].amplitude_n"] = {"low": 0.0, "high": max(3.0 * abs(term.amplitude_n), 1000.0)}
    return out


def calibrate_campaign(c: Campaign, progress: ProgressFn | None = None,
                       should_stop: StopFn | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """(calibration/v1 result on every run, structure report); `should_stop()` true ends it with
    `tuner.calibrate.Stopped`."""
    base_doc = c.base.model_dump(mode="json")
    if not c.base.friction.active:
        base_doc["friction"] = {**base_doc["friction"], "coulomb_n": 0.0, "static_n": 1.0}  # fitted from 0 up
    sens = c.base.sensors
    # The candidates are compared at 4 RK4 substeps and 30 evaluations per fit stage (the ranking needs
    # no more); the chosen structure's final fit chooses its substeps and runs to convergence.
    spec = {"name": f"{c.base.name}-calibrated", "base": base_doc, "seed": c.spec.seed, "starts": 1,
            "substeps": SCREEN_SUBSTEPS, "max_evaluations": SCREEN_EVALUATIONS,
            "noise": {"angle_deg": max(sens.encoder_resolution_deg, 1e-4),
                      "load_pressure_mpa": sens.pressure_noise_mpa if sens.pressure_noise_mpa > 0 else 0.01}}
    fitted = [n for n in c.runs if n not in c.spec.holdout]

    def calibrate(doc: dict[str, Any], texts: Mapping[str, str]) -> dict[str, Any]:
        return run_calibration(doc, dict(texts), should_stop=should_stop)

    common = common_parameters(c.base)
    fits: dict[str, dict[str, Any]] = {}
    fold_fits: dict[tuple[str, int], dict[str, Any]] = {}
    # After round 0 the structure is chosen forward: fitted on the runs the earlier rounds had,
    # scored on the runs new in this round (logged with the last round's gains: closed-loop data
    # no fit has seen, at the gains the next ones will be near). One fold instead of one per run.
    previous = c.rounds[-1]["runs"] if c.rounds else []
    new = [n for n in fitted if n not in previous]
    old = [n for n in fitted if n in previous]
    forward = not c.spec.holdout and bool(old) and bool(new)
    runs, scored = (old, new) if forward else (fitted, list(c.spec.holdout))
    # The delay and latency each candidate found in round 0 are held: properties of the rig, and
    # searching them costs each candidate 12 (delay, latency) screening fits.
    held = (c.rounds[0].get("integers") or {}) if c.rounds else {}
    chosen, report = choose_structure(spec, c.base, runs, scored, c.texts, common, calibrate, progress, fits, held,
                                      known=c.spec.known, prefetch=lambda docs: prefetch_fits(docs, c.texts),
                                      fold_fits=fold_fits)
    if c.spec.known:
        report["integers_known"] = dict(c.spec.known)
    if held:
        report["integers_held_from_round"] = 0
    if forward:
        report["scored_on"] = "the runs new in this round, fitted on the earlier rounds' runs"
    integers = dict(report.get("integers", {}).get("values") or {})
    report["evidence_by_candidate"] = attach_integer_evidence(report, fits, c.rounds)
    # The effects are tested for dropping on the first-fold fits' intervals (every candidate's is
    # in `fits`, and a reduced structure's comes with its test), before the one whole-run fit: on
    # every rig of the bench but one the play was dropped, and the chosen structure's whole-run
    # fit with the play, whose intervals the test used to read, cost 50-70 s of a round.
    chosen, _ = reduce_structure(chosen, fits[chosen.name], lambda cand: fits[cand.name], report, spec, c.base, runs,
                                 scored, c.texts, calibrate, progress, fits, fold_fits)
    if progress:
        progress(f"calibrating {chosen.name} on every run")
    if (fold_fit := fits.get(chosen.name)) is not None:
        prefetch_models(tuning_model_keys(c, fold_fit, report.get("integers")))
    result = _final(spec, base_doc, chosen, fitted, c, integers, fold_fit, should_stop)
    return result, report


def attach_integer_evidence(report: dict[str, Any], fits: Mapping[str, Mapping[str, Any]],
                            rounds: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """What each candidate's search of the integers found (`integer_evidence`; read by
    `model_error_corners` and `unpinned_integers`), by candidate name: its first-fold fit of this
    round where that searched them (round 0), else round 0's (its `round.json` keeps them:
    later rounds hold round 0's integers, and their evidence with them). The structure report's
    `integers` gets the evidence of the candidate that searched them (`evidence`, and
    `evidence_from_round: 0` when carried)."""
    carried = (rounds[0].get("integer_evidence") or {}) if rounds else {}
    fresh = {name: ev for name, r in fits.items() if (ev := integer_evidence(r)) is not None}
    by_candidate = {**carried, **fresh}
    if (ints := report.get("integers")) is not None:
        searched_by = ints.get("searched_by", report.get("chosen"))
        ints["evidence"] = by_candidate.get(searched_by)
        if ints["evidence"] is not None and searched_by not in fresh:
            ints["evidence_from_round"] = 0
    return by_candidate


def _final(spec: dict[str, Any], base_doc: dict[str, Any], cand: Candidate, fitted: list[str], c: Campaign,
           integers: Mapping[str, int], start: Mapping[str, Any] | None = None,
           should_stop: StopFn | None = None) -> dict[str, Any]:
    """The chosen structure fitted on every run (`final_spec`)."""
    return run_calibration(final_spec(spec, base_doc, cand, fitted, list(c.spec.holdout), integers, start),
                           dict(c.texts), should_stop=should_stop)


def final_spec(spec: Mapping[str, Any], base_doc: dict[str, Any], cand: Candidate, fitted: list[str],
               holdout: list[str], integers: Mapping[str, int], start: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The calibration spec of the final fit: the chosen structure on every run, fitted at the
    screening substeps (`SCREEN_SUBSTEPS`) and polished at the substeps the replays need
    (`POLISH_EVALUATIONS`: from a near solution a few suffice; at 16 substeps the whole fit
    took 72-107 s of a round). It holds the delay and latency the structure choice searched
    (`integers`) and starts from the structure's first-fold fit (`start`: that calibration
    result, one start; without it the base values and one seeded random start)."""
    doc = {k: v for k, v in spec.items() if k != "substeps"} | {
        "max_evaluations": FINAL_EVALUATIONS, "fit_substeps": SCREEN_SUBSTEPS, "polish_evaluations": POLISH_EVALUATIONS}
    base = (scenario_from_document(start["scenario"], prefix="scenario").model_dump(mode="json") if start is not None
            else cand.base_document(base_doc))  # every field present: the integers are set below
    for path, value in integers.items():
        base = set_path(base, path, int(value))
    # From a fold fit (the whole runs of that fold, fitted): no continuation over run prefixes.
    return doc | {"starts": 1 if start is not None else 2, "base": base, "runs": fitted, "holdout": holdout,
                  "parameters": {k: v for k, v in cand.parameters.items() if k not in integers},
                  "continuation": start is None}


# -- tuning -------------------------------------------------------------------------------------

def integer_evidence(result: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """What a calibration that searched the control delay and the encoder latency says of them
    (`result`: its `calibration/v1` document; in a round, the chosen structure's first-fold fit,
    `calibrate_campaign` keeps it as the structure report's `integers.evidence`): the fitted
    values, the best cost found per delay and per latency (`searched`), every (delay, latency)
    pair's screening cost (`screened`: "d,n" -> cost; absent in results from before it was
    recorded), and the fit's own cost on its whole runs. None when it did not search them (the integers were held)."""
    prm = (result or {}).get("parameters") or {}
    d, n = prm.get(DELAY_PATH) or {}, prm.get(LATENCY_PATH) or {}
    cost = ((result or {}).get("statistics") or {}).get("cost")
    if not d.get("searched") or cost is None:
        return None
    out: dict[str, Any] = {"delay": int(d["estimate"]), "latency": int(n["estimate"]) if n.get("estimate") is not None else None,
                           "cost": float(cost), "delay_costs": {str(k): float(v) for k, v in d["searched"].items()},
                           "latency_costs": {str(k): float(v) for k, v in (n.get("searched") or {}).items()}}
    if d.get("screened"):
        out["screened"] = {str(k): float(v) for k, v in d["screened"].items()}
    if d.get("continued"):
        out["continued"] = {"stage_samples": [int(v) for v in d["continued"]["stage_samples"]],
                            "costs": {str(k): [float(c) for c in v] for k, v in d["continued"]["costs"].items()}}
    return out


def unpinned_integers(evidence: Mapping[str, Any] | None,
                      known: Mapping[KnownPath, int] | None = None) -> list[dict[str, Any]]:
    """The (delay, latency) pairs other than the fitted one that the runs do not tell from it:
    screened (`evidence["screened"]`, every pair on the runs' first 0.5 s with the same
    evaluations) within the structure choice's tie (`SIMPLER_WITHIN`: an RMS within 5 %, a cost
    within 1.05^2) of the fitted pair's screen, or below it, and, when the calibration carried
    the pair on to its first longer prefix (`evidence["continued"]`: the screening's finalists,
    fitted on twice the screen's length), within the same tie of the fitted pair's cost there.
    The integers show in the opening transient, where the command jumps; the longer prefixes'
    costs are the model's drift from the rig as much as its timing (on unseen-play-latency the
    whole-run fits put the rig's own pair at 1.14x the fitted one's). A pair against a value the
    campaign states (`known`) is not one. Each: `{"control_delay_samples",
    "sensors.encoder_latency_samples", "screen_ratio", "first_stage_ratio"}` (its cost over the
    fitted pair's on the screen and on the first prefix, None when it was only screened), the
    closest screen first. None without a per-pair screen."""
    ev = evidence or {}
    screened = ev.get("screened") or {}
    d, lat = ev.get("delay"), ev.get("latency")
    if not screened or d is None or lat is None or not float(screened.get(f"{d},{lat}", 0.0)) > 0:
        return []
    tie = (1 + SIMPLER_WITHIN) ** 2
    mine = float(screened[f"{d},{lat}"])
    staged = (ev.get("continued") or {}).get("costs") or {}
    fitted_first = (staged.get(f"{d},{lat}") or [0.0])[0]
    stated: dict[str, int] = {str(k): int(v) for k, v in (known or {}).items()}
    out = []
    for pair, cost in screened.items():
        a, b = (int(v) for v in pair.split(","))
        if (a, b) == (d, lat) or stated.get(DELAY_PATH, a) != a or stated.get(LATENCY_PATH, b) != b:
            continue
        if cost > tie * mine:
            continue
        first = None
        if (own := staged.get(pair)) and fitted_first > 0:
            first = float(own[0] / fitted_first)
            if first > tie:
                continue
        out.append({DELAY_PATH: a, LATENCY_PATH: b, "screen_ratio": float(cost / mine), "first_stage_ratio": first})
    return sorted(out, key=lambda x: x["screen_ratio"])


def integer_alternatives(calibrated: Scenario, unpinned: Sequence[Mapping[str, Any]]) -> list[Scenario]:
    """The calibrated scenario with each pair of `unpinned_integers` instead of the fitted one:
    as nominal as it, tuned on alike (the job's `aggregation.nominal_scenarios`)."""
    out = []
    for u in unpinned:
        doc = json.loads(json.dumps(calibrated.document()))
        doc["control_delay_samples"] = int(u[DELAY_PATH])
        doc["sensors"] = {**doc.get("sensors", {}), "encoder_latency_samples": int(u[LATENCY_PATH])}
        name = f"{calibrated.name}-delay{u[DELAY_PATH]}-latency{u[LATENCY_PATH]}"
        out.append(scenario_from_document({**doc, "name": name}))
    return out


def one_more_sample_ruled_out(evidence: Mapping[str, Any] | None, which: str) -> bool:
    """Whether the data rule out one more sample of control delay (`which` "delay") or encoder
    latency ("latency") than the fit chose: the fit with it left at least `POLISH_RATIO` (10)
    times the cost of the fit at the chosen values, on the same footing. 10x is the factor past
    which the calibration itself does not run a (delay, latency) pair to convergence: its search
    already discarded it (far past a likelihood-ratio test, which with the residuals' correlation
    time asks 1 + 3.84 tau / dof, about 1.1 on spool55-latency-sag-drift's fit).

    The same footing: a calibration's search screens every pair on the runs' first 0.5 s, then runs
    the best screened pairs to convergence on the whole runs, and records per delay and per latency
    the lowest cost found, a screen's or a whole-run one. So:

    - per (delay, latency) screening costs (`screened`), where recorded: the pair with one more
      sample against the chosen pair, the other integer as chosen;
    - else the recorded best at one more sample (any value of the other integer) against the
      fit's whole-run cost: a screen covers a sixteenth of the samples, so it errs toward keeping
      the corner. (Comparing it with the recorded best at the chosen value could compare a
      screen with a whole-run cost, or hide a pair the search did run to convergence.)

    False (the corner stays) without evidence, or when one more sample is outside what was
    searched."""
    if not evidence:
        return False
    d, n = evidence.get("delay"), evidence.get("latency")
    mine = d if which == "delay" else n
    if mine is None:
        return False
    screened = evidence.get("screened") or {}
    if screened and d is not None and n is not None:
        chosen, more = screened.get(f"{d},{n}"), screened.get(f"{d + 1},{n}" if which == "delay" else f"{d},{n + 1}")
        if chosen is not None and more is not None:
            return bool(more >= POLISH_RATIO * chosen)
    more = (evidence.get(f"{which}_costs") or {}).get(str(mine + 1))
    return more is not None and bool(more >= POLISH_RATIO * float(evidence["cost"]))


def model_error_corners(sc: Scenario, calibration: Mapping[str, Any] | None = None,
                        integers: Mapping[str, Any] | None = None,
                        known: Mapping[KnownPath, int] | None = None) -> list[Scenario]:
    """What the runs cannot pin down, as corners tuned on beside the calibrated scenario, sized by
    what the calibration says of itself (`calibration`: its `calibration/v1` result; None: no
    evidence, the wide corners; `integers`: the structure report's `integers`, whose `evidence`
    is what the search of the delay and the latency found, `integer_evidence`):

    - the model explains every run down to the sensors' noise (adequacy `adequate`): one corner,
      the spool and the pressure lag at the slow ends of their 95 % intervals (`ci95`, as fitted:
      the fit pinned the delay and the latency, and the intervals are what the runs leave open);
    - otherwise (`marginal`, `inadequate`: the residuals say something moves the rig that the
      model does not hold): the fixed corners, a slower spool (second order: 0.7x the frequency;
      first order: 1.5x the lag), one more sample of control delay, twice the pressure lag plus
      0.5 ms and one more sample of encoder latency, each also at least as slow as its interval's
      end. The extra sample of delay (the `delay+1` corner) and of latency (in `sensors-late`)
      are left out when the search of the integers ruled them out (`one_more_sample_ruled_out`:
      the fit with that sample cost 10x; the evidence from `integers`, else from `calibration`
      if it searched them); without evidence they stay. The two are one question (a sample
      more of loop delay, before the valve or after the encoder) and get one rule; the pressure
      lag in `sensors-late` is continuous and stays. A delay or latency the campaign states
      (`known`: the datasheet's, a timing test's) gets no extra sample either."""
    doc = sc.document()
    params = dict((calibration or {}).get("parameters") or {})
    verdict = ((calibration or {}).get("adequacy") or {}).get("verdict", "inadequate") if calibration else "inadequate"
    evidence = (integers or {}).get("evidence") or integer_evidence(calibration)
    known = known or {}

    def end(path: str, slow_high: bool, value: float) -> float:
        """The interval's slow end of a fitted path (its value if it was not fitted)."""
        prm = params.get(path)
        if not prm or prm.get("ci95") is None:
            return value
        lo, hi = (float(v) for v in prm["ci95"])
        return max(value, hi) if slow_high else min(value, lo)

    second = sc.valve.second_order
    fn = float(sc.valve.natural_frequency_hz or 0)
    tv, tp = sc.valve.time_constant_s, sc.sensors.pressure_lag_s
    out = []
    if verdict == "adequate":
        ends = json.loads(json.dumps(doc))
        if second:
            ends["valve"]["natural_frequency_hz"] = end("valve.natural_frequency_hz", False, fn)
        else:
            ends["valve"]["time_constant_s"] = end("valve.time_constant_s", True, tv)
        ends["sensors"]["pressure_lag_s"] = end("sensors.pressure_lag_s", True, tp)
        out.append(("interval-ends", ends))
    else:
        slow = json.loads(json.dumps(doc))
        if second:
            slow["valve"]["natural_frequency_hz"] = end("valve.natural_frequency_hz", False, 0.7 * fn)
        else:
            slow["valve"]["time_constant_s"] = end("valve.time_constant_s", True, 1.5 * tv)
        out.append(("slow-spool", slow))
        if DELAY_PATH not in known and not one_more_sample_ruled_out(evidence, "delay"):
            late = json.loads(json.dumps(doc))
            late["control_delay_samples"] = min(sc.control_delay_samples + 1, 5)
            out.append(("delay+1", late))
        lag = json.loads(json.dumps(doc))
        lag["sensors"]["pressure_lag_s"] = end("sensors.pressure_lag_s", True, 2 * tp + 0.0005)
        if LATENCY_PATH not in known and not one_more_sample_ruled_out(evidence, "latency"):
            lag["sensors"]["encoder_latency_samples"] = min(sc.sensors.encoder_latency_samples + 1, 5)
        out.append(("sensors-late", lag))
    return [scenario_from_document({**d, "name": f"{sc.name}-{n}"}) for n, d in out]


WORST_WITHIN = 3.0  # the objective: the calibrated scenario's rmse, or any other's over 3x it, /3


def default_tuning(calibrated: Scenario, tuning: list[Scenario], calibration: dict[str, Any] | None,
                   margin_deg: float, seed: int, warm: list[dict[str, float]] | None = None,
                   nominal: int = 1) -> dict[str, Any]:
    """The campaign's job spec before the user's `tuning` fragment is merged over it; the first
    `nominal` scenarios of `tuning` are the nominal ones (the calibrated one, then the integer
    pairs the runs cannot tell from its own, `unpinned_integers`)."""
    rig = calibrated.friction.active or calibrated.valve.deadband_fraction > 0
    job: dict[str, Any] = {
        "name": f"campaign-{calibrated.name}", "controller": "absmc",
        "scenarios": [s.document() for s in tuning],
        "aggregation": {"kind": "nominal", "worst_within": WORST_WITHIN, "nominal_scenarios": nominal},
        "constraints": {"u_tv_max": U_TV_MAX, "angle_margin_deg": margin_deg},
        "budget": {"max_simulations": 40000, "max_wall_s": TUNING_WALL_S},
        "strategy": {"global": "cmaes", "local": "slsqp", "local_fraction": 0.05, "batch_size": 16},
        "warm_start": [dict(PAPER_EXPERIMENT_GAINS), *(warm or [])],
        "seed": seed,
    }
    if rig:  # the switching term: without integral action stiction holds the cover off target
        job["bounds"] = {"eta": {"low": 1, "high": 1000, "allow_zero": True}, "phi_b": {"low": 0.01, "high": 10}}
    if calibration is not None:
        job["variations"] = {"from_calibration": calibration, "draws": 6, "seed": seed + 1}
        job["validation"] = {"monte_carlo": {"from_calibration": calibration, "draws": 8, "seed": seed + 2}}
    return job


# -- a round ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RoundResult:
    round: int
    safe: bool
    reason: str
    gainset: dict[str, Any] | None
    directory: Path


def measured_tracking(run: Recording, reference: QuinticReference, limits: Any) -> dict[str, Any]:
    """A logged run's tracking: its logged angle against the reference [deg]."""
    ref = quintic_deg(reference, run.t_s)[0]
    err = run.angle_deg - ref
    return {"rmse_deg": float(np.sqrt(np.mean(err**2))), "max_deg": float(np.max(run.angle_deg)),
            "final_err_deg": float(run.angle_deg[-1] - reference.target_deg),
            "u_tv": float(np.sum(np.abs(np.diff(run.command_m3_per_s)))),
            "hard_constraints_met": bool(np.max(run.angle_deg) <= limits.max_angle_deg
                                         and limits.in_place_low_deg <= run.angle_deg[-1] <= limits.in_place_high_deg)}


def run_round(directory: str | Path, progress: ProgressFn | None = None,
              should_stop: StopFn | None = None) -> RoundResult:
    """One campaign round on a folder (see the module docstring). Raises `InvalidInput` before
    anything is written when the folder's input is bad; `should_stop()` true (polled through the
    calibration and the tuning) ends it with `tuner.calibrate.Stopped`, nothing written."""
    from tuner.tune import run_tuning

    t0 = time.monotonic()
    say = progress or (lambda _m: None)
    c = load_campaign(directory)
    n = len(c.rounds)
    previous = c.rounds[-1] if c.rounds else None
    new_runs = [r for r in c.runs if previous is None or r not in previous["runs"]]
    say(f"round {n}: {len(c.runs)} runs ({len(new_runs)} new), choosing the model structure")
    cal, structure = calibrate_campaign(c, say, should_stop)
    # what each candidate's search of the integers found (round 0's, carried: later rounds hold its integers)
    evidence_by_candidate = structure.pop("evidence_by_candidate", None)
    verdict = cal["adequacy"]["verdict"]
    calibrated = scenario_from_document(cal["scenario"], prefix="scenario")
    for advice in bound_advice(cal):
        say(f"round {n}: " + advice.replace("**", ""))
    margin = MARGIN_DEG[verdict]
    warm = []
    comparison = []
    proven: dict[str, float] | None = None
    if previous is not None and previous.get("gains"):
        for name in new_runs:
            m = measured_tracking(c.runs[name], c.base.reference, c.base.limits)
            comparison.append({"run": name, "logged_with_round": previous["round"], "measured": m,
                               "predicted": previous.get("predicted")})
        if comparison and all(x["measured"]["hard_constraints_met"] for x in comparison):
            warm.append(previous["gains"])  # gains that ran safely: the search starts from them too
    unpinned, alternatives, corners = round_scenarios(c, calibrated, cal, structure.get("integers"))
    refutation: dict[str, Any] = {}
    if comparison and previous is not None and previous.get("gains"):  # the last gains ran on the rig
        corners, refutation = refute_corners(calibrated, corners, previous["gains"],
                                             [x["measured"]["max_deg"] for x in comparison], margin,
                                             str(c.spec.tuning.get("controller", "absmc")))
        if refutation.get("refuted"):
            say(f"round {n}: corners refuted by the runs logged with round {previous['round']}'s gains: "
                f"{', '.join(refutation['refuted'])}")
    if unpinned:
        say(f"round {n}: the runs cannot tell the fitted delay and latency from "
            + ", ".join(f"({u[DELAY_PATH]}, {u[LATENCY_PATH]})" for u in unpinned) + ": tuned on alike")
    tuning = [calibrated, *alternatives, *corners]
    job = merge_tuning(default_tuning(calibrated, tuning, cal, margin, c.spec.seed, warm, 1 + len(alternatives)),
                       c.spec.tuning)
    deadline = "max_wall_s" not in (c.spec.tuning.get("budget") or {})  # a wall the user set is theirs
    if deadline:
        job["budget"] = {**job["budget"], "max_wall_s": first_tuning_wall_s(time.monotonic() - t0,
                                                                            float(job["budget"]["max_wall_s"]))}
    spec = parse_job(job)
    u_max = spec.constraints.u_tv_max
    if warm and all(x["measured"]["max_deg"] <= c.base.limits.max_angle_deg - margin
                    and (u_max is None or x["measured"]["u_tv"] <= u_max) for x in comparison):
        proven = warm[0]  # ... with the round's margin and the valve-wear bound: kept unless beaten
    draws = int(getattr(spec.variations, "draws", 0) or 0)
    say(f"round {n}: model {structure['chosen']} ({verdict}); tuning over {len(tuning)} scenarios + {draws} draws "
        f"(search wall {spec.budget.max_wall_s:.0f} s)")
    last = [0.0]

    def tune_progress(simulations: int, best: float | None, *args: Any, **kw: Any) -> None:
        if time.monotonic() - last[0] >= 5:
            last[0] = time.monotonic()
            say(f"round {n}: tuning, {simulations} simulations, best {best if best is None else f'{best:.4g}'} deg")

    def tune(spec: JobSpec) -> tuple[dict[str, Any], dict[str, Scenario]]:
        gainset = run_tuning(spec, progress=tune_progress, should_stop=should_stop,
                             on_phase=lambda phase: say(f"round {n}: {phase} (the best gains at converged substeps)"))
        if should_stop is not None and should_stop():
            raise Stopped("the round was stopped while tuning")
        return gainset, job_scenarios(spec)

    gainset, scenarios = tune(spec)
    safe, reason, predicted = judge_prediction(gainset, scenarios, spec.constraints)
    retuned: list[str] = []
    retune_skipped = None
    for _ in range(MAX_RETUNES):
        failed = retune_failures(gainset, scenarios, spec.constraints)
        if failed is None:
            break
        draws_only = failed_draws_only(gainset, scenarios, spec.constraints)
        what = (f"{len(failed)} validation draw(s) and nothing else" if draws_only else
                "hard constraints on tuning scenarios (the search found no gains keeping them all)"
                + (f" and {len(failed)} validation draw(s)" if failed else ""))
        wall = (retune_wall_s(gainset, time.monotonic() - t0, spec.budget.max_wall_s) if deadline
                else spec.budget.max_wall_s)
        if wall is None:
            retune_skipped = (f"no further tuning for the gains that fail {what}: less than "
                              f"{MIN_RETUNE_WALL_S} s of search wall left of the round's {ROUND_WALL_S} s")
            say(f"round {n}: {retune_skipped}")
            break
        say(f"round {n}: the gains fail {what}; tuning again from them"
            + (", with those draws among the tuning scenarios" if failed else "")
            + f", judged on fresh draws (search wall {wall:.0f} s)")
        job = retune_job(job, [scenarios[name] for name in failed], gainset["gains"])
        job["budget"] = {**job.get("budget", {}), "max_wall_s": wall}
        retuned += [d["name"] for d in job["scenarios"][len(job["scenarios"]) - len(failed):]]
        spec = parse_job(job)
        gainset, scenarios = tune(spec)
        safe, reason, predicted = judge_prediction(gainset, scenarios, spec.constraints)
    if retune_skipped is not None and not safe:
        reason = f"{reason}; {retune_skipped}"
    misfit = replay_misfit_deg(cal)
    if safe and misfit is not None and misfit > max(MARGIN_DEG.values()):
        safe, reason = False, (f"the calibrated model's replays miss the runs by {misfit:.3g} deg RMS (angle), more than "
                               f"the widest margin a round keeps ({max(MARGIN_DEG.values())} deg): its predictions "
                               "cannot vouch for the limit on this rig (the tuned gains are in gains.json, not deployed)")
    kept, steps = None, None
    if proven is not None and previous is not None:
        gainset, safe, reason, predicted, kept, steps = keep_proven(gainset, safe, reason, predicted, proven, spec,
                                                                    scenarios, previous, comparison, say,
                                                                    refutation.get("refuted") or ())
    gainset["campaign"] = {
        "round": n, "kept_from_round": kept, "runs": list(c.runs), "new_runs": new_runs, "structure": structure,
        "adequacy": {"verdict": verdict, "runs": {k: v["verdict"] for k, v in cal["adequacy"]["runs"].items()}},
        "margin_deg": margin, "replay_misfit_deg": misfit, "integers_unpinned": unpinned,
        "corners_refuted": refutation or None,
        "steps_toward_tuned": steps,
        "retuned_for_draws": retuned,
        "retune_skipped": retune_skipped, "predicted": predicted, "safe": safe, "reason": reason,
        "measured_vs_predicted": comparison, "wall_s": round(time.monotonic() - t0, 1),
    }
    record = {"round": n, "runs": list(c.runs), "gains": gainset["gains"] if safe else None,
              "predicted": predicted, "safe": safe, "structure": structure["chosen"], "verdict": verdict,
              "integers": {e["name"]: e["integers"] for e in structure.get("candidates", []) if e.get("integers")},
              "integer_evidence": evidence_by_candidate}
    out = _write_round(c, n, cal, gainset, record, structure, comparison)
    return RoundResult(n, safe, reason, gainset, out)


def keep_proven(gainset: dict[str, Any], safe: bool, reason: str, predicted: dict[str, Any],
                proven: Mapping[str, float], spec: JobSpec, scenarios: Mapping[str, Scenario],
                previous: Mapping[str, Any], comparison: list[dict[str, Any]],
                say: ProgressFn, corners_refuted: Sequence[str] = (),
                ) -> tuple[dict[str, Any], bool, str, dict[str, Any], int | None, dict[str, Any] | None]:
    """The newly tuned gains, or the last round's if they are not beaten: gains whose logged runs
    kept every hard constraint on the rig with the round's margin (`proven`) are evidence no model
    is; the new gains replace them only when judged safe and predicted to track better by the
    round's objective (the job's `aggregation` over the tuning scenarios' metrics at converged
    substeps: the campaign's is the calibrated scenario's rmse, or another scenario's over
    `WORST_WITHIN` x it). When the new gains are not safe, the model vouches for the proven ones
    (they keep every constraint on every scenario) and the rig refuted none of the model-error
    corners (`corners_refuted`), steps part of the way toward the new gains from the proven ones
    are judged the same way (`tuner.trust_step.step_toward`) and the first safe one predicted to
    beat the proven gains is deployed. `scenarios`: the job's (`job_scenarios`). Returns (gain
    set, safe, why, predicted, round kept or None, the steps tried or None)."""
    from tuner.tune import gainset_for

    say(f"round {previous['round'] + 1}: the gains of round {previous['round']} ran safely on the rig; comparing")
    old = gainset_for(spec, proven)
    o_safe, o_reason, o_pred = judge_prediction(old, scenarios, spec.constraints)

    def objective(g: Mapping[str, Any]) -> float:
        rmse = [m.get("rmse_deg") if m else None for m in (g.get("metrics") or {}).values()]
        values = [float(r) for r in rmse if r is not None]
        if not values or len(values) < len(rmse):
            return math.inf
        return aggregate(values, spec.aggregation)

    new_rmse, old_rmse = objective(gainset), objective(old)
    if safe and new_rmse < old_rmse:
        return gainset, safe, reason + (f"; predicted {new_rmse:.4g} deg by the round's objective against "
                                        f"{old_rmse:.4g} for round {previous['round']}'s gains"), predicted, None, None
    runs = ", ".join(f"{x['run']}: rmse {x['measured']['rmse_deg']:.4g}, max {x['measured']['max_deg']:.4f} deg"
                     for x in comparison)
    steps: dict[str, Any] | None = None
    if not safe and o_safe and not corners_refuted and dict(gainset["gains"]) != dict(proven):
        def judge(g: dict[str, float]) -> Judged:
            doc = gainset_for(spec, g)
            s_safe, s_reason, s_pred = judge_prediction(doc, scenarios, spec.constraints)
            return doc, s_safe, s_reason, s_pred, objective(doc)

        say(f"round {previous['round'] + 1}: the tuned gains are not safe; judging steps toward them from "
            f"round {previous['round']}'s")
        found, fraction, tried = step_toward(proven, gainset["gains"], judge, old_rmse,
                                             say=lambda m: say(f"round {previous['round'] + 1}: {m}"))
        steps = {"from_round": int(previous["round"]), "tuned_gains": dict(gainset["gains"]),
                 "tuned_reason": reason, "tried": tried, "deployed_fraction": fraction}
        if found is not None and fraction is not None:
            doc, s_safe, s_reason, s_pred, s_obj = found
            return doc, s_safe, (f"a step {fraction:g} of the way from round {previous['round']}'s gains, which ran "
                                 f"on the rig within every hard constraint and the margin ({runs}), toward the "
                                 f"newly tuned ones, which are not safe ({reason}): {s_reason}; predicted "
                                 f"{s_obj:.4g} deg by the round's objective against {old_rmse:.4g}"), s_pred, None, steps
    why = (f"round {previous['round']}'s gains kept: they ran on the rig within every hard constraint and the "
           f"margin ({runs}), and the newly tuned gains " + (f"are predicted {new_rmse:.4g} deg by the round's "
                                                              f"objective against their {old_rmse:.4g}" if safe else
                                                              f"are not safe ({reason})"))
    if not o_safe:
        why += f"; the model alone would not vouch for them ({o_reason})"
    if not safe and corners_refuted:
        why += (f"; no step toward them: the rig refuted model-error corners ({', '.join(corners_refuted)}), so the "
                "model's judgement of gains near these is not trusted")
    if steps is not None:
        why += "; no step toward them was safe and better (" + ", ".join(
            f"{t['fraction']:g}: {'predicted ' + format(t['objective_deg'], '.4g') + ' deg' if t['safe'] else 'not safe'}"
            for t in steps["tried"]) + ")"
    return old, True, why, o_pred, int(previous["round"]), steps


def replay_misfit_deg(cal: Mapping[str, Any]) -> float | None:
    """The worst angle residual RMS [deg] of the calibration's replays over its runs (fitted and
    held out): how far the model's open-loop replay misses what the rig logged. A round whose
    model misses by more than the widest margin it keeps (`MARGIN_DEG`) deploys nothing: a
    closed-loop prediction is only as good as the model, and a margin smaller than the model's
    own error is no margin (on spool55-latency-sag-drift, 0.27 deg: gains predicted at 95.02 deg
    and u_tv 0.07 reached 95.24 deg and 0.63 on the rig)."""
    rms = [r["angle"]["rms"] for r in (cal.get("adequacy") or {}).get("runs", {}).values()
           if isinstance(r.get("angle"), Mapping) and r["angle"].get("rms") is not None]
    return float(max(rms)) if rms else None


RETUNE_SEED_STEP = 1000  # each further tuning's validation draws: the last seed + this (`retune_job`)
MAX_RETUNES = 1  # further tunings of a round whose gains fail hard constraints (`retune_failures`; 2 cost
# spool55-latency-sag-drift 70 s more and deployed nothing either: its third search missed the margin)
DRAW_MARGIN_FRACTION = 0.5  # of the round's margin, kept on each validation draw (`judge_prediction`)
# The validation draws' names in a gain set: `tuner.tune.validation_scenarios` names the Monte-Carlo
# draws `mc-<i>` (`tuner.variations.draw_scenarios`), `#<n>` added when a name repeats.
_VALIDATION_DRAW = re.compile(r"validation:mc-\d+(#\d+)?")


def prediction_problems(gainset: Mapping[str, Any], scenarios: Mapping[str, Scenario], constraints: Constraints,
                        ) -> tuple[list[tuple[str, str]], dict[str, Any], int, Constraints, Constraints]:
    """What `judge_prediction` finds: (scenario name, what it broke) per problem (name "" for the
    gain set as a whole: no metrics, the certificate), the metrics per scenario, the number of
    validation draws, and the constraints applied to the tuning scenarios and to the draws."""
    from tuner.objective import scenario_violations

    full = Constraints(angle_margin_deg=constraints.angle_margin_deg, u_tv_max=constraints.u_tv_max)
    half = Constraints(angle_margin_deg=DRAW_MARGIN_FRACTION * constraints.angle_margin_deg,
                       u_tv_max=constraints.u_tv_max)
    per = dict(gainset.get("metrics") or {})
    per.update({f"validation:{k}": v for k, v in ((gainset.get("validation") or {}).get("scenarios") or {}).items()})
    if not per or any(m is None for m in per.values()):
        return [("", "some scenario has no metrics (the certificate refused the gains, or a run failed)")], per, 0, full, half
    problems: list[tuple[str, str]] = []  # (scenario, what it broke)
    draws = 0
    for name, m in per.items():
        sc = scenarios.get(name)
        if sc is None:
            problems.append((name, f"{name}: not a scenario of the job"))
            continue
        if m.get("diverged") or m.get("max_deg") is None or m.get("final_err_deg") is None:
            problems.append((name, f"{name}: diverged"))
            continue
        if full.u_tv_max is not None and m.get("u_tv") is None:
            problems.append((name, f"{name}: no u_tv"))
            continue
        draw = _VALIDATION_DRAW.fullmatch(name) is not None
        draws += draw
        hard = half if draw else full
        viol = scenario_violations(sc, m, hard)
        lim = sc.limits
        if viol["max_angle"] > 0:
            problems.append((name, f"{name}: max {m['max_deg']:.4f} deg above {lim.max_angle_deg - hard.angle_margin_deg:.3f} "
                             + (f"(the limit less half the margin, {hard.angle_margin_deg:g} deg: a validation draw)"
                                if draw else f"(the limit less the margin, {hard.angle_margin_deg:g} deg)")))
        if viol["final_angle"] > 0:
            problems.append((name, f"{name}: final angle {m['final_err_deg'] + sc.reference.target_deg:.4f} deg outside "
                                   f"the in-place band [{lim.in_place_low_deg}, {lim.in_place_high_deg}]"))
        if viol.get("u_tv", 0.0) > 0:
            problems.append((name, f"{name}: u_tv {m['u_tv']:.4g} above {full.u_tv_max}"))
    if not (gainset.get("certificate") or {}).get("admissible", False):
        problems.append(("", "the Lyapunov certificate does not hold"))
    return problems, per, draws, full, half


def failed_draws_only(gainset: Mapping[str, Any], scenarios: Mapping[str, Scenario],
                      constraints: Constraints) -> list[str]:
    """The validation draws (`validation:mc-<i>`) the gains fail when they fail nothing else (every
    tuning scenario and the certificate held); else []."""
    problems, *_ = prediction_problems(gainset, scenarios, constraints)
    names = {name for name, _ in problems}
    if not names or not all(_VALIDATION_DRAW.fullmatch(name) for name in names):
        return []
    return sorted(names)


def retune_failures(gainset: Mapping[str, Any], scenarios: Mapping[str, Scenario],
                    constraints: Constraints) -> list[str] | None:
    """Whether a further tuning may mend the gains, and the validation draws it takes on: the
    failed draws (to join the tuning scenarios, `retune_job`) when everything the gains fail is a
    hard constraint (the angle limit, the in-place band, `u_tv`) on validation draws or on tuning
    scenarios (the search's budget ended before it found gains keeping them all); None when
    nothing failed, or something else did (the certificate, a diverged or missing run).

    Why tuning scenarios too: spool80-sag-drift round 0 (2026-12-25), with the calibration's race
    leaving 120 s of the round, ended its 38000 simulations 0.0009 deg short of the in-place band
    on one tuning draw and deployed nothing."""
    problems, *_ = prediction_problems(gainset, scenarios, constraints)
    if not problems:
        return None
    for name, why in problems:
        if name == "" or why.endswith((": diverged", ": no u_tv", ": not a scenario of the job")):
            return None
    return sorted({name for name, _ in problems if _VALIDATION_DRAW.fullmatch(name)})


def first_tuning_wall_s(elapsed_s: float, job_wall_s: float) -> float:
    """The first search's wall [s], `elapsed_s` into a round (the calibration's time): the job's
    wall, cut to what `ROUND_WALL_S` leaves once `FIRST_TUNING_OVERHEAD_S` is set aside for the
    work after the search, never under `MIN_TUNING_WALL_S`.

    Why: with a cold compile cache (the first round on a machine) unseen-play-latency's structure
    choice took 172 s, the search its 100 s and the rest 30 s: 303 s (2026-12-23)."""
    return round(min(job_wall_s, max(MIN_TUNING_WALL_S, ROUND_WALL_S - elapsed_s - FIRST_TUNING_OVERHEAD_S)), 1)


def retune_wall_s(gainset: Mapping[str, Any], elapsed_s: float, job_wall_s: float) -> float | None:
    """The search wall [s] of a further tuning started `elapsed_s` into a round: what is left of
    `ROUND_WALL_S` once the first tuning's work beyond its search (compiling, the converged
    metrics, validation: its `provenance.wall_s` less its `search.wall_s`) is set aside for this
    one too, at most the job's own wall budget; None when under `MIN_RETUNE_WALL_S`.

    Why: on spool55-latency-sag-drift round 0 (2026-12-22) calibration, the search, its
    validation and a second search of the full 100 s took 303 s, over acceptance 5's 300."""
    overhead = float((gainset.get("provenance") or {}).get("wall_s", 0.0)) - float(
        (gainset.get("search") or {}).get("wall_s", 0.0))
    left = min(float(job_wall_s), ROUND_WALL_S - elapsed_s - max(overhead, 0.0))
    return None if left < MIN_RETUNE_WALL_S else round(left, 1)


def retune_job(job: Mapping[str, Any], failed: Sequence[Scenario], gains: Mapping[str, float]) -> dict[str, Any]:
    """The round's job for a further tuning (`run_round`, when the gains fail hard constraints
    only, `retune_failures`, at most `MAX_RETUNES` times): the failed validation draws join the tuning scenarios (there with the full margin,
    named `<draw>-seed<validation seed>`, as draws of different seeds share names), the gains that
    failed them are one more warm start, and the validation's Monte-Carlo draws are fresh (its
    seed moved by `RETUNE_SEED_STEP`): the new gains are judged on draws nothing was tuned on.

    Why: with 6 draws tuned on and 8 fresh ones, gains can sit on the tuned draws' edge and miss
    fresh ones by more than half the margin; on spool55-latency-sag-drift 3 of 8 did, and on the
    rig those gains reached 95.23 deg. The failed draws are the spread the tuning had not seen."""
    out: dict[str, Any] = json.loads(json.dumps(job))
    mc = (out.get("validation") or {}).get("monte_carlo")
    seed = int(mc.get("seed", 0)) if isinstance(mc, dict) else 0
    out["scenarios"] = [*out["scenarios"], *[{**sc.document(), "name": f"{sc.name}-seed{seed}"} for sc in failed]]
    out["warm_start"] = [*out.get("warm_start", []), dict(gains)]
    if isinstance(mc, dict):
        mc["seed"] = seed + RETUNE_SEED_STEP
    return out


def judge_prediction(gainset: Mapping[str, Any], scenarios: Mapping[str, Scenario],
                     constraints: Constraints) -> tuple[bool, str, dict[str, Any]]:
    """(safe, why, predicted metrics with their spread) from a gain set's tuning and validation
    metrics: safe when every hard constraint holds on every scenario, each scenario's own limits
    (`tuner.objective.scenario_violations`: its largest angle less the margin, its in-place band
    around its target, no divergence) and `u_tv <= constraints.u_tv_max`, and the certificate
    holds. `scenarios` maps the names the gain set uses (validation ones as `validation:NAME`)
    to the scenarios.

    The margin: `constraints.angle_margin_deg` on every tuning scenario (the calibrated one, the
    corners, the draws tuned on) and on explicit validation scenarios; `DRAW_MARGIN_FRACTION`
    (half) of it on the validation's Monte-Carlo draws (`validation:mc-<i>`). Those are fresh
    draws from the same intervals as the tuning draws, and the search drives the worst tuning
    scenario onto the margin (the constraint it is active on): with the search's 6 draws and 8
    fresh ones exchangeable, the fresh maximum exceeds the tuned one with probability 8/14, so
    a full margin on the draws refuses about every other round for a sampling excess
    (unseen-sagdyn-fricasym: 95.104 deg against 95.1, gains that hold on the rig at 0.96x its
    optimum). The draws are there to catch gains that only hold on the scenarios tuned on; such
    gains miss by more than half the margin, and the limit keeps at least half the margin on
    every scenario (0.015, 0.03, 0.05 deg)."""
    problems, per, draws, full, half = prediction_problems(gainset, scenarios, constraints)
    if not per or any(m is None for m in per.values()):
        return False, problems[0][1], {}
    rm = [m["rmse_deg"] for m in per.values() if m.get("rmse_deg") is not None]
    mx = [m["max_deg"] for m in per.values() if m.get("max_deg") is not None]
    first = next(iter(gainset["metrics"].values()))
    predicted = {"rmse_deg": first.get("rmse_deg"), "rmse_deg_range": [min(rm), max(rm)] if rm else None,
                 "max_deg": first.get("max_deg"), "max_deg_worst": max(mx) if mx else None,
                 "scenarios": len(per)}
    if problems:
        text = [msg for _, msg in problems]
        return False, "; ".join(text[:5]) + (f" (+{len(text) - 5} more)" if len(text) > 5 else ""), predicted
    margins = (f"a {full.angle_margin_deg:g} deg margin"
               + (f" ({half.angle_margin_deg:g} deg, half, on the {draws} validation draws)" if draws else ""))
    return True, (f"every hard constraint holds on {len(per)} scenarios with {margins}"
                  + (f" and u_tv <= {full.u_tv_max}" if full.u_tv_max is not None else "")), predicted


def round_scenarios(c: Campaign, calibrated: Scenario, cal: Mapping[str, Any], integers: Mapping[str, Any] | None,
                    ) -> tuple[list[dict[str, Any]], list[Scenario], list[Scenario]]:
    """What a round tunes on beside `calibrated` (the scenario of calibration `cal`): the (delay,
    latency) pairs the runs cannot tell from the fitted one (`unpinned_integers`, from the
    structure report's `integers`), the calibrated scenario with each (`integer_alternatives`), and
    the corners (`model_error_corners`, before any is refuted)."""
    unpinned = unpinned_integers((integers or {}).get("evidence"), c.spec.known)
    return unpinned, integer_alternatives(calibrated, unpinned), model_error_corners(calibrated, cal, integers,
                                                                                      c.spec.known)


def tuning_model_keys(c: Campaign, cal: Mapping[str, Any], integers: Mapping[str, Any] | None) -> list[ModelKey]:
    """The compiled models a round's tuning on calibration `cal` (`calibration/v1`) builds: its
    scenario, the integer alternatives and the corners (`model_error_corners`, before any is
    refuted), at the search's substeps and then at its fine pick's (`FINE_FACTOR` times). With a
    fold's fit of the chosen structure as `cal`, they compile in the background while the
    whole-run fit runs (`calibrate_campaign`): the same structures, as the whole-run fit keeps
    the candidate and its integers. With a cold cache they were 6 libraries of 4-6 s of gcc each
    on spool80-sag-drift, 12 s of them before the first search could start. A calibration whose
    scenario does not load gives no keys."""
    try:
        calibrated = scenario_from_document(cal["scenario"], prefix="scenario")
    except (InvalidInput, KeyError, TypeError):
        return []
    _, alternatives, corners = round_scenarios(c, calibrated, cal, integers)
    scenarios = [calibrated, *alternatives, *corners]
    controller = str(c.spec.tuning.get("controller", "absmc"))
    substeps = int(c.spec.tuning.get("substeps") or DEFAULT_SUBSTEPS)
    return list(dict.fromkeys(model_key(sc, controller, n) for n in (substeps, FINE_FACTOR * substeps)
                              for sc in scenarios))


def job_scenarios(spec: JobSpec) -> dict[str, Scenario]:
    """The job's tuning and validation scenarios by the names its gain set uses."""
    from tuner.gainset import unique_names
    from tuner.tune import tuning_scenarios, validation_scenarios

    tuning, validation = tuning_scenarios(spec), validation_scenarios(spec)
    return {**dict(zip(unique_names(tuning), tuning, strict=True)),
            **{f"validation:{n}": sc for n, sc in zip(unique_names(validation), validation, strict=True)}}


def _write_round(c: Campaign, n: int, cal: dict[str, Any], gainset: dict[str, Any], record: dict[str, Any],
                 structure: dict[str, Any], comparison: list[dict[str, Any]]) -> Path:
    """`DIR/rounds/N/` written in a temporary folder and renamed into place (never half there)."""
    from tuner.calibrate import fit_png_of_result

    rounds = c.directory / "rounds"
    rounds.mkdir(exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".round-{n}-", dir=rounds))
    try:
        (tmp / "calibrated.json").write_text(json.dumps(cal, indent=2) + "\n")
        (tmp / "gains.json").write_text(json.dumps(gainset, indent=2) + "\n")
        (tmp / "round.json").write_text(json.dumps(record, indent=2) + "\n")
        (tmp / "fit.png").write_bytes(fit_png_of_result(cal, c.texts))
        (tmp / "report.md").write_text(report_md(n, cal, gainset, structure, comparison))
        final = rounds / str(n)
        if final.exists():
            raise InvalidInput(str(final), "exists already: another round ran at the same time")
        os.rename(tmp, final)
        return final
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_gains(path: str | Path, gainset: Mapping[str, Any]) -> None:
    """The gain set to deploy, written atomically (a temporary file renamed over `path`)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=p.parent)
    with os.fdopen(fd, "w") as f:
        f.write(json.dumps(gainset, indent=2) + "\n")
    os.replace(tmp, p)


def report_md(n: int, cal: Mapping[str, Any], gainset: Mapping[str, Any], structure: Mapping[str, Any],
              comparison: list[dict[str, Any]]) -> str:
    camp = gainset["campaign"]
    lines = [f"# Campaign round {n}", "",
             f"**{'Safe: deploy gains.json' if camp['safe'] else 'No gains it can call safe: nothing new to deploy'}**"
             f" ({camp['reason']}).", "",
             "## Model structure", "", f"Chosen: **{structure['chosen']}**: {structure['reason']}. "
             f"Scored on {structure['scored_on']}."
             + (" Delay and encoder latency, searched by {}: {}.".format(
                 structure["integers"]["searched_by"],
                 ", ".join(f"{k} {v}" for k, v in structure["integers"]["values"].items()))
                if structure.get("integers") else ""), "",
             "| candidate | held-out misfit (x noise floor) per fold | mean |", "|---|---|---|"]
    for cand in structure["candidates"]:
        lines.append(f"| {cand['name']} | {', '.join(f'{s:.3g}' for s in cand['fold_scores'])}"
                     f"{' (dropped: ' + cand['dropped'] + ')' if cand.get('dropped') else ''} | {cand['score']:.3g} |")
    if unpinned := gainset["campaign"].get("integers_unpinned"):
        lines += ["", "The runs cannot tell the fitted delay and latency from "
                  + ", ".join(f"delay {u[DELAY_PATH]} with latency {u[LATENCY_PATH]} (screened at {u['screen_ratio']:.3g}x"
                              + (f", {u['first_stage_ratio']:.3g}x on twice its length"
                                 if u.get("first_stage_ratio") is not None else "") + ")"
                              for u in unpinned)
                  + " (their costs within 5 % RMS of its own or below, on the screen's prefix of the runs and on twice its length): "
                  "each is a nominal scenario of the tuning, the objective the worst of their rmse "
                  "(docs/campaign.md, step 4)."]
    ad = cal["adequacy"]
    lines += ["", f"## Adequacy: {ad['verdict']}", "",
              "| run | angle RMS / floor | lag-1 autocorrelation | pressure RMS / floor | verdict |",
              "|---|---|---|---|---|"]
    for name, r in ad["runs"].items():
        a, p = r.get("angle", {}), r.get("pressure") or {}
        lines.append(f"| {name}{' (held out)' if r['held_out'] else ''} | {_f(a.get('ratio'))} | "
                     f"{_f(a.get('autocorrelation_lag1'))} | {_f(p.get('ratio'))} | {r['verdict']} |")
    lines += ["", f"Intervals widened by {math.sqrt(ad['interval_inflation']):.3g}x for the residuals' correlation "
              "(docs/calibration.md).", "", "## Fitted parameters", "", "| parameter | estimate | 95 % interval |",
              "|---|---|---|"]
    for path, prm in cal["parameters"].items():
        lines.append(f"| {path} | {_f(prm['estimate'])} | [{_f(prm['ci95'][0])}, {_f(prm['ci95'][1])}]"
                     f"{' (at its bound)' if prm.get('at_bound') else ''} |")
    if advice := bound_advice(cal):
        lines += ["", *advice]
    pred = camp["predicted"]
    lines += ["", "## Gains and predicted tracking", "", "`" + " ".join(f"{k}={_f(v)}" for k, v in gainset["gains"].items())
              + "`", "", f"Predicted rmse {_f(pred.get('rmse_deg'))} deg (range {pred.get('rmse_deg_range')}), "
              f"max {_f(pred.get('max_deg'))} deg (worst {_f(pred.get('max_deg_worst'))}) over "
              f"{pred.get('scenarios')} scenarios; margin kept to 95.2 deg: {camp['margin_deg']} deg.", ""]
    if comparison:
        lines += ["## Measured against predicted", "", *_table(
            ["run", "logged with round", "measured rmse", "predicted rmse", "measured max", "predicted max"],
            [[x["run"], x["logged_with_round"], _f(x["measured"]["rmse_deg"]), _f((x.get("predicted") or {}).get("rmse_deg")),
              _f(x["measured"]["max_deg"]), _f((x.get("predicted") or {}).get("max_deg"))] for x in comparison]), ""]
    if ref := camp.get("corners_refuted"):
        pm = ref["predicted_max_deg"]
        lines += ["## Corners refuted by the rig", "",
                  f"Round {comparison[0]['logged_with_round'] if comparison else '-'}'s gains ran on the rig to "
                  f"{', '.join(_f(m) for m in ref['measured_max_deg'])} deg; the calibrated model predicted "
                  f"{_f(next(iter(pm.values())))} deg ({'within' if ref['model_agrees'] else 'not within'} half the "
                  "margin). Corners predicting them more than the margin above the rig are left out of the tuning "
                  "(tuner/refutation.py):", "", *_table(
                      ["corner", "predicted max [deg]", "refuted"],
                      [[name, _f(v), "yes" if name in ref["refuted"] else "no"] for name, v in list(pm.items())[1:]]), ""]
    if steps := camp.get("steps_toward_tuned"):
        f = steps["deployed_fraction"]
        lines += ["## Steps toward the tuned gains", "",
                  f"The newly tuned gains were not safe ({steps['tuned_reason']}). Steps part of the way toward them "
                  f"from round {steps['from_round']}'s gains, which ran safely on the rig, were judged like any gain "
                  "set (tuner/trust_step.py); " + (f"the step {f:g} is deployed." if f is not None else
                                                   "none was safe and predicted better, so those gains stay."),
                  "", *_table(["fraction", "safe", "predicted objective [deg]", "why"],
                              [[f"{t['fraction']:g}", "yes" if t["safe"] else "no", _f(t["objective_deg"]),
                                str(t["reason"]).replace("|", "/")] for t in steps["tried"]]), ""]
    lines += ["![fit](fit.png)", ""]
    return "\n".join(lines)


def bound_advice(cal: Mapping[str, Any]) -> list[str]:
    """What to change in the campaign's base when a friction fit ended at a bound that the base
    sets (`common_parameters`: the Coulomb force and the static force's excess over it, each up to
    `FRICTION_BOX` x the base's static force; in results from before that box, the static force
    at its lower bound, the base's static force, or the Coulomb force at its upper one, that
    force): such an estimate and its interval say nothing of the rig. The runs often do not excite
    the breakaway force at all, so the advice is conditional."""
    params = cal.get("parameters") or {}
    larger = ("the rig's friction may be larger than the box the base sets allows, or the fit absorbed another "
              "effect into it. If the seals' forces are known to be larger, give the base a larger `friction.static_n` "
              "(the box is twice it)")
    smaller = ("the rig's breakaway (static) force may be lower than the base's, or the runs do not excite it. If the "
               "seals' breakaway force is known to be lower, give the base a smaller `friction.static_n`, between the "
               "seals' running and breakaway forces")
    out = []
    for path, end, what in (("friction.static_n", 0, smaller), ("friction.coulomb_n", 1, larger),
                            (STATIC_EXCESS_PATH, 1, larger)):
        prm = params.get(path) or {}
        bounds = prm.get("bounds")
        if (prm.get("at_bound") and bounds and (end == 1 or bounds[0] > 0)
                and abs(prm["estimate"] - bounds[end]) <= 1e-6 * max(1.0, abs(bounds[end]))):
            out.append(f"**{path} ended at its {'lower' if end == 0 else 'upper'} bound, {_f(float(bounds[end]))} N, "
                       f"which the base's static friction sets; its interval says nothing of the rig**: {what}, and "
                       "run the round again (docs/campaign.md, step 2).")
    return out


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    """A Markdown table's lines: the header, its rule, one line per row."""
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *["| " + " | ".join(str(c) for c in row) + " |" for row in rows]]


def _f(v: Any) -> str:
    return "-" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)
