"""Readers and writers of motion data for the musculoskeletal stage (SI units out).

Formats read natively (DESIGN.md, "OpenSim formats are read natively"):

- TRC marker files (OpenSim / Vicon / Cortex exports): :func:`read_trc`.
- C3D marker and analog data, through ezc3d: :func:`read_c3d`, :func:`read_c3d_analogs`.
- OpenSim storage files (.mot / .sto, header versions 1, 2 and 3, i.e. the old ``Storage``
  header and the OpenSim 4 ``STOFileAdapter`` header): :func:`read_storage`; and written by
  :func:`write_storage` (classic version-1 header, readable by OpenSim 3 and 4).
- OpenSim ExternalLoads XML (document versions 30000 and 40000): :func:`read_external_loads`,
  with :func:`ground_reactions` to pull each force's columns out of the data file.

Conventions
-----------
- Marker positions come out in metres, shape ``(n_frames, n_markers, 3)``, NaN where the
  marker is missing. A sample is missing when any of its three cells is blank or when all three
  are exactly 0 (Vicon and many exporters write ``0 0 0`` for a gap). A marker with no valid
  sample at all is listed in ``MarkerTrajectories.all_zero_markers`` and a warning names it.
- Storage values are returned as read; the reader records ``inDegrees`` but cannot know which
  columns are angles, so degrees are converted only by :meth:`Storage.to_radians` with the
  caller's list of rotational columns.
- Every bad-input error is a :class:`kneeflow.errors.InputError` naming the file, the field
  and what was expected.
"""

from __future__ import annotations

import math
import os
import re
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from kneeflow.errors import InputError

__all__ = [
    "MarkerTrajectories", "Storage", "ExternalForce",
    "read_trc", "read_c3d", "read_c3d_analogs",
    "read_storage", "write_storage",
    "read_external_loads", "ground_reactions", "check_time_coverage",
    "LENGTH_UNITS_TO_M",
]

#: Length unit names accepted in TRC ``Units`` and C3D ``POINT:UNITS`` (lower case) -> metres.
LENGTH_UNITS_TO_M = {
    "mm": 1e-3, "millimeter": 1e-3, "millimeters": 1e-3, "millimetre": 1e-3, "millimetres": 1e-3,
    "cm": 1e-2, "centimeter": 1e-2, "centimeters": 1e-2, "centimetre": 1e-2, "centimetres": 1e-2,
    "m": 1.0, "meter": 1.0, "meters": 1.0, "metre": 1.0, "metres": 1.0,
}

_AXES = ("x", "y", "z")


def _short_list(items: Sequence, limit: int = 12) -> str:
    items = [str(i) for i in items]
    if len(items) <= limit:
        return ", ".join(items)
    return ", ".join(items[:limit]) + f", ... ({len(items)} in all)"


def _require_file(path: Path, what: str) -> None:
    if not path.is_file():
        raise InputError(path, "file", f"an existing {what} file", "no such file")


def _read_lines(path: Path) -> list[str]:
    try:
        with open(path, "r", encoding="utf-8", errors="replace", newline=None) as handle:
            return handle.read().splitlines()
    except OSError as exc:
        raise InputError(path, "file", "a readable file", str(exc)) from None


# ---------------------------------------------------------------------------------------------
# Markers
# ---------------------------------------------------------------------------------------------

@dataclass
class MarkerTrajectories:
    """Marker trajectories in SI units.

    Attributes
    ----------
    time_s : (n,) float, seconds (as written in the file; C3D: ``(first_frame + i) / rate``).
    names : marker names, in file order.
    positions_m : (n, m, 3) float, metres, NaN where missing.
    rate_hz : sampling rate from the file header.
    source : path of the file read (``None`` for data built in memory).
    units_in_file : length unit of the file (``"mm"``, ``"m"``, ...).
    all_zero_markers : markers with no valid sample (every frame 0 or blank), set to NaN.
    header : the raw header fields (``DataRate``, ``NumFrames``, ...), strings as read.
    """

    time_s: np.ndarray
    names: list[str]
    positions_m: np.ndarray
    rate_hz: float
    source: str | None = None
    units_in_file: str = "m"
    all_zero_markers: list[str] = field(default_factory=list)
    header: dict = field(default_factory=dict)

    def __post_init__(self):
        self.time_s = np.asarray(self.time_s, dtype=float)
        self.positions_m = np.asarray(self.positions_m, dtype=float)
        self.names = [str(n) for n in self.names]
        n, m = len(self.time_s), len(self.names)
        if self.positions_m.shape != (n, m, 3):
            raise ValueError(f"positions_m has shape {self.positions_m.shape}, expected ({n}, {m}, 3)")

    @property
    def n_frames(self) -> int:
        return int(len(self.time_s))

    def index(self, name: str) -> int:
        """Column index of a marker; InputError naming the file when it is absent."""
        try:
            return self.names.index(name)
        except ValueError:
            raise InputError(self.source, f"marker {name!r}",
                             f"one of the {len(self.names)} markers in the file "
                             f"({_short_list(self.names, 8)})", "not present") from None

    def marker(self, name: str) -> np.ndarray:
        """(n, 3) positions of one marker in metres (NaN where missing)."""
        return self.positions_m[:, self.index(name), :]

    def valid(self) -> np.ndarray:
        """(n, m) bool: True where the marker sample is present."""
        return np.isfinite(self.positions_m).all(axis=2)

    def with_positions(self, positions_m: np.ndarray) -> "MarkerTrajectories":
        """A copy carrying new positions (same time base, names and metadata)."""
        return replace(self, positions_m=np.asarray(positions_m, dtype=float),
                       all_zero_markers=list(self.all_zero_markers), header=dict(self.header))

    def select(self, names: Iterable[str]) -> "MarkerTrajectories":
        """A copy holding only the named markers, in the order given."""
        names = list(names)
        idx = [self.index(n) for n in names]
        return replace(self, names=names, positions_m=self.positions_m[:, idx, :].copy(),
                       all_zero_markers=[n for n in self.all_zero_markers if n in names],
                       header=dict(self.header))


