"""Request and response models of the HTTP API (they make the OpenAPI document accurate)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from jobs.store import JobState

ControllerName = Literal["absmc", "smc_dob", "smc", "pi"]


class JobProgress(BaseModel):
    model_config = ConfigDict(extra="allow")

    simulations: int = Field(default=0, description="simulations run so far")
    best_objective: float | None = Field(
        default=None, description="best objective so far (aggregated rmse_deg)"
    )


class JobLinks(BaseModel):
    self: str
    result: str
    events: str
    plot: str
    cancel: str


class JobStatus(BaseModel):
    id: str
    name: str | None = Field(default=None, description="the job spec's name")
    owner: str | None = Field(
        default=None, description="the tenant that submitted the job (null: auth was off)"
    )
    state: JobState
    attempts: int
    max_attempts: int
    cancel_requested: bool
    progress: JobProgress
    error: str | None = Field(default=None, description="why the job failed (state failed)")
    budget: dict[str, Any] | None = Field(
        default=None, description="the effective budget of the job (after the server's caps)"
    )
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    updated_at: datetime | None = None
    version: int = Field(description="increases with every change of the job (the ETag)")
    links: JobLinks


class JobPageLinks(BaseModel):
    next: str | None = None


class JobPage(BaseModel):
    items: list[JobStatus]
    next_cursor: str | None = Field(
        default=None, description="pass as `cursor` for the next page; null on the last page"
    )
    links: JobPageLinks = Field(default_factory=JobPageLinks)


class Certificate(BaseModel):
    model_config = ConfigDict(extra="allow")

    q_minors: list[float] | None = None
    q_min_eig: float | None = None
    admissible: bool


class GainSet(BaseModel):
    """A gain set (spec section 11); further fields are allowed."""

    model_config = ConfigDict(extra="allow", populate_by_name=True)

    schema_: str = Field(alias="schema", examples=["gainset/v1"])
    controller: str
    gains: dict[str, float]
    units: dict[str, str]
    certificate: Certificate
    metrics: dict[str, dict[str, Any]] = Field(description="scenario name -> the section-9 metrics")
    provenance: dict[str, Any]


class Metrics(BaseModel):
    """The section-9 metrics of one simulation (null where undefined)."""

    model_config = ConfigDict(extra="allow")

    rmse_deg: float | None = None
    rmse_pct: float | None = None
    max_deg: float | None = None
    final_err_deg: float | None = None
    max_abs_err_deg: float | None = None
    t_in_place_s: float | None = None
    time_err_pct: float | None = None
    u_tv: float | None = None
    sat_frac: float | None = None
    diverged: bool = False


class SimulateRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {
                    "scenario": "paper-30m",
                    "controller": "absmc",
                    "gains": {
                        "k1": 240,
                        "k2": 150,
                        "k3": 60,
                        "c1": 40,
                        "c2": 80,
                        "tau2": 0,
                        "tau3": 0,
                        "tau4": 0,
                        "b": 500,
                    },
                }
            ]
        },
    )

    scenario: str | dict[str, Any] = Field(
        description="a preset name (GET /v1/scenarios) or a whole scenario document"
    )
    controller: ControllerName | None = Field(
        default=None,
        description="defaults to the gain-set document's controller, else absmc",
    )
    gains: dict[str, Any] = Field(
        description='bare {"name": value} gains, or a whole gain-set document (schema gainset/v1)'
    )
    trajectories: bool = Field(default=False, description="also return t, phi_deg, phi_d_deg, u")
    max_points: int = Field(
        default=2000,
        ge=2,
        le=200_001,
        strict=False,  # JSON Schema's integer includes 2000.0
        description="decimate trajectories to at most this many",
    )


class Trajectories(BaseModel):
    t: list[float]
    phi_deg: list[float | None]
    phi_d_deg: list[float | None]
    u: list[float | None]


class SimulateResponse(BaseModel):
    scenario: str
    controller: ControllerName
    gains: dict[str, float]
    metrics: Metrics
    substeps: int = Field(description="RK4 steps per sample the metrics were computed at: doubled "
                                      "from 2 until three counts agree (rmse within 0.25 %)")
    substeps_converged: bool = Field(description="false: the metrics did not settle by 32 substeps "
                                                 "(a chaotic trajectory); they may be off by more than 0.5 %")
    trajectories: Trajectories | None = None


class ScenarioLink(BaseModel):
    name: str
    href: str


class ScenarioList(BaseModel):
    names: list[str]
    items: list[ScenarioLink]


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Readiness(BaseModel):
    status: Literal["ready"] = "ready"


# ---------------------------------------------------------------- calibrations


class CalibrationProgress(BaseModel):
    model_config = ConfigDict(extra="allow")

    evaluations: int = Field(
        default=0, description="replays and Jacobians of the fit so far (a Jacobian counts one)"
    )
    best_weighted_rms: float | None = Field(
        default=None, description="best weighted RMS of the residuals so far (1 = the noise level)"
    )
    phase: str | None = Field(default=None, description="what the fit is doing (screening, ...)")


class CalibrationLinks(JobLinks):  # the same links, under a calibration's path
    pass


class RunSummary(BaseModel):
    rows: int = Field(description="data rows of the run's CSV")
    sha256: str = Field(description="SHA-256 of the CSV text as uploaded")
    fitted: bool = Field(description="true: fitted (runs); false: only replayed (holdout)")


class CalibrationStatus(BaseModel):
    id: str
    name: str = Field(description="the name of the fitted scenario (the spec's name)")
    owner: str | None = Field(
        default=None, description="the tenant that submitted it (null: auth was off)"
    )
    state: JobState
    attempts: int
    max_attempts: int
    cancel_requested: bool
    progress: CalibrationProgress
    error: str | None = Field(default=None, description="why it failed (state failed)")
    base: str | None = Field(default=None, description="the base preset's name (null: inline)")
    parameters: list[str] = Field(description="the fitted parameters' paths in the scenario")
    runs: dict[str, RunSummary] = Field(description="the recorded runs by name")
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    updated_at: datetime | None = None
    version: int = Field(description="increases with every change (the ETag)")
    links: CalibrationLinks


class CalibrationPage(BaseModel):
    items: list[CalibrationStatus]
    next_cursor: str | None = Field(
        default=None, description="pass as `cursor` for the next page; null on the last page"
    )
    links: JobPageLinks = Field(default_factory=JobPageLinks)


class CalibrationDocument(BaseModel):
    """A calibration result (`calibration/v1`, docs/calibration.md): the fitted scenario, per
    parameter the estimate, standard error and 95 % interval, correlations, fit and holdout
    RMSEs, warnings and provenance. Usable inline as a tuning job's scenario
    (`{calibration: ...}`) and `variations.from_calibration`."""

    model_config = ConfigDict(extra="allow", populate_by_name=True)

    schema_: Literal["calibration/v1"] = Field(alias="schema")
    scenario: dict[str, Any] = Field(description="the fitted scenario document")
    parameters: dict[str, dict[str, Any]] = Field(
        description="path -> {estimate, std_error, ci95: [low, high], initial, bounds, ...}"
    )
    correlation: dict[str, Any]
    fit: dict[str, dict[str, Any]] = Field(description="fitted run -> angle/pressure RMSE")
    holdout: dict[str, dict[str, Any]] = Field(description="held-out run -> angle/pressure RMSE")
    warnings: list[str]
    provenance: dict[str, Any]


# ---------------------------------------------------------------- campaigns


class CampaignLinks(BaseModel):
    self: str
    runs: str = Field(description="GET: the logged runs; POST: upload runs")
    rounds: str = Field(description="GET: the rounds; POST: start the next round")


class CampaignStatus(BaseModel):
    id: str
    owner: str | None = Field(default=None, description="the tenant that created it (null: auth was off)")
    base: str | None = Field(default=None, description="the base preset's name (null: a scenario document)")
    spec: dict[str, Any] = Field(description="the campaign.yaml fields: base, reference, holdout, tuning, known, seed")
    runs: int = Field(description="runs uploaded so far")
    rounds: int = Field(description="rounds started so far")
    created_at: datetime
    updated_at: datetime
    version: int = Field(description="increases with every run uploaded and round started (the ETag)")
    links: CampaignLinks


class CampaignPage(BaseModel):
    items: list[CampaignStatus]
    next_cursor: str | None = Field(
        default=None, description="pass as `cursor` for the next page; null on the last page"
    )
    links: JobPageLinks = Field(default_factory=JobPageLinks)


class CampaignRunLinks(BaseModel):
    self: str = Field(description="GET: the run's CSV")


class CampaignRunInfo(BaseModel):
    name: str = Field(description="the run's file name as uploaded")
    rows: int = Field(description="data rows of the CSV")
    sha256: str = Field(description="SHA-256 of the CSV text")
    uploaded_at: datetime
    logged_with_round: int | None = Field(
        default=None,
        description="the round whose gains it was logged with (taken as the last round finished "
        "before its upload); null: uploaded before any round finished",
    )
    created: bool | None = Field(default=None, description="upload answers: false when it was there already")
    links: CampaignRunLinks


class CampaignRunList(BaseModel):
    items: list[CampaignRunInfo]


class RoundProgress(BaseModel):
    model_config = ConfigDict(extra="allow")

    simulations: int = Field(default=0, description="tuning simulations so far")
    best_objective: float | None = Field(default=None, description="best value so far of the objective the round minimises [deg]: by default the calibrated scenario's rmse_deg, or another tuning scenario's over 3x it, divided by 3")
    phase: str | None = Field(default=None, description="structure, calibration, tuning or done")
    message: str | None = Field(default=None, description="the round's latest progress line")


class RoundLinks(BaseModel):
    self: str
    campaign: str
    gains: str = Field(description="the gain set to deploy (gainset/v1)")
    events: str
    plot: str = Field(description="the calibration's fit plot (PNG)")
    report: str = Field(description="report.md (text/markdown)")
    cancel: str


class RoundStatus(BaseModel):
    id: str = Field(description="the round's job id")
    campaign_id: str
    round: int = Field(description="the round's number n (0 first)")
    owner: str | None = None
    state: JobState
    attempts: int
    max_attempts: int
    cancel_requested: bool
    progress: RoundProgress
    error: str | None = Field(default=None, description="why it failed (state failed)")
    runs: list[str] = Field(description="the runs the round uses (a snapshot taken when it started)")
    safe: bool | None = Field(default=None, description="null until it succeeded; false: no gains it can call safe")
    reason: str | None = Field(default=None, description="why the gains are (not) safe")
    structure: dict[str, Any] | None = Field(default=None, description="the model structure chosen, and why")
    adequacy: dict[str, Any] | None = Field(default=None, description="the verdict, overall and per run")
    margin_deg: float | None = Field(default=None, description="the margin kept to 95.2 deg")
    gains: dict[str, float] | None = Field(default=None, description="the gains (only when safe)")
    predicted: dict[str, Any] | None = Field(default=None, description="predicted rmse and max angle with their spread")
    measured_vs_predicted: list[dict[str, Any]] = Field(
        default_factory=list,
        description="runs logged with the previous round's gains: measured tracking beside its prediction",
    )
    corners_refuted: dict[str, Any] | None = Field(
        default=None,
        description="from round 1: the previous gains' largest angle measured and predicted per model-error "
        "corner, and the corners refuted (left out of the tuning)",
    )
    integers_unpinned: list[dict[str, Any]] = Field(
        default_factory=list,
        description="the (control_delay_samples, sensors.encoder_latency_samples) pairs the runs do not tell from "
        "the fitted one (screen_ratio, first_stage_ratio: cost ratios within 1.05^2 on the screen's prefix of the "
        "runs and on twice its length), each tuned on as a nominal scenario",
    )
    steps_toward_tuned: dict[str, Any] | None = Field(
        default=None,
        description="from round 1, when the newly tuned gains were not safe: the steps judged part of the way "
        "toward them from the gains that ran safely (fraction, gains, safe, why, predicted objective) and "
        "`deployed_fraction`, the one deployed (null: none was safe and better)",
    )
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    updated_at: datetime | None = None
    version: int = Field(description="increases with every change (the ETag)")
    links: RoundLinks


class RoundList(BaseModel):
    items: list[RoundStatus]
