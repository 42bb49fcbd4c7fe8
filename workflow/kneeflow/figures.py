"""Reviewer figures shared by the stages: headless matplotlib, Grood & Suntay quantities in display
units, a PNG written whole or not at all.

The stages' own figures live with them (``segment.figures``, ``calibrate.figures``,
``predict.figures``); they read the stages' CSV files, so that a figure can be remade from a
results folder alone (``kneeflow plot DIR``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import InputError

#: Grood & Suntay column suffix (:data:`kneeflow.knee.kinematics.GS_COLUMNS`) -> axis label and
#: the factor from SI (rad, m) to the display unit (deg, mm); signs as in
#: :mod:`kneeflow.knee.kinematics` (right-knee meaning kept for a left knee)
GS_DISPLAY = {
    "flexion_rad": ("flexion (deg)", np.degrees(1.0)),
    "adduction_rad": ("adduction, varus + (deg)", np.degrees(1.0)),
    "internal_rotation_rad": ("internal rotation (deg)", np.degrees(1.0)),
    "lateral_translation_m": ("lateral translation (mm)", 1e3),
    "anterior_translation_m": ("anterior translation (mm)", 1e3),
    "superior_translation_m": ("superior translation (mm)", 1e3),
}


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_png(figure, path: str | os.PathLike, dpi: int = 100) -> Path:
    """Write ``figure`` to ``path`` (PNG) through a temporary file in the same folder, so that an
    interrupted save leaves no truncated image; the figure is closed."""
    plt = pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    try:
        figure.savefig(partial, dpi=dpi, format="png", metadata={"Software": None})
        os.replace(partial, path)
    finally:
        plt.close(figure)
        partial.unlink(missing_ok=True)
    return path


def read_result_table(path: str | os.PathLike, field: str) -> pd.DataFrame:
    """A stage's CSV output read for a figure; one :class:`InputError` when it is missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, field, "a file the stage writes", "no such file")
    try:
        return pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as error:
        raise InputError(path, field, "a CSV file", f"unreadable ({error})") from None


def write_table_figures(folder: str | os.PathLike, out_dir: str | os.PathLike | None, figures: dict,
                        field: str, label: str = "") -> list[Path]:
    """Draw each of ``figures`` (file name -> (``draw(table, path, title=...)``, the CSV of
    ``folder`` it reads, a title template with ``{label}``)) into ``out_dir`` (default
    ``<folder>/figures``); with an empty ``label`` the functions' own titles. A missing or
    unreadable table, or one without the columns a figure needs, is one InputError naming it."""
    folder = Path(folder)
    out_dir = Path(out_dir) if out_dir is not None else folder / "figures"
    written = []
    for name, (draw, table, title) in figures.items():
        frame = read_result_table(folder / table, field)
        try:
            written.append(draw(frame, out_dir / name, title=title.format(label=label) if label else ""))
        except InputError as error:
            raise InputError(folder / table, error.field, error.expected, error.found) from None
    return written