def _missing_to_nan(positions: np.ndarray) -> np.ndarray:
    """Blank cells and 0,0,0 samples -> NaN (in place); returns the (n, m) missing mask."""
    missing = ~np.isfinite(positions).all(axis=2) | (positions == 0.0).all(axis=2)
    positions[missing] = np.nan
    return missing


#: marker coordinates (m) beyond this are no capture volume (an overground walkway is ~10-20 m)
MAX_MARKER_COORDINATE_M = 100.0
#: a body's markers spread over more than this (m) in every frame (head to toe ~1.7 m; one
#: limb segment's cluster ~0.1 m)
MIN_MARKER_SPREAD_M = 0.02


def _check_marker_units(path, field: str, units: str, positions_m: np.ndarray) -> None:
    """Marker positions (frames, markers, 3; m after the file's ``units``) that no human trial
    in those units gives: an InputError naming the unit field and the likely unit."""
    finite = positions_m[np.isfinite(positions_m).all(axis=2)]
    if len(finite) == 0:
        return
    largest = float(np.max(np.abs(finite)))
    if largest > MAX_MARKER_COORDINATE_M:
        raise InputError(path, field, f"the unit of the coordinates (a lab's capture volume, |coordinate| <= "
                         f"{MAX_MARKER_COORDINATE_M:g} m)", f"{units!r}, giving coordinates up to {largest:.4g} m: "
                         "are they in millimetres?")
    centred = positions_m - np.nanmean(positions_m, axis=1, keepdims=True)
    with np.errstate(invalid="ignore"):
        spread = np.nanmax(np.linalg.norm(centred, axis=2), axis=1)
    if positions_m.shape[1] >= 4 and np.isfinite(spread).any() and float(np.nanmax(spread)) < MIN_MARKER_SPREAD_M:
        raise InputError(path, field, f"the unit of the coordinates (the markers spread over more than "
                         f"{MIN_MARKER_SPREAD_M * 1e3:g} mm)", f"{units!r}, giving a spread of at most "
                         f"{float(np.nanmax(spread)) * 1e3:.3g} mm: are they in metres?")


def _flag_all_missing(path, names: list[str], positions: np.ndarray) -> list[str]:
    if positions.shape[0] == 0:
        return []
    dead = ~np.isfinite(positions).all(axis=2).any(axis=0)
    dead_names = [n for n, d in zip(names, dead) if d]
    if dead_names:
        warnings.warn(f"{path}: {len(dead_names)} marker(s) have no valid sample (every frame 0 "
                      f"or blank) and are treated as missing (NaN): {', '.join(dead_names)}",
                      stacklevel=3)
    return dead_names


def _split_header_line(line: str) -> list[str]:
    cells = line.split("\t") if "\t" in line else line.split()
    return [c.strip() for c in cells]


_NAN_SPELLINGS = re.compile(r"^[+-]?(nan(\(\w*\))?|1\.#(qnan|snan|ind)0*|nan\w*)$", re.I)


def _trc_cell(cell: str) -> float:
    """A TRC cell as a float: blank and NaN spellings of any C runtime -> NaN."""
    text = cell.strip()
    if not text:
        return float("nan")
    try:
        return float(text)
    except ValueError:
        if _NAN_SPELLINGS.match(text):
            return float("nan")
        raise


def _regularized_time(path, frames: np.ndarray, time_s: np.ndarray, rate_hz: float,
                      header: dict) -> np.ndarray:
    """``t0 + (frame - frame0) / rate`` when the Time column agrees with it to half a frame."""
    steps = np.diff(frames)
    if frames.size and np.all(np.isfinite(frames)) and np.all(steps >= 1) and \
            np.all(steps == np.round(steps)):
        k = frames - frames[0]
    else:
        k = np.arange(len(time_s), dtype=float)
    uniform = time_s[0] + k / rate_hz
    shift = float(np.abs(uniform - time_s).max()) if time_s.size else 0.0
    if shift <= 0.5 / rate_hz:
        header["time_regularized_max_shift_s"] = shift
        return uniform
    warnings.warn(f"{path}: the Time column departs from DataRate={rate_hz:g} Hz by up to "
                  f"{shift:.4g} s (more than half a frame); the file's times are kept", stacklevel=3)
    return time_s


