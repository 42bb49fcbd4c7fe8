"""Reviewer figures of a load-controlled prediction, from its files
(``results/<subject>/prediction/<trial>/``).

* :func:`tracking_figure` (``pid.csv``): the measured flexion and internal rotation against the
  predicted, and the two controllers' outputs (quadriceps tension, internal-external torque) with
  their saturated steps marked (a negative quadriceps output acts on the flexors: the config's
  ``quadriceps_limits_n``);
* :func:`kinematics_figure` (``kinematics.csv``): the predicted secondary tibiofemoral
  kinematics over time, against a truth when one is given (the demo's validation);
* :func:`loads_figure` (``forces.csv``): TF contact (total, medial, lateral), PF contact,
  every ligament bundle and the muscles.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError
from ..figures import GS_DISPLAY, pyplot, save_png, write_table_figures
from .validation import DOFS

#: the secondary DOFs of :func:`kinematics_figure`, in panel order (names of :data:`.validation.DOFS`)
SECONDARY = ("anterior", "internal_rotation", "varus_valgus", "medial_lateral", "superior")


def _require(table: pd.DataFrame, columns, what: str) -> None:
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise InputError(None, what, f"columns {', '.join(columns)}", f"missing {', '.join(missing)}")


def _mark_saturated(ax, time_s, values, saturated) -> None:
    saturated = np.asarray(saturated, bool)
    if saturated.any():
        ax.plot(time_s[saturated], values[saturated], "x", color="tab:red", label=f"saturated ({saturated.sum()} steps)")


def tracking_figure(pid: pd.DataFrame, path: str | os.PathLike, title: str = "") -> Path:
    """PNG of the controllers (a prediction's ``pid.csv``): targets against the predicted flexion
    and internal rotation (deg), the quadriceps tension (N) and the rotation torque (N m)."""
    _require(pid, ("time_s", "target_flexion_rad", "flexion_rad", "quadriceps_n"), "prediction controllers")
    t = pid["time_s"].to_numpy(float)
    plt = pyplot()
    figure, axes = plt.subplots(2, 2, figsize=(12, 7.5), sharex=True)
    panels = (("flexion", "target_flexion_rad", "flexion_rad"),
              ("internal rotation", "target_internal_rotation_rad", "internal_rotation_rad"))
    for ax, (name, target, predicted) in zip(axes[0], panels):
        if predicted in pid.columns:
            ax.plot(t, np.degrees(pid[predicted].to_numpy(float)), color="tab:blue", label="predicted")
        if target in pid.columns and np.isfinite(pid[target].to_numpy(float)).any():
            ax.plot(t, np.degrees(pid[target].to_numpy(float)), "--", color="black", label="measured (target)")
            error = np.degrees(pid[predicted].to_numpy(float) - pid[target].to_numpy(float))
            ax.set_title(f"{name}: tracking RMS {np.sqrt(np.nanmean(error ** 2)):.3f} deg")
        else:
            ax.set_title(f"{name}: not tracked (no measurement)")
        ax.set_ylabel(f"{name} (deg)")
    outputs = (("quadriceps_n", "quadriceps_saturated", "quadriceps tension (N; < 0: on the flexors)"),
               ("rotation_torque_nm", "rotation_saturated", "internal-external torque (N m)"))
    for ax, (column, saturated, label) in zip(axes[1], outputs):
        if column in pid.columns:
            values = pid[column].to_numpy(float)
            ax.plot(t, values, color="tab:green", label="controller output")
            if saturated in pid.columns:
                _mark_saturated(ax, t, values, pid[saturated].astype(bool).to_numpy())
        ax.set_ylabel(label)
        ax.set_xlabel("time (s)")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(frameon=False, fontsize=9)
    figure.suptitle(title or "Load-controlled prediction: PID tracking")
    figure.tight_layout()
    return save_png(figure, path)


def kinematics_figure(kinematics: pd.DataFrame, path: str | os.PathLike, title: str = "",
                      truth: pd.DataFrame | None = None) -> Path:
    """PNG of the predicted secondary TF DOFs (mm, deg) over time (a prediction's
    ``kinematics.csv``), with ``truth`` (a table of ``time_s`` and the truth columns of
    :data:`.validation.DOFS`, deg and mm) drawn against it and each DOF's RMS error in its title."""
    _require(kinematics, ("time_s", *(DOFS[d][0] for d in SECONDARY)), "prediction kinematics")
    if truth is not None:
        _require(truth, ("time_s", *(DOFS[d][2] for d in SECONDARY)), "truth kinematics")
    t = kinematics["time_s"].to_numpy(float)
    plt = pyplot()
    figure, axes = plt.subplots(2, 3, figsize=(13, 7.5), sharex=True)
    for ax, dof in zip(axes.flat, SECONDARY):
        column, scale, truth_column, unit = DOFS[dof]
        predicted = kinematics[column].to_numpy(float) * scale
        ax.plot(t, predicted, color="tab:blue", label="predicted")
        if truth is not None:
            tt = truth["time_s"].to_numpy(float)
            true = truth[truth_column].to_numpy(float)
            ax.plot(tt, true, "--", color="black", label="truth")
            inside = (t >= tt[0]) & (t <= tt[-1])
            rms = np.sqrt(np.mean((predicted[inside] - np.interp(t[inside], tt, true)) ** 2)) if inside.any() else np.nan
            ax.set_title(f"RMS error {rms:.3f} {unit}")
        ax.set_ylabel(GS_DISPLAY[column[len("tf_"):]][0])
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("time (s)")
    legend_ax = axes.flat[-1]
    legend_ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    legend_ax.legend(handles, labels, loc="center", frameon=False, title="tibiofemoral (Grood & Suntay)")
    figure.suptitle(title or "Load-controlled prediction: secondary tibiofemoral kinematics")
    figure.tight_layout()
    return save_png(figure, path)


def force_groups(forces: pd.DataFrame) -> dict[str, list[str]]:
    """The columns of a ``forces.csv`` (:func:`kneeflow.knee.stage.forces_table` order: bundles,
    contact pairs, muscles, then the PID actuators) by kind: ``contact`` (each pair's
    ``<pair>_<total|medial|lateral>_N``), ``ligaments``, ``muscles`` and ``actuators``."""
    pairs = [c[:-len("_total_N")] for c in forces.columns if c.endswith("_total_N")]
    contact_columns = [c for c in forces.columns if any(c.startswith(f"{p}_") for p in pairs)]
    first = forces.columns.get_loc(contact_columns[0]) if contact_columns else len(forces.columns)
    actuators = [c for c in ("quadriceps_pid_N", "rotation_pid_Nm") if c in forces.columns]
    newtons = [c for c in forces.columns if c.endswith("_N") and c not in contact_columns and c not in actuators]
    return {"contact": [c for c in contact_columns if c.endswith(("_total_N", "_medial_N", "_lateral_N"))],
            "ligaments": [c for c in newtons if forces.columns.get_loc(c) < first],
            "muscles": [c for c in newtons if forces.columns.get_loc(c) > first],
            "actuators": actuators}


def loads_figure(forces: pd.DataFrame, path: str | os.PathLike, title: str = "", min_peak_n: float = 1.0) -> Path:
    """PNG of a prediction's ``forces.csv`` over time: contact (N), ligament bundles and muscles
    (those whose peak reaches ``min_peak_n``; N) and the quadriceps PID tension."""
    _require(forces, ("time_s",), "prediction forces")
    groups = force_groups(forces)
    t = forces["time_s"].to_numpy(float)
    plt = pyplot()
    figure, axes = plt.subplots(1, 3, figsize=(16, 5.5), sharex=True)
    styles = {"total": "-", "medial": "--", "lateral": ":"}
    for column in groups["contact"]:
        pair, part = column[:-2].rsplit("_", 1)
        axes[0].plot(t, forces[column].to_numpy(float), styles[part], label=f"{pair} {part}")
    axes[0].set_ylabel("contact force (N)")
    for ax, group, label in ((axes[1], "ligaments", "ligament bundle force (N)"), (axes[2], "muscles", "muscle tension (N)")):
        shown = [c for c in groups[group] if np.nanmax(np.abs(forces[c].to_numpy(float)), initial=0.0) >= min_peak_n]
        for column in shown:
            ax.plot(t, forces[column].to_numpy(float), label=column[:-2])
        ax.set_ylabel(label)
    if "quadriceps_pid_N" in forces.columns:
        axes[2].plot(t, forces["quadriceps_pid_N"].to_numpy(float), color="black", linewidth=2.0,
                     label="quadriceps PID (< 0: on the flexors)")
    for ax in axes:
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(frameon=False, fontsize=8, ncol=2)
    figure.suptitle(title or "Load-controlled prediction: contact, ligament and muscle forces")
    figure.tight_layout()
    return save_png(figure, path)


#: prediction figure file name -> (function, the file it reads, its title for a named trial)
PREDICTION_FIGURES = {
    "tracking.png": (tracking_figure, "pid.csv", "Prediction of {label}: PID tracking"),
    "kinematics.png": (kinematics_figure, "kinematics.csv", "Prediction of {label}: secondary TF kinematics"),
    "loads.png": (loads_figure, "forces.csv", "Prediction of {label}: contact, ligament and muscle forces"),
}


def write_prediction_figures(prediction_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None,
                             trial: str = "") -> list[Path]:
    """The figures of :data:`PREDICTION_FIGURES` from a prediction folder, into ``out_dir``
    (default ``<prediction_dir>/figures``). A missing or unreadable table is one InputError."""
    return write_table_figures(prediction_dir, out_dir, PREDICTION_FIGURES, "prediction table", trial)
