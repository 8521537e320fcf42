"""Recorded rig runs (spec section 13): the CSV a rig logs at the controller's sample time.

Columns (header line required, any order; other columns are ignored):
`t_s, command_m3_per_s, angle_deg[, load_pressure_mpa]` -- the controller's output `u_k` before
the valve clip [m^3/s], the encoder reading [deg] and optionally the measured load pressure [MPa].
One row per sample `k = 0..N`, `t_k = k Ts` from 0. A bad file raises `InvalidInput` whose field
names the file, the row (1 = the header line, data from row 2, as a spreadsheet counts) and the
column.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.errors import InvalidInput

REQUIRED = ("t_s", "command_m3_per_s", "angle_deg")
OPTIONAL = ("load_pressure_mpa",)
MIN_ROWS = 100
# Logged times carry few digits: a row may sit this fraction of a sample away from k*Ts.
TIME_TOLERANCE = 1e-3


@dataclass(frozen=True)
class Recording:
    """One recorded run: `N+1` samples at `sample_time_s`; arrays of shape (N+1,)."""

    name: str
    sample_time_s: float
    t_s: NDArray[np.float64] = field(repr=False)
    command_m3_per_s: NDArray[np.float64] = field(repr=False)
    angle_deg: NDArray[np.float64] = field(repr=False)
    load_pressure_mpa: NDArray[np.float64] | None = field(repr=False)
    sha256: str = ""

    @property
    def n_samples(self) -> int:
        """N: the run has N+1 rows and lasts N * sample_time_s."""
        return len(self.t_s) - 1

    @property
    def duration_s(self) -> float:
        return self.n_samples * self.sample_time_s


def _where(name: str, row: int | None = None, column: str | None = None) -> str:
    parts = [name] + ([f"row {row}"] if row is not None else []) + ([f"column {column}"] if column else [])
    return ", ".join(parts)


def parse_recording(text: str, name: str, sample_time_s: float) -> Recording:
    """Validate and parse CSV text. Raises `InvalidInput` naming file, row and column."""
    reader = csv.reader(io.StringIO(text))
    try:
        header = next(reader)
    except StopIteration:
        raise InvalidInput(_where(name, 1), "empty file (a header line is required)") from None
    except csv.Error as exc:
        raise InvalidInput(_where(name, 1), f"not CSV: {exc}") from None
    cols = [h.strip() for h in header]
    for c in REQUIRED:
        if c not in cols:
            raise InvalidInput(_where(name, 1, c), f"missing column (the header must name {', '.join(REQUIRED)})")
    wanted = [c for c in (*REQUIRED, *OPTIONAL) if c in cols]
    index = {c: cols.index(c) for c in wanted}
    data: dict[str, list[float]] = {c: [] for c in wanted}
    row = 1
    try:
        for row, values in enumerate(reader, start=2):
            if not values or all(not v.strip() for v in values):
                raise InvalidInput(_where(name, row), "empty row")
            for c in wanted:
                if index[c] >= len(values):
                    raise InvalidInput(_where(name, row, c), "missing value")
                raw = values[index[c]].strip()
                try:
                    v = float(raw)
                except ValueError:
                    raise InvalidInput(_where(name, row, c), f"not a number: {raw!r}") from None
                if not math.isfinite(v):
                    raise InvalidInput(_where(name, row, c), f"not finite: {raw!r}")
                data[c].append(v)
    except csv.Error as exc:
        raise InvalidInput(_where(name, row + 1), f"not CSV: {exc}") from None
    n_rows = len(data["t_s"])
    if n_rows < MIN_ROWS:
        raise InvalidInput(_where(name, n_rows + 1), f"{n_rows} data rows; at least {MIN_ROWS} are required")
    t = np.array(data["t_s"])
    _check_time(t, name, sample_time_s)
    pressure = np.array(data["load_pressure_mpa"]) if "load_pressure_mpa" in data else None
    return Recording(
        name=name, sample_time_s=sample_time_s, t_s=t, command_m3_per_s=np.array(data["command_m3_per_s"]),
        angle_deg=np.array(data["angle_deg"]), load_pressure_mpa=pressure,
        sha256=hashlib.sha256(text.encode()).hexdigest(),
    )


def _check_time(t: NDArray[np.float64], name: str, ts: float) -> None:
    """`t_k = k ts` from 0, increasing, within `TIME_TOLERANCE` of a sample (rows counted from 2)."""
    tol = TIME_TOLERANCE * ts
    if abs(t[0]) > tol:
        raise InvalidInput(_where(name, 2, "t_s"), f"the first sample must be at t = 0, not {t[0]:g} s")
    dt = np.diff(t)
    if (bad := np.flatnonzero(dt <= 0)).size:
        k = int(bad[0]) + 1
        raise InvalidInput(_where(name, k + 2, "t_s"), f"time does not increase ({t[k - 1]:g} s then {t[k]:g} s)")
    if abs(dt[0] - ts) > tol:
        raise InvalidInput(
            _where(name, 3, "t_s"), f"sample time {dt[0]:g} s differs from the scenario's sample_time_s {ts:g} s"
        )
    off = np.abs(t - np.arange(len(t)) * ts)
    if (bad := np.flatnonzero(off > tol)).size:
        k = int(bad[0])
        raise InvalidInput(
            _where(name, k + 2, "t_s"), f"uneven time: {t[k]:g} s where sample {k} is at {k * ts:g} s"
        )


def read_recording(path: str | Path, sample_time_s: float, name: str | None = None) -> Recording:
    """Read and validate one CSV file (the error names the file as given)."""
    p = Path(path)
    label = name or str(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise InvalidInput(label, f"cannot read file: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise InvalidInput(label, "not a text (CSV) file") from None
    return parse_recording(text, label, sample_time_s)


def format_recording(
    t_s: NDArray[np.float64],
    command_m3_per_s: NDArray[np.float64],
    angle_deg: NDArray[np.float64],
    load_pressure_mpa: NDArray[np.float64] | None = None,
) -> str:
    """CSV text of one run (17 significant digits: the file round-trips every float exactly)."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    cols = [t_s, command_m3_per_s, angle_deg] + ([load_pressure_mpa] if load_pressure_mpa is not None else [])
    w.writerow(list(REQUIRED) + (list(OPTIONAL) if load_pressure_mpa is not None else []))
    for row in zip(*cols, strict=True):
        w.writerow([repr(float(v)) for v in row])
    return out.getvalue()


def record_run(scenario: Any, gains: Mapping[str, Any], controller: str = "absmc") -> str:
    """CSV text of a closed-loop simulation logged as a rig would: the controller's command, the
    encoder reading [deg] (quantised) and the measured load pressure [MPa] (with its noise)."""
    from tuner.simulate import simulate

    r = simulate(scenario, gains, controller)
    s = r.signals
    lever = r.scenario.kinematics.lever_arm_m
    angle = np.asarray(s["x1m"]) / lever * (180 / np.pi)
    return format_recording(r.t, np.asarray(s["u"]), angle, np.asarray(s["x3m"]))
