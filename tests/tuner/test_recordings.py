"""Recorded-run CSV files (spec section 13): valid files parse, bad ones name file, row, column."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from models.errors import InvalidInput
from tuner.cli import main
from tuner.recordings import MIN_ROWS, format_recording, parse_recording, read_recording

TS = 0.001


def csv_text(n: int = 200, ts: float = TS, pressure: bool = True) -> str:
    t = np.arange(n) * ts
    u = 1e-5 * np.sin(t)
    angle = 10 * t
    return format_recording(t, u, angle, 7 + t if pressure else None)


def replace_line(text: str, row: int, line: str) -> str:
    """Replace file row `row` (1 = header) by `line`."""
    lines = text.splitlines()
    lines[row - 1] = line
    return "\n".join(lines) + "\n"


def test_valid_file_round_trips_every_float() -> None:
    t = np.arange(150) * TS
    u = np.random.default_rng(0).normal(size=150) * 1e-4
    a = np.cumsum(u) * 1e3
    p = 7 + np.sin(t)
    rec = parse_recording(format_recording(t, u, a, p), "run.csv", TS)
    assert rec.n_samples == 149 and rec.duration_s == pytest.approx(0.149)
    assert np.array_equal(rec.command_m3_per_s, u) and np.array_equal(rec.angle_deg, a)
    assert rec.load_pressure_mpa is not None and np.array_equal(rec.load_pressure_mpa, p)
    assert len(rec.sha256) == 64


def test_pressure_column_is_optional_and_extra_columns_are_ignored() -> None:
    rec = parse_recording(csv_text(pressure=False), "a.csv", TS)
    assert rec.load_pressure_mpa is None
    text = "\n".join(line + ",x" for line in csv_text().splitlines())
    text = text.replace("load_pressure_mpa,x", "load_pressure_mpa,comment", 1)
    assert parse_recording(text, "b.csv", TS).load_pressure_mpa is not None


def error(text: str, ts: float = TS) -> str:
    with pytest.raises(InvalidInput) as exc:
        parse_recording(text, "run.csv", ts)
    return str(exc.value)


def test_missing_column_names_the_column() -> None:
    text = csv_text().replace("angle_deg", "angle", 1)
    assert error(text).startswith("run.csv, row 1, column angle_deg: missing column")


def test_non_numeric_and_non_finite_values_name_row_and_column() -> None:
    text = csv_text()
    assert error(replace_line(text, 57, "0.055,1e-5,abc,7.0")).startswith("run.csv, row 57, column angle_deg: not a number")
    assert error(replace_line(text, 12, "0.010,nan,0.1,7.0")).startswith("run.csv, row 12, column command_m3_per_s: not finite")
    assert error(replace_line(text, 30, "0.028,1e-5,0.2,inf")).startswith("run.csv, row 30, column load_pressure_mpa: not finite")
    assert error(replace_line(text, 40, "0.038,1e-5")).startswith("run.csv, row 40, column angle_deg: missing value")


def test_time_must_start_at_zero_increase_evenly_at_the_scenario_sample_time() -> None:
    text = csv_text()
    assert "row 2, column t_s: the first sample must be at t = 0" in error(replace_line(text, 2, "0.5,0,0,7"))
    assert "row 11, column t_s: time does not increase" in error(replace_line(text, 11, "0.008,0,0,7"))
    assert "row 21, column t_s: uneven time: 0.0195 s where sample 19 is at 0.019 s" in error(replace_line(text, 21, "0.0195,0,0,7"))
    assert "row 3, column t_s: sample time 0.002 s differs from the scenario's sample_time_s 0.001 s" in error(csv_text(ts=0.002))


def test_too_few_rows_and_empty_files() -> None:
    assert f"{MIN_ROWS - 1} data rows; at least {MIN_ROWS}" in error(csv_text(n=MIN_ROWS - 1))
    assert error("").startswith("run.csv, row 1: empty file")
    assert "row 5: empty row" in error(replace_line(csv_text(), 5, ""))


def test_read_recording_names_an_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(InvalidInput, match="cannot read file"):
        read_recording(tmp_path / "nope.csv", TS)


def test_cli_replay_exits_2_naming_file_row_and_column(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text(replace_line(csv_text(), 77, "0.075,1e-5,oops,7"))
    assert main(["replay", "--scenario", "paper-30m", "--run", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"tuner: error: {bad}, row 77, column angle_deg: not a number: 'oops'"
