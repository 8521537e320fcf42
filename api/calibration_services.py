"""Calibration jobs over HTTP (what `api.calibration_routes` calls): reading the two body forms,
validating everything before anything is stored, status documents, results and fit plots.

A calibration job is a job of kind ``calibration`` in the one job queue (`jobs.store`): same
leases, retries, fencing, cancel, quotas and tenants as tuning jobs. Its stored spec is
``{"calibration": <the normalised calibration spec>, "runs": {name: {rows, sha256, fitted}}}``
(the digests make an Idempotency-Key replay with other CSV contents a conflict); the CSV texts
are the job's inputs (``{"runs": {name: text}}``), stored in the same insert, read by the worker
(`jobs.calibration`) and by the fit plot only.

Body forms (both validated the same way, before the job is stored: a bad spec field, a bad CSV
file or a run without its file is a 422 naming it and nothing is stored):

- a JSON or YAML document: the calibration spec (docs/calibration.md) with ``runs`` (and
  ``holdout``) as mappings ``{run name: CSV text}`` instead of lists of file names;
- ``multipart/form-data``: a part ``spec`` (the spec exactly as `tuner calibrate` reads it,
  JSON or YAML, ``runs``/``holdout`` naming the files) and one part per run: its part name is the
  run's name as the spec gives it, or it is a file whose filename is that name or its last path
  component (``curl -F spec=@calibrate.yaml -F run=@recordings/fit-a.csv ...``).

Field names: spec fields are ``body.<field>`` (``body.parameters.load[2].force_n.low``); a
run's CSV errors are ``body.runs.<name>`` (or ``body.holdout.<name>``) with the CLI's message
naming the file, row and column (``fit-a.csv, row 102, column t_s: not a number: '0.1x'``).
"""

from __future__ import annotations

import posixpath
import re
import threading
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from pydantic import ValidationError

from api import services
from api.auth import Principal
from api.bodies import JSON_TYPES, YAML_TYPES, parse_document
from api.problems import PointedInput
from api.schemas import (
    CalibrationLinks,
    CalibrationProgress,
    CalibrationStatus,
    RunSummary,
)
from api.services import (
    error_text,
    json_safe,
    owner_visible,
    resource_links,
    timestamp,
    visible_page,
)
from api.settings import Settings
from jobs.store import CALIBRATION_KIND, Job, JobPage, JobState, JobStore
from models.errors import InvalidInput, NotFound

SPEC_PART = "spec"
RUN_GROUPS = ("runs", "holdout")
INPUT_RUNS = "runs"  # = jobs.calibration.INPUT_RUNS
MAX_RUN_PARTS = 64


class CalibrationNotFound(NotFound):
    """No calibration has this id (or it belongs to another tenant, or it is a tuning job)."""

    def __init__(self, calibration_id: str) -> None:
        self.calibration_id = calibration_id
        super().__init__("calibration", f"calibration {calibration_id!r} not found")

    def __reduce__(self) -> tuple[type, tuple[str]]:  # type: ignore[override]
        return (type(self), (self.calibration_id,))


# ---------------------------------------------------------------- the two body forms


@dataclass(frozen=True)
class CalibrationInput:
    """A submitted calibration: the spec document (runs and holdout as lists of names), the CSV
    text of every run by name, and how to name a run in errors."""

    spec: dict[str, Any]
    texts: dict[str, str]
    inline: bool  # True: a JSON/YAML document with the runs in it; False: multipart
    document: dict[str, Any]  # what the client sent as the document (for JSON pointers)


def _escape(token: str) -> str:
    return token.replace("~", "~0").replace("/", "~1")


def from_document(doc: dict[str, Any]) -> CalibrationInput:
    """The JSON/YAML form: ``runs`` and ``holdout`` map run names to CSV texts."""
    texts: dict[str, str] = {}
    spec = dict(doc)
    for group in RUN_GROUPS:
        if group not in doc:
            continue
        runs = doc[group]
        if isinstance(runs, list):
            raise InvalidInput(
                f"body.{group}",
                "give the runs inline as {name: CSV text} (or upload the spec and its files "
                "as multipart/form-data)",
            )
        if not isinstance(runs, dict):
            raise InvalidInput(f"body.{group}", "must be a mapping {run name: CSV text}")
        for name, text in runs.items():
            if not isinstance(text, str):
                raise PointedInput(
                    f"body.{group}.{name}",
                    "must be the run's CSV text (a string)",
                    f"/{group}/{_escape(name)}",
                )
            if name in texts:
                raise PointedInput(
                    f"body.{group}.{name}", f"run {name!r} is named twice", f"/{group}/{_escape(name)}"
                )
            texts[name] = text
        spec[group] = list(runs)
    return CalibrationInput(spec, texts, inline=True, document=doc)


