"""Figures with matplotlib's Agg backend: angle vs reference, tracking error, control signal
(as the paper's figures 15-17), and overlays of several runs."""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from tuner.simulate import SimulationResult, simulate  # noqa: E402


def plot_runs(runs: Sequence[tuple[str, SimulationResult]], title: str = "") -> bytes:
    """PNG bytes: one column of three panels, each run a labelled line."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    first = runs[0][1]
    axes[0].plot(first.t, first.phi_d_deg, "k--", lw=1, label="reference")
    for label, r in runs:
        axes[0].plot(r.t, r.phi_deg, lw=1, label=label)
        axes[1].plot(r.t, r.phi_deg - r.phi_d_deg, lw=1, label=label)
        axes[2].plot(r.t, r.u * 6e4, lw=0.8, label=label)  # m^3/s -> L/min
    lim = first.scenario.limits
    axes[0].axhline(lim.max_angle_deg, color="r", lw=0.8, ls=":", label=f"limit {lim.max_angle_deg} deg")
    axes[0].set_ylabel("angle [deg]")
    axes[1].set_ylabel("tracking error [deg]")
    qr = first.scenario.valve.rated_flow_m3_per_s * 6e4
    axes[2].axhline(qr, color="r", lw=0.6, ls=":")
    axes[2].axhline(-qr, color="r", lw=0.6, ls=":", label="valve rated flow")
    axes[2].set_ylabel("flow demand u [L/min]")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(title or f"{first.scenario.name}")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def plot_result(result: SimulationResult, path: str | Path | None = None) -> bytes:
    m = result.metrics
    rmse = "diverged" if m["diverged"] else f"rmse {m['rmse_deg']:.4g} deg, max {m['max_deg']:.3f} deg"
    png = plot_runs([(result.controller, result)], f"{result.scenario.name} / {result.controller}: {rmse}")
    if path is not None:
        Path(path).write_bytes(png)
    return png


def gainset_png(gainset: Mapping[str, Any]) -> bytes:
    """The gain set re-simulated on its first scenario (the provenance keeps the documents)."""
    scenarios = gainset.get("provenance", {}).get("scenarios") or ["paper-30m"]
    first = scenarios[0]
    doc = first.get("document", first) if isinstance(first, Mapping) else first
    controller = gainset.get("controller", "absmc")
    return plot_result(simulate(doc, gainset["gains"], controller))
