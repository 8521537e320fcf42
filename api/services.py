"""What the route handlers call: job submission with caps, status documents, ETags, the
synchronous simulation. Kept apart from the routes so they stay thin."""

from __future__ import annotations

import asyncio
import json
import math
import threading
from collections import OrderedDict
from datetime import UTC, datetime
from typing import Any, TypeVar, get_args

from anyio import to_thread
from fastapi.responses import JSONResponse

from api.auth import Principal
from api.budget import BUDGET_KEY, apply_caps
from api.problems import located
from api.schemas import (
    ControllerName,
    GainSet,
    JobLinks,
    JobProgress,
    JobStatus,
    Metrics,
    SimulateRequest,
    SimulateResponse,
    Trajectories,
)
from api.settings import Settings
from jobs.errors import JobNotFound
from jobs.store import DEFAULT_KIND, Job, JobPage, JobState, JobStore
from models.errors import Conflict, InvalidInput
from models.scenario import PRESET_NAMES, scenario_from_document

GAINSET_SCHEMA = "gainset/v1"


# ---------------------------------------------------------------- JSON hygiene


def json_safe(value: Any) -> Any:
    """Plain JSON types; non-finite floats become null (JSON has no NaN/inf)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return json_safe(value.tolist())
    return value


def timestamp(value: Any) -> datetime | None:
    if value is None:
        return None
    if isinstance(value, datetime):
        return value if value.tzinfo else value.replace(tzinfo=UTC)
    if isinstance(value, int | float):
        return datetime.fromtimestamp(float(value), tz=UTC)
    if isinstance(value, str):
        parsed = datetime.fromisoformat(value)
        return parsed if parsed.tzinfo else parsed.replace(tzinfo=UTC)
    raise TypeError(f"not a timestamp: {value!r}")


def error_text(error: Any) -> str | None:
    if error is None or isinstance(error, str):
        return error
    if isinstance(error, dict):
        msg = error.get("message") or error.get("detail")
        kind = error.get("type")
        if msg:
            return f"{kind}: {msg}" if kind else str(msg)
        return json.dumps(json_safe(error), sort_keys=True)
    return str(error)


# ---------------------------------------------------------------- job documents


L = TypeVar("L", bound=JobLinks)


def resource_links(base: str, model: type[L]) -> L:
    """The links of the job or calibration at path `base`."""
    return model(
        self=base, result=f"{base}/result", events=f"{base}/events", plot=f"{base}/plot.png", cancel=f"{base}/cancel"
    )


def job_links(job_id: str) -> JobLinks:
    return resource_links(f"/v1/jobs/{job_id}", JobLinks)


def job_status(job: Job) -> JobStatus:
    progress = json_safe(dict(job.progress or {}))
    spec = job.spec if isinstance(job.spec, dict) else {}
    budget = spec.get(BUDGET_KEY)
    name = spec.get("name")
    return JobStatus(
        id=str(job.id),
        name=name if isinstance(name, str) else None,
        owner=job.owner,
        state=JobState(job.state),
        attempts=int(job.attempts),
        max_attempts=int(job.max_attempts),
        cancel_requested=bool(job.cancel_requested),
        progress=JobProgress.model_validate(progress),
        error=error_text(job.error),
        budget=json_safe(budget) if isinstance(budget, dict) else None,
        created_at=timestamp(job.created_at) or datetime.now(UTC),
        started_at=timestamp(job.started_at),
        finished_at=timestamp(job.finished_at),
        updated_at=timestamp(job.updated_at),
        version=int(job.version),
        links=job_links(str(job.id)),
    )


def etag(job: Job) -> str:
    return f'"{job.id}.{job.version}"'


def etag_matches(if_none_match: str | None, tag: str) -> bool:
    """RFC 9110 weak comparison of `If-None-Match` against our (strong) tag."""
    if not if_none_match:
        return False
    for candidate in if_none_match.split(","):
        c = candidate.strip()
        if c == "*":
            return True
        if c.startswith("W/"):
            c = c[2:]
        if c == tag:
            return True
    return False


# ---------------------------------------------------------------- submission

_CALIBRATED_KEYS = ("from_calibration", "draws", "seed")


def _calibrated_blocks_alone(spec: dict[str, Any]) -> dict[str, Any]:
    """The normalised spec with every Monte-Carlo block that draws `from_calibration` cut to
    that, `draws` and `seed`: normalising fills in the other ranges' defaults, which a block
    drawing from a calibration refuses (`tuner.jobspec.MonteCarlo`), so the stored spec
    would fail in the worker although the submitted one was valid."""

    def alone(block: Any) -> Any:
        if isinstance(block, dict) and block.get("from_calibration") is not None:
            return {k: block[k] for k in _CALIBRATED_KEYS if k in block}
        return block

    out = dict(spec)
    if "variations" in out:
        out["variations"] = alone(out["variations"])
    validation = out.get("validation")
    if isinstance(validation, dict) and "monte_carlo" in validation:
        out["validation"] = {**validation, "monte_carlo": alone(validation["monte_carlo"])}
    return out



def submit_job(
    store: JobStore,
    settings: Settings,
    raw_spec: dict[str, Any],
    idempotency_key: str | None,
    *,
    principal: Principal | None = None,
) -> tuple[Job, bool]:
    """Validate (tuner), apply the server's caps, enqueue as `principal`'s job (at most
    `TUNER_MAX_ACTIVE_JOBS_PER_TENANT` active: `QuotaExceeded`). Field errors are `body.*`.
    Idempotency keys are per tenant."""
    from tuner.service import validate_job

    with located("body"):
        try:
            spec = validate_job(raw_spec)  # also refuses scenario strings that are not presets
        except OverflowError as exc:  # e.g. duration_s / sample_time_s beyond float range
            raise InvalidInput("", f"a number is out of range: {exc}") from None
        spec = apply_caps(raw_spec, spec, settings)
    spec = _calibrated_blocks_alone(json_safe(spec))
    owner = None if principal is None else principal.name
    if idempotency_key is not None and owner is not None:
        idempotency_key = f"{owner}\x1f{idempotency_key}"
    return store.submit(
        spec,
        idempotency_key=idempotency_key,
        owner=owner,
        max_active=None if principal is None else settings.max_active_jobs_per_tenant,
    )


# ---------------------------------------------------------------- tenant visibility


def owner_visible(owner: str | None, principal: Principal | None) -> bool:
    """None (auth off) and admins see every job; a tenant only its own (not ownerless ones)."""
    return principal is None or principal.admin or owner == principal.name


def can_see(job: Job, principal: Principal | None) -> bool:
    return owner_visible(job.owner, principal)


def get_job(store: JobStore, job_id: str, *, principal: Principal | None) -> Job:
    """The tuning job, or `JobNotFound` if it does not exist, belongs to someone else or is a
    job of another kind (a calibration: see `api.calibration_services`)."""
    job = store.get(job_id)
    if not can_see(job, principal) or job.kind != DEFAULT_KIND:
        raise JobNotFound(job_id)
    return job


class StatusCache:
    """Rendered status documents (JSON bytes) by job id, each valid for one job version: a
    status poll of an unchanged job costs one (version, owner) read and no decoding."""

    def __init__(self, size: int = 4096) -> None:
        self._size = size
        self._items: OrderedDict[str, tuple[int, bytes]] = OrderedDict()
        self._lock = threading.Lock()
        # (job id, version, event loop) -> the one read and render of that version under way
        self.inflight: dict[tuple[str, int, int], asyncio.Future[tuple[str, bytes]]] = {}

    def get(self, job_id: str, version: int) -> bytes | None:
        with self._lock:
            item = self._items.get(job_id)
            if item is None or item[0] != version:
                return None
            self._items.move_to_end(job_id)
            return item[1]

    def put(self, job: Job) -> bytes:
        body = JSONResponse(job_status(job).model_dump(mode="json")).body
        with self._lock:
            old = self._items.get(job.id)
            if old is None or old[0] <= job.version:
                self._items[job.id] = (job.version, bytes(body))
                self._items.move_to_end(job.id)
            while len(self._items) > self._size:
                self._items.popitem(last=False)
        return bytes(body)


def _peek_visible(
    store: JobStore, job_id: str, principal: Principal | None, if_none_match: str | None
) -> tuple[str, bool]:
    peeked = store.peek(job_id, kind=DEFAULT_KIND)
    if peeked is None or not owner_visible(peeked[1], principal):
        raise JobNotFound(job_id)
    tag = f'"{job_id}.{peeked[0]}"'
    return tag, etag_matches(if_none_match, tag)


def job_status_body(
    store: JobStore,
    cache: StatusCache,
    job_id: str,
    *,
    principal: Principal | None,
    if_none_match: str | None = None,
) -> tuple[str, bytes | None]:
    """(ETag, the status document as JSON bytes), or (ETag, None) when `if_none_match` matches
    (a 304). `JobNotFound` for an unknown job or someone else's."""
    tag, matches = _peek_visible(store, job_id, principal, if_none_match)
    if matches:
        return tag, None
    body = cache.get(job_id, int(tag.strip('"').rpartition(".")[2]))
    if body is None:
        job = get_job(store, job_id, principal=principal)
        tag, body = etag(job), cache.put(job)
    return tag, body