def read_trc(path: str | os.PathLike, uniform_time: bool = True) -> MarkerTrajectories:
    """Read a TRC marker file into metres (NaN for missing samples).

    Header: line 1 ``PathFileType ...``; line 2 the field names (``DataRate CameraRate
    NumFrames NumMarkers Units OrigDataRate ...``), line 3 their values; line 4 ``Frame# Time``
    and one name per marker (every third cell); line 5 ``X1 Y1 Z1 ...``; then (after optional
    blank lines) one row per frame. Tab-separated, trailing tabs tolerated; missing trailing
    cells, blank cells and NaN cells (any spelling: ``nan``, ``-nan(ind)``, ``1.#QNAN``) are
    missing samples; so are samples written ``0 0 0``.
    Units ``mm``, ``cm`` or ``m`` (the ``Units`` field). The sampling rate is ``DataRate``
    (``CameraRate`` if ``DataRate`` is absent). The ``Time`` column must increase strictly.

    With ``uniform_time`` (default) the times returned are ``t0 + (Frame# - Frame#_0) / rate``
    (``t0`` the first time in the file) whenever the Time column agrees with that to within half
    a frame everywhere: some exporters round the Time column (the DM treadmill TRCs write it to
    1 ms, so the steps alternate 8 and 9 ms at 120 Hz), which would corrupt derivatives; the
    largest correction is kept in ``header["time_regularized_max_shift_s"]``. A Time column
    that disagrees by more (dropped frames without Frame# jumps, a wrong DataRate) is kept as
    written, with a warning.
    """
    path = Path(path)
    _require_file(path, "TRC")
    lines = _read_lines(path)
    if len(lines) < 5:
        raise InputError(path, "header", "a TRC header of 5 lines (PathFileType, field names, "
                         "values, marker names, X/Y/Z labels)", f"{len(lines)} line(s)")
    if not lines[0].strip().lower().startswith("pathfiletype"):
        raise InputError(path, "line 1", "'PathFileType ...' (the first line of a TRC file)",
                         repr(lines[0][:60]))
    keys = _split_header_line(lines[1])
    values = _split_header_line(lines[2])
    header = {k: v for k, v in zip(keys, values) if k}
    lower = {k.lower(): v for k, v in header.items()}

    rate_text = lower.get("datarate") or lower.get("camerarate")
    if rate_text is None:
        raise InputError(path, "DataRate", "a DataRate (or CameraRate) field in header line 2",
                         f"fields {_short_list(keys)}")
    try:
        rate_hz = float(rate_text)
    except ValueError:
        raise InputError(path, "DataRate", "a positive number (Hz)", repr(rate_text)) from None
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(path, "DataRate", "a positive number (Hz)", repr(rate_text))

    units = lower.get("units")
    if units is None:
        raise InputError(path, "Units", "a Units field in header line 2 (mm, cm or m)",
                         f"fields {_short_list(keys)}")
    scale = LENGTH_UNITS_TO_M.get(units.strip().lower())
    if scale is None:
        raise InputError(path, "Units", "mm, cm or m", repr(units))

    name_cells = [c.strip() for c in lines[3].split("\t")]
    if len(name_cells) < 2 or not name_cells[0].lower().startswith("frame"):
        raise InputError(path, "line 4", "'Frame#<TAB>Time<TAB>marker names...'", repr(lines[3][:60]))
    names = [c for c in name_cells[2:] if c]
    if not names:
        raise InputError(path, "line 4", "at least one marker name after Frame# and Time", "none")
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise InputError(path, "marker names", "unique marker names", f"duplicates {_short_list(duplicates)}")
    n_markers_header = lower.get("nummarkers")
    if n_markers_header is not None:
        try:
            declared = int(float(n_markers_header))
        except ValueError:
            declared = None
        if declared is not None and declared != len(names):
            warnings.warn(f"{path}: NumMarkers={declared} but the marker-name row holds "
                          f"{len(names)} names; using the names row", stacklevel=2)

    m = len(names)
    width = 2 + 3 * m
    frames: list[float] = []
    times: list[float] = []
    rows: list[list[float]] = []
    nan = float("nan")
    for line_no, line in enumerate(lines[5:], start=6):
        if not line.strip():
            continue
        cells = line.split("\t") if "\t" in line else line.split()
        if len(cells) > width and any(c.strip() for c in cells[width:]):
            raise InputError(path, f"line {line_no}", f"at most {width} values (Frame#, Time and "
                             f"X/Y/Z of {m} markers)", f"{sum(1 for c in cells if c.strip())} values")
        cells = cells[:width]
        last_row_cells, last_line_no = len(cells), line_no
        time_cell = cells[1].strip() if len(cells) > 1 else ""
        if not time_cell:
            raise InputError(path, f"line {line_no} Time", "a time in seconds", "blank")
        try:
            frame = float(cells[0]) if cells[0].strip() else nan
            t = float(time_cell)
            try:
                row = [float(c) if c.strip() else nan for c in cells[2:]]
            except ValueError:  # slow path: Windows NaN spellings such as -nan(ind), 1.#QNAN
                row = [_trc_cell(c) for c in cells[2:]]
        except ValueError:
            for col, cell in enumerate(cells):
                try:
                    if cell.strip():
                        _trc_cell(cell) if col >= 2 else float(cell)
                except ValueError:
                    what = ("Frame#" if col == 0 else "Time" if col == 1 else
                            f"marker {names[(col - 2) // 3]} {'XYZ'[(col - 2) % 3]}")
                    raise InputError(path, f"line {line_no} {what}", "a number or a blank cell",
                                     repr(cell)) from None
            raise
        frames.append(frame)
        times.append(t)
        if len(row) < 3 * m:
            row.extend([nan] * (3 * m - len(row)))
        rows.append(row)
    if not rows:
        raise InputError(path, "data", "at least one data row after the header", "none")

    time_s = np.asarray(times, dtype=float)
    if not np.all(np.isfinite(time_s)):
        bad = int(np.flatnonzero(~np.isfinite(time_s))[0])
        raise InputError(path, "Time", "finite times", f"{time_s[bad]} in data row {bad + 1}")
    step = np.diff(time_s)
    if np.any(step <= 0):
        bad = int(np.flatnonzero(step <= 0)[0])
        raise InputError(path, "Time", "strictly increasing times",
                         f"{time_s[bad]} then {time_s[bad + 1]} at data rows {bad + 1}-{bad + 2}")
    num_frames = lower.get("numframes")
    if num_frames is not None:
        try:
            declared = int(float(num_frames))
        except ValueError:
            declared = None
        if declared is not None and declared > len(rows) and last_row_cells < width:
            raise InputError(path, "data", f"NumFrames={declared} complete rows (the file ends inside "
                             f"line {last_line_no}: truncated?)", f"{len(rows)} rows, the last one cut short")
        if declared is not None and declared != len(rows):
            warnings.warn(f"{path}: NumFrames={declared} but {len(rows)} data rows were read",
                          stacklevel=2)

    if uniform_time:
        time_s = _regularized_time(path, np.asarray(frames, dtype=float), time_s, rate_hz, header)

    positions = np.asarray(rows, dtype=float).reshape(len(rows), m, 3)
    _missing_to_nan(positions)
    positions *= scale
    _check_marker_units(path, "Units", units.strip(), positions)
    dead = _flag_all_missing(path, names, positions)
    return MarkerTrajectories(time_s=time_s, names=names, positions_m=positions, rate_hz=rate_hz,
                              source=str(path), units_in_file=units.strip(), all_zero_markers=dead,
                              header=header)


