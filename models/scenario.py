"""The scenario contract (spec section 11): pydantic models, presets, JSON/YAML loading.

Every field carries its unit in its name. Unknown fields and out-of-range values are rejected
with `models.errors.InvalidInput` naming the field as a dotted path (``load.2.force_n``).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    ValidationError,
    model_validator,
)
from pydantic_core import PydanticCustomError

from models.errors import InvalidInput, NotFound
from models.yaml_numbers import load_yaml

DEFAULT_DAMPING_RATIO = 0.7


def _no_bool(value: Any) -> Any:
    """JSON's `true`/`false` are not numbers (pydantic's lax mode would read them as 1/0)."""
    if isinstance(value, bool):
        raise PydanticCustomError("number_type", "Input should be a number, not a boolean")
    return value


NO_BOOL = BeforeValidator(_no_bool)
"""Last in an `Annotated[float | int, Field(...), NO_BOOL]`: after the constraints, so that they
stay JSON Schema keywords (`exclusiveMinimum`, ...) in the OpenAPI document."""
Float = Annotated[float, NO_BOOL]
"""A float field that refuses booleans (ints and numeric values otherwise as pydantic's lax mode)."""
Int = Annotated[int, NO_BOOL]
"""An int field that refuses booleans."""
PositiveFloat = Annotated[float, Field(gt=0), NO_BOOL]
NonNegFloat = Annotated[float, Field(ge=0), NO_BOOL]


class StrictModel(BaseModel):
    """Frozen, no unknown fields, no NaN/inf."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class QuinticReference(StrictModel):
    """Minimum-jerk rise of the angle from `start_deg` to `target_deg` in `move_time_s`, then hold."""

    kind: Literal["quintic"] = "quintic"
    start_deg: Float = 0.0
    target_deg: Float = 95.0
    move_time_s: PositiveFloat = 6.0


class Limits(StrictModel):
    max_angle_deg: Float = 95.2
    in_place_low_deg: Float = 94.8
    in_place_high_deg: Float = 95.2

    @model_validator(mode="after")
    def _ordered(self) -> Limits:
        if not self.in_place_low_deg < self.in_place_high_deg:
            raise ValueError("in_place_low_deg: must be below in_place_high_deg")
        return self


class Nominal(StrictModel):
    """Nominal (design-model) parameters, SI units (paper section 4)."""

    piston_area_m2: PositiveFloat = 1.88e-3
    viscous_damping_n_s_per_m: NonNegFloat = 7261.0
    bulk_modulus_pa: PositiveFloat = 1.37e9
    total_volume_m3: PositiveFloat = 3.8e-4
    mass_kg: PositiveFloat = 350.0
    leakage_m3_per_s_pa: NonNegFloat = 9.2e-13
    supply_pressure_pa: PositiveFloat = 2e7


class TruthFactors(StrictModel):
    """True value = nominal value x factor (spec section 3). Drift over a run (docs/model.md,
    "Supply and direction effects"; absent: off): the oil warms, so the true damping and leakage
    are `Bp(t) = Bp (1 + viscous_damping_rate_per_s t)`, `Ctp(t) = Ctp (1 + leakage_rate_per_s t)`,
    t [s] from the start of the run (each factor must stay > 0 over the run)."""

    viscous_damping: PositiveFloat = 1.3
    bulk_modulus: PositiveFloat = 0.8
    leakage: PositiveFloat = 2.0
    mass: PositiveFloat = 1.0
    viscous_damping_rate_per_s: Annotated[float, Field(ge=-10, le=10), NO_BOOL] | None = None
    leakage_rate_per_s: Annotated[float, Field(ge=-10, le=10), NO_BOOL] | None = None

    @property
    def drifts(self) -> bool:
        """Damping or leakage drift over the run (either rate given)."""
        return self.viscous_damping_rate_per_s is not None or self.leakage_rate_per_s is not None


class Valve(StrictModel):
    """Servo valve (spec sections 3, 12, 14). `deadband_fraction` d: the overlapped spool's dead
    band as a fraction of the rated command (0: critically lapped, off), smoothed over
    `deadband_smoothing_fraction` delta (`i_db = delta (softplus((i-d)/delta) - softplus((-i-d)/delta))`).
    `natural_frequency_hz` fn (absent: off): a second-order spool
    `xv'' = wn^2 (i_db - xv) - 2 zeta wn xv'`, `wn = 2 pi fn`, `zeta = damping_ratio`, in place of
    the first-order lag `time_constant_s`.

    Supply and direction effects (docs/model.md; absent: off): `opening_flow_factor` fo and
    `closing_flow_factor` fc scale the rated flow for a positive (opening) and a negative spool
    (`Qr fo`, `Qr fc`; a single-rod cylinder's or a worn valve's direction-dependent flow gain;
    one given, the other is 1); `supply_sag_fraction` k: the supply pressure sags with the flow
    drawn, `Ps_eff = Ps max(1 - k |Q0|/Qr, 0)`, `Q0` the flow at the nominal `Ps` (no effect
    without the pressure-flow nonlinearity)."""

    rated_flow_m3_per_s: PositiveFloat = 6.667e-4
    time_constant_s: NonNegFloat = 0.005
    pressure_flow_nonlinearity: StrictBool = True
    deadband_fraction: Annotated[float, Field(ge=0, le=0.2), NO_BOOL] = 0.0
    deadband_smoothing_fraction: Annotated[float, Field(gt=0, le=0.2), NO_BOOL] = 0.002
    natural_frequency_hz: Annotated[float, Field(gt=0, le=1e4), NO_BOOL] | None = None
    damping_ratio: Annotated[float, Field(gt=0, le=10), NO_BOOL] = DEFAULT_DAMPING_RATIO
    opening_flow_factor: Annotated[float, Field(gt=0, le=10), NO_BOOL] | None = None
    closing_flow_factor: Annotated[float, Field(gt=0, le=10), NO_BOOL] | None = None
    supply_sag_fraction: Annotated[float, Field(ge=0, le=1), NO_BOOL] | None = None

    @property
    def flow_factors(self) -> bool:
        """Direction-dependent flow gain (either factor given)."""
        return self.opening_flow_factor is not None or self.closing_flow_factor is not None

    @property
    def second_order(self) -> bool:
        """The spool is second order (`natural_frequency_hz` given)."""
        return self.natural_frequency_hz is not None


class Friction(StrictModel):
    """Seal friction (spec section 12): `F_f = (Fc + (Fs - Fc) exp(-(vp/vs)^2)) tanh(vp/eps)` [N].
    Both forces 0 (the default): no friction."""

    coulomb_n: NonNegFloat = 0.0
    static_n: NonNegFloat = 0.0
    stribeck_velocity_m_per_s: PositiveFloat = 0.005
    smoothing_velocity_m_per_s: PositiveFloat = 5e-4

    @model_validator(mode="after")
    def _ordered(self) -> Friction:
        if self.static_n < self.coulomb_n:
            raise ValueError("static_n: must not be below coulomb_n (Fs >= Fc)")
        return self

    @property
    def active(self) -> bool:
        return self.coulomb_n > 0 or self.static_n > 0


class Kinematics(StrictModel):
    """The lever from the piston to the cover (spec section 3), and play in the linkage between
    them (docs/model.md, "Linkage play"; absent: off): a gap of `linkage_play_deg` [deg of cover
    angle], across which the load holds the cover on one side. Quasi-static (the cover is
    massless in the gap): the cover sits at `xc = xp - (r g/2) tanh(F_L/Fp)` [m at the piston],
    `g` the gap [rad], `F_L` the load force [N] at the piston's angle and rate, `Fp` =
    `linkage_play_smoothing_force_n` the load over which it crosses the gap. The encoder and
    the metrics read the cover; the loads act on the piston."""

    lever_arm_m: PositiveFloat = 0.3
    linkage_play_deg: Annotated[float, Field(ge=0, le=5), NO_BOOL] | None = None
    linkage_play_smoothing_force_n: Annotated[float, Field(gt=0, le=1e6), NO_BOOL] = 100.0

    @property
    def play(self) -> bool:
        """Play in the linkage (`linkage_play_deg` given)."""
        return self.linkage_play_deg is not None


class GravityLoad(StrictModel):
    """`M g l cos(phi) / r` [N], net of buoyancy."""

    kind: Literal["gravity"]
    net_mass_kg: Float = 304.3
    cg_distance_m: NonNegFloat = 0.5
    gravity_m_per_s2: PositiveFloat = 9.81


class DragLoad(StrictModel):
    """`K phi' |phi'| / r` [N] (hydrodynamic torque over the lever arm)."""

    kind: Literal["drag"]
    coefficient_n_m_s2: NonNegFloat = 200.0


class DecayingLoad(StrictModel):
    """`F0 exp(-t/T)` [N] (seal break-out impact at the start)."""

    kind: Literal["decaying"]
    force_n: Float = 8000.0
    time_constant_s: PositiveFloat = 0.3


class SineLoad(StrictModel):
    """`A sin(2 pi f t + p)` [N] (current, boat motion)."""

    kind: Literal["sine"]
    amplitude_n: Float = 1500.0
    frequency_hz: NonNegFloat = 0.5
    phase_rad: Float = 0.0


class ConstantLoad(StrictModel):
    kind: Literal["constant"]
    force_n: Float


class StepLoad(StrictModel):
    """`F` for `t >= time_s`, else 0 [N]."""

    kind: Literal["step"]
    force_n: Float
    time_s: NonNegFloat


Load = Annotated[
    GravityLoad | DragLoad | DecayingLoad | SineLoad | ConstantLoad | StepLoad,
    Field(discriminator="kind"),
]


def _default_loads() -> list[Any]:
    return [
        GravityLoad(kind="gravity"),
        DragLoad(kind="drag"),
        DecayingLoad(kind="decaying"),
        SineLoad(kind="sine"),
    ]


MAX_DELAY_SAMPLES = 5


class Sensors(StrictModel):
    """Encoder quantisation, pressure noise (seeded) and the velocity low-pass; 0 switches off.
    Spec section 14: `pressure_lag_s` tp, a discrete first-order lag of the measured pressure
    (`pf_k = pf_{k-1} + a (PL_k - pf_{k-1})`, `a = Ts/(Ts + tp)`, before the noise), and
    `encoder_latency_samples` n, the angle read at sample k is the one of sample `max(k - n, 0)`."""

    encoder_resolution_deg: NonNegFloat = 0.0027
    pressure_noise_mpa: NonNegFloat = 0.01
    velocity_filter_hz: NonNegFloat = 100.0
    noise_seed: Annotated[int, Field(ge=0), NO_BOOL] = 0
    pressure_lag_s: Annotated[float, Field(ge=0, le=1.0), NO_BOOL] = 0.0
    encoder_latency_samples: Annotated[int, Field(strict=True, ge=0, le=MAX_DELAY_SAMPLES)] = 0

# The rig effects of spec sections 12 and 14 that are left out of a scenario's document when off
# (their defaults), so that the documents (and hashes) of scenarios without them stay as they were.
_RIG_DEFAULTS: dict[str, Any] = {"deadband_fraction": 0.0, "deadband_smoothing_fraction": 0.002}
_SPOOL_DEFAULTS: dict[str, Any] = {"natural_frequency_hz": None, "damping_ratio": DEFAULT_DAMPING_RATIO}
_SENSOR_DEFAULTS: dict[str, Any] = {"pressure_lag_s": 0.0, "encoder_latency_samples": 0}
_SUPPLY_DEFAULTS: dict[str, Any] = {"opening_flow_factor": None, "closing_flow_factor": None,
                                    "supply_sag_fraction": None}
_DRIFT_DEFAULTS: dict[str, Any] = {"viscous_damping_rate_per_s": None, "leakage_rate_per_s": None}
_PLAY_DEFAULTS: dict[str, Any] = {"linkage_play_deg": None, "linkage_play_smoothing_force_n": 100.0}


class Scenario(StrictModel):
    """One simulated situation: plant truth, valve, loads, sensors, reference, limits, and the
    optional rig effects (spec section 12: seal friction, valve dead band, control delay) and
    servo and sensor dynamics (section 14: second-order spool, pressure lag, encoder latency)."""

    name: str = "custom"
    duration_s: PositiveFloat = 8.0
    sample_time_s: Annotated[float, Field(gt=0, le=0.1), NO_BOOL] = 0.001
    reference: QuinticReference = QuinticReference()
    limits: Limits = Limits()
    nominal: Nominal = Nominal()
    truth_factors: TruthFactors = TruthFactors()
    valve: Valve = Valve()
    kinematics: Kinematics = Kinematics()
    load: list[Load] = Field(default_factory=_default_loads)
    sensors: Sensors = Sensors()
    friction: Friction = Friction()
    control_delay_samples: Annotated[int, Field(strict=True, ge=0, le=MAX_DELAY_SAMPLES)] = 0

    @model_validator(mode="after")
    def _grid(self) -> Scenario:
        n = self.duration_s / self.sample_time_s
        if not math.isfinite(n):  # e.g. 1e308 / 1e-5: round() would raise OverflowError
            raise ValueError("duration_s: duration_s / sample_time_s must not exceed 200000 samples")
        if abs(n - round(n)) > 1e-6 * max(1.0, n):
            raise ValueError("duration_s: must be a whole number of sample_time_s")
        if round(n) > 200_000:
            raise ValueError("duration_s: duration_s / sample_time_s must not exceed 200000 samples")
        for name in _DRIFT_DEFAULTS:
            rate = getattr(self.truth_factors, name)
            if rate is not None and not 1 + rate * self.duration_s > 0:
                raise ValueError(f"truth_factors.{name}: the factor 1 + rate*t must stay > 0 over the run "
                                 f"(duration_s {self.duration_s:g})")
        return self

    @property
    def n_samples(self) -> int:
        """N = duration/Ts; the simulation has N+1 samples k = 0..N."""
        return round(self.duration_s / self.sample_time_s)

    def document(self) -> dict[str, Any]:
        """The JSON document of this scenario; rig effects at their (off) defaults are left out."""
        doc = self.model_dump(mode="json")
        if self.friction == Friction():
            del doc["friction"]
        if self.control_delay_samples == 0:
            del doc["control_delay_samples"]
        if all(doc["valve"][k] == v for k, v in _RIG_DEFAULTS.items()):
            for k in _RIG_DEFAULTS:
                del doc["valve"][k]
        for block, defaults in (("valve", _SPOOL_DEFAULTS), ("sensors", _SENSOR_DEFAULTS), ("valve", _SUPPLY_DEFAULTS),
                                ("truth_factors", _DRIFT_DEFAULTS), ("kinematics", _PLAY_DEFAULTS)):
            for k, v in defaults.items():
                if doc[block][k] == v:
                    del doc[block][k]
        return doc


def _paper_30m() -> Scenario:
    return Scenario(name="paper-30m")


def _paper_50m() -> Scenario:
    doc = _paper_30m().document()
    doc["name"] = "paper-50m"
    for term in doc["load"]:
        if term["kind"] == "decaying":
            term["force_n"] = 13300.0
        if term["kind"] == "sine":
            term["amplitude_n"] = 2000.0
    return Scenario.model_validate(doc)


def _paper_ideal() -> Scenario:
    return Scenario(
        name="paper-ideal",
        truth_factors=TruthFactors(viscous_damping=1.0, bulk_modulus=1.0, leakage=1.0, mass=1.0),
        valve=Valve(time_constant_s=0.0, pressure_flow_nonlinearity=False),
        sensors=Sensors(encoder_resolution_deg=0.0, pressure_noise_mpa=0.0, velocity_filter_hz=0.0),
    )


def _rig_30m() -> Scenario:
    """`paper-30m` with seal friction, a 2 % valve dead band and a 1-sample delay (spec section 12)."""
    return Scenario(
        name="rig-30m",
        friction=Friction(coulomb_n=400.0, static_n=600.0, stribeck_velocity_m_per_s=0.005, smoothing_velocity_m_per_s=5e-4),
        valve=Valve(deadband_fraction=0.02),
        control_delay_samples=1,
    )


_PRESETS = {"paper-30m": _paper_30m, "paper-50m": _paper_50m, "paper-ideal": _paper_ideal, "rig-30m": _rig_30m}
PRESET_NAMES: tuple[str, ...] = tuple(_PRESETS)


def preset(name: str) -> Scenario:
    """A named preset scenario (`paper-30m`, `paper-50m`, `paper-ideal`, `rig-30m`)."""
    try:
        return _PRESETS[name]()
    except KeyError:
        raise NotFound(
            f"scenario {name!r}", f"no preset scenario {name!r} (presets: {', '.join(PRESET_NAMES)})"
        ) from None


def first_error(exc: ValidationError, prefix: str = "") -> InvalidInput:
    """Turn a pydantic error into `InvalidInput` naming the first bad field as a dotted path."""
    err = exc.errors()[0]
    loc = [str(p) for p in err["loc"] if not (isinstance(p, str) and p in _UNION_TAGS)]
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown field"
    # Cross-field validators raise "field: message"; pydantic prefixes "Value error, ".
    if m := re.fullmatch(r"Value error, ([A-Za-z_][\w.]*): (.*)", msg, flags=re.S):
        loc.append(m.group(1))
        msg = m.group(2)
    field = ".".join(([prefix] if prefix else []) + loc)
    return InvalidInput(field or "document", msg)


_UNION_TAGS = {"gravity", "drag", "decaying", "sine", "constant", "step"}


def scenario_from_document(doc: Any, prefix: str = "") -> Scenario:
    """Validate a scenario document (dict). Raises `InvalidInput` naming the bad field."""
    if isinstance(doc, Scenario):
        return doc
    if not isinstance(doc, dict):
        raise InvalidInput(prefix or "scenario", "must be a JSON/YAML object")
    try:
        return Scenario.model_validate(doc)
    except ValidationError as exc:
        raise first_error(exc, prefix) from None


def read_document(path: Path) -> Any:
    """Parse a JSON or YAML file (by extension; YAML is a superset, so it is the fallback)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise InvalidInput(str(path), f"cannot read file: {exc.strerror}") from None
    try:
        if path.suffix.lower() == ".json":
            return json.loads(text)
        return load_yaml(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise InvalidInput(str(path), f"not valid JSON/YAML: {str(exc).splitlines()[0]}") from None


CALIBRATION_SCHEMA = "calibration/v1"


def _document_of(doc: Any, prefix: str) -> tuple[Any, str]:
    """A scenario document and its field prefix; a calibration result (`calibration/v1`, spec
    section 13) stands for its fitted scenario."""
    if isinstance(doc, dict) and doc.get("schema") == CALIBRATION_SCHEMA:
        return doc.get("scenario"), f"{prefix}scenario" if prefix else "scenario"
    return doc, prefix


def load_scenario(source: str | Path | dict[str, Any] | Scenario) -> Scenario:
    """A scenario from a preset name, a JSON/YAML file path, or a document (a calibration
    result counts as its fitted scenario)."""
    if isinstance(source, Scenario):
        return source
    if isinstance(source, dict):
        return scenario_from_document(*_document_of(source, ""))
    if str(source) in _PRESETS:
        return preset(str(source))
    path = Path(source)
    if not path.exists():
        raise NotFound(
            f"scenario {str(source)!r}",
            f"scenario {str(source)!r} is neither a preset ({', '.join(PRESET_NAMES)}) nor a file",
        )
    return scenario_from_document(*_document_of(read_document(path), ""))
