"""Acceptance of the tuner on the shipped example jobs (slow: real budgets)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


def tuner(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tuner.cli", *args], capture_output=True, text=True, timeout=900, cwd=ROOT)


def hard_ok(m: dict) -> bool:
    return not m["diverged"] and m["max_deg"] <= 95.2 and 94.8 <= 95 + m["final_err_deg"] <= 95.2


def test_paper_30m_job(tmp_path):
    out = tmp_path / "paper-30m.json"
    r = tuner("tune", "examples/paper-30m.yaml", "-o", str(out))
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    assert doc["provenance"]["wall_s"] <= 120
    assert doc["search"]["simulations"] <= 4000
    assert doc["certificate"]["admissible"] and doc["objective"]["feasible"]
    # re-checked independently of the tuner, by `tuner simulate` on the written gain set
    check = tuner("simulate", "--scenario", "paper-30m", "--gains", str(out), "--json")
    m = json.loads(check.stdout)["metrics"]
    assert m["rmse_deg"] <= 0.0020, m
    assert hard_ok(m), m


def test_robust_job(tmp_path):
    out = tmp_path / "robust.json"
    r = tuner("tune", "examples/robust.yaml", "-o", str(out))
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    for name in ("paper-30m", "paper-50m"):
        check = tuner("simulate", "--scenario", name, "--gains", str(out), "--json")
        m = json.loads(check.stdout)["metrics"]
        assert m["rmse_deg"] <= 0.0030, (name, m)
        assert hard_ok(m), (name, m)
        assert m["u_tv"] <= 0.3, (name, m)
    v = doc["validation"]
    assert v["n"] == 50
    assert v["hard_constraints_met_fraction"] >= 0.95