async def job_status_body_async(
    store: JobStore,
    cache: StatusCache,
    job_id: str,
    *,
    principal: Principal | None,
    if_none_match: str | None = None,
) -> tuple[str, bytes | None]:
    """`job_status_body` for the event loop: the (version, owner) read runs inline (one indexed
    SELECT, ~20 us on SQLite: cheaper than a hop to the thread pool); only a changed job's full
    read and render go to a thread."""
    tag, matches = _peek_visible(store, job_id, principal, if_none_match)
    if matches:
        return tag, None
    version = int(tag.strip('"').rpartition(".")[2])
    body = cache.get(job_id, version)
    if body is None:
        # single flight: when a running job's version moves, every open poll misses at once; one
        # full read renders the new version and the others wait for it instead of each taking a
        # thread for the same read (a burst of ~100 under `wrk -c100`, the p99 with a job running).
        # Visibility was checked above, by the peek, for each caller.
        key = (job_id, version, id(asyncio.get_running_loop()))
        fetch = cache.inflight.get(key)
        if fetch is None:
            fetch = asyncio.ensure_future(_render(store, cache, job_id))
            cache.inflight[key] = fetch
            fetch.add_done_callback(lambda _: cache.inflight.pop(key, None))
        tag, body = await asyncio.shield(fetch)
    return tag, body


