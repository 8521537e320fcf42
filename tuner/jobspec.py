"""The tuning job spec (pydantic; JSON or YAML): what to tune, on what, within which budget.

Every field has a documented default, so `{}` is a valid job: ABSMC on `paper-30m`, mean
aggregation, the default search bounds, 4000 simulations or 120 s, seed 0.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from models.errors import InvalidInput
from models.scenario import (
    MAX_DELAY_SAMPLES,
    NO_BOOL,
    PRESET_NAMES,
    Scenario,
    first_error,
    load_scenario,
    scenario_from_document,
)

PositiveFloat = Annotated[float, Field(gt=0), NO_BOOL]
GainValue = Annotated[float, NO_BOOL]
Fraction = Annotated[float, Field(gt=0, le=1), NO_BOOL]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Bound(Strict):
    """Search range of one gain. `log`: sample log-uniformly. `allow_zero`: the decade below
    `low` maps to exactly 0 (e.g. "no adaptation" for a `tau`)."""

    low: PositiveFloat
    high: PositiveFloat
    log: Annotated[bool, Field(strict=True)] = True
    allow_zero: Annotated[bool, Field(strict=True)] = False

    @model_validator(mode="after")
    def _ordered(self) -> Bound:
        if not self.low < self.high:
            raise ValueError("low: must be below high")
        return self


# Defaults chosen from the model's scales (spec sections 2 and 7): the paper's gains sit inside,
# the tau ranges span many decades because their scale is unknown (the paper's are unusable).
DEFAULT_BOUNDS: dict[str, dict[str, Bound]] = {
    "absmc": {
        "k1": Bound(low=10, high=5000),
        "k2": Bound(low=10, high=5000),
        "k3": Bound(low=1, high=5000),
        "c1": Bound(low=1, high=2000),
        "c2": Bound(low=1, high=2000),
        "tau2": Bound(low=1e-2, high=1e5, allow_zero=True),
        "tau3": Bound(low=1, high=1e8, allow_zero=True),
        "tau4": Bound(low=1e-4, high=1e3, allow_zero=True),
        "b": Bound(low=10, high=1e4),
    },
    "smc_dob": {
        "c1": Bound(low=10, high=1e5),
        "c2": Bound(low=1, high=2000),
        "k": Bound(low=1, high=2000),
        "b": Bound(low=10, high=1e4),
    },
    "smc": {"c1": Bound(low=10, high=1e5), "c2": Bound(low=1, high=2000), "k": Bound(low=1, high=2000)},
    "pi": {"kp": Bound(low=1e-3, high=10), "ki": Bound(low=1e-4, high=10)},
}


class Aggregation(Strict):
    """How per-scenario rmse_deg values become one objective: mean, worst (max), CVaR_alpha
    (mean of the worst ceil(alpha*n) scenarios), or nominal (the first scenario's rmse: the
    other scenarios constrain, through the hard constraints they must all keep, and, with
    `worst_within` = r, count once their rmse exceeds r x it: max(rmse_0, max_i rmse_i / r)).
    `nominal_scenarios` = k: the first k scenarios are nominal alike (what the data cannot tell
    apart, e.g. a sample of loop delay before the valve or after the encoder), the objective the
    largest of their rmse: max(max_{i<k} rmse_i, max_{i>=k} rmse_i / r)."""

    kind: Literal["mean", "worst", "cvar", "nominal"] = "mean"
    alpha: Fraction = 0.25
    worst_within: Annotated[float, Field(ge=1), NO_BOOL] | None = None
    nominal_scenarios: Annotated[int, Field(ge=1, le=64), NO_BOOL] = 1

    @model_validator(mode="after")
    def _worst_within_nominal(self) -> Aggregation:
        if self.worst_within is not None and self.kind != "nominal":
            raise ValueError("worst_within: only with kind nominal")
        if self.nominal_scenarios != 1 and self.kind != "nominal":
            raise ValueError("nominal_scenarios: only with kind nominal")
        return self


class Range(Strict):
    low: Annotated[float, NO_BOOL]
    high: Annotated[float, NO_BOOL]

    @model_validator(mode="after")
    def _ordered(self) -> Range:
        if self.low > self.high:
            raise ValueError("low: must not exceed high")
        return self


class ScaleRange(Range):
    """A range of non-negative scale factors."""

    low: Annotated[float, Field(ge=0), NO_BOOL]
    high: Annotated[float, Field(ge=0), NO_BOOL]


class DeadbandRange(Range):
    """A range of valve dead bands, fractions of the command range (spec section 12)."""

    low: Annotated[float, Field(ge=0, le=0.2), NO_BOOL]
    high: Annotated[float, Field(ge=0, le=0.2), NO_BOOL]


DelayChoice = Annotated[int, Field(strict=True, ge=0, le=MAX_DELAY_SAMPLES)]


class MonteCarlo(Strict):
    """`draws` scenarios around `base`, each factor drawn uniformly from its range (seeded).
    `load_scale` multiplies every load amplitude except gravity (the cover's own weight).

    The rig effects (spec section 12) are drawn only when given (else the base's own are kept):
    `friction_scale` multiplies both friction forces of the base, `deadband_fraction` is the
    valve dead band, `control_delay_samples` a list of delays or an integer range, each value
    equally likely."""

    base: str | dict[str, Any] = "paper-30m"
    draws: Annotated[int, Field(ge=1, le=1000), NO_BOOL] = 50
    seed: Annotated[int, Field(ge=0), NO_BOOL] = 12345
    truth_factors: Range = Range(low=0.7, high=1.3)
    valve_time_constant_s: Range = Range(low=0.003, high=0.008)
    load_scale: Range = Range(low=0.7, high=1.3)
    encoder_resolution_deg: Range = Range(low=0.0027, high=0.01)
    pressure_noise_mpa: Range = Range(low=0.005, high=0.02)
    friction_scale: ScaleRange | None = None
    deadband_fraction: DeadbandRange | None = None
    control_delay_samples: Annotated[list[DelayChoice], Field(min_length=1)] | None = None
    # A calibration result (file path, or the calibration/v1 document inline): the base is its
    # fitted scenario and every fitted parameter is drawn uniformly from its 95 % interval.
    from_calibration: str | dict[str, Any] | None = None

    @field_validator("control_delay_samples", mode="before")
    @classmethod
    def _delay_range(cls, v: Any) -> Any:
        """`{low, high}` (integers, both ends included) is the list `[low, ..., high]`."""
        if not isinstance(v, dict):
            return v
        low, high = v.get("low"), v.get("high")
        if set(v) != {"low", "high"} or not isinstance(low, int) or not isinstance(high, int) or not 0 <= low <= high:
            raise ValueError("low: give a list of delays or {low, high}, integers with 0 <= low <= high")
        return list(range(low, high + 1))

    def delays(self) -> list[int] | None:
        """The delays to draw from (None: keep the base's)."""
        return None if self.control_delay_samples is None else list(self.control_delay_samples)

    @model_validator(mode="after")
    def _calibration_alone(self) -> MonteCarlo:
        """`from_calibration` sets the base and every range itself (its 95 % intervals)."""
        if self.from_calibration is not None:
            # a field counts when it says something: its default written out (as in a normalised
            # spec, `model_dump`) is not a range the calibration would override
            other = sorted(
                k for k in self.model_fields_set - {"from_calibration", "draws", "seed"}
                if getattr(self, k) != type(self).model_fields[k].get_default(call_default_factory=True)
            )  # fmt: skip
            if other:
                raise ValueError(f"{other[0]}: not used with from_calibration (the draws span the calibration's 95 % intervals)")
        return self


class Validation(Strict):
    scenarios: list[str | dict[str, Any]] = Field(default_factory=list)
    monte_carlo: MonteCarlo | None = None


class Budget(Strict):
    """Both limits are enforced: the search stops at whichever comes first."""

    max_simulations: Annotated[int, Field(ge=1, le=10_000_000), NO_BOOL] = 4000
    max_wall_s: Annotated[float, Field(gt=0, le=7 * 24 * 3600), NO_BOOL] = 120.0


class Strategy(Strict):
    """`global_`: Optuna sampler (`tpe` constrained TPE, `cmaes` CMA-ES on a feasibility-penalised
    objective, `random`); `local`: gradient phase with the exact CasADi gradients (`slsqp`) or
    none. `local_fraction` of the budget is kept for the local phase."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    global_: Literal["cmaes", "tpe", "random"] = Field("cmaes", alias="global")
    local: Literal["slsqp", "none"] = "slsqp"
    local_fraction: Annotated[float, Field(ge=0, lt=1), NO_BOOL] = 0.1
    batch_size: Annotated[int, Field(ge=1, le=256), NO_BOOL] = 16


class Constraints(Strict):
    """Optional user constraints on every tuning scenario (None: unconstrained), and a margin kept
    to the structural angle limit."""

    u_tv_max: PositiveFloat | None = None
    sat_frac_max: Annotated[float, Field(ge=0, le=1), NO_BOOL] | None = None
    t_in_place_max_s: PositiveFloat | None = None
    angle_margin_deg: Annotated[float, Field(ge=0, le=5), NO_BOOL] = 0.0


def _default_scenarios() -> list[str | dict[str, Any]]:
    return ["paper-30m"]


class JobSpec(Strict):
    name: str = "tuning-job"
    controller: Literal["absmc", "smc_dob", "smc", "pi"] = "absmc"
    scenarios: list[str | dict[str, Any]] = Field(default_factory=_default_scenarios, min_length=1)
    variations: MonteCarlo | None = None
    aggregation: Aggregation = Aggregation()
    validation: Validation = Validation()
    bounds: dict[str, Bound] = Field(default_factory=dict)
    fixed: dict[str, GainValue] = Field(default_factory=dict)
    budget: Budget = Budget()
    seed: Annotated[int, Field(ge=0), NO_BOOL] = 0
    strategy: Strategy = Strategy.model_validate({})
    warm_start: list[dict[str, GainValue]] = Field(default_factory=list)
    constraints: Constraints = Constraints()
    substeps: Annotated[int, Field(ge=1, le=16), NO_BOOL] | None = None

    @model_validator(mode="after")
    def _nominal_scenarios_exist(self) -> JobSpec:
        if self.aggregation.nominal_scenarios > len(self.scenarios):
            raise ValueError(f"aggregation.nominal_scenarios: not more than the job's scenarios ({len(self.scenarios)})")
        return self

    def search_bounds(self) -> dict[str, Bound]:
        """Default bounds of the controller, overridden by `bounds`, minus the `fixed` gains."""
        merged = DEFAULT_BOUNDS[self.controller] | self.bounds
        return {k: v for k, v in merged.items() if k not in self.fixed}


def _check_names(spec: JobSpec) -> None:
    from tuner.gains import law

    names = set(law(spec.controller).all_gains)
    for where, keys in (("bounds", spec.bounds), ("fixed", spec.fixed)):
        for k in keys:
            if k not in names:
                raise InvalidInput(f"{where}.{k}", f"not a gain of {spec.controller} ({', '.join(sorted(names))})")
    if "phi_b" in spec.fixed and not spec.fixed["phi_b"] > 0:  # as tuner.gains.parse_gains
        raise InvalidInput("fixed.phi_b", "must be > 0")
    for i, ws in enumerate(spec.warm_start):
        for k, v in ws.items():
            if k not in names:
                raise InvalidInput(f"warm_start.{i}.{k}", f"not a gain of {spec.controller}")
            if not math.isfinite(v):
                raise InvalidInput(f"warm_start.{i}.{k}", "must be finite")
            if k == "phi_b" and not v > 0:
                raise InvalidInput(f"warm_start.{i}.{k}", "must be > 0")


def parse_job(doc: Any, *, allow_files: bool = True) -> JobSpec:
    """Validate a job document; scenarios are resolved too, so a bad one names its field.
    `allow_files=False` (the service): a scenario string must be a preset name, never a path."""
    if not isinstance(doc, dict):
        raise InvalidInput("spec", "must be a JSON/YAML object")
    try:
        spec = JobSpec.model_validate(doc)
    except ValidationError as exc:
        raise first_error(exc) from None
    _check_names(spec)
    for i, s in enumerate(spec.scenarios):
        resolve_scenario(s, f"scenarios.{i}", allow_files)
    for i, s in enumerate(spec.validation.scenarios):
        resolve_scenario(s, f"validation.scenarios.{i}", allow_files)
    for where, mc in (("variations", spec.variations), ("validation.monte_carlo", spec.validation.monte_carlo)):
        if mc is not None and mc.from_calibration is not None:
            resolve_calibration(mc.from_calibration, f"{where}.from_calibration", allow_files)
        elif mc is not None:
            base = resolve_scenario(mc.base, f"{where}.base", allow_files)
            if mc.friction_scale is not None and not base.friction.active:
                raise InvalidInput(f"{where}.friction_scale", "the base scenario has no friction to scale (give it a `friction`)")
    return spec


def resolve_calibration(ref: str | dict[str, Any], field: str, allow_files: bool = True) -> dict[str, Any]:
    """A calibration result (`calibration/v1`): a file path (if `allow_files`) or inline."""
    from tuner.calibrate import load_calibration

    return load_calibration(ref, field, allow_files)


def resolve_scenario(s: str | dict[str, Any], field: str, allow_files: bool = True) -> Scenario:
    """A scenario from a preset name, an inline document, `{calibration: result}` (the fitted
    scenario of a calibration result, a file or inline) or (if `allow_files`) a file path."""
    if isinstance(s, dict) and set(s) == {"calibration"}:
        doc = resolve_calibration(s["calibration"], f"{field}.calibration", allow_files)
        return scenario_from_document(doc["scenario"], prefix=f"{field}.calibration.scenario")
    if isinstance(s, dict):
        return scenario_from_document(s, prefix=field)
    if not allow_files and s not in PRESET_NAMES:
        raise InvalidInput(
            field,
            f"unknown preset {s!r}: name a preset ({', '.join(PRESET_NAMES)}) or give "
            "the scenario document inline (the service does not read files)",
        )
    try:
        return load_scenario(s)
    except InvalidInput as exc:
        raise InvalidInput(field, exc.message) from None
    except Exception as exc:  # NotFound and friends: still name the field
        raise InvalidInput(field, str(exc)) from None
