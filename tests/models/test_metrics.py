"""The running summary (models.metrics) against the same quantities computed from whole arrays."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from models.metrics import ACCUMULATORS, SUMMARY, summary_finish, summary_start, summary_update


def fold(t, phi, phi_d, u, xp, qr, low, high):
    acc = [ca.DM(v) for v in summary_start()]
    for k in range(len(phi)):
        acc = summary_update(acc, t[k], phi[k], phi_d[k], u[k], xp[k], qr, low, high)
    return dict(zip(SUMMARY, np.array(summary_finish(acc)).ravel(), strict=True)), acc


def test_running_summary_matches_array_formulas():
    rng = np.random.default_rng(3)
    n = 400
    t = np.arange(n) * 1e-3
    phi = np.cumsum(rng.normal(0.3, 0.5, n))
    phi_d = phi + rng.normal(0, 0.05, n)
    u = rng.normal(0, 1e-3, n)
    xp = rng.normal(0, 0.1, n)
    qr, low, high = 1.5e-3, 40.0, 60.0
    s, acc = fold(t, phi, phi_d, u, xp, qr, low, high)
    err = phi - phi_d
    outside = np.flatnonzero((phi < low) | (phi > high))
    assert s["rmse_deg"] == pytest.approx(math.sqrt(np.mean(err**2)), rel=1e-12)
    assert s["max_deg"] == phi.max()
    assert s["final_deg"] == phi[-1]
    assert s["max_abs_err_deg"] == np.abs(err).max()
    assert s["u_tv"] == pytest.approx(np.abs(np.diff(u)).sum(), rel=1e-12)
    assert s["sat_frac"] == pytest.approx(np.mean(np.abs(u) >= qr))
    assert s["last_out"] == outside[-1] + 1
    assert s["max_abs_xp"] == np.abs(xp).max()
    assert s["checksum"] == pytest.approx(phi.sum() + u.sum() + xp.sum(), rel=1e-12)
    t_max = float(acc[ACCUMULATORS.index("t_max_phi")])
    assert t_max == t[np.argmax(phi)]


def test_a_non_finite_sample_poisons_the_checksum():
    n = 10
    phi = np.linspace(0, 9, n)
    phi[4] = np.nan
    s, _ = fold(np.arange(n) * 1.0, phi, phi, np.zeros(n), np.zeros(n), 1.0, -1.0, 100.0)
    assert not math.isfinite(s["checksum"])


def test_inside_the_window_throughout_gives_last_out_zero():
    n = 5
    phi = np.full(n, 50.0)
    s, _ = fold(np.arange(n) * 1.0, phi, phi, np.zeros(n), np.zeros(n), 1.0, 40.0, 60.0)
    assert s["last_out"] == 0 and s["rmse_deg"] == 0
