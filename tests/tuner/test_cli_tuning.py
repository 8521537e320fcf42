"""`tuner tune`, `tuner batch` (resumable), `tuner compare`, run as subprocesses."""

import json
import subprocess
import sys
from pathlib import Path

import yaml

from tuner.cli import main


def tuner(*args, **kw):
    return subprocess.run([sys.executable, "-m", "tuner.cli", *args], capture_output=True, text=True, timeout=600, **kw)


def write_spec(path: Path, **kw) -> Path:
    doc = {"scenarios": ["paper-ideal"], "budget": {"max_simulations": 120, "max_wall_s": 120}} | kw
    path.write_text(yaml.safe_dump(doc))
    return path


def test_tune_writes_a_gainset_that_simulate_confirms(tmp_path):
    spec = write_spec(tmp_path / "job.yaml")
    out = tmp_path / "out.json"
    r = tuner("tune", str(spec), "-o", str(out), "--plot", str(tmp_path / "p.png"))
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    assert (tmp_path / "p.png").stat().st_size > 1000
    check = tuner("simulate", "--scenario", "paper-ideal", "--gains", str(out), "--json")
    m = json.loads(check.stdout)["metrics"]
    assert m["rmse_deg"] == doc["metrics"]["paper-ideal"]["rmse_deg"]


def test_bad_spec_exit_2_naming_the_field(tmp_path, capsys):
    spec = write_spec(tmp_path / "bad.yaml", budget={"max_simulations": -5})
    assert main(["tune", str(spec), "-o", str(tmp_path / "o.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert "budget.max_simulations" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o.json").exists()


def test_batch_resumes_and_reports_failures(tmp_path):
    specs = tmp_path / "specs"
    specs.mkdir()
    for i in range(2):
        write_spec(specs / f"job{i}.yaml", seed=i)
    write_spec(specs / "broken.yaml", controller="lqr")
    out = tmp_path / "out"
    first = tuner("batch", str(specs), "-o", str(out), "--jobs", "2")
    assert first.returncode != 0  # the broken spec fails ...
    assert (out / "job0.json").exists() and (out / "job1.json").exists()  # ... the others finish
    assert "broken" in first.stdout and "failed" in first.stdout
    stamp = (out / "job0.json").stat().st_mtime_ns
    (out / "job1.json").unlink()  # as if the run had been interrupted before job1 finished
    second = tuner("batch", str(specs), "-o", str(out))
    status = {line.split()[0]: line.split()[1] for line in second.stdout.splitlines()[1:]}
    assert status["job0"] == "skipped" and status["job1"] == "ok" and status["broken"] == "failed"
    assert (out / "job0.json").stat().st_mtime_ns == stamp  # not redone
    assert (out / "job1.json").exists()
