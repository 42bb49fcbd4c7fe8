"""Time-indexed CSV tables shared by the stages (``time_s`` plus value columns)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import InputError


#: delimiters a spreadsheet export may use instead of commas (a European locale's semicolon, tabs)
OTHER_DELIMITERS = (";", "\t", "|")


def read_csv_table(path: str | os.PathLike, field: str, expected: str = "an existing CSV file") -> pd.DataFrame:
    """A comma-separated table with a header row; one :class:`InputError` naming the file when it
    is missing, unreadable, or separated by something else than commas (a semicolon export reads
    as one column: named as such, not as missing columns)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, field, expected, "no such file")
    try:
        frame = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(path, field, "a CSV table with a header row", str(exc).strip()) from None
    if len(frame.columns) == 1:
        header = str(frame.columns[0])
        other = next((d for d in OTHER_DELIMITERS if d in header), None)
        if other is not None:
            raise InputError(path, field, "comma-separated columns (CSV)",
                             f"one column, its header separated by {other!r}: {header[:80]!r} (save it with commas)")
    return frame


def read_time_table(path: str | os.PathLike, field: str, expected: str = "an existing CSV file") -> pd.DataFrame:
    """A CSV with a finite, strictly increasing ``time_s`` column (s); one :class:`InputError`
    naming the file and the problem otherwise (``field``/``expected`` describe the file)."""
    frame = read_csv_table(path, field, expected)
    if "time_s" not in frame.columns:
        raise InputError(path, "column time_s", "the time of each row (s)", f"columns {', '.join(map(str, frame.columns[:6]))}")
    t = pd.to_numeric(frame["time_s"], errors="coerce").to_numpy(float)
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise InputError(path, "column time_s", "finite, increasing times (s)", "not increasing or missing")
    return frame
