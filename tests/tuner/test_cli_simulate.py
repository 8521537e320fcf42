"""The `tuner simulate` / `tuner scenarios` commands, run as a user runs them."""

import json
import subprocess
import sys

import pytest

from tuner.cli import main


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tuner.cli", *args], capture_output=True, text=True, timeout=300)


def test_simulate_json_and_plot(tmp_path):
    out = tmp_path / "p.png"
    r = run("simulate", "--scenario", "paper-30m", "--json", "--plot", str(out))
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["metrics"]["rmse_deg"] == pytest.approx(0.02477, rel=2e-3)
    assert doc["certificate"]["admissible"] is True
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_gains_file_bare_or_gainset(tmp_path, capsys):
    bare = {"k1": 240, "k2": 150, "k3": 60, "c1": 40, "c2": 80, "tau2": 0, "tau3": 0, "tau4": 0, "b": 500}
    (tmp_path / "bare.json").write_text(json.dumps(bare))
    (tmp_path / "set.json").write_text(json.dumps({"schema": "gainset/v1", "controller": "absmc", "gains": bare}))
    results = []
    for f in ("bare.json", "set.json"):
        assert main(["simulate", "--gains", str(tmp_path / f), "--json"]) == 0
        results.append(json.loads(capsys.readouterr().out)["metrics"])
    assert results[0] == results[1]


@pytest.mark.parametrize(
    ("args", "doc", "needle"),
    [
        (["--scenario", "{f}"], {"bogus": 1}, "bogus: unknown field"),
        (["--scenario", "{f}"], {"nominal": {"mass_kg": -350}}, "nominal.mass_kg"),
        (["--gains", "k1=240,k2=150,k3=60,c1=40,c2=80,tau2=0,tau3=0,tau4=0,b=nan"], None, "gains.b: must be finite"),
        (["--gains", "k1=240,k2=150"], None, "gains.k3: missing"),
        (["--scenario", "nowhere"], None, "nowhere"),
        (["--scenario", "{f}"], {"friction": {"coulomb_n": 500, "static_n": 400}}, "friction.static_n"),
        (["--scenario", "{f}"], {"control_delay_samples": 7}, "control_delay_samples"),
        (["--scenario", "{f}"], {"valve": {"deadband_fraction": 0.3}}, "valve.deadband_fraction"),
    ],
)
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, args, doc, needle):
    f = tmp_path / "scenario.json"
    if doc is not None:
        f.write_text(json.dumps(doc))
    code = main(["simulate", *[a.replace("{f}", str(f)) for a in args]])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert needle in err and len(err.splitlines()) == 1


def test_scenarios_lists_and_prints(capsys):
    assert main(["scenarios"]) == 0
    assert capsys.readouterr().out.split() == ["paper-30m", "paper-50m", "paper-ideal", "rig-30m"]
    assert main(["scenarios", "paper-50m"]) == 0
    assert json.loads(capsys.readouterr().out)["name"] == "paper-50m"