@dataclass(frozen=True)
class Part:
    """One part of a multipart body: its field name, filename (file parts) and content."""

    name: str
    filename: str | None
    content: bytes
    content_type: str | None = None


def _text(part: Part, field: str) -> str:
    try:
        return part.content.decode("utf-8")
    except UnicodeDecodeError:
        raise InvalidInput(field, "is not UTF-8 text (a CSV file)") from None


def from_parts(parts: list[Part]) -> CalibrationInput:
    """The multipart form: a ``spec`` part and one part per run (see the module docstring)."""
    specs = [p for p in parts if p.name == SPEC_PART]
    if not specs:
        raise InvalidInput("body.spec", "a multipart calibration needs a part named spec")
    if len(specs) > 1:
        raise InvalidInput("body.spec", "more than one part named spec")
    spec_part = specs[0]
    try:
        doc = parse_document(spec_part.content, _spec_syntax(spec_part))
    except InvalidInput as exc:
        raise InvalidInput("body.spec", exc.message) from None
    names: list[str] = []
    for group in RUN_GROUPS:
        value = doc.get(group, [])
        if isinstance(value, list):
            names += [n for n in value if isinstance(n, str)]
    texts: dict[str, str] = {}
    for part in parts:
        if part is spec_part:
            continue
        name = _run_of(part, names)
        if name in texts:
            raise InvalidInput(f"body.{part.name}", f"a second file for run {name!r}")
        texts[name] = _text(part, f"body.runs.{name}")
    return CalibrationInput(doc, texts, inline=False, document=doc)


def _spec_syntax(part: Part) -> str:
    """JSON or YAML: by the part's content type, else its filename, else its first character
    (YAML 1.1 would read JSON's `1e-06` as a string)."""
    media = (part.content_type or "").split(";", 1)[0].strip().lower()
    if media in JSON_TYPES:
        return "json"
    if media in YAML_TYPES:
        return "yaml"
    name = (part.filename or "").lower()
    if name.endswith(".json"):
        return "json"
    if name.endswith((".yaml", ".yml")):
        return "yaml"
    return "json" if part.content.lstrip()[:1] in (b"{", b"[") else "yaml"


def _run_of(part: Part, names: list[str]) -> str:
    """The run name a part is the file of."""
    if part.name in names:
        return part.name
    if part.filename:
        if part.filename in names:
            return part.filename
        base = posixpath.basename(part.filename.replace("\\", "/"))
        matches = [n for n in names if posixpath.basename(n) == base]
        if len(matches) == 1:
            return matches[0]
        if len(matches) > 1:
            raise InvalidInput(
                f"body.{part.name}",
                f"file {part.filename!r} could be any of the runs {matches}: name the part after "
                "the run",
            )
    label = f"file {part.filename!r}" if part.filename else f"part {part.name!r}"
    raise InvalidInput(
        f"body.{part.name}", f"{label} is not named in the spec's runs or holdout (not a run)"
    )


# ---------------------------------------------------------------- validation


def pointer_in(doc: Any, path: str) -> str:
    """The JSON pointer of a dotted `path` into `doc`, where keys may contain dots (a parameter
    path, a run name): the longest key that matches at each level; stops where nothing does."""
    node, pointer, rest = doc, "", path
    while rest:
        if isinstance(node, dict):
            keys = [k for k in node if rest == k or rest.startswith(k + ".")]
            if not keys:
                break
            key = max(keys, key=len)
            node = node[key]
        elif isinstance(node, list):
            head = rest.split(".", 1)[0]
            if not head.isdigit() or int(head) >= len(node):
                break
            key, node = head, node[int(head)]
        else:
            break
        pointer += "/" + _escape(str(key))
        rest = rest[len(key) + 1 :]
    return pointer


