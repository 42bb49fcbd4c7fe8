"""Reviewer figure of a musculoskeletal trial, from its files (``results/<subject>/ms/<trial>/``):
:func:`trial_overview_figure` draws the hip, knee and ankle flexion angles (``ik.csv``) and
moments (``id.csv``) of one side, the largest muscle tensions of that side
(``muscle_forces.csv``) and the tibiofemoral reaction (``joint_reactions.csv``: total, medial,
lateral).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError
from ..figures import pyplot, save_png
from ..tables import read_time_table

#: the sagittal coordinates drawn (OpenSim gait-model names, ``_<side>`` appended)
SAGITTAL = ("hip_flex", "knee_flex", "ankle_flex")


def trial_overview_figure(ik: pd.DataFrame, inverse_dynamics: pd.DataFrame, muscle_forces: pd.DataFrame,
                          joint_reactions: pd.DataFrame, path: str | os.PathLike, side: str = "r",
                          title: str = "", muscles_shown: int = 10) -> Path:
    """PNG of one trial (module docstring), ``side`` "r"/"right" or "l"/"left"; the
    ``muscles_shown`` muscles of that side with the largest peak tension."""
    if side not in ("r", "l", "right", "left"):
        raise InputError(None, "side", "'right' or 'left' ('r' or 'l')", repr(side))
    side = side[0]
    for table, what in ((ik, "inverse kinematics"), (inverse_dynamics, "inverse dynamics"),
                        (muscle_forces, "muscle forces"), (joint_reactions, "joint reactions")):
        if "time_s" not in table.columns:
            raise InputError(None, what, "a time_s column", f"columns {', '.join(table.columns[:6])}")
    plt = pyplot()
    figure, axes = plt.subplots(2, 2, figsize=(13, 8), sharex=True)
    for name in SAGITTAL:
        angle, moment = f"{name}_{side}_rad", f"{name}_{side}_moment_Nm"
        if angle in ik.columns:
            axes[0, 0].plot(ik["time_s"], np.degrees(ik[angle].to_numpy(float)), label=f"{name}_{side}")
        if moment in inverse_dynamics.columns:
            axes[0, 1].plot(inverse_dynamics["time_s"], inverse_dynamics[moment], label=f"{name}_{side}")
    axes[0, 0].set_ylabel("joint angle (deg)")
    axes[0, 1].set_ylabel("inverse-dynamics moment (N m)")
    tensions = [c for c in muscle_forces.columns if c.endswith(f"_{side}_N")]
    peaks = {c: float(np.nanmax(np.abs(muscle_forces[c].to_numpy(float)), initial=0.0)) for c in tensions}
    for column in sorted(peaks, key=peaks.get, reverse=True)[:muscles_shown]:
        axes[1, 0].plot(muscle_forces["time_s"], muscle_forces[column], label=column[:-2])
    axes[1, 0].set_ylabel(f"muscle tension (N; the {muscles_shown} largest)")
    for part, style in (("total", "-"), ("medial", "--"), ("lateral", ":")):
        column = f"tf_{part}_N"
        if column in joint_reactions.columns:
            axes[1, 1].plot(joint_reactions["time_s"], joint_reactions[column], style, color="tab:blue",
                            label=f"tibiofemoral {part}")
    axes[1, 1].set_ylabel("knee joint reaction (N)")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(frameon=False, fontsize=8, ncol=2)
    for ax in axes[1]:
        ax.set_xlabel("time (s)")
    figure.suptitle(title or "Musculoskeletal trial: kinematics, moments, muscle forces, knee reaction")
    figure.tight_layout()
    return save_png(figure, path)


#: the trial's files the overview reads, by argument
TRIAL_FILES = {"ik": "ik.csv", "inverse_dynamics": "id.csv", "muscle_forces": "muscle_forces.csv",
               "joint_reactions": "joint_reactions.csv"}


def write_trial_overview(trial_dir: str | os.PathLike, path: str | os.PathLike, side: str = "r",
                         title: str = "") -> Path:
    """:func:`trial_overview_figure` of a musculoskeletal trial folder; a missing table, or one
    without increasing times, is one InputError naming it."""
    trial_dir = Path(trial_dir)
    tables = {key: read_time_table(trial_dir / name, f"musculoskeletal table {name}", "a file the stage writes")
              for key, name in TRIAL_FILES.items()}
    return trial_overview_figure(**tables, path=path, side=side, title=title)