def _c3d_param(c3d, group: str, name: str, default=None):
    try:
        return c3d["parameters"][group][name]["value"]
    except (KeyError, TypeError):
        return default


def _open_c3d(path: Path):
    _require_file(path, "C3D")
    try:
        import ezc3d
    except ImportError as exc:  # pragma: no cover - ezc3d is a declared dependency of the stage
        raise InputError(path, "file", "ezc3d installed to read C3D files", str(exc)) from None
    try:
        return ezc3d.c3d(str(path))
    except Exception as exc:  # ezc3d raises plain RuntimeError/IOError on bad files
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(path, "file", "a readable C3D file", message) from None


def _as_str_list(value) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    return [str(v).strip() for v in list(value)]


def read_c3d(path: str | os.PathLike) -> MarkerTrajectories:
    """Read the POINT (marker) data of a C3D file into metres, via ezc3d.

    Units from ``POINT:UNITS`` (mm, cm or m); rate from ``POINT:RATE``; time
    ``(first_frame + i) / rate`` with ezc3d's 0-based first frame (so a file whose first frame
    is 1 starts at 0 s, as in a TRC exported from it). Samples with a negative residual (the C3D
    convention for "invalid") and samples at exactly 0,0,0 are missing (NaN). Points listed
    in ``POINT:ANGLES``, ``FORCES``, ``MOMENTS``, ``POWERS`` or ``SCALARS`` (model outputs some
    systems store as points) are not markers and are left out.
    """
    path = Path(path)
    c3d = _open_c3d(path)
    labels = _as_str_list(_c3d_param(c3d, "POINT", "LABELS", []))
    labels2 = _as_str_list(_c3d_param(c3d, "POINT", "LABELS2", []))
    points = np.asarray(c3d["data"]["points"], dtype=float)  # (4, m, n)
    m_all = points.shape[1] if points.ndim == 3 else 0
    if len(labels) < m_all and labels2:
        labels = labels + labels2
    if len(labels) < m_all:
        raise InputError(path, "POINT:LABELS", f"{m_all} labels (one per point)", f"{len(labels)}")
    labels = labels[:m_all]
    units_value = _as_str_list(_c3d_param(c3d, "POINT", "UNITS", []))
    units = units_value[0] if units_value else ""
    scale = LENGTH_UNITS_TO_M.get(units.strip().lower())
    if scale is None:
        raise InputError(path, "POINT:UNITS", "mm, cm or m", repr(units))
    rate_value = _c3d_param(c3d, "POINT", "RATE", None)
    try:
        rate_hz = float(np.ravel(rate_value)[0])
    except (TypeError, ValueError, IndexError):
        rate_hz = float("nan")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(path, "POINT:RATE", "a positive sampling rate (Hz)", repr(rate_value))

    non_markers: set[str] = set()
    for key in ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS"):
        non_markers.update(_as_str_list(_c3d_param(c3d, "POINT", key, [])))
    keep = [i for i, name in enumerate(labels) if name not in non_markers]
    names = [labels[i] for i in keep]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise InputError(path, "POINT:LABELS", "unique marker labels", f"duplicates {_short_list(duplicates)}")

    n = points.shape[2] if points.ndim == 3 else 0
    xyz = np.transpose(points[:3, keep, :], (2, 1, 0)).copy() if keep else np.zeros((n, 0, 3))
    try:
        residuals = np.asarray(c3d["data"]["meta_points"]["residuals"], dtype=float)[0][keep, :].T
        xyz[residuals < 0] = np.nan
    except (KeyError, IndexError, TypeError, ValueError):
        pass
    _missing_to_nan(xyz)
    xyz *= scale
    _check_marker_units(path, "POINT:UNITS", units.strip(), xyz)
    first = int(c3d["header"]["points"].get("first_frame", 0))
    time_s = (first + np.arange(n)) / rate_hz
    dead = _flag_all_missing(path, names, xyz)
    header = {"POINT:UNITS": units, "POINT:RATE": rate_hz, "first_frame": first}
    return MarkerTrajectories(time_s=time_s, names=names, positions_m=xyz, rate_hz=rate_hz,
                              source=str(path), units_in_file=units.strip(), all_zero_markers=dead,
                              header=header)


