"""Signal processing of motion data: marker gaps and zero-lag low-pass filtering.

- :func:`find_gaps` / :func:`fill_gaps`: interior gaps of marker trajectories, filled by a cubic
  spline through the valid samples; gaps longer than the limit are an InputError.
- :func:`butterworth_lowpass`: zero-lag Butterworth low-pass (``scipy.signal.butter`` as
  second-order sections + ``sosfiltfilt``), NaN-safe; :func:`lowpass_markers` applies it to
  :class:`~kneeflow.ms.motion_io.MarkerTrajectories`.

Filter conventions (what ``order`` and ``cutoff_hz`` mean)
----------------------------------------------------------
``order`` is the order of the Butterworth filter *before* the forward-backward pass. Running
it forward and backward squares the magnitude response and cancels the phase, so the effective
filter has order ``2 * order`` and zero lag, and its gain at ``cutoff_hz`` is 0.5 (-6 dB), not
1/sqrt(2). This is also what OpenSim does: ``Signal::LowpassIIR`` (used by the ID and Analyze
tools' ``lowpass_cutoff_frequency_for_coordinates`` through ``Storage::lowpassIIR``) is a
3rd-order Butterworth run forward then backward, with no cutoff correction, after padding the
data by reflection; ``order=3`` reproduces its response. (The IK tool itself does not filter
markers.) With ``correct_cutoff=True`` the design cutoff is raised so that the *combined*
forward-backward response is -3 dB at ``cutoff_hz`` (Winter's correction, with the bilinear
pre-warping): ``tan(pi f_d / fs) = tan(pi f_c / fs) / (sqrt(2) - 1) ** (1 / (2 order))``.
The default is ``correct_cutoff=False`` (the OpenSim/scipy convention).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import butter, sosfiltfilt

from kneeflow.errors import InputError
from kneeflow.ms.motion_io import MarkerTrajectories

__all__ = ["find_gaps", "fill_gaps", "butterworth_lowpass", "lowpass_markers",
           "design_cutoff_hz", "sosfiltfilt_padlen"]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) index ranges (stop exclusive) of the True runs of a 1-D bool array."""
    if mask.size == 0:
        return []
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def find_gaps(positions: np.ndarray) -> dict[int, list[tuple[int, int]]]:
    """Interior gaps of each marker: ``{marker index: [(start, stop), ...]}``.

    ``positions`` is (n, m, 3); a frame is missing when any coordinate is NaN. ``start`` is
    the first missing frame and ``stop`` the first valid frame after it (Python slice
    convention, ``stop - start`` missing frames). Leading and trailing missing frames are "not
    captured" rather than gaps and are not listed; a marker with no valid sample has no gaps.
    Only markers with at least one interior gap appear in the dict.
    """
    positions = np.asarray(positions, dtype=float)
    if positions.ndim != 3 or positions.shape[2] != 3:
        raise ValueError(f"positions must be (n, m, 3), got shape {positions.shape}")
    valid = np.isfinite(positions).all(axis=2)
    gaps: dict[int, list[tuple[int, int]]] = {}
    for j in range(valid.shape[1]):
        idx = np.flatnonzero(valid[:, j])
        if idx.size == 0:
            continue
        first, last = int(idx[0]), int(idx[-1])
        runs = [(first + a, first + b) for a, b in _runs(~valid[first:last + 1, j])]
        if runs:
            gaps[j] = runs
    return gaps


def _edges(valid: np.ndarray) -> tuple[int, int]:
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return len(valid), 0
    return int(idx[0]), int(len(valid) - 1 - idx[-1])


