"""Rig campaigns over HTTP (what `api.campaign_routes` calls, and the dashboard's campaign
pages): campaigns, their logged runs and their rounds, tenant-scoped, validated before anything
is stored.

A campaign is its campaign.yaml fields (`jobs.campaign.check_campaign`: the base a preset or a
scenario document); its runs are CSV files stored by name (`jobs.store.CampaignStore`); a round
is a job of kind ``campaign-round`` in the one queue (`jobs.campaign.run_round_job`, the CLI's
round on a temporary folder), its inputs a snapshot of the runs and the earlier rounds.

Rules: runs are validated at upload against the base's sample time (every part before any is
stored: a bad one is a 422 naming the file, row and column and nothing is stored); a run name
already stored with the same content is kept (200, ``created: false``), with other content a
409 (runs are never replaced); one round at a time per campaign (409 while one is queued or
running); a round that failed or was cancelled is started again under its number; someone
else's campaign, runs and rounds are 404. Field names: ``body.<field>`` for the campaign,
``body.run.<file name>`` for a run (its message names the file, row and column).
"""

from __future__ import annotations

import base64
import posixpath
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from api.auth import Principal
from api.problems import PointedInput, located
from api.schemas import (
    CampaignLinks,
    CampaignRunInfo,
    CampaignRunLinks,
    CampaignStatus,
    RoundLinks,
    RoundProgress,
    RoundStatus,
)
from api.services import error_text, json_safe, owner_visible, require_result, timestamp
from api.settings import Settings
from jobs.campaign import RUN_NAME, base_scenario, check_campaign, check_run, round_inputs
from jobs.errors import CampaignNotFound, NoSafeGains
from jobs.store import (
    Campaign,
    CampaignJobStore,
    CampaignPage,
    CampaignRun,
    CampaignStore,
    Job,
    JobState,
    JobStore,
    Round,
)
from models.errors import Conflict, InvalidInput

RUN_PART = "run"
MAX_RUN_PARTS = 64


def campaign_store(store: JobStore) -> CampaignJobStore:
    """The app's job store as the campaign store it also is (`SqlJobStore`); `TypeError` for a
    store that holds no campaigns."""
    if not isinstance(store, CampaignJobStore):
        raise TypeError(f"{type(store).__name__} holds no campaigns")
    return store


def _owner(principal: Principal | None) -> str | None:
    return None if principal is None else principal.name


def _key(principal: Principal | None, key: str | None, *scope: str) -> str | None:
    """Idempotency keys are per tenant (and, for rounds, per campaign)."""
    if key is None:
        return None
    return "\x1f".join([*( [principal.name] if principal is not None else []), *scope, key])


# ---------------------------------------------------------------- campaigns


def create_campaign(
    store: CampaignStore,
    doc: dict[str, Any],
    idempotency_key: str | None = None,
    *,
    principal: Principal | None = None,
) -> tuple[Campaign, bool]:
    """Check the campaign.yaml fields `doc` (422 naming ``body.<field>``) and store it as
    `principal`'s; (campaign, created) — a replayed Idempotency-Key returns its campaign."""
    with located("body"):
        try:
            spec = check_campaign(doc)
        except OverflowError as exc:
            raise InvalidInput("", f"a number is out of range: {exc}") from None
    return store.create_campaign(
        json_safe(spec), owner=_owner(principal), idempotency_key=_key(principal, idempotency_key, "campaign")
    )


def get_campaign(store: CampaignStore, campaign_id: str, *, principal: Principal | None) -> Campaign:
    """The campaign; `CampaignNotFound` when there is none the principal may see."""
    campaign = store.get_campaign(campaign_id)
    if not owner_visible(campaign.owner, principal):
        raise CampaignNotFound(campaign_id)
    return campaign


def list_campaigns(
    store: CampaignStore, *, principal: Principal | None, limit: int = 50, cursor: str | None = None
) -> CampaignPage:
    """A page of the campaigns `principal` may see, newest first."""
    owner = None if principal is None or principal.admin else principal.name
    return store.list_campaigns(owner=owner, limit=limit, cursor=cursor)


def campaign_links(campaign_id: str) -> CampaignLinks:
    base = f"/v1/campaigns/{campaign_id}"
    return CampaignLinks(self=base, runs=f"{base}/runs", rounds=f"{base}/rounds")


def campaign_status(c: Campaign) -> CampaignStatus:
    base = c.spec.get("base")
    return CampaignStatus(
        id=c.id, owner=c.owner, base=base if isinstance(base, str) else None, spec=c.spec,
        runs=c.runs, rounds=c.rounds, created_at=timestamp(c.created_at) or datetime.now(UTC),
        updated_at=timestamp(c.updated_at) or datetime.now(UTC), version=c.version,
        links=campaign_links(c.id),
    )  # fmt: skip


