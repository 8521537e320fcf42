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
