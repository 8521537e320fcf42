"""Make the example recordings `examples/recordings/*.csv` with the simulator on a documented truth.

    python -m bench.make_recordings [OUTDIR]

The truth (`TRUTH`, also written to `OUTDIR/truth.json`) is `rig-30m` (spec section 12: seal
friction, valve dead band, control delay all on) with other truth factors, spool time constant,
friction, dead band, delay and load amplitudes; sensors as spec section 6 (0.0027 deg encoder
steps, 0.01 MPa pressure noise), a different noise seed per run. Each run is the closed loop
(ABSMC) on that truth, logged as a rig would (`tuner record`): the controller's command, the
encoder reading and the measured pressure. `fit-a`, `fit-b` are fitted; `holdout` (another
reference and other gains) is only replayed.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from tuner.gains import PAPER_EXPERIMENT_GAINS, PAPER_SIMULATION_GAINS
from tuner.recordings import record_run

TRUTH: dict[str, Any] = {
    "name": "rig-truth",
    "truth_factors": {"viscous_damping": 1.2, "bulk_modulus": 0.7, "leakage": 1.5, "mass": 1.15},
    "valve": {"time_constant_s": 0.0065, "deadband_fraction": 0.015},
    "friction": {"coulomb_n": 350.0, "static_n": 550.0},
    "control_delay_samples": 2,
    "load": [
        {"kind": "gravity", "net_mass_kg": 304.3, "cg_distance_m": 0.5},
        {"kind": "drag", "coefficient_n_m_s2": 200},
        {"kind": "decaying", "force_n": 9000, "time_constant_s": 0.3},
        {"kind": "sine", "amplitude_n": 1800, "frequency_hz": 0.5, "phase_rad": 0},
    ],
}

HOLDOUT_GAINS = {"k1": 320.0, "k2": 200.0, "k3": 120.0, "c1": 60.0, "c2": 90.0, "tau2": 0.0, "tau3": 0.0, "tau4": 0.0, "b": 650.0}

# run name -> (reference, gains, noise seed)
RUNS: dict[str, tuple[dict[str, Any], dict[str, float], int]] = {
    "fit-a": ({"kind": "quintic", "start_deg": 0, "target_deg": 95, "move_time_s": 6}, PAPER_EXPERIMENT_GAINS, 1),
    "fit-b": ({"kind": "quintic", "start_deg": 0, "target_deg": 70, "move_time_s": 4}, PAPER_SIMULATION_GAINS, 2),
    "holdout": ({"kind": "quintic", "start_deg": 0, "target_deg": 85, "move_time_s": 5}, HOLDOUT_GAINS, 3),
}


def truth_scenario(reference: dict[str, Any], seed: int) -> dict[str, Any]:
    doc = {**json.loads(json.dumps(TRUTH)), "reference": reference}
    doc["sensors"] = {"encoder_resolution_deg": 0.0027, "pressure_noise_mpa": 0.01, "velocity_filter_hz": 100,
                      "noise_seed": seed}
    return doc


def make(outdir: Path) -> list[Path]:
    outdir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, (ref, gains, seed) in RUNS.items():
        path = outdir / f"{name}.csv"
        path.write_text(record_run(truth_scenario(ref, seed), gains))
        written.append(path)
    (outdir / "truth.json").write_text(json.dumps(TRUTH, indent=2) + "\n")
    return written


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("examples/recordings")
    for p in make(out):
        print(p)