def campaign_etag(c: Campaign) -> str:
    return f'"{c.id}.{c.version}"'


# ---------------------------------------------------------------- runs


@dataclass(frozen=True)
class RunPart:
    """One uploaded run: its file name (last path component kept) and content."""

    filename: str | None
    content: bytes
    field: str = RUN_PART


def run_name(filename: str | None, field: str) -> str:
    """The run's name from an uploaded file's name (its last path component)."""
    if not filename:
        raise InvalidInput(f"body.{field}", "a run part needs a file name (its run name, e.g. run-1.csv)")
    name = posixpath.basename(filename.replace("\\", "/"))
    if not RUN_NAME.match(name):
        raise InvalidInput(
            f"body.{field}",
            f"file name {name!r}: a run's file name is letters, digits, '.', '_' or '-', ending in .csv",
        )
    return name


def upload_runs(
    store: CampaignStore, campaign_id: str, parts: list[RunPart], *, principal: Principal | None
) -> list[tuple[CampaignRun, bool]]:
    """Validate every part against the base's sample time, then store them all (or none):
    [(run, created)]. 422 naming ``body.run.<file>`` and, in its message, the row and column."""
    campaign = get_campaign(store, campaign_id, principal=principal)
    if not parts:
        raise InvalidInput(f"body.{RUN_PART}", "no run: send one or more parts named run (CSV files)")
    if len(parts) > MAX_RUN_PARTS:
        raise InvalidInput(f"body.{RUN_PART}", f"at most {MAX_RUN_PARTS} runs per upload")
    sample_time_s = base_scenario(campaign.spec).sample_time_s
    checked: dict[str, tuple[str, str, int]] = {}
    for part in parts:
        if part.field != RUN_PART:
            raise InvalidInput(f"body.{part.field}", "unexpected part: send each run as a part named run")
        name = run_name(part.filename, part.field)
        field = f"body.{RUN_PART}.{name}"
        if name in checked:
            raise PointedInput(field, f"run {name!r} is named twice", None)
        try:
            text = part.content.decode("utf-8")
        except UnicodeDecodeError:
            raise PointedInput(field, f"{name}: is not UTF-8 text (a CSV file)", None) from None
        try:
            sha, rows = check_run(name, text, sample_time_s)
        except InvalidInput as exc:
            raise PointedInput(field, exc.message, None) from None
        checked[name] = (text, sha, rows)
    return store.add_runs(campaign_id, checked)


def logged_with(run: CampaignRun, rounds: list[Round]) -> int | None:
    """The round whose gains `run` was taken as logged with: the last round finished (succeeded)
    before its upload."""
    found = None
    for r in rounds:
        done = r.job.finished_at
        if r.job.state is JobState.SUCCEEDED and done is not None and done <= run.uploaded_at:
            found = r.n
    return found


def run_info(campaign_id: str, run: CampaignRun, rounds: list[Round], created: bool | None = None) -> CampaignRunInfo:
    return CampaignRunInfo(
        name=run.name, rows=run.rows, sha256=run.sha256, uploaded_at=timestamp(run.uploaded_at) or datetime.now(UTC),
        logged_with_round=logged_with(run, rounds), created=created,
        links=CampaignRunLinks(self=f"/v1/campaigns/{campaign_id}/runs/{run.name}"),
    )  # fmt: skip


def list_runs(store: CampaignStore, campaign_id: str, *, principal: Principal | None) -> list[CampaignRunInfo]:
    get_campaign(store, campaign_id, principal=principal)
    rounds = store.list_rounds(campaign_id)
    return [run_info(campaign_id, r, rounds) for r in store.list_runs(campaign_id)]


def run_csv(
    store: CampaignStore, campaign_id: str, name: str, *, principal: Principal | None
) -> tuple[CampaignRun, str]:
    """(run, its CSV text as uploaded)."""
    get_campaign(store, campaign_id, principal=principal)
    return store.run_text(campaign_id, name)


# ---------------------------------------------------------------- rounds


def start_round(
    store: CampaignStore,
    settings: Settings,
    campaign_id: str,
    idempotency_key: str | None = None,
    *,
    principal: Principal | None = None,
) -> tuple[Round, bool]:
    """Enqueue the campaign's next round (see `jobs.store.CampaignStore.start_round`): 409 while
    one is queued or running, 422 with no runs (or a holdout run missing), 429 over the quota."""
    campaign = get_campaign(store, campaign_id, principal=principal)

    def build(runs: dict[str, str], earlier: list[Round]) -> tuple[dict[str, Any], dict[str, Any]]:
        return round_inputs(campaign.spec, runs, [r.job.result for r in earlier])

    return store.start_round(
        campaign_id, build, owner=_owner(principal),
        max_active=None if principal is None else settings.max_active_jobs_per_tenant,
        idempotency_key=_key(principal, idempotency_key, "round", campaign_id),
    )  # fmt: skip