async def _render(store: JobStore, cache: StatusCache, job_id: str) -> tuple[str, bytes]:
    job = await to_thread.run_sync(store.get, job_id)
    return etag(job), cache.put(job)


def list_jobs(
    store: JobStore,
    *,
    principal: Principal | None,
    state: JobState | None = None,
    limit: int = 50,
    cursor: str | None = None,
) -> JobPage:
    """A page of the tuning jobs `principal` may see, newest first."""
    return visible_page(store, DEFAULT_KIND, principal=principal, state=state, limit=limit,
                        cursor=cursor)  # fmt: skip


def visible_page(
    store: JobStore,
    kind: str,
    *,
    principal: Principal | None,
    state: JobState | None,
    limit: int,
    cursor: str | None,
) -> JobPage:
    """A page of the jobs of `kind` that `principal` may see (all of them for an admin or with
    auth off), newest first."""
    owner = None if principal is None or principal.admin else principal.name
    return store.list(state=state, limit=limit, cursor=cursor, owner=owner, kind=kind)


def cancel_job(store: JobStore, job_id: str, *, principal: Principal | None) -> Job:
    """Request the job's cancellation (see `JobStore.request_cancel`)."""
    get_job(store, job_id, principal=principal)
    return store.request_cancel(job_id)


def job_result(store: JobStore, job_id: str, *, principal: Principal | None) -> tuple[Job, Any]:
    """(job, its gain-set document); `Conflict` while there is none."""
    job = get_job(store, job_id, principal=principal)
    return job, gainset_document(job)


def job_plot(
    store: JobStore, plots: PlotCache, job_id: str, *, principal: Principal | None
) -> tuple[Job, bytes]:
    """(job, PNG of its gain set); `Conflict` while there is none."""
    job = get_job(store, job_id, principal=principal)
    return job, plots.get(job)


def require_result(job: Job, noun: str = "job") -> dict[str, Any]:
    """The job's result (a tuning job's gain set), or Conflict explaining why there is none
    (yet); `noun` names the job in the message ("calibration")."""
    state = JobState(job.state)
    if state is JobState.SUCCEEDED and job.result is not None:
        return dict(job.result)
    if state is JobState.FAILED:
        raise Conflict(f"{noun} {job.id} failed, it has no result: {error_text(job.error)}")
    if state is JobState.CANCELLED:
        raise Conflict(f"{noun} {job.id} was cancelled, it has no result")
    raise Conflict(f"{noun} {job.id} is {state.value}; its result is not ready yet")


