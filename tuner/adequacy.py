"""Model adequacy of a calibration: does the fitted model explain the recorded runs?

Per run and signal, the residual (replayed - measured) is compared with what the sensors alone
would leave if the model were right:

- the **noise floor**: the encoder's quantisation error `q/sqrt(12)` [deg] (uniform over one
  count) for the angle, the transducer's noise `sigma` [MPa] for the pressure;
- the **ratio** RMS / floor (1: the model explains the run down to the sensors);
- the residual's **autocorrelation** at lag 1 and its integrated correlation time
  `tau = 1 + 2 sum_k rho_k` [samples] (summed until rho first drops below 0.05): a model that
  misses a dynamic leaves slow, correlated residuals.

Verdict per signal, run and overall: `adequate` (ratio <= `ADEQUATE`), `marginal` (<=
`MARGINAL`) or `inadequate`. The angle's quantisation error is itself correlated wherever the
cover moves slowly, so the ratio decides the verdict and the correlation time sizes the
intervals: the Gauss-Newton covariance assumes white residuals, `m` independent samples; with a
correlation time `tau` there are only about `m / tau` (the effective sample size of an AR
process), so the covariance is scaled by `tau` (per signal, the largest over the runs), on top
of the residual variance the covariance already carries. An inadequate model therefore gets
intervals that widen with both its misfit and the slowness of its errors.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

ADEQUATE = 2.0  # residual RMS / noise floor at most this: the model explains the run
MARGINAL = 3.0  # ... at most this: marginal; above: inadequate
MAX_LAG = 500  # samples of autocorrelation summed at most
RHO_STOP = 0.05
VERDICTS = ("adequate", "marginal", "inadequate")


def verdict_of(ratio: float | None) -> str:
    if ratio is None or not math.isfinite(ratio):
        return "inadequate"
    return "adequate" if ratio <= ADEQUATE else "marginal" if ratio <= MARGINAL else "inadequate"


def worst(verdicts: Sequence[str]) -> str:
    return max(verdicts, key=VERDICTS.index) if verdicts else "adequate"


def autocorrelation(r: NDArray[np.float64], max_lag: int = MAX_LAG) -> NDArray[np.float64]:
    """The normalised autocorrelation rho_0..rho_L of a residual (mean removed), by FFT."""
    x = np.asarray(r, dtype=float) - float(np.mean(r))
    n = x.size
    if n < 2 or not np.any(x):
        return np.ones(1)
    f = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[: min(max_lag, n - 1) + 1]
    return acf / acf[0]


def correlation_time(rho: NDArray[np.float64]) -> float:
    """`1 + 2 sum rho_k` over k >= 1 until rho first falls below `RHO_STOP` [samples], >= 1."""
    below = np.flatnonzero(rho[1:] < RHO_STOP)
    k_end = int(below[0]) + 1 if below.size else rho.size
    return max(1.0, 1.0 + 2.0 * float(np.sum(rho[1:k_end])))


def signal_report(residual: NDArray[np.float64], floor: float) -> dict[str, Any]:
    rms = float(np.sqrt(np.mean(residual**2)))
    rho = autocorrelation(residual)
    ratio = rms / floor if floor > 0 else None
    return {"rms": rms, "noise_floor": floor, "ratio": ratio,
            "autocorrelation_lag1": float(rho[1]) if rho.size > 1 else 0.0,
            "correlation_time_samples": correlation_time(rho), "verdict": verdict_of(ratio)}


def floors(encoder_resolution_deg: float, pressure_noise_mpa: float, noise_angle_deg: float,
           noise_pressure_mpa: float | None) -> tuple[float, float]:
    """(angle floor [deg], pressure floor [MPa]): the sensors' own, else the spec's noise levels."""
    angle = encoder_resolution_deg / math.sqrt(12) if encoder_resolution_deg > 0 else noise_angle_deg
    pressure = pressure_noise_mpa if pressure_noise_mpa > 0 else (noise_pressure_mpa or 0.0)
    return angle, pressure


def assess(residuals: Mapping[str, Mapping[str, NDArray[np.float64] | None]], angle_floor: float,
           pressure_floor: float, held_out: Sequence[str] = ()) -> dict[str, Any]:
    """The adequacy block: per run (`residuals[run] = {"angle": r [deg], "pressure": r [MPa] or
    None}`) each signal's report, the run's verdict, the overall verdict and the factors that
    scale the covariance per signal (`interval_scale`: the largest correlation time over the
    fitted runs). `held_out` runs count for the verdict, not for the scale."""
    runs: dict[str, Any] = {}
    scale = {"angle": 1.0, "pressure": 1.0}
    for name, sig in residuals.items():
        rep: dict[str, Any] = {}
        for key, floor in (("angle", angle_floor), ("pressure", pressure_floor)):
            r = sig.get(key)
            if r is None:
                continue
            rep[key] = signal_report(np.asarray(r), floor)
            if name not in held_out:
                scale[key] = max(scale[key], rep[key]["correlation_time_samples"])
        rep["verdict"] = worst([v["verdict"] for v in rep.values() if isinstance(v, dict)])
        rep["held_out"] = name in held_out
        runs[name] = rep
    overall = worst([r["verdict"] for r in runs.values()])
    return {"verdict": overall, "runs": runs, "interval_scale": scale,
            "thresholds": {"adequate": ADEQUATE, "marginal": MARGINAL},
            "explains_runs": overall == "adequate"}
