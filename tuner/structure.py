"""Choosing the model structure of a calibration on data it did not fit.

Candidates differ in what the plant holds (spec sections 12 and 14): a first- or second-order
spool, with or without the pressure transducer's lag; the control delay and the encoder latency
are searched inside every fit (integers). Each candidate is fitted with the runs of one fold and
scored on the run(s) it did not fit: the named holdout runs if any, else leave-one-run-out over
the fitted runs (each run held out once, the others fitted). The score is the held-out residual
RMS over the noise floor, angle and pressure averaged (`tuner.adequacy`), then averaged over the
folds. The candidate with the lowest score wins, unless a simpler one (fewer fitted parameters)
scores within `SIMPLER_WITHIN` of it. Then friction, the dead band and the linkage play are
dropped from the winner when its first-fold fit cannot tell them from zero (their 95 % interval
holds 0) and dropping them does not score worse on held-out data. The report lists every
candidate, its score per fold, and why one won.

Three shortcuts keep the choice within a round's time (issue 17: a round in 5 minutes):

- **the integers are searched once per candidate**: the control delay and the encoder latency
  are searched (over their whole ranges) in the candidate's first fold (in a campaign's later
  rounds not at all: they hold what round 0 found for the candidate, `held`); its other folds fit the
  continuous parameters with the delay and latency that fold found (a property of the rig and
  the structure, not of which run is held out), which saves fitting every other (delay,
  latency) pair there. Not once for all candidates: a second-order spool absorbs a sample of
  delay (on the in-family rig it found 1 sample of the true 2, and the first-order candidates,
  held at 1, lost). The chosen structure's final fit holds its values (the report's `integers`);
- **a race inside the first fold** (with several folds): the first folds run the most flexible
  candidate first, and a later candidate's fit stops after a continuation stage on which it
  costs over `RACE_DROP`^2 x the best candidate's so far on the same prefixes (`_race_costs`, the
  calibration's `race_costs`); it is dropped (it cannot win);
- **a race over the folds**: every candidate is scored on the first fold; one that misses the
  held-out run by more than `RACE_DROP` x the best candidate's first-fold score is not scored on
  the other folds and cannot win (its report entry says `dropped`; its score is that fold's).
  Nor is a candidate with the pressure lag whose first-fold fit cannot tell the lag from 0 and
  that scores no better there than the same spool without it (`_lag_adds_nothing`): the same
  model with one more parameter, which the simpler one beats within `SIMPLER_WITHIN`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from models.scenario import Scenario
from tuner.adequacy import floors
from tuner.calibrate import INTEGER_PATHS, STATIC_EXCESS_PATH

SIMPLER_WITHIN = 0.05  # a simpler candidate within 5 % of the best score wins
UNSEEN_EFFECTS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # effect -> (the paths whose intervals must all hold 0, the paths no longer fitted without it)
    "friction": (("friction.coulomb_n", "friction.static_n", STATIC_EXCESS_PATH),
                 ("friction.coulomb_n", "friction.static_n", STATIC_EXCESS_PATH)),
    "dead band": (("valve.deadband_fraction",), ("valve.deadband_fraction",)),
    "linkage play": (("kinematics.linkage_play_deg",),
                     ("kinematics.linkage_play_deg", "kinematics.linkage_play_smoothing_force_n")),
}
RACE_DROP = 1.5  # a candidate this many times worse than the best on the first fold is not scored further
ProgressFn = Callable[[str], None]


@dataclass(frozen=True)
class Candidate:
    name: str
    parameters: dict[str, dict[str, Any]]  # calibration paths -> bounds
    dropped: tuple[str, ...] = ()  # effects switched off in the base ("friction", "dead band")

    def base_document(self, base: dict[str, Any]) -> dict[str, Any]:
        """The base scenario document with the dropped effects off."""
        for effect in self.dropped:
            base = _without(base, effect)
        return base


def spool_candidates(base: Scenario, common: Mapping[str, dict[str, Any]]) -> list[Candidate]:
    """The spool x pressure-lag candidates over the `common` parameters, simplest first."""
    first = {"valve.time_constant_s": {"low": 0.0005, "high": 0.03, "log": True}}
    second = {"valve.natural_frequency_hz": {"low": 15.0, "high": 500.0, "log": True},
              "valve.damping_ratio": {"low": 0.15, "high": 2.0}}
    lag = {"sensors.pressure_lag_s": {"low": 0.0, "high": 0.005}}
    out = [Candidate("first-order spool", {**common, **first}),
           Candidate("second-order spool", {**common, **second}),
           Candidate("first-order spool + pressure lag", {**common, **first, **lag}),
           Candidate("second-order spool + pressure lag", {**common, **second, **lag})]
    if base.valve.time_constant_s == 0 and not base.valve.second_order:
        out = [c for c in out if "first-order" not in c.name]  # an ideal valve has no lag to fit
    return out


def folds(runs: Sequence[str], holdout: Sequence[str]) -> list[tuple[list[str], list[str]]]:
    """(fitted, scored) run names per fold: the holdout if named, else leave-one-run-out."""
    if holdout:
        return [(list(runs), list(holdout))]
    if len(runs) < 2:
        return [(list(runs), list(runs))]  # nothing to hold out: scored on what it fitted (said)
    return [([r for r in runs if r != out], [out]) for out in runs]


def score_of(result: Mapping[str, Any], scored: Sequence[str], angle_floor: float, pressure_floor: float) -> float:
    """Held-out RMS / noise floor, angle and pressure averaged, over the scored runs."""
    parts = []
    for name in scored:
        m = result["holdout"].get(name) or result["fit"].get(name)
        ratios = [m["angle_rmse_deg"] / angle_floor]
        if m.get("load_pressure_rmse_mpa") is not None and pressure_floor > 0:
            ratios.append(m["load_pressure_rmse_mpa"] / pressure_floor)
        parts.append(sum(ratios) / len(ratios))
    return float(sum(parts) / len(parts)) if parts else math.inf


def choose_structure(
    spec: Mapping[str, Any], base: Scenario, runs: Sequence[str], holdout: Sequence[str], texts: Mapping[str, str],
    common: Mapping[str, dict[str, Any]], calibrate: Callable[[dict[str, Any], Mapping[str, str]], dict[str, Any]],
    progress: ProgressFn | None = None, fits: dict[str, dict[str, Any]] | None = None,
    held: Mapping[str, Mapping[str, int]] | None = None, known: Mapping[Any, int] | None = None,
    prefetch: Callable[[list[dict[str, Any]]], None] | None = None,
    fold_fits: dict[tuple[str, int], dict[str, Any]] | None = None,
) -> tuple[Candidate, dict[str, Any]]:
    """The structure chosen and the report (`candidates`: name, parameters, per-fold scores,
    score; `chosen`, `reason`, `scored_on`, `integers`: the delay and latency every fit held).
    `calibrate(spec_doc, texts)` runs one calibration; `fits` (if given) receives every
    candidate's first-fold result by name (a start for the final fit); `held` (candidate name ->
    delay and latency) holds those integers instead of searching them (a campaign's earlier
    round searched them on the same rig); `known` (path -> value) holds those for every candidate
    (a campaign's `known`: the datasheet's), over `held`. `prefetch(spec_docs)` (if given) is
    handed every candidate's first-fold spec before the first fit (to compile their replays
    side by side, `tuner.calibrate.prefetch_fits`); `fold_fits` (if given) receives every fit by
    (candidate name, fold index) (the starts of `drop_unseen_effects`' fits)."""
    af, pf = floors(base.sensors.encoder_resolution_deg, base.sensors.pressure_noise_mpa,
                    float(spec.get("noise", {}).get("angle_deg", 0.0027)), 0.01)
    plan = folds(runs, holdout)
    report: dict[str, Any] = {"scored_on": "holdout" if holdout else ("leave-one-run-out" if len(runs) > 1 else
                                                                       "the fitted run (only one run)"),
                              "folds": [{"fitted": f, "scored": s} for f, s in plan], "candidates": []}

    cands = spool_candidates(base, common)
    # Each candidate searches the integers on its first fold (a more flexible spool absorbs a
    # sample of delay: the integers belong to the structure) and holds them on its other folds.
    held = held or {}
    fits = fits if fits is not None else {}
    hold = [{**(held.get(cand.name) or {}), **(known or {})} or None for cand in cands]
    # The first folds run the most flexible candidate first: its costs on the continuation's
    # prefixes are the ones to beat, and a candidate whose every fit is over RACE_DROP^2 of the
    # best so far on a prefix stops there (`_race_costs`; the race below drops it). Only with
    # several folds, as the race over the folds: one fold is a forward one in a campaign (scored
    # on runs at other gains), where the fitted cost does not rank the held-out misfit
    # (spool55-latency-sag-drift round 1, 2026-12-25: the first-order spool, raced out on its
    # cost at 2.25x the leader's, then scored 209 against the leader's 1806 fitted in full).
    order = sorted(range(len(cands)), key=lambda i: -len(cands[i].parameters))
    if prefetch is not None:
        prefetch([_fold_doc(cands[i], plan[0], spec, hold[i]) for i in order])
    first_by: dict[int, tuple[float, dict[str, int]]] = {}
    done: list[dict[str, Any]] = []
    for i in order:
        first_by[i] = _fold(cands[i], 0, plan, spec, texts, calibrate, af, pf, progress, hold[i], fits=fits,
                            fold_fits=fold_fits, race=_race_costs(done) if len(plan) > 1 else None)
        done.append(fits[cands[i].name])
    first = [first_by[i] for i in range(len(cands))]
    raced_at = [(fits[c.name].get("search") or {}).get("raced_out_at_stage") for c in cands]
    # the best first-fold score of a fit that ran to the end (a raced-out fit's is not a full fit's)
    lead = min([score for (score, _), r in zip(first, raced_at, strict=True) if r is None]
               or [score for score, _ in first])
    by_name = {cand.name: score for cand, (score, _) in zip(cands, first, strict=True)}
    entries: list[dict[str, Any]] = []
    for cand, (score, fixed), raced in zip(cands, first, raced_at, strict=True):
        scores = [score]
        why_dropped = None
        if raced is not None:
            why_dropped = (f"its first-fold fit stopped after continuation stage {raced + 1}: its cost there over "
                           f"{RACE_DROP ** 2:g}x the best candidate's so far")
        elif len(plan) > 1 and score > RACE_DROP * lead:
            why_dropped = f"over {RACE_DROP:g}x the best first-fold score, {lead:.3g}"
        elif len(plan) > 1 and (parent := _lag_adds_nothing(cand, fits.get(cand.name), by_name)) is not None:
            why_dropped = (f"its pressure lag's interval holds 0 on the first fold and it scores no better than "
                           f"{parent} there: the same model with one more parameter")
        if why_dropped is None:
            scores += [_fold(cand, k, plan, spec, texts, calibrate, af, pf, progress, fixed, fold_fits=fold_fits)[0]
                       for k in range(1, len(plan))]
        entry: dict[str, Any] = {"name": cand.name, "parameters": sorted(cand.parameters), "fold_scores": scores,
                                 "score": float(sum(scores) / len(scores)), "integers": fixed}
        if why_dropped is not None:
            entry["dropped"] = why_dropped
        report["candidates"].append(entry)
        entries.append(entry)
    # The race's survivors compete; a dropped candidate cannot win on its one fold.
    alive = [i for i, e in enumerate(entries) if "dropped" not in e]
    best = min((entries[i] for i in alive), key=lambda e: e["score"])
    chosen_i = next(i for i in alive
                    if entries[i]["score"] <= best["score"] * (1 + SIMPLER_WITHIN)
                    and len(entries[i]["parameters"]) <= len(best["parameters"]))
    e = entries[chosen_i]
    chosen, entry = cands[chosen_i], e
    why = (f"{chosen.name}: lowest held-out misfit ({entry['score']:.3g}x the noise floor)" if entry is best else
           f"{chosen.name}: within {SIMPLER_WITHIN:.0%} of the best ({best['name']}, {best['score']:.3g}) with fewer parameters")
    report.update(chosen=chosen.name, reason=why, integers={"values": entry["integers"], "searched_by": chosen.name})
    return chosen, report


def _race_costs(results: Sequence[Mapping[str, Any]]) -> list[float] | None:
    """The costs a next candidate's first-fold fit must beat on each continuation stage:
    `RACE_DROP`^2 (the race's ratio, on residual RMS, in cost) x the best of `results`' stage
    costs (fits of the same runs: the same prefixes); None without any."""
    best: list[float] = []
    samples: list[int] | None = None
    for r in results:
        search = r.get("search") or {}
        costs, stages = search.get("stage_costs") or [], search.get("stage_samples") or []
        if not costs or (samples is not None and stages != samples):
            continue
        samples = samples or list(stages)
        best = [min(c for c in (best[j] if j < len(best) else None, costs[j] if j < len(costs) else None)
                    if c is not None) for j in range(max(len(best), len(costs)))]
    return [RACE_DROP ** 2 * c for c in best] or None


def _lag_adds_nothing(cand: Candidate, result: Mapping[str, Any] | None, first_scores: Mapping[str, float]) -> str | None:
    """The candidate without the pressure lag (its name) when `cand` adds the lag and its
    first-fold fit (`result`) cannot tell the lag from 0 (its 95 % interval holds 0) while it
    scores no better than that candidate on the same fold (not below it by `SIMPLER_WITHIN`):
    such a candidate could not win (a simpler one within 5 % does), so its other folds are not
    run. None otherwise."""
    suffix = " + pressure lag"
    if not cand.name.endswith(suffix) or result is None:
        return None
    parent = cand.name[: -len(suffix)]
    lag = (result.get("parameters") or {}).get("sensors.pressure_lag_s") or {}
    ci = lag.get("ci95")
    if parent not in first_scores or ci is None or float(ci[0]) > 0.0:
        return None
    return parent if first_scores[cand.name] * (1 + SIMPLER_WITHIN) >= first_scores[parent] else None


def _fold(cand: Candidate, k: int, plan: Sequence[tuple[list[str], list[str]]], spec: Mapping[str, Any],
          texts: Mapping[str, str], calibrate: Callable[[dict[str, Any], Mapping[str, str]], dict[str, Any]],
          af: float, pf: float, progress: ProgressFn | None = None, fixed: Mapping[str, int] | None = None,
          base_doc: Mapping[str, Any] | None = None,
          fits: dict[str, dict[str, Any]] | None = None,
          fold_fits: dict[tuple[str, int], dict[str, Any]] | None = None,
          warm: bool = False, race: list[float] | None = None) -> tuple[float, dict[str, int]]:
    """(held-out score, the integers the fit found) of one candidate on fold `k`. `fixed`: the
    delay and latency to hold (not searched), set in the base document. `fits`: the first fold's
    calibration result is kept there under the candidate's name; `fold_fits`: every fold's, by
    (name, k). `warm`: `base_doc` is a fit of this fold's runs (no continuation over prefixes).
    `race`: the fit's `race_costs`."""
    if progress:
        progress(f"structure: {cand.name}, fold {k + 1}/{len(plan)}" + (" (from the fit with it)" if warm else ""))
    doc = _fold_doc(cand, plan[k], spec, fixed, base_doc)
    doc = doc | ({"continuation": False} if warm else {}) | ({"race_costs": race} if race else {})
    result = calibrate(doc, texts)
    if fits is not None and k == 0:
        fits[cand.name] = result
    if fold_fits is not None:
        fold_fits[(cand.name, k)] = result
    found = {path: int(result["parameters"][path]["estimate"]) for path in INTEGER_PATHS if path in result["parameters"]}
    return score_of(result, plan[k][1], af, pf), {**(fixed or {}), **found}


def _fold_doc(cand: Candidate, fold: tuple[list[str], list[str]], spec: Mapping[str, Any],
              fixed: Mapping[str, int] | None = None, base_doc: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The calibration spec of one candidate on one (fitted, scored) fold, `fixed` integers held."""
    fitted, scored = fold
    params = dict(cand.parameters)
    base = dict(base_doc if base_doc is not None else spec["base"])
    for path, value in (fixed or {}).items():
        params.pop(path, None)
        base = _set(base, path, value)
    return {**spec, "runs": fitted, "holdout": [s for s in scored if s not in fitted], "parameters": params,
            "base": base}


def _set(doc: Mapping[str, Any], path: str, value: Any) -> dict[str, Any]:
    """`doc` with the dotted `path` (objects only) set to `value`, copied along the path."""
    head, _, rest = path.partition(".")
    out = dict(doc)
    out[head] = _set(out.get(head) or {}, rest, value) if rest else value
    return out


def drop_unseen_effects(
    chosen: Candidate, result: Mapping[str, Any], report: dict[str, Any], spec: Mapping[str, Any], base: Scenario,
    runs: Sequence[str], holdout: Sequence[str], texts: Mapping[str, str],
    calibrate: Callable[[dict[str, Any], Mapping[str, str]], dict[str, Any]], progress: ProgressFn | None = None,
    fits: dict[str, dict[str, Any]] | None = None, tried: set[str] | None = None,
    fold_fits: dict[tuple[str, int], dict[str, Any]] | None = None,
) -> Candidate:
    """Friction, the dead band and the linkage play off (`UNSEEN_EFFECTS`: friction forces and
    dead band 0, the play's fields out of the document) when the chosen fit's interval of each
    of the effect's tested paths holds 0 and the structure without it scores no worse
    (`SIMPLER_WITHIN`) on held-out data. A play the runs cannot tell from 0 is not harmless: it
    moves the modelled cover by up to half its gap whatever the gains (spool55-latency-sag-drift,
    a rig without play, fitted 0.09 deg, interval [-0.06, 0.24], and no gains kept the limit's
    margin on that model). The fits hold the integers of `report["integers"]` (else those of
    `result`); `fits` as in `choose_structure`; `tried` (if given): effects not to test again,
    and the effects this call scores are added to it. `fold_fits` (if given, as in
    `choose_structure`): an effect is tested only if its intervals hold 0 in every fold's fit
    of `chosen` there too (not only in `result`'s: a campaign hands the first fold's, of one run
    fewer than the whole, whose wider intervals alone sent spool55-latency-sag-drift's friction and
    dead band to be scored, 55 s, and both were kept; an effect pinned on a fold is listed in
    the report's `kept_pinned`); a fold whose fit of `chosen` is there starts from it with the effect
    switched off and fits the whole runs at once (no continuation over their prefixes: the start
    is a fit of those runs; a fold fit from the base took 15-20 s of a round), and every new fold
    fit is added."""
    af, pf = floors(base.sensors.encoder_resolution_deg, base.sensors.pressure_noise_mpa, 0.0027, 0.01)
    plan = folds(runs, holdout)
    for effect, (tested, removed) in UNSEEN_EFFECTS.items():
        present = [p for p in tested if p in chosen.parameters]
        if not present or (tried is not None and effect in tried):
            continue
        if not all(result["parameters"][p]["ci95"][0] <= 0.0 for p in present):
            continue
        pinned = [k + 1 for k in range(len(plan)) if not _holds_zero((fold_fits or {}).get((chosen.name, k)), present)]
        if pinned:
            report.setdefault("kept_pinned", []).append({"effect": effect, "structure": chosen.name, "folds": pinned})
            report["reason"] = (report.get("reason", "") + f"; {effect} kept on {chosen.name} (its interval does not "
                                f"hold 0 in the fit of fold {', '.join(map(str, pinned))})")
            continue
        if tried is not None:
            tried.add(effect)
        reduced = Candidate(f"{chosen.name} without {effect}",
                            {k: v for k, v in chosen.parameters.items() if k not in removed}, (*chosen.dropped, effect))
        fixed = dict((report.get("integers") or {}).get("values") or {}) or {
            path: int(result["parameters"][path]["estimate"]) for path in INTEGER_PATHS if path in result["parameters"]}
        scores = []
        for k in range(len(plan)):
            start = (fold_fits or {}).get((chosen.name, k))
            warm = start is not None and isinstance(start.get("scenario"), dict)
            base_doc = reduced.base_document(start["scenario"] if warm and start is not None else spec["base"])
            scores.append(_fold(reduced, k, plan, spec, texts, calibrate, af, pf, progress, fixed, base_doc, fits,
                                fold_fits, warm)[0])
        score = float(sum(scores) / len(scores))
        report["candidates"].append({"name": reduced.name, "parameters": sorted(reduced.parameters),
                                     "fold_scores": scores, "score": score})
        best = next(c for c in report["candidates"] if c["name"] == chosen.name)["score"]
        if score <= best * (1 + SIMPLER_WITHIN):
            report["reason"] += f"; {effect} dropped (its interval holds 0 and without it scores {score:.3g})"
            report["chosen"] = reduced.name
            chosen = reduced
    return chosen


def _holds_zero(fit: Mapping[str, Any] | None, paths: Sequence[str]) -> bool:
    """Whether `fit`'s 95 % interval of every one of `paths` holds 0 (a path it has no interval
    of, or no fit, says nothing against it)."""
    params = (fit or {}).get("parameters") or {}
    return all((ci := (params.get(p) or {}).get("ci95")) is None or float(ci[0]) <= 0.0 for p in paths)


def reduce_structure(
    chosen: Candidate, result: dict[str, Any], refit: Callable[[Candidate], dict[str, Any]],
    report: dict[str, Any], spec: Mapping[str, Any], base: Scenario, runs: Sequence[str], holdout: Sequence[str],
    texts: Mapping[str, str], calibrate: Callable[[dict[str, Any], Mapping[str, str]], dict[str, Any]],
    progress: ProgressFn | None = None, fits: dict[str, dict[str, Any]] | None = None,
    fold_fits: dict[tuple[str, int], dict[str, Any]] | None = None,
) -> tuple[Candidate, dict[str, Any]]:
    """(structure, the fit its effects were last tested on): `drop_unseen_effects` on `result`'s
    intervals until nothing more drops. After a drop the effects not yet scored are tested on the
    reduced structure's fit (`refit(reduced)`; a campaign hands its first-fold fit, which the drop's
    own scoring made): one effect's interval can hold 0 only once another is gone
    (unseen-sagdyn-fricasym, 2026-12-24: the friction forces pinned beside a linkage play, and
    their intervals holding 0 once the play was dropped). At most one pass per effect."""
    tried: set[str] = set()
    for _ in range(len(UNSEEN_EFFECTS)):
        reduced = drop_unseen_effects(chosen, result, report, spec, base, runs, holdout, texts, calibrate, progress,
                                      fits, tried, fold_fits)
        if reduced is chosen:
            break
        chosen, result = reduced, refit(reduced)
    return chosen, result


def _without(base: dict[str, Any], effect: str) -> dict[str, Any]:
    """The base document with an effect switched off (friction forces 0, dead band 0, the
    linkage play's fields left out: absent, the play is off and not part of the structure)."""
    doc = dict(base)
    if effect == "friction":
        doc["friction"] = {**doc.get("friction", {}), "coulomb_n": 0.0, "static_n": 0.0}
    elif effect == "linkage play":
        doc["kinematics"] = {k: v for k, v in (doc.get("kinematics") or {}).items() if not k.startswith("linkage_play_")}
    else:
        doc["valve"] = {**doc.get("valve", {}), "deadband_fraction": 0.0}
    return doc
