"""Measurement files of the model lab: a CSV of rig signals plus an optional JSON sidecar, read and checked.

File format (issue 3, "Measurement files"):

- CSV with one header row, SI units (s, m, rad, N, N m), uniform sampling (100 Hz on the rig).
  Required columns: ``t, tau_p1, tau_p2, p_s, p_mz, alpha_m, beta_m, theta_p1, theta_p2``.
  Optional: ``f_s`` (the slider force; required in force mode), velocities, anything else: kept, not used.
  Column order is free. A run CSV written by ``umm simulate`` (``Run.to_csv``) is a valid file.
- Inputs are the values applied over ``[t_k, t_k + Ts)`` (zero-order hold, as the rig's real-time loop
  applies them); outputs are sampled at ``t_k``.
- Optional sidecar ``NAME.meta.json`` beside ``NAME.csv``: ``slider_mode`` (``"kinematic"``, the default:
  the measured p_s is imposed, as the rig's stepper does; ``"force"``: f_s is the input of eq 10),
  ``load_mass_kg``, ``p_mx``, ``p_my`` (m) and free-text ``notes``. Other keys are kept in ``meta``.

What the reader refuses (``MeasurementError``, a ValueError; the message names the file, the row and the
column). Rows are counted as *sample* ``i`` (0-based, the index into the arrays) and *file line* ``L``
(1-based, the header is line 1):

- missing required columns (or ``f_s`` in force mode), duplicate or empty column names, rows with the wrong
  number of cells, fewer than ``MIN_SAMPLES`` rows;
- non-numeric cells (and +-inf) in the required columns (and ``f_s`` in force mode); an empty cell or
  ``nan``/``NA`` is a *missing* value. Columns the lab does not use are kept as they are: numbers (missing
  values as NaN) or, when any cell is not a number, as strings;
- any missing time; time not strictly increasing; irregular sampling: a step more than 1 % away from the
  median step;
- a run of missing values longer than ``MAX_GAP`` = 5 samples in a used column. Shorter runs are bridged
  by linear interpolation between the neighbouring samples (at the start or end of the file: by the
  nearest value) and reported in ``Measurement.gaps`` as ``(first sample, length, column)``;
- angles that look like degrees (the test is on magnitudes a radian file cannot reach on this rig):
  a pendulum angle ``|theta_pk| > 2 pi`` (more than a full turn; the pendulums swing, they do not spin),
  or a platform tilt ``|alpha_m|``, ``|beta_m| > 0.3 rad`` (17 deg: the cables hold the platform within a
  few degrees; the static tilt at full slider travel is about 0.04 rad, so 1 deg written as "1.0" is caught).
  Likewise ``|p_s| > 1 m`` (the rail is +-0.295 m) is refused as "looks like millimetres".

The reader opens the file read-only and never writes beside it; ``save_measurement`` writes new files only.
The column checks themselves (and their limits, ``MAX_GAP`` etc.) are `umm_engine.lab.measurement_checks`.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from umm_engine.lab.measurement_checks import (
    MeasurementError,
    bridge_gaps,
    check_time,
    check_units,
    column_from_array,
    column_from_cells,
)

REQUIRED = ("t", "tau_p1", "tau_p2", "p_s", "p_mz", "alpha_m", "beta_m", "theta_p1", "theta_p2")
#: Measured outputs in kinematic mode (p_s is imposed, so it is an input there).
OUTPUT_CHANNELS = ("p_mz", "alpha_m", "beta_m", "theta_p1", "theta_p2")
#: Unit of every channel the lab uses (SI).
UNITS = {
    "t": "s",
    "tau_p1": "N m",
    "tau_p2": "N m",
    "f_s": "N",
    "p_s": "m",
    "p_mz": "m",
    "alpha_m": "rad",
    "beta_m": "rad",
    "theta_p1": "rad",
    "theta_p2": "rad",
}
SLIDER_MODES = ("kinematic", "force")
META_KEYS = ("slider_mode", "load_mass_kg", "p_mx", "p_my", "notes")
MIN_SAMPLES = 10


@dataclass(frozen=True, eq=False)
class Measurement:
    """One measured (or synthetic) record, checked. Arrays are read-only.

    ``columns`` holds every column of the file by name (``t`` included), gaps in used columns bridged.
    """

    t: np.ndarray  #: (N,) time, s
    columns: dict[str, np.ndarray]  #: every column by name
    slider_mode: str = "kinematic"  #: "kinematic" (p_s imposed) or "force" (f_s is the input)
    load_mass_kg: float | None = None  #: load on the slider, kg (None: not stated, the model's own)
    p_mx: float | None = None  #: in-plane platform position X, m (None: not stated)
    p_my: float | None = None  #: in-plane platform position Y, m
    notes: str = ""
    path: str | None = None  #: the CSV it came from (None for in-memory data)
    gaps: tuple[tuple[int, int, str], ...] = ()  #: bridged gaps: (first sample, length, column)
    meta: dict[str, object] = field(default_factory=dict)  #: the whole sidecar (unknown keys too)

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    def __len__(self) -> int:
        return self.n

    @property
    def Ts(self) -> float:
        """Sampling period, s (median step)."""
        return float(np.median(np.diff(self.t)))

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def output_channels(self) -> tuple[str, ...]:
        """Channels the model predicts: the five platform/pendulum signals, plus p_s in force mode."""
        return OUTPUT_CHANNELS + (("p_s",) if self.slider_mode == "force" else ())

    @property
    def input_channels(self) -> tuple[str, ...]:
        """What drives the model: the pendulum torques and p_s (kinematic) or f_s (force)."""
        return ("tau_p1", "tau_p2", "p_s" if self.slider_mode == "kinematic" else "f_s")

    @property
    def outputs(self) -> dict[str, np.ndarray]:
        return {c: self.columns[c] for c in self.output_channels}

    @property
    def inputs(self) -> dict[str, np.ndarray]:
        return {c: self.columns[c] for c in self.input_channels}

    def signal(self, name: str) -> np.ndarray:
        """One column by name."""
        if name not in self.columns:
            raise KeyError(f"signal {name!r}: allowed {list(self.columns)}")
        return self.columns[name]

    @property
    def name(self) -> str:
        return Path(self.path).name if self.path else "<arrays>"

    def slice(self, start: int, stop: int) -> Measurement:
        """Samples [start, stop) as a new Measurement (checked again; gaps inside the slice kept)."""
        idx = range(self.n)[start:stop]
        if len(idx) < MIN_SAMPLES:
            raise MeasurementError(
                f"{self.name}: slice [{start}, {stop}) has {len(idx)} samples, at least {MIN_SAMPLES} needed"
            )
        a, b = idx.start, idx.stop
        gaps = tuple((g0 - a, min(g0 + n, b) - max(g0, a), c) for g0, n, c in self.gaps if g0 < b and g0 + n > a)
        cols = {k: v[a:b].copy() for k, v in self.columns.items()}
        return _finish(
            self.t[a:b].copy(),
            cols,
            self.slider_mode,
            self.load_mass_kg,
            self.p_mx,
            self.p_my,
            self.notes,
            self.path,
            gaps,
            dict(self.meta),
        )

    def to_csv(self) -> str:
        """CSV text of every column (numbers with 10 significant digits)."""
        names = list(self.columns)
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(names)
        cols = [self.columns[n] for n in names]
        for i in range(self.n):
            w.writerow([_fmt(c[i]) for c in cols])
        return buf.getvalue()

    def sidecar(self) -> dict[str, object]:
        """The sidecar JSON object for this record."""
        out: dict[str, object] = {k: v for k, v in self.meta.items() if k not in META_KEYS}
        out["slider_mode"] = self.slider_mode
        for key, value in (("load_mass_kg", self.load_mass_kg), ("p_mx", self.p_mx), ("p_my", self.p_my)):
            if value is not None:
                out[key] = value
        if self.notes:
            out["notes"] = self.notes
        return out


def _fmt(v: object) -> str:
    if isinstance(v, (float, np.floating)):
        return "" if math.isnan(v) else f"{float(v):.10g}"
    return str(v)


def sidecar_path(path: str | Path) -> Path:
    """NAME.meta.json beside NAME.csv."""
    path = Path(path)
    stem = path.name[: -len(path.suffix)] if path.suffix else path.name
    return path.with_name(stem + ".meta.json")


def load_measurement(path: str | Path, slider_mode: str | None = None) -> Measurement:
    """Read and check a measurement CSV and its optional sidecar. `slider_mode` overrides the sidecar's."""
    path = Path(path)
    name = str(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise MeasurementError(f"{name}: cannot read ({exc.strerror or exc})") from exc
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise MeasurementError(f"{name}: not a UTF-8 text file (byte {exc.start})") from exc
    meta = _read_sidecar(path)
    mode, load, p_mx, p_my, notes = _meta_fields(meta, sidecar_path(path).name)
    if slider_mode is not None:
        mode = _check_mode(slider_mode, "slider_mode argument")
    header, cells, lines = _parse_csv(text, name)
    return _from_cells(name, header, cells, lines, mode, (load, p_mx, p_my, notes, meta), str(path))


def measurement_from_arrays(
    t: np.ndarray,
    columns: Mapping[str, np.ndarray],
    slider_mode: str = "kinematic",
    load_mass_kg: float | None = None,
    p_mx: float | None = None,
    p_my: float | None = None,
    notes: str = "",
    meta: Mapping[str, object] | None = None,
    name: str = "<arrays>",
) -> Measurement:
    """A checked Measurement from arrays (copied; NaN = missing). `columns` may include `t` (must match)."""
    t = np.array(t, dtype=float).ravel()
    cols: dict[str, np.ndarray] = {}
    for key, value in columns.items():
        arr = np.array(value)
        if arr.ndim != 1 or arr.shape[0] != t.shape[0]:
            raise MeasurementError(f"{name}: column {key!r} has shape {arr.shape}, expected ({t.shape[0]},)")
        cols[str(key)] = arr
    if "t" in cols:
        if not np.array_equal(np.asarray(cols["t"], dtype=float), t, equal_nan=True):
            raise MeasurementError(f"{name}: column 't' differs from the time vector given")
        del cols["t"]
    mode = _check_mode(slider_mode, "slider_mode")
    load, px, py, nt = _meta_fields(
        {"load_mass_kg": load_mass_kg, "p_mx": p_mx, "p_my": p_my, "notes": notes}, "arguments"
    )[1:]
    return _from_arrays(name, {"t": t, **cols}, mode, (load, px, py, nt, dict(meta or {})))


def save_measurement(meas: Measurement, path: str | Path, overwrite: bool = False) -> tuple[Path, Path]:
    """Write `meas` as NAME.csv + NAME.meta.json (refuses to overwrite unless asked). Returns both paths."""
    path = Path(path)
    side = sidecar_path(path)
    for p in (path, side):
        if p.exists() and not overwrite:
            raise FileExistsError(f"{p}: exists (pass overwrite=True to replace it)")
    path.write_text(meas.to_csv())
    side.write_text(json.dumps(meas.sidecar(), indent=1) + "\n")
    return path, side


# --- internals -------------------------------------------------------------------------------------------


def _check_mode(mode: object, where: str) -> str:
    if mode not in SLIDER_MODES:
        raise MeasurementError(f"{where}: slider_mode = {mode!r}; allowed {list(SLIDER_MODES)}")
    return str(mode)


def _read_sidecar(path: Path) -> dict[str, object]:
    side = sidecar_path(path)
    if not side.exists():
        return {}
    try:
        meta = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MeasurementError(f"{side}: not readable JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise MeasurementError(f"{side}: must hold a JSON object, found {type(meta).__name__}")
    return meta


def _meta_fields(meta: Mapping[str, object], where: str) -> tuple[str, float | None, float | None, float | None, str]:
    mode = _check_mode(meta.get("slider_mode", "kinematic"), where)
    values: list[float | None] = []
    for key in ("load_mass_kg", "p_mx", "p_my"):
        v = meta.get(key)
        if v is not None:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise MeasurementError(f"{where}: {key} = {v!r}: must be a finite number")
            if key == "load_mass_kg" and v < 0:
                raise MeasurementError(f"{where}: load_mass_kg = {v!r}: must be >= 0")
            v = float(v)
        values.append(v)
    notes = meta.get("notes", "")
    if notes is None:
        notes = ""
    if not isinstance(notes, str):
        raise MeasurementError(f"{where}: notes = {notes!r}: must be text")
    return mode, values[0], values[1], values[2], notes


def _parse_csv(text: str, name: str) -> tuple[list[str], list[list[str]], list[int]]:
    reader = csv.reader(io.StringIO(text))
    rows: list[list[str]] = []
    lines: list[int] = []
    header: list[str] | None = None
    try:
        for row in reader:
            if header is None:
                header = [c.strip() for c in row]
                continue
            if not row or all(not c.strip() for c in row):
                continue  # blank line (e.g. at the end)
            rows.append(row)
            lines.append(reader.line_num)
    except csv.Error as exc:
        raise MeasurementError(f"{name}: file line {reader.line_num}: not valid CSV ({exc})") from exc
    if not header or all(not c for c in header):
        raise MeasurementError(f"{name}: empty file (a header row naming the columns is required)")
    for j, c in enumerate(header):
        if not c:
            raise MeasurementError(f"{name}: file line 1, column {j + 1}: empty column name")
    seen: set[str] = set()
    for c in header:
        if c in seen:
            raise MeasurementError(f"{name}: file line 1: column {c!r} appears twice")
        seen.add(c)
    for i, row in enumerate(rows):
        if len(row) != len(header):
            raise MeasurementError(
                f"{name}: sample {i} (file line {lines[i]}): {len(row)} cells, the header has {len(header)} columns"
            )
    return header, rows, lines


def _used_columns(mode: str) -> tuple[str, ...]:
    return REQUIRED + (("f_s",) if mode == "force" else ())


def _used_header(name: str, header: list[str], mode: str, n: int) -> tuple[str, ...]:
    """The columns the lab uses in `mode`, after checking the header has them and there are enough rows."""
    used = _used_columns(mode)
    missing = [c for c in used if c not in header]
    if missing:
        extra = " (force mode needs the slider force f_s)" if missing == ["f_s"] else ""
        raise MeasurementError(f"{name}: missing column(s) {missing}{extra}; required {list(used)}, found {header}")
    if n < MIN_SAMPLES:
        raise MeasurementError(f"{name}: {n} data rows; at least {MIN_SAMPLES} samples needed")
    return used


def _from_cells(
    name: str, header: list[str], rows: list[list[str]], lines: list[int], mode: str, fields: tuple, path: str
) -> Measurement:
    """A checked Measurement from a CSV file's cells (`lines`: file line of each row, for the messages)."""
    used = _used_header(name, header, mode, len(rows))
    cols = {c: column_from_cells(name, c, [row[j] for row in rows], lines, c in used) for j, c in enumerate(header)}
    return _checked(name, cols, used, lines, mode, fields, path)


def _from_arrays(name: str, data: dict[str, np.ndarray], mode: str, fields: tuple) -> Measurement:
    """A checked Measurement from in-memory columns (`data`: "t" first, then the columns)."""
    header = list(data)
    used = _used_header(name, header, mode, len(data["t"]))
    cols = {c: column_from_array(name, c, data[c], c in used) for c in header}
    return _checked(name, cols, used, None, mode, fields, None)


def _checked(
    name: str,
    cols: dict[str, np.ndarray],
    used: tuple[str, ...],
    lines: list[int] | None,
    mode: str,
    fields: tuple,
    path: str | None,
) -> Measurement:
    """Check time, gaps and units of parsed columns and assemble. `fields`: (load, p_mx, p_my, notes, meta)."""
    t = cols["t"]
    check_time(name, t, lines)
    gaps: list[tuple[int, int, str]] = []
    for c in used[1:]:
        cols[c], found = bridge_gaps(name, c, cols[c], lines)
        gaps.extend(found)
    check_units(name, cols, lines)
    gaps.sort()
    load, p_mx, p_my, notes, meta = fields
    return _finish(t, cols, mode, load, p_mx, p_my, notes, path, tuple(gaps), meta)


def _finish(t, cols, mode, load, p_mx, p_my, notes, path, gaps, meta) -> Measurement:
    for arr in cols.values():
        arr.setflags(write=False)
    t = cols["t"] if "t" in cols else t
    t.setflags(write=False)
    return Measurement(
        t=t,
        columns=cols,
        slider_mode=mode,
        load_mass_kg=load,
        p_mx=p_mx,
        p_my=p_my,
        notes=notes,
        path=path,
        gaps=gaps,
        meta=meta,
    )