# ---------------------------------------------------------------------------------------------
# Storage (.mot / .sto)
# ---------------------------------------------------------------------------------------------

@dataclass
class Storage:
    """An OpenSim storage table (.mot/.sto) as read: values unconverted.

    Attributes
    ----------
    time_s : (n,) the first (independent) column, usually ``time`` in seconds.
    columns : names of the data columns (the time column excluded).
    values : (n, k) float.
    in_degrees : the header's ``inDegrees`` (False when absent): the unit of the rotational
        columns, which only the caller can name (see :meth:`to_radians`).
    name : the name line of the header (file stem when absent).
    source : path read.
    header : the header ``key=value`` fields (strings), plus ``time_column``.
    """

    time_s: np.ndarray
    columns: list[str]
    values: np.ndarray
    in_degrees: bool = False
    name: str = ""
    source: str | None = None
    header: dict = field(default_factory=dict)

    def __post_init__(self):
        self.time_s = np.asarray(self.time_s, dtype=float)
        self.values = np.asarray(self.values, dtype=float)
        self.columns = [str(c) for c in self.columns]
        if self.values.ndim != 2 or self.values.shape != (len(self.time_s), len(self.columns)):
            raise ValueError(f"values has shape {self.values.shape}, expected "
                             f"({len(self.time_s)}, {len(self.columns)})")

    @property
    def n_rows(self) -> int:
        return int(len(self.time_s))

    @property
    def rate_hz(self) -> float:
        """1 / median time step (NaN with fewer than two rows)."""
        if len(self.time_s) < 2:
            return float("nan")
        return float(1.0 / np.median(np.diff(self.time_s)))

    def index(self, column: str) -> int:
        try:
            return self.columns.index(column)
        except ValueError:
            raise InputError(self.source, f"column {column!r}",
                             f"a column of the storage file ({_short_list(self.columns, 8)})",
                             "not present") from None

    def column(self, column: str) -> np.ndarray:
        """(n,) values of one column."""
        return self.values[:, self.index(column)]

    def __contains__(self, column: str) -> bool:
        return column in self.columns

    def to_radians(self, rotational_columns: Iterable[str]) -> "Storage":
        """A copy with the named rotational columns in radians and ``in_degrees=False``.

        If the file is not in degrees the values are returned unchanged (copied); unknown
        column names are an InputError. Columns not named keep their values (translations,
        forces...).
        """
        idx = [self.index(c) for c in rotational_columns]
        values = self.values.copy()
        if self.in_degrees and idx:
            values[:, idx] = np.deg2rad(values[:, idx])
        return replace(self, values=values, in_degrees=False, columns=list(self.columns),
                       header=dict(self.header))

    def to_dataframe(self):
        """A pandas DataFrame with the time column first."""
        import pandas as pd

        frame = pd.DataFrame(self.values, columns=self.columns)
        frame.insert(0, self.header.get("time_column", "time"), self.time_s)
        return frame


_KEY_SPACE_VALUE = re.compile(r"^\s*(nRows|nColumns|version|inDegrees|DataType)\s+(\S+)\s*$", re.I)


def _parse_bool(text: str) -> bool | None:
    value = text.strip().lower()
    if value in ("yes", "true", "1", "y"):
        return True
    if value in ("no", "false", "0", "n"):
        return False
    return None


