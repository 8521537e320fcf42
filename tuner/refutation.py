"""Model-error corners that a run logged on the rig refutes (a campaign round, step 4).

A corner (`tuner.campaign.model_error_corners`: a slower spool, one more sample of delay, a
later sensor) stands for what the runs cannot pin down, and the round's gains must keep every
hard constraint on it. Once the last round's gains have run on the rig, the rig has answered one
question the corners ask: how far those very gains carry the cover past the target. A corner that
predicts them far past what the rig measured is not this rig, near these gains, and tuning on it
only buys conservatism the rig does not need (spool55-latency-sag-drift round 1, 2026-12-24: the
`delay+1` corner predicted round 0's gains at 95.34 deg, the rig measured 95.064 and the
calibrated model predicted 95.04; no new gain set kept that corner, so round 0's gains stayed at
2.04x the rig's optimum).

The rule (`refute_corners`): only when the calibrated scenario itself predicts the measured
largest angle of every run logged with those gains within half the round's margin (else the model
is off at these gains and proves nothing); then a corner is refuted when, for every such run, it
predicts the largest angle more than the round's margin above the measured one. The largest
angle compares the model's cover with the logged reading: an encoder latency delays the reading
but not its peak. Only the angle's overshoot, the constraint the corners guard, is compared.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from models.scenario import Scenario
from tuner.simulate import simulate_many


def refute_corners(
    calibrated: Scenario, corners: Sequence[Scenario], gains: Mapping[str, float], measured_max_deg: Sequence[float],
    margin_deg: float, controller: str = "absmc",
) -> tuple[list[Scenario], dict[str, Any]]:
    """(the corners kept, the evidence): `gains` ran on the rig and logged runs whose largest
    angles [deg] are `measured_max_deg` (the campaign's reference); `margin_deg`: the round's
    margin to the angle limit. The evidence: the measured and predicted largest angles, whether
    the calibrated scenario predicted them (`model_agrees`), and the corners refuted by name."""
    if not measured_max_deg or not corners:
        return list(corners), {}
    worst_measured = max(measured_max_deg)
    predicted = {sc.name: _max_deg(sc, gains, controller) for sc in (calibrated, *corners)}
    nominal = predicted[calibrated.name]
    agrees = nominal is not None and all(abs(nominal - m) <= margin_deg / 2 for m in measured_max_deg)
    refuted = [sc.name for sc in corners if agrees and (p := predicted[sc.name]) is not None
               and p - worst_measured > margin_deg]
    evidence = {"gains_ran": dict(gains), "measured_max_deg": [round(m, 4) for m in measured_max_deg],
                "predicted_max_deg": {k: None if v is None else round(v, 4) for k, v in predicted.items()},
                "model_agrees": agrees, "threshold_deg": round(worst_measured + margin_deg, 4) if agrees else None,
                "refuted": refuted}
    return [sc for sc in corners if sc.name not in refuted], evidence


def _max_deg(sc: Scenario, gains: Mapping[str, float], controller: str) -> float | None:
    """The largest angle [deg] of `gains` on `sc` at converged substeps; None when it diverged."""
    (m,) = simulate_many(sc, [gains], controller)
    return None if m.get("diverged") or m.get("max_deg") is None else float(m["max_deg"])