def _names(spec: dict[str, Any], group: str) -> list[str]:
    value = spec.get(group)
    return [n for n in value if isinstance(n, str)] if isinstance(value, list) else []


_INDEXED = re.compile(r"^(runs|holdout)\.(\d+)(?:\.(.*))?$")


def _located(exc: InvalidInput, inp: CalibrationInput) -> InvalidInput:
    """`exc` from the tuner, renamed to what the client sent (see the module docstring)."""
    field = exc.field or ""
    for group in RUN_GROUPS:  # a CSV error: its field is "<file>, row R, column C"
        for name in sorted(_names(inp.spec, group), key=len, reverse=True):
            if field == name or field.startswith(name + ", "):
                pointer = f"/{group}/{_escape(name)}" if inp.inline else None
                return PointedInput(f"body.{group}.{name}", f"{field}: {exc.message}", pointer)
    m = _INDEXED.match(field)
    if m and inp.inline:  # runs.0 of the list we made -> the run's name in the mapping
        names = _names(inp.spec, m.group(1))
        i = int(m.group(2))
        if i < len(names):
            name = names[i]
            return PointedInput(
                f"body.{m.group(1)}.{name}", exc.message, f"/{m.group(1)}/{_escape(name)}"
            )
    doc = inp.document
    return PointedInput(f"body.{field}" if field else "body", exc.message, pointer_in(doc, field))


@dataclass(frozen=True)
class Checked:
    """A validated calibration, ready to store."""

    spec: dict[str, Any]  # the job's stored spec
    inputs: dict[str, Any]  # the job's inputs


def check_calibration(inp: CalibrationInput) -> Checked:
    """Everything the tuner checks before it fits (spec fields, parameter paths and bounds, the
    base, every CSV file), plus types exactly as the OpenAPI states them (no numbers as strings
    or booleans). `InvalidInput` naming the field; cheap: no model is compiled."""
    from models.scenario import first_error
    from tuner.calibrate import CalibrationSpec, parse_spec, prepare_problem

    try:
        try:
            CalibrationSpec.model_validate(inp.spec, strict=True)
        except ValidationError as exc:
            raise first_error(exc) from None
        spec = parse_spec(inp.spec)
        named = set(spec.runs) | set(spec.holdout)
        for name in inp.texts:
            if name not in named:
                raise InvalidInput(f"runs.{name}", "not named in the spec's runs or holdout")
        try:
            problem = prepare_problem(spec, inp.texts, None)
        except OverflowError as exc:
            raise InvalidInput("", f"a number is out of range: {exc}") from None
    except InvalidInput as exc:
        if isinstance(exc, PointedInput):
            raise
        raise _located(exc, inp) from None
    runs = {
        r.name: {"rows": len(r.t_s), "sha256": r.sha256, "fitted": fitted}
        for fitted, group in ((True, problem.runs), (False, problem.holdout))
        for r in group
    }
    doc = json_safe(spec.model_dump(mode="json"))
    texts = {name: inp.texts[name] for name in runs}
    return Checked({"calibration": doc, "runs": runs}, {INPUT_RUNS: texts})


def submit_calibration(
    store: JobStore,
    settings: Settings,
    checked: Checked,
    idempotency_key: str | None,
    *,
    principal: Principal | None = None,
) -> tuple[Job, bool]:
    """Enqueue a checked calibration as `principal`'s (quota and idempotency as tuning jobs)."""
    owner = None if principal is None else principal.name
    if idempotency_key is not None and owner is not None:
        idempotency_key = f"{owner}\x1f{idempotency_key}"
    return store.submit(
        checked.spec,
        idempotency_key=idempotency_key,
        owner=owner,
        max_active=None if principal is None else settings.max_active_jobs_per_tenant,
        kind=CALIBRATION_KIND,
        inputs=checked.inputs,
    )


# ---------------------------------------------------------------- reading