def read_storage(path: str | os.PathLike) -> Storage:
    """Read an OpenSim .mot/.sto file.

    The header runs up to a line ``endheader``. It may open with a name line (version 1/2
    ``Storage`` files) and holds ``key=value`` lines (``version``, ``nRows``, ``nColumns``,
    ``inDegrees``, ``DataType``, ``OpenSimVersion``...; ``nRows 5150`` written with a space is
    accepted too); other lines are kept as comments. The next non-blank line holds the column
    labels (tab-separated, or whitespace-separated when it holds no tab; trailing tabs ignored),
    the first being the independent column (``time``). Data rows are whitespace/tab-separated.
    ``nRows``/``nColumns`` that disagree with the table read give a warning (the table wins).
    Non-numeric, NaN or infinite values are an InputError naming the column and the first bad
    row and time. Time must not decrease.
    """
    path = Path(path)
    _require_file(path, "OpenSim storage (.mot/.sto)")
    lines = _read_lines(path)
    end = next((i for i, line in enumerate(lines) if line.strip().lower() == "endheader"), None)
    if end is None:
        raise InputError(path, "header", "a header ending with a line 'endheader' (OpenSim .mot/.sto)",
                         "no 'endheader' line")
    header: dict[str, str] = {}
    comments: list[str] = []
    name = ""
    for i, line in enumerate(lines[:end]):
        text = line.strip()
        if not text:
            continue
        if "=" in text:
            key, _, value = text.partition("=")
            header[key.strip()] = value.strip()
            continue
        match = _KEY_SPACE_VALUE.match(text)
        if match:
            header[match.group(1)] = match.group(2)
        elif i == 0:
            name = text
        else:
            comments.append(text)
    if comments:
        header["comments"] = "\n".join(comments)
    if not name:
        name = path.stem

    lower = {k.lower(): v for k, v in header.items()}
    in_degrees = False
    if "indegrees" in lower:
        parsed = _parse_bool(lower["indegrees"])
        if parsed is None:
            raise InputError(path, "inDegrees", "yes or no", repr(lower["indegrees"]))
        in_degrees = parsed

    label_line = end + 1
    while label_line < len(lines) and not lines[label_line].strip():
        label_line += 1
    if label_line >= len(lines):
        raise InputError(path, "column labels", "a line of column labels after 'endheader'", "end of file")
    raw = lines[label_line]
    labels = [c.strip() for c in (raw.split("\t") if "\t" in raw else raw.split())]
    while labels and not labels[-1]:
        labels.pop()
    while labels and not labels[0]:
        labels.pop(0)
    if len(labels) < 1 or any(not c for c in labels):
        raise InputError(path, f"column labels (line {label_line + 1})",
                         "non-empty tab-separated labels, the first the time column", repr(raw[:80]))
    duplicates = sorted({c for c in labels if labels.count(c) > 1})
    if duplicates:
        raise InputError(path, f"column labels (line {label_line + 1})", "unique column labels",
                         f"duplicates {_short_list(duplicates)}")
    width = len(labels)

    data_lines = [(i + 1, line) for i, line in enumerate(lines[label_line + 1:], start=label_line + 1)
                  if line.strip()]
    if not data_lines:
        raise InputError(path, "data", "at least one data row after the column labels", "none")
    rows = [line.split() for _, line in data_lines]
    for (line_no, _), row in zip(data_lines, rows):
        if len(row) != width:
            raise InputError(path, f"line {line_no}", f"{width} values (one per column label)",
                             f"{len(row)} values")
    try:
        table = np.array(rows, dtype=float).reshape(len(rows), width)
    except ValueError:
        for (line_no, _), row in zip(data_lines, rows):
            for col, cell in enumerate(row):
                try:
                    float(cell)
                except ValueError:
                    raise InputError(path, f"column {labels[col]}", "numbers",
                                     f"{cell!r} at line {line_no}") from None
        raise
    finite = np.isfinite(table)
    if not finite.all():
        bad_row, bad_col = (int(v) for v in np.argwhere(~finite)[0])
        t = table[bad_row, 0]
        raise InputError(path, f"column {labels[bad_col]}", "finite numbers (no NaN or infinity)",
                         f"{table[bad_row, bad_col]} at data row {bad_row + 1} (line "
                         f"{data_lines[bad_row][0]}, {labels[0]} {t:g})")
    time_s = table[:, 0].copy()
    if len(time_s) > 1 and np.any(np.diff(time_s) < 0):
        bad = int(np.flatnonzero(np.diff(time_s) < 0)[0])
        raise InputError(path, labels[0], "non-decreasing times",
                         f"{time_s[bad]:g} then {time_s[bad + 1]:g} at data rows {bad + 1}-{bad + 2}")

    for key, actual in (("nrows", len(rows)), ("ncolumns", width)):
        if key in lower:
            try:
                declared = int(float(lower[key]))
            except ValueError:
                continue
            if declared != actual:
                warnings.warn(f"{path}: header says {key[0]}{key[1:].capitalize()}={declared} but "
                              f"the table has {actual}; using the table", stacklevel=2)
    header["time_column"] = labels[0]
    return Storage(time_s=time_s, columns=labels[1:], values=table[:, 1:].copy(),
                   in_degrees=in_degrees, name=name, source=str(path), header=header)


def write_storage(path: str | os.PathLike, time_s, columns: Sequence[str], values,
                  in_degrees: bool = False, name: str | None = None,
                  time_column: str = "time") -> Path:
    """Write an OpenSim-readable .sto/.mot file atomically (temporary name, then rename).

    Classic version-1 header (name line, ``version=1``, ``nRows``, ``nColumns`` counting the time
    column, ``inDegrees``, ``endheader``), read by OpenSim 3 ``Storage`` and OpenSim 4
    ``STOFileAdapter`` alike; tab-separated; numbers written with the shortest repr that reads
    back to the same double (exact round trip). ``columns`` excludes the time column.
    Non-finite values are refused (``ValueError``): OpenSim and :func:`read_storage` reject them.
    """
    path = Path(path)
    time_s = np.asarray(time_s, dtype=float).reshape(-1)
    values = np.asarray(values, dtype=float)
    if values.ndim == 1:
        values = values.reshape(-1, 1)
    columns = [str(c) for c in columns]
    if values.shape != (len(time_s), len(columns)):
        raise ValueError(f"values has shape {values.shape}, expected ({len(time_s)}, {len(columns)})")
    if any(("\t" in c or "\n" in c or not c.strip()) for c in columns):
        raise ValueError("column names must be non-empty and hold no tab or newline")
    if not (np.isfinite(values).all() and np.isfinite(time_s).all()):
        raise ValueError(f"{path}: refusing to write non-finite values to an OpenSim storage file")
    name = name or path.stem
    lines = [name, "version=1", f"nRows={len(time_s)}", f"nColumns={len(columns) + 1}",
             f"inDegrees={'yes' if in_degrees else 'no'}", "endheader",
             "\t".join([time_column] + columns)]
    table = np.column_stack([time_s, values]).tolist()
    lines.extend("\t".join(map(repr, row)) for row in table)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w", newline="\n") as handle:
            handle.write("\n".join(lines))
            handle.write("\n")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


# ---------------------------------------------------------------------------------------------
# External loads
# ---------------------------------------------------------------------------------------------