def fill_gaps(trajectories: MarkerTrajectories, max_gap_s: float, names=None
              ) -> tuple[MarkerTrajectories, dict]:
    """Fill interior marker gaps of at most ``max_gap_s`` with a cubic spline.

    For each marker (all, or those in ``names``), a ``scipy.interpolate.CubicSpline``
    (not-a-knot ends, so a cubic polynomial is reproduced exactly) through all its valid samples,
    against time, gives the missing interior samples. A gap's duration is
    ``time[stop] - time[start]`` (the number of missing frames times the frame interval). Any
    longer gap is an InputError naming the marker(s), frames and times; nothing is filled then.
    Leading/trailing missing frames stay NaN (extrapolation is not gap filling).

    Returns the filled copy and a report: ``filled`` (one entry per gap: marker, frames
    ``start``-``stop`` with ``stop`` exclusive, 0-based, ``n_frames``, ``start_time_s``,
    ``end_time_s`` = time of the last missing frame, ``duration_s``), ``not_captured`` (leading
    and trailing missing frames per marker), ``all_missing`` (markers with no valid sample),
    ``max_gap_s`` and ``method``.
    """
    max_gap_s = float(max_gap_s)
    if not (math.isfinite(max_gap_s) and max_gap_s >= 0):
        raise InputError(trajectories.source, "max_gap_s", "a non-negative number of seconds", repr(max_gap_s))
    if names is None:
        selected = list(range(len(trajectories.names)))
    else:
        selected = [trajectories.index(n) for n in names]
    positions = trajectories.positions_m.copy()
    time_s = trajectories.time_s
    gaps = find_gaps(positions)

    too_long = []
    planned = []
    for j in selected:
        for start, stop in gaps.get(j, []):
            duration = float(time_s[stop] - time_s[start])
            entry = {"marker": trajectories.names[j], "start": int(start), "stop": int(stop),
                     "n_frames": int(stop - start), "start_time_s": float(time_s[start]),
                     "end_time_s": float(time_s[stop - 1]), "duration_s": duration}
            (too_long if duration > max_gap_s + 1e-9 else planned).append((j, entry))
    if too_long:
        described = "; ".join(
            f"{e['marker']}: {e['n_frames']} frames ({e['duration_s']:.4g} s), frames "
            f"{e['start']}-{e['stop'] - 1}, t = {e['start_time_s']:.4g}-{e['end_time_s']:.4g} s"
            for _, e in too_long[:5])
        more = f"; ... ({len(too_long)} gaps in all)" if len(too_long) > 5 else ""
        markers = sorted({e["marker"] for _, e in too_long})
        raise InputError(trajectories.source, f"marker {', '.join(markers)}",
                         f"interior gaps of at most {max_gap_s:g} s to fill", described + more)

    valid = np.isfinite(positions).all(axis=2)
    for j in sorted({j for j, _ in planned}):
        ok = valid[:, j]
        spline = CubicSpline(time_s[ok], positions[ok, j, :], axis=0)
        for start, stop in gaps[j]:
            positions[start:stop, j, :] = spline(time_s[start:stop])

    not_captured = {}
    all_missing = []
    for j in selected:
        lead, trail = _edges(valid[:, j])
        if lead == len(time_s):
            all_missing.append(trajectories.names[j])
        elif lead or trail:
            not_captured[trajectories.names[j]] = {"leading_frames": lead, "trailing_frames": trail}
    report = {
        "method": "cubic spline (scipy.interpolate.CubicSpline, not-a-knot) through the valid samples",
        "max_gap_s": max_gap_s,
        "filled": [e for _, e in planned],
        "not_captured": not_captured,
        "all_missing": all_missing,
    }
    return trajectories.with_positions(positions), report


def design_cutoff_hz(cutoff_hz: float, rate_hz: float, order: int, correct_cutoff: bool) -> float:
    """The cutoff given to ``butter``: ``cutoff_hz`` itself, or Winter's corrected value
    (combined forward-backward response -3 dB at ``cutoff_hz``, bilinear pre-warping)."""
    if not correct_cutoff:
        return float(cutoff_hz)
    c = (math.sqrt(2.0) - 1.0) ** (1.0 / (2 * order))
    return float(rate_hz / math.pi * math.atan(math.tan(math.pi * cutoff_hz / rate_hz) / c))


def sosfiltfilt_padlen(sos: np.ndarray) -> int:
    """The default ``padlen`` of ``scipy.signal.sosfiltfilt`` for these sections."""
    n_zeros = min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    return 3 * (2 * len(sos) + 1 - n_zeros)


