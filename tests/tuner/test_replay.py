"""Open-loop replay (spec section 13): the recorded commands through the models' truth plant."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from models.scenario import load_scenario
from tuner.calibrate import Counter, Residuals, parse_spec, prepare_problem, replay_recording
from tuner.cli import main
from tuner.gains import PAPER_EXPERIMENT_GAINS
from tuner.recordings import format_recording, parse_recording
from tuner.simulate import simulate

ROOT = Path(__file__).resolve().parents[2]
RECORDINGS = ROOT / "examples" / "recordings"


def test_replay_of_a_closed_loop_run_reproduces_its_true_angle_and_pressure() -> None:
    """rig-30m (friction, dead band, 1-sample delay): the commands the controller sent, replayed
    open loop on the same plant, give back the simulated true angle and pressure to rounding."""
    sc = load_scenario("rig-30m")
    r = simulate(sc, PAPER_EXPERIMENT_GAINS, substeps=2)  # the same discretisation on both sides
    pl_mpa = np.asarray(r.signals["PL_pa"]) / 1e6
    run = parse_recording(format_recording(r.t, r.u, r.phi_deg, pl_mpa), "sim.csv", sc.sample_time_s)
    rep = replay_recording(sc, run, substeps=2)
    assert np.max(np.abs(rep.Y[0] - r.phi_deg)) < 1e-9
    assert np.max(np.abs(rep.Y[1] - pl_mpa)) < 1e-9
    assert rep.metrics["angle_rmse_deg"] < 1e-9
    # The delay is part of the replay: without it the same commands give another motion.
    no_delay = load_scenario({**sc.document(), "control_delay_samples": 0})
    assert replay_recording(no_delay, run, substeps=2).metrics["angle_rmse_deg"] > 1e-4


def _short_runs(rows: int = 1001) -> dict[str, str]:
    out = {}
    for name in ("fit-a.csv", "fit-b.csv"):
        lines = (RECORDINGS / name).read_text().splitlines()
        out[name] = "\n".join(lines[: rows + 1]) + "\n"
    return out


def test_exact_replay_jacobian_agrees_with_central_differences() -> None:
    """d(weighted residuals)/d(theta) by forward sensitivities vs central differences, for a
    truth factor, a friction force, the dead band and a load amplitude (<= 1e-4 relative)."""
    spec = parse_spec({
        "base": "rig-30m", "runs": ["fit-a.csv", "fit-b.csv"],
        "parameters": {"truth_factors.bulk_modulus": {"low": 0.4, "high": 2.0},
                       "friction.coulomb_n": {"low": 0, "high": 600},
                       "valve.deadband_fraction": {"low": 0.0, "high": 0.05},
                       "load[2].force_n": {"low": 0, "high": 20000}},
    })
    prob = prepare_problem(spec, _short_runs())
    theta = np.array([0.75, 300.0, 0.012, 8500.0])
    res = Residuals(prob, prob.runs, (2, 0), Counter())
    _, J = res.jacobian_theta(theta, np.ones(4))
    for j, prm in enumerate(prob.params):
        h = 1e-6 * (prm.high - prm.low)
        tp, tm = theta.copy(), theta.copy()
        tp[j] += h
        tm[j] -= h
        fd = (_residual(res, tp) - _residual(res, tm)) / (2 * h)
        rel = np.linalg.norm(fd - J[:, j]) / np.linalg.norm(J[:, j])
        assert rel <= 1e-4, (prm.path, rel)


def _residual(res: Residuals, theta: np.ndarray) -> np.ndarray:
    z = np.array([p.z(t) for p, t in zip(res.prob.params, theta, strict=True)])
    return res.residual(z)


def test_cli_replay_prints_the_fit_and_plots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = str(RECORDINGS / "holdout.csv")
    truth = str(RECORDINGS / "truth.json")
    assert main(["replay", "--scenario", truth, "--run", run, "--json", "--plot", str(tmp_path / "r.png")]) == 0
    doc = json.loads(capsys.readouterr().out)
    # On its own truth the replay is down to the encoder's quantisation (q / sqrt(12) = 0.00078 deg)
    # and the pressure noise (0.01 MPa).
    assert doc["angle_rmse_deg"] < 0.001 and doc["load_pressure_rmse_mpa"] < 0.0102
    assert (tmp_path / "r.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["replay", "--scenario", "paper-30m", "--run", run]) == 0
    out = capsys.readouterr().out
    rmse = float(out.split("angle RMSE")[1].split()[0])
    assert rmse > 1.0  # the uncalibrated model drifts by degrees


def test_a_prefetched_replay_is_the_one_asked_for_later(monkeypatch: pytest.MonkeyPatch) -> None:
    """`prefetch_replayer` builds on a background thread; `replayer` of the same key waits for
    that build instead of starting its own (one build per key)."""
    import threading

    from tuner import replay as R
    from tuner.calibrate import replay_key

    key = replay_key(load_scenario("paper-30m"), substeps=3)  # 3 substeps: a key no other test asks for
    R._compiled.cache_clear()
    built: list[object] = []
    lock = threading.Lock()
    real = R.Replayer

    class Counting(real):  # type: ignore[misc, valid-type]
        def __init__(self, k: R.ReplayKey) -> None:
            with lock:
                built.append(k)
            super().__init__(k)

    monkeypatch.setattr(R, "Replayer", Counting)
    future = R.prefetch_replayer(key)
    r = R.replayer(key)
    assert future.result(timeout=600) is r and built == [key]
    R._compiled.cache_clear()


def test_prefetched_fits_build_the_replays_their_calibrations_fit_with(monkeypatch: pytest.MonkeyPatch) -> None:
    """`prefetch_fits` builds, in the background, the replay each spec's calibration fits with
    first (`fit_replay_key`: its `fit_substeps` when it fits coarser); the calibration then finds
    it built (one build per key). An invalid spec is skipped, left for its own calibration."""
    from tuner import replay as R
    from tuner.calibrate import fit_replay_key, prefetch_fits, run_calibration

    texts = {p.name: p.read_text() for p in sorted(RECORDINGS.glob("*.csv"))}
    names = sorted(texts)
    base = {"name": "prefetch", "base": "rig-30m", "runs": names[:1], "seed": 1, "starts": 1, "max_evaluations": 10}
    specs = [base | {"substeps": 1, "parameters": {"truth_factors.bulk_modulus": {"low": 0.3, "high": 3.0}}},
             base | {"fit_substeps": 1, "polish_evaluations": 1,
                     "parameters": {"truth_factors.bulk_modulus": {"low": 0.3, "high": 3.0},
                                    "valve.time_constant_s": {"low": 0.0005, "high": 0.03}}},
             base | {"parameters": {"no.such_path": {"low": 0, "high": 1}}}]
    keys = [fit_replay_key(s, texts) for s in specs[:2]]
    assert keys[1].substeps == 1 and keys[0].n_dir == 1 and keys[1].n_dir == 2
    R._compiled.cache_clear()
    built: list[object] = []
    real = R.Replayer

    class Counting(real):  # type: ignore[misc, valid-type]
        def __init__(self, k: R.ReplayKey) -> None:
            built.append(k)
            super().__init__(k)

    monkeypatch.setattr(R, "Replayer", Counting)
    future = R.prefetch_replayers(lambda: [fit_replay_key(s, texts) for s in specs[:2]])
    future.result(timeout=600)
    # (working out the second key replays at several substeps, to choose the polish's: built too)
    assert all(k in built for k in keys)
    n = len(built)
    prefetch_fits(specs, texts)  # the invalid spec is skipped, the others are loaded: nothing new
    run_calibration(specs[0], texts)
    assert len(built) == n
    R._compiled.cache_clear()