@dataclass
class ExternalForce:
    """One ``<ExternalForce>`` of an OpenSim ExternalLoads file.

    The identifiers are column-name prefixes: ``force_identifier="ground_force_v"`` means
    columns ``ground_force_vx``, ``ground_force_vy``, ``ground_force_vz``; likewise the point
    (``..._px/py/pz``, metres) and torque (``ground_torque_x/y/z``, N m). ``point_identifier``
    and ``torque_identifier`` may be ``None`` (force at the body origin / no free torque).
    ``data_source`` is the force's ``<data_source_name>`` (``None`` when absent/Unassigned);
    ``enabled`` is False when ``<isDisabled>true`` (3.x) or ``<appliesForce>false`` (4.x).
    """

    name: str
    applied_to_body: str
    force_expressed_in_body: str = "ground"
    point_expressed_in_body: str = "ground"
    force_identifier: str = ""
    point_identifier: str | None = None
    torque_identifier: str | None = None
    data_source: str | None = None
    enabled: bool = True

    def columns(self) -> dict[str, list[str] | None]:
        """The storage columns each identifier stands for (``None`` when not given)."""
        def expand(prefix):
            return None if not prefix else [prefix + axis for axis in _AXES]
        return {"force": expand(self.force_identifier), "point": expand(self.point_identifier),
                "torque": expand(self.torque_identifier)}


def _body_name(text: str) -> str:
    """``/bodyset/calcn_r`` -> ``calcn_r`` (OpenSim 4 paths) ; plain names unchanged."""
    return text.rstrip("/").rsplit("/", 1)[-1]


def read_external_loads(path: str | os.PathLike, known_bodies: set[str] | None = None
                        ) -> tuple[list[ExternalForce], Path | None]:
    """Parse an OpenSim ExternalLoads XML file (document versions 30000 and 40000).

    Returns the external forces in file order and the ``<datafile>`` resolved against the XML's
    folder (``None`` when the element is empty or absent; the path is returned whether or not
    it exists, since callers often supply the data file themselves). With ``known_bodies``,
    every ``applied_to_body``, ``force_expressed_in_body`` and ``point_expressed_in_body`` must
    be one of them (or ``ground``): otherwise an InputError names the body, the force and the file.
    """
    path = Path(path)
    _require_file(path, "OpenSim ExternalLoads XML")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise InputError(path, "XML", "a well-formed OpenSim ExternalLoads document", str(exc)) from None
    loads = root if root.tag == "ExternalLoads" else root.find(".//ExternalLoads")
    if loads is None:
        raise InputError(path, "<ExternalLoads>", "an <ExternalLoads> element (OpenSim external loads file)",
                         f"root <{root.tag}>")
    elements = loads.findall("./objects/ExternalForce") or list(loads.iter("ExternalForce"))
    if not elements:
        raise InputError(path, "<ExternalLoads>/<objects>", "at least one <ExternalForce>", "none")

    def text_of(element, tag):
        child = element.find(tag)
        if child is None or child.text is None:
            return None
        value = child.text.strip()
        return value or None

    known = None if known_bodies is None else set(known_bodies) | {"ground"}
    forces: list[ExternalForce] = []
    seen: set[str] = set()
    for number, element in enumerate(elements, start=1):
        fname = (element.get("name") or "").strip() or f"ExternalForce{number}"
        if fname in seen:
            raise InputError(path, f"ExternalForce {fname!r}", "unique ExternalForce names", "duplicate name")
        seen.add(fname)
        body = text_of(element, "applied_to_body")
        if body is None:
            raise InputError(path, f"ExternalForce {fname!r} <applied_to_body>", "the name of a body", "empty")
        force_id = text_of(element, "force_identifier")
        if force_id is None:
            raise InputError(path, f"ExternalForce {fname!r} <force_identifier>",
                             "a column prefix such as ground_force_v", "empty")
        force_in = text_of(element, "force_expressed_in_body") or "ground"
        point_in = text_of(element, "point_expressed_in_body") or "ground"
        source = text_of(element, "data_source_name")
        if source is not None and source.lower() == "unassigned":
            source = None
        enabled = True
        disabled = text_of(element, "isDisabled")
        if disabled is not None and _parse_bool(disabled):
            enabled = False
        applies = text_of(element, "appliesForce")
        if applies is not None and _parse_bool(applies) is False:
            enabled = False
        if known is not None:
            for tag, value in (("applied_to_body", body), ("force_expressed_in_body", force_in),
                               ("point_expressed_in_body", point_in)):
                if _body_name(value) not in known and value not in known:
                    raise InputError(path, f"ExternalForce {fname!r} <{tag}>",
                                     f"a body of the model ({_short_list(sorted(known), 10)})",
                                     repr(value))
        forces.append(ExternalForce(
            name=fname, applied_to_body=body, force_expressed_in_body=force_in,
            point_expressed_in_body=point_in, force_identifier=force_id,
            point_identifier=text_of(element, "point_identifier"),
            torque_identifier=text_of(element, "torque_identifier"),
            data_source=source, enabled=enabled))
    datafile_text = text_of(loads, "datafile")
    datafile = None
    if datafile_text is not None:
        datafile = Path(datafile_text)
        if not datafile.is_absolute():
            datafile = path.parent / datafile
    return forces, datafile


#: A centre of pressure farther than this from the origin (m) while the force is above
#: ``_COP_FORCE_N`` is taken as a sign of millimetre point columns.
_COP_LIMIT_M = 20.0
_COP_FORCE_N = 20.0


