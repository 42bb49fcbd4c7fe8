"""Time-indexed CSV tables shared by the stages (``time_s`` plus value columns)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import InputError


def read_time_table(path: str | os.PathLike, field: str, expected: str = "an existing CSV file") -> pd.DataFrame:
    """A CSV with a finite, strictly increasing ``time_s`` column (s); one :class:`InputError`
    naming the file and the problem otherwise (``field``/``expected`` describe the file)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, field, expected, "no such file")
    frame = pd.read_csv(path)
    if "time_s" not in frame.columns:
        raise InputError(path, "column time_s", "the time of each row (s)", f"columns {', '.join(map(str, frame.columns[:6]))}")
    t = pd.to_numeric(frame["time_s"], errors="coerce").to_numpy(float)
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise InputError(path, "column time_s", "finite, increasing times (s)", "not increasing or missing")
    return frame