def gainset_document(job: Job) -> dict[str, Any]:
    doc = json_safe(require_result(job))
    return GainSet.model_validate(doc).model_dump(mode="json", by_alias=True)


class PlotCache:
    """Rendered plots by job id (results never change once a job succeeded); rendering is
    serialised because matplotlib's state is not thread-safe."""

    def __init__(self, size: int = 32) -> None:
        self._size = size
        self._items: OrderedDict[str, bytes] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, job: Job) -> bytes:
        key = f"{job.id}.{job.version}"
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            from tuner.plots import gainset_png

            png = gainset_png(require_result(job))
            self._items[key] = png
            while len(self._items) > self._size:
                self._items.popitem(last=False)
            return png


# ---------------------------------------------------------------- simulation


def _number(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidInput(field, "must be a number")
    out = float(value)
    if not math.isfinite(out):
        raise InvalidInput(field, "must be finite")
    return out


def resolve_gains(gains: dict[str, Any], controller: str | None) -> tuple[str, dict[str, float]]:
    """(controller, {name: value}) from bare gains or a whole gain-set document."""
    prefix = "body.gains"
    if "schema" in gains or isinstance(gains.get("gains"), dict):
        schema = gains.get("schema")
        if schema is not None and schema != GAINSET_SCHEMA:
            raise InvalidInput(f"{prefix}.schema", f"unsupported gain-set schema {schema!r}")
        inner = gains.get("gains")
        if not isinstance(inner, dict):
            raise InvalidInput(f"{prefix}.gains", "a gain-set document needs a gains object")
        doc_controller = gains.get("controller")
        if controller is None and doc_controller is not None:
            if doc_controller not in get_args(ControllerName):
                raise InvalidInput(f"{prefix}.controller", f"unknown controller {doc_controller!r}")
            controller = str(doc_controller)
        values = {str(k): _number(v, f"{prefix}.gains.{k}") for k, v in inner.items()}
    else:
        values = {str(k): _number(v, f"{prefix}.{k}") for k, v in gains.items()}
    return controller or "absmc", values


def resolve_scenario(scenario: str | dict[str, Any]) -> tuple[str, str | dict[str, Any]]:
    """(name, preset name or validated document). Strings must be preset names: the API never
    reads files named by a client."""
    if isinstance(scenario, str):
        if scenario not in PRESET_NAMES:
            raise InvalidInput(
                "body.scenario",
                f"unknown preset {scenario!r} (presets: {', '.join(PRESET_NAMES)})",
            )
        return scenario, scenario
    from api.bodies import json_numbers

    doc = scenario_from_document(json_numbers(scenario), prefix="body.scenario")
    return doc.name, doc.document()


def _decimate(values: Any, step: int) -> list[Any]:
    return list(json_safe(list(values[::step])))


SimulationInput = tuple[str, str | dict[str, Any], str, dict[str, float]]
"""(scenario name, preset name or validated document, controller, gains)."""


def check_simulation(req: SimulateRequest) -> SimulationInput:
    """Validate a simulation request (cheap: no model is built); field errors are `body.*`."""
    from tuner.gains import parse_gains

    name, scenario = resolve_scenario(req.scenario)
    controller, gains = resolve_gains(req.gains, req.controller)
    with located("body"):
        parse_gains(controller, gains)
    return name, scenario, controller, gains


def simulate(req: SimulateRequest, checked: SimulationInput | None = None) -> SimulateResponse:
    """Run the simulation of `req` (validated by `check_simulation` unless `checked` is given)."""
    from tuner import simulate as run_simulation

    name, scenario, controller, gains = checked or check_simulation(req)
    with located("body"):
        try:
            result = run_simulation(scenario, gains, controller)
        except OverflowError as exc:  # gains so large their certificate overflows a float
            raise InvalidInput("gains", f"out of range: {exc}") from None
    trajectories = None
    if req.trajectories:
        n = len(result.t)
        step = max(1, math.ceil(n / req.max_points))
        trajectories = Trajectories(
            t=_decimate(result.t, step),
            phi_deg=_decimate(result.phi_deg, step),
            phi_d_deg=_decimate(result.phi_d_deg, step),
            u=_decimate(result.u, step),
        )
    return SimulateResponse(
        scenario=name,
        controller=controller,  # type: ignore[arg-type]
        gains=gains,
        metrics=Metrics.model_validate(json_safe(dict(result.metrics))),
        substeps=result.substeps,
        substeps_converged=result.converged,
        trajectories=trajectories,
    )