def ground_reactions(storage: Storage, forces: Sequence[ExternalForce]
                     ) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Force (N), point (m) and torque (N m) arrays, each (n, 3), of every external force.

    Columns are the identifiers plus ``x, y, z``; a missing column is an InputError naming the
    column, the force and the file. A force without a point identifier gets zeros (the body
    origin, in OpenSim's semantics); without a torque identifier, zero torque. Point columns are
    metres (OpenSim convention, and so in the DM and Lenhart files); a storage header
    ``Units=mm`` (or ``units=mm``) scales them to metres, and a centre of pressure more than
    20 m from the origin while the force exceeds 20 N is refused as "probably millimetres".
    """
    lower = {k.lower(): v.strip().lower() for k, v in storage.header.items() if isinstance(v, str)}
    point_scale = 1.0
    if "units" in lower:
        unit = lower["units"]
        if unit in LENGTH_UNITS_TO_M:
            point_scale = LENGTH_UNITS_TO_M[unit]
    out: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    n = storage.n_rows
    for force in forces:
        arrays = []
        for kind, cols in force.columns().items():
            if cols is None:
                arrays.append(np.zeros((n, 3)))
                continue
            missing = [c for c in cols if c not in storage.columns]
            if missing:
                raise InputError(storage.source, f"column {missing[0]}",
                                 f"the columns {', '.join(cols)} named by the {kind} identifier "
                                 f"{getattr(force, kind + '_identifier')!r} of ExternalForce "
                                 f"{force.name!r}", "not present")
            arrays.append(storage.values[:, [storage.index(c) for c in cols]].copy())
        f, p, t = arrays
        if force.point_identifier:
            p *= point_scale
            loaded = np.linalg.norm(f, axis=1) > _COP_FORCE_N
            if loaded.any():
                far = np.abs(p[loaded]).max()
                if far > _COP_LIMIT_M:
                    raise InputError(storage.source, f"columns {force.point_identifier}x/y/z",
                                     f"a point of application in metres (OpenSim convention) for "
                                     f"ExternalForce {force.name!r}",
                                     f"|coordinate| up to {far:g} while loaded; millimetres?")
        out[force.name] = (f, p, t)
    return out


def check_time_coverage(markers_time, storage_time, path: str | os.PathLike | None,
                        tolerance_s: float | None = None) -> None:
    """InputError, giving both ranges, unless the storage covers the trial (marker) time range.

    ``tolerance_s`` defaults to one sample interval of the coarser of the two series (their
    median steps): the DM overground files start one force sample (0.83 ms) after the first
    marker frame, with times rounded to 1 us, and cover the trial for every practical purpose;
    a force file missing more than a marker frame at either end does not.
    """
    markers_time = np.asarray(markers_time, dtype=float).reshape(-1)
    storage_time = np.asarray(storage_time, dtype=float).reshape(-1)
    if markers_time.size == 0:
        return
    t0, t1 = float(markers_time.min()), float(markers_time.max())
    if storage_time.size == 0:
        raise InputError(path, "time", f"rows covering the trial, {t0:g}-{t1:g} s", "no rows")
    if tolerance_s is None:
        steps = [float(np.median(np.diff(x))) for x in (markers_time, storage_time) if x.size > 1]
        tolerance_s = max(steps) if steps else 0.0
    tolerance_s = float(tolerance_s) + 1e-9
    s0, s1 = float(storage_time.min()), float(storage_time.max())
    if s0 > t0 + tolerance_s or s1 < t1 - tolerance_s:
        raise InputError(path, "time", f"a time range covering the trial, {t0:g}-{t1:g} s "
                         f"(tolerance {tolerance_s:.3g} s)", f"{s0:g}-{s1:g} s")


def read_c3d_analogs(path: str | os.PathLike) -> Storage:
    """The ANALOG data of a C3D file as a :class:`Storage` (values as ezc3d scales them).

    ``time_s = first_frame / point_rate + i / analog_rate``; column names from
    ``ANALOG:LABELS``; ``header["units"]`` lists ``ANALOG:UNITS`` when present. Force-plate
    processing (COP, free moment, calibration matrices) is not done here.
    """
    path = Path(path)
    c3d = _open_c3d(path)
    analogs = np.asarray(c3d["data"]["analogs"], dtype=float)  # (1, k, n)
    if analogs.ndim != 3 or analogs.shape[1] == 0:
        raise InputError(path, "ANALOG", "analog channels in the C3D file", "none")
    k, n = analogs.shape[1], analogs.shape[2]
    labels = _as_str_list(_c3d_param(c3d, "ANALOG", "LABELS", []))
    labels2 = _as_str_list(_c3d_param(c3d, "ANALOG", "LABELS2", []))
    if len(labels) < k and labels2:
        labels = labels + labels2
    if len(labels) < k:
        labels = labels + [f"analog_{i + 1}" for i in range(len(labels), k)]
    labels = labels[:k]
    rate_value = _c3d_param(c3d, "ANALOG", "RATE", None)
    try:
        rate = float(np.ravel(rate_value)[0])
    except (TypeError, ValueError, IndexError):
        rate = float("nan")
    if not (math.isfinite(rate) and rate > 0):
        raise InputError(path, "ANALOG:RATE", "a positive sampling rate (Hz)", repr(rate_value))
    point_rate = _c3d_param(c3d, "POINT", "RATE", None)
    try:
        point_rate = float(np.ravel(point_rate)[0])
    except (TypeError, ValueError, IndexError):
        point_rate = rate
    first = int(c3d["header"]["points"].get("first_frame", 0))
    time_s = first / point_rate + np.arange(n) / rate
    units = _as_str_list(_c3d_param(c3d, "ANALOG", "UNITS", []))
    header = {"ANALOG:RATE": str(rate), "units": units[:k]}
    return Storage(time_s=time_s, columns=labels, values=analogs[0].T.copy(), in_degrees=False,
                   name=path.stem, source=str(path), header=header)