def list_rounds(store: CampaignStore, campaign_id: str, *, principal: Principal | None) -> list[Round]:
    get_campaign(store, campaign_id, principal=principal)
    return store.list_rounds(campaign_id)


def get_round(store: CampaignStore, campaign_id: str, n: int, *, principal: Principal | None) -> Round:
    """Round `n`; 404 for an unknown one, or one of a campaign the principal may not see."""
    get_campaign(store, campaign_id, principal=principal)
    return store.get_round(campaign_id, n)


def cancel_round(store: CampaignJobStore, campaign_id: str, n: int, *, principal: Principal | None) -> Round:
    """Request the round's cancellation (`JobStore.request_cancel`: 409 once it finished)."""
    r = get_round(store, campaign_id, n, principal=principal)
    return Round(campaign_id, n, store.request_cancel(r.job.id))


def round_links(campaign_id: str, n: int) -> RoundLinks:
    base = f"/v1/campaigns/{campaign_id}/rounds/{n}"
    return RoundLinks(self=base, campaign=f"/v1/campaigns/{campaign_id}", gains=f"{base}/gains",
                      events=f"{base}/events", plot=f"{base}/plot.png", report=f"{base}/report",
                      cancel=f"{base}/cancel")  # fmt: skip


def round_status(r: Round) -> RoundStatus:
    job = r.job
    spec = job.spec if isinstance(job.spec, dict) else {}
    result = job.result if isinstance(job.result, dict) and job.state is JobState.SUCCEEDED else {}
    camp = (result.get("gainset") or {}).get("campaign") or {}
    safe = result.get("safe") if result else None
    structure = camp.get("structure")
    return RoundStatus(
        id=job.id, campaign_id=r.campaign_id, round=r.n, owner=job.owner, state=JobState(job.state),
        attempts=job.attempts, max_attempts=job.max_attempts, cancel_requested=job.cancel_requested,
        progress=RoundProgress.model_validate(json_safe(dict(job.progress or {}))),
        error=error_text(job.error), runs=sorted(spec.get("runs") or {}),
        safe=safe, reason=result.get("reason") if result else None,
        structure=json_safe(structure) if isinstance(structure, dict) else None,
        adequacy=json_safe(camp.get("adequacy")) if isinstance(camp.get("adequacy"), dict) else None,
        margin_deg=camp.get("margin_deg"),
        gains=json_safe((result.get("gainset") or {}).get("gains")) if safe else None,
        predicted=json_safe(camp.get("predicted")) if isinstance(camp.get("predicted"), dict) else None,
        measured_vs_predicted=json_safe(camp.get("measured_vs_predicted") or []),
        corners_refuted=json_safe(camp.get("corners_refuted")) if isinstance(camp.get("corners_refuted"), dict) else None,
        integers_unpinned=[json_safe(u) for u in camp.get("integers_unpinned") or [] if isinstance(u, dict)],
        steps_toward_tuned=(json_safe(camp.get("steps_toward_tuned"))
                            if isinstance(camp.get("steps_toward_tuned"), dict) else None),
        created_at=timestamp(job.created_at) or datetime.now(UTC), started_at=timestamp(job.started_at),
        finished_at=timestamp(job.finished_at), updated_at=timestamp(job.updated_at), version=job.version,
        links=round_links(r.campaign_id, r.n),
    )  # fmt: skip


def round_document(r: Round) -> dict[str, Any]:
    return round_status(r).model_dump(mode="json")


def round_etag(job: Job) -> str:
    return f'"{job.id}.{job.version}"'


def _result(r: Round) -> dict[str, Any]:
    return require_result(r.job, noun=f"round {r.n}")


def round_gains(r: Round) -> dict[str, Any]:
    """The round's gain set to deploy: `Conflict` (409) until the round succeeded,
    `NoSafeGains` (422 naming why) when it found none it calls safe."""
    from api.schemas import GainSet

    result = _result(r)
    if not result.get("safe"):
        raise NoSafeGains(r.n, str(result.get("reason")))
    doc = json_safe(result["gainset"])
    return GainSet.model_validate(doc).model_dump(mode="json", by_alias=True)


def round_plot(r: Round) -> bytes:
    """fit.png of the round (409 until it succeeded)."""
    return base64.b64decode(_result(r)["fit_png"])


def round_report(r: Round) -> str:
    """report.md of the round (409 until it succeeded)."""
    return str(_result(r)["report"])


def round_result(r: Round) -> dict[str, Any]:
    """The whole round (round.json, gains.json, calibrated.json, report.md, fit.png in base64):
    what `tuner campaign --url` writes as DIR/rounds/N/. 409 until the round succeeded."""
    if r.job.state is not JobState.SUCCEEDED:
        raise Conflict(f"round {r.n} is {r.job.state.value}; it has no result")
    return _result(r)
