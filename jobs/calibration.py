"""The runner of calibration jobs: `tuner.calibrate.run_calibration` in the job queue.

A calibration job's spec is ``{"calibration": <the calibration spec document>, "runs": {name:
summary}}`` as `api.calibration_services` stores it (a bare calibration spec document works
too); the spec's ``runs`` and ``holdout`` are lists of run names, as the CLI's spec names its
files; its inputs (`JobStore.inputs`, handed to the
runner as ``ctx.inputs``) are ``{"runs": {name: CSV text}}``. Progress is reported as
``simulations`` = replay evaluations so far (a Jacobian counts as one), ``best_objective`` =
the best weighted RMS of the residuals so far, and the fit's ``phase``. A stop request
(cancel, drain, lost lease) raises `tuner.service.JobStopped`, as the worker expects.
"""

from __future__ import annotations

from typing import Any, Protocol

INPUT_RUNS = "runs"


class CalibrationContext(Protocol):
    inputs: dict[str, Any]

    def progress(self, simulations: int, best_objective: float | None, **extra: Any) -> None: ...

    def should_stop(self) -> bool: ...


def run_calibration_job(spec: dict[str, Any], ctx: CalibrationContext) -> dict[str, Any]:
    """Fit the calibration `spec` to the runs in ``ctx.inputs``; the calibration/v1 document."""
    from tuner.calibrate import Stopped, run_calibration
    from tuner.service import JobStopped

    runs = ctx.inputs.get(INPUT_RUNS)
    if not isinstance(runs, dict):
        raise ValueError("a calibration job needs its runs (inputs.runs: {name: CSV text})")

    def progress(evaluations: int, best: float | None, **extra: Any) -> None:
        ctx.progress(int(evaluations), best, **extra)

    doc = spec["calibration"] if isinstance(spec.get("calibration"), dict) else spec
    try:
        return run_calibration(doc, runs, progress=progress, should_stop=ctx.should_stop)
    except Stopped as exc:
        raise JobStopped(str(exc)) from exc