def get_calibration(store: JobStore, calibration_id: str, *, principal: Principal | None) -> Job:
    """The calibration job; `CalibrationNotFound` if there is none of that id the principal
    may see (someone else's, or a tuning job, is the same 404)."""
    from jobs.errors import JobNotFound

    try:
        job = store.get(calibration_id)
    except JobNotFound:
        raise CalibrationNotFound(calibration_id) from None
    if job.kind != CALIBRATION_KIND or not owner_visible(job.owner, principal):
        raise CalibrationNotFound(calibration_id)
    return job


def list_calibrations(
    store: JobStore,
    *,
    principal: Principal | None,
    state: JobState | None = None,
    limit: int = 50,
    cursor: str | None = None,
) -> JobPage:
    return visible_page(store, CALIBRATION_KIND, principal=principal, state=state, limit=limit,
                        cursor=cursor)  # fmt: skip


def cancel_calibration(store: JobStore, calibration_id: str, *, principal: Principal | None) -> Job:
    get_calibration(store, calibration_id, principal=principal)
    return store.request_cancel(calibration_id)


def calibration_links(calibration_id: str) -> CalibrationLinks:
    return resource_links(f"/v1/calibrations/{calibration_id}", CalibrationLinks)


def calibration_status(job: Job) -> CalibrationStatus:
    spec = job.spec if isinstance(job.spec, dict) else {}
    cal = spec.get("calibration") if isinstance(spec.get("calibration"), dict) else {}
    assert isinstance(cal, dict)
    progress = dict(job.progress or {})
    runs = spec.get("runs") if isinstance(spec.get("runs"), dict) else {}
    assert isinstance(runs, dict)
    base = cal.get("base")
    extra = {k: v for k, v in progress.items() if k not in ("simulations", "best_objective")}
    return CalibrationStatus(
        id=str(job.id),
        name=str(cal.get("name", "calibrated")),
        owner=job.owner,
        state=JobState(job.state),
        attempts=int(job.attempts),
        max_attempts=int(job.max_attempts),
        cancel_requested=bool(job.cancel_requested),
        progress=CalibrationProgress.model_validate(
            json_safe(
                {
                    **extra,
                    "evaluations": int(progress.get("simulations") or 0),
                    "best_weighted_rms": progress.get("best_objective"),
                }
            )
        ),
        error=error_text(job.error),
        base=base if isinstance(base, str) else None,
        parameters=[str(p) for p in (cal.get("parameters") or {})],
        runs={str(n): RunSummary.model_validate(r) for n, r in runs.items()},
        created_at=timestamp(job.created_at) or datetime.now(UTC),
        started_at=timestamp(job.started_at),
        finished_at=timestamp(job.finished_at),
        updated_at=timestamp(job.updated_at),
        version=int(job.version),
        links=calibration_links(str(job.id)),
    )


def status_document(job: Job) -> dict[str, Any]:
    return calibration_status(job).model_dump(mode="json")


def require_result(job: Job) -> dict[str, Any]:
    """The calibration/v1 document, or `Conflict` saying why there is none (yet)."""
    result: dict[str, Any] = json_safe(services.require_result(job, noun="calibration"))
    return result


def calibration_result(
    store: JobStore, calibration_id: str, *, principal: Principal | None
) -> tuple[Job, dict[str, Any]]:
    job = get_calibration(store, calibration_id, principal=principal)
    return job, require_result(job)


class FitPlotCache:
    """Rendered fit plots by calibration id and version (a result never changes); rendering is
    serialised (matplotlib's state is not thread-safe)."""

    def __init__(self, size: int = 16) -> None:
        self._size = size
        self._items: OrderedDict[str, bytes] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, store: JobStore, job: Job) -> bytes:
        key = f"{job.id}.{job.version}"
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            result = require_result(job)
            from tuner.calibrate import fit_png_of_result

            runs = store.inputs(job.id).get(INPUT_RUNS) or {}
            png = fit_png_of_result(result, _texts(runs))
            self._items[key] = png
            while len(self._items) > self._size:
                self._items.popitem(last=False)
            return png


def _texts(runs: Mapping[str, Any]) -> dict[str, str]:
    return {str(k): str(v) for k, v in runs.items()}


def calibration_plot(
    store: JobStore, plots: FitPlotCache, calibration_id: str, *, principal: Principal | None
) -> tuple[Job, bytes]:
    job = get_calibration(store, calibration_id, principal=principal)
    return job, plots.get(store, job)