def butterworth_lowpass(values, rate_hz: float, cutoff_hz: float, order: int = 4, axis: int = 0,
                        correct_cutoff: bool = False, return_report: bool = False,
                        source=None):
    """Zero-lag Butterworth low-pass along ``axis`` (see the module notes on order and cutoff).

    ``butter(order, f_design, fs=rate_hz, output="sos")`` run by ``sosfiltfilt`` (odd
    extension of ``padlen`` samples at each end, scipy's default). NaN-safe: each contiguous run
    of finite samples of each series is filtered on its own; runs no longer than ``padlen``
    (15 samples for order 4) are left unfiltered, reported and warned about; NaNs stay NaN.
    ``cutoff_hz`` (after correction) must lie in (0, rate_hz / 2): otherwise an InputError
    (``source`` names the file in the message).

    Returns the filtered array (same shape), or ``(filtered, report)`` with
    ``return_report=True``; the report gives the cutoffs, orders, padlen and the
    ``unfiltered_runs`` (series index as a tuple over the non-filtered axes, start, stop).
    """
    rate_hz = float(rate_hz)
    cutoff_hz = float(cutoff_hz)
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(source, "rate_hz", "a positive sampling rate (Hz)", repr(rate_hz))
    nyquist = rate_hz / 2.0
    if not (math.isfinite(cutoff_hz) and cutoff_hz > 0):
        raise InputError(source, "cutoff_hz", f"a cutoff in (0, {nyquist:g}) Hz (below Nyquist)",
                         repr(cutoff_hz))
    if int(order) != order or order < 1:
        raise InputError(source, "order", "a positive integer filter order", repr(order))
    order = int(order)
    if cutoff_hz >= nyquist:
        raise InputError(source, "cutoff_hz", f"a cutoff below the Nyquist frequency {nyquist:g} Hz "
                         f"(sampling rate {rate_hz:g} Hz)", f"{cutoff_hz:g} Hz")
    f_design = design_cutoff_hz(cutoff_hz, rate_hz, order, correct_cutoff)
    if not f_design < nyquist * (1 - 1e-9):
        raise InputError(source, "cutoff_hz", f"a corrected cutoff below the Nyquist frequency "
                         f"{nyquist:g} Hz", f"{cutoff_hz:g} Hz corrects to {f_design:g} Hz")
    sos = butter(order, f_design, btype="low", fs=rate_hz, output="sos")
    padlen = sosfiltfilt_padlen(sos)

    x = np.asarray(values, dtype=float)
    if x.ndim == 0:
        raise ValueError("values must have at least one dimension")
    moved = np.moveaxis(x, axis, 0)
    n = moved.shape[0]
    rest = moved.shape[1:]
    flat = moved.reshape(n, -1).copy()
    out = flat.copy()
    finite = np.isfinite(flat)
    unfiltered = []

    # Series with the same missing pattern are filtered together.
    groups: dict[bytes, list[int]] = {}
    for col in range(flat.shape[1]):
        groups.setdefault(np.packbits(finite[:, col]).tobytes(), []).append(col)
    for cols in groups.values():
        mask = finite[:, cols[0]]
        for start, stop in _runs(mask):
            if stop - start > padlen:
                out[start:stop, cols] = sosfiltfilt(sos, flat[start:stop, cols], axis=0)
            else:
                for col in cols:
                    index = tuple(int(i) for i in np.unravel_index(col, rest)) if rest else ()
                    unfiltered.append({"series": index, "start": int(start), "stop": int(stop)})
    if unfiltered:
        warnings.warn(f"{source + ': ' if source else ''}{len(unfiltered)} run(s) of valid samples "
                      f"no longer than the filter padding ({padlen} samples) were left unfiltered",
                      stacklevel=2)
    result = np.moveaxis(out.reshape(moved.shape), 0, axis)
    if not return_report:
        return result
    report = {
        "filter": "Butterworth low-pass, forward-backward (scipy.signal.butter sos + sosfiltfilt)",
        "cutoff_hz": cutoff_hz,
        "design_cutoff_hz": f_design,
        "cutoff_correction": bool(correct_cutoff),
        "gain_at_cutoff": float(1 / math.sqrt(2)) if correct_cutoff else 0.5,
        "order": order,
        "effective_order": 2 * order,
        "rate_hz": rate_hz,
        "padlen": padlen,
        "unfiltered_runs": unfiltered,
    }
    return result, report


def lowpass_markers(trajectories: MarkerTrajectories, cutoff_hz: float, order: int = 4,
                    correct_cutoff: bool = False) -> tuple[MarkerTrajectories, dict]:
    """:func:`butterworth_lowpass` of every marker coordinate (NaN runs kept apart), at the
    trajectories' ``rate_hz``; the report's ``unfiltered_runs`` name the marker and coordinate."""
    filtered, report = butterworth_lowpass(trajectories.positions_m, trajectories.rate_hz, cutoff_hz,
                                           order=order, axis=0, correct_cutoff=correct_cutoff,
                                           return_report=True, source=trajectories.source)
    for run in report["unfiltered_runs"]:
        j, k = run.pop("series")
        run["marker"] = trajectories.names[j]
        run["coordinate"] = "xyz"[k]
    return trajectories.with_positions(filtered), report
