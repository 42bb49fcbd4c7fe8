"""Reviewer figures of a calibration, from its files (``results/<subject>/calibration/``).

* :func:`calibration_space_figure` (``kinematics.csv``): every secondary tibiofemoral DOF over
  flexion, the measured trial against the model's initial, calibrated and cruciate-deficient runs.
  The ACL- and PCL-deficient runs bound the anterior-posterior translation an intact knee can
  show under the trial's loads: the calibration-space plot of Ali et al. (2020, J Biomech Eng 142).
* :func:`convergence_figure` (``doe.csv``): every evaluation's objective by phase (design,
  refinement, polish), failures marked, and the best so far.
* :func:`sensitivity_figure` (``sensitivity.csv``): the change of each DOF's RMS at -1 and +1 sd
  of each parameter;
* :func:`recovery_figure` (a known truth's recovery, the demo's ``validation.json``): calibrated
  values with their 95 % half-widths against the truth, the nominal values and the bounds.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError
from ..figures import GS_DISPLAY, pyplot, save_png, write_table_figures

#: how each run of ``kinematics.csv`` is drawn (others: matplotlib's colour cycle, solid)
RUN_STYLES = {
    "measured": {"color": "black", "marker": "o", "linestyle": "none", "markersize": 3.5},
    "initial": {"color": "tab:gray", "linestyle": "--"},
    "calibrated": {"color": "tab:blue", "linewidth": 2.0},
    "acl_deficient": {"color": "tab:red", "linestyle": ":"},
    "pcl_deficient": {"color": "tab:orange", "linestyle": ":"},
}
#: the secondary DOFs drawn, in panel order
SECONDARY_DOFS = ("anterior_translation_m", "internal_rotation_rad", "adduction_rad",
                  "lateral_translation_m", "superior_translation_m")
PHASE_COLOURS = {"design": "tab:gray", "refinement": "tab:blue", "polish": "tab:green"}


def _runs(kinematics: pd.DataFrame, joint: str = "tf") -> list[str]:
    """The runs of a calibration ``kinematics.csv`` (column ``<run>_<joint>_<dof>``), in file order."""
    runs = []
    for column in kinematics.columns:
        match = re.fullmatch(rf"(\w+?)_{joint}_(\w+)", column)
        if match and match.group(2) in GS_DISPLAY and match.group(1) not in runs:
            runs.append(match.group(1))
    return runs


def calibration_space_figure(kinematics: pd.DataFrame, path: str | os.PathLike, title: str = "") -> Path:
    """PNG of the secondary TF DOFs (mm, deg) over flexion (deg) for every run of ``kinematics``
    (a calibration's ``kinematics.csv``): measured points, model runs as lines."""
    runs = _runs(kinematics)
    if "flexion_deg" in kinematics.columns:
        flexion_deg = kinematics["flexion_deg"].to_numpy(float)
    elif runs:
        flexion_deg = np.degrees(kinematics[f"{runs[0]}_tf_flexion_rad"].to_numpy(float))
    else:
        flexion_deg = None
    if flexion_deg is None or not runs:
        raise InputError(None, "calibration kinematics", "columns flexion_deg and <run>_tf_<dof> "
                         "(measured, initial, calibrated, ...)", f"columns {', '.join(kinematics.columns[:6])}")
    plt = pyplot()
    figure, axes = plt.subplots(2, 3, figsize=(13, 7.5))
    for ax, dof in zip(axes.flat, SECONDARY_DOFS):
        label, scale = GS_DISPLAY[dof]
        for run in runs:
            column = f"{run}_tf_{dof}"
            if column in kinematics.columns:
                ax.plot(flexion_deg, kinematics[column].to_numpy(float) * scale, label=run.replace("_", " "),
                        **RUN_STYLES.get(run, {}))
        ax.set_xlabel("knee flexion (deg)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    legend_ax = axes.flat[-1]
    legend_ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    legend_ax.legend(handles, labels, loc="center", frameon=False, title="tibiofemoral (Grood & Suntay)")
    figure.suptitle(title or "Calibration space: measured, initial, calibrated and cruciate-deficient knees")
    figure.tight_layout()
    return save_png(figure, path)


def convergence_figure(doe: pd.DataFrame, path: str | os.PathLike, title: str = "") -> Path:
    """PNG of each evaluation's objective (log scale) by phase, failures as crosses at the top,
    and the best objective so far (a calibration's ``doe.csv``)."""
    missing = [c for c in ("evaluation", "phase", "objective") if c not in doe.columns]
    if missing:
        raise InputError(None, "calibration design table", "columns evaluation, phase, objective",
                         f"missing {', '.join(missing)}")
    evaluation = doe["evaluation"].to_numpy(float)
    objective = pd.to_numeric(doe["objective"], errors="coerce").to_numpy(float)
    ok = np.isfinite(objective) & (doe["status"].eq("ok").to_numpy() if "status" in doe.columns else True)
    plt = pyplot()
    figure, ax = plt.subplots(figsize=(9, 5))
    for phase in dict.fromkeys(doe["phase"]):
        mask = ok & doe["phase"].eq(phase).to_numpy()
        ax.plot(evaluation[mask], objective[mask], "o", markersize=4, label=f"{phase} ({mask.sum()})",
                color=PHASE_COLOURS.get(phase))
    if ok.any():
        best = np.fmin.accumulate(np.where(ok, objective, np.inf))
        shown = np.isfinite(best)
        ax.step(evaluation[shown], best[shown], where="post", color="black", label="best so far")
        failed = ~ok
        if failed.any():
            ax.plot(evaluation[failed], np.full(failed.sum(), objective[ok].max()), "x", color="tab:red",
                    label=f"failed ({failed.sum()})")
        if objective[ok].min() > 0:
            ax.set_yscale("log")
    ax.set_xlabel("evaluation")
    ax.set_ylabel("objective (sum of weight x RMS, mm and deg)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(frameon=False)
    ax.set_title(title or "Calibration: design of experiments, Bayesian refinement, polish")
    figure.tight_layout()
    return save_png(figure, path)


def sensitivity_figure(sensitivity: pd.DataFrame, path: str | os.PathLike, title: str = "") -> Path:
    """PNG of the change of each DOF's RMS (``delta_<dof>_rms_<unit>`` columns) at -1 and +1 sd of
    each parameter (a calibration's ``sensitivity.csv``), one horizontal bar chart per DOF."""
    columns = [c for c in sensitivity.columns if re.fullmatch(r"delta_\w+_rms_\w+", c)]
    if not columns or not {"parameter", "step_sd"} <= set(sensitivity.columns):
        raise InputError(None, "calibration sensitivity table", "columns parameter, step_sd, delta_<dof>_rms_<unit>",
                         f"columns {', '.join(sensitivity.columns[:6])}")
    parameters = list(dict.fromkeys(sensitivity["parameter"]))
    y = np.arange(len(parameters))
    plt = pyplot()
    figure, axes = plt.subplots(1, len(columns), figsize=(5.5 * len(columns), 0.45 * len(parameters) + 2),
                                sharey=True, squeeze=False)
    for ax, column in zip(axes[0], columns):
        for offset, (step, colour) in zip((-0.2, 0.2), ((-1, "tab:blue"), (1, "tab:orange"))):
            rows = sensitivity[sensitivity["step_sd"] == step].set_index("parameter")
            values = pd.to_numeric(rows[column], errors="coerce").reindex(parameters).to_numpy(float)
            ax.barh(y + offset, np.nan_to_num(values), height=0.38, color=colour, label=f"{step:+d} sd")
        ax.axvline(0.0, color="black", linewidth=0.8)
        dof, unit = re.fullmatch(r"delta_(\w+)_rms_(\w+)", column).groups()
        ax.set_xlabel(f"change of {dof.upper()} RMS ({unit})")
        ax.grid(alpha=0.3, axis="x")
    axes[0, 0].set_yticks(y, parameters)
    axes[0, 0].invert_yaxis()
    axes[0, -1].legend(frameon=False)
    figure.suptitle(title or "Sensitivity of the fit at ±1 sd of each parameter")
    figure.tight_layout()
    return save_png(figure, path)


def recovery_figure(recovery: dict, path: str | os.PathLike, title: str = "") -> Path:
    """PNG of a known truth's recovery (the demo's ``validation.json``,
    :func:`kneeflow.calibrate.recovery.calibration_recovery`): one row per parameter (each on its
    own axis: stiffnesses, strains and offsets have their own units) with its bounds, nominal
    (literature) value, the truth with the +-``tolerance`` band, and the calibrated value with its
    linearised 95 % half-width (blue when identifiable, grey otherwise)."""
    parameters = recovery.get("parameters") or {}
    if not parameters:
        raise InputError(None, "parameters", "the recovery summary of each calibrated parameter", "none")
    tolerance = float(recovery.get("tolerance", 0.0))
    plt = pyplot()
    figure, axes = plt.subplots(len(parameters), 1, figsize=(10, 0.9 * len(parameters) + 1.6), squeeze=False)
    for ax, (name, entry) in zip(axes[:, 0], parameters.items()):
        if entry.get("lower") is not None and entry.get("upper") is not None:
            ax.axvspan(entry["lower"], entry["upper"], color="0.92", label="bounds")
            margin = 0.25 * (entry["upper"] - entry["lower"])    # a wider half-width runs off the axis
            ax.set_xlim(entry["lower"] - margin, entry["upper"] + margin)
        if entry.get("true") is not None:
            ax.axvspan(entry["true"] - tolerance, entry["true"] + tolerance, color="tab:green", alpha=0.25,
                       label=f"truth ±{tolerance:g}")
            ax.plot(entry["true"], 0, "D", color="tab:green", label="truth")
        ax.plot(entry["nominal"], 0, "|", color="black", markersize=16, markeredgewidth=2, label="nominal")
        identifiable = bool(entry.get("identifiable"))
        half_width = entry.get("half_width_95")
        ax.errorbar(entry["calibrated"], 0, xerr=None if half_width is None else half_width, fmt="o", capsize=4,
                    color="tab:blue" if identifiable else "tab:gray",
                    label="calibrated (identifiable)" if identifiable else "calibrated (not identifiable)")
        ax.set_yticks([0], [name])
        ax.set_ylim(-1, 1)
        ax.grid(alpha=0.3, axis="x")
    handles = {}
    for ax in axes[:, 0]:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    figure.legend(handles.values(), handles.keys(), loc="lower center", ncol=len(handles), frameon=False, fontsize=9)
    figure.suptitle(title or "Recovery of the hidden truth: calibrated ±95 % half-width")
    figure.tight_layout(rect=(0, 0.06, 1, 1))
    return save_png(figure, path)


#: calibration figure file name -> (function, the file it reads, its title for a named subject)
CALIBRATION_FIGURES = {
    "calibration_space.png": (calibration_space_figure, "kinematics.csv", "Calibration space of {label}"),
    "convergence.png": (convergence_figure, "doe.csv", "Calibration of {label}: objective per evaluation"),
    "sensitivity.png": (sensitivity_figure, "sensitivity.csv", "Sensitivity of {label}'s fit at ±1 sd"),
}


def write_calibration_figures(calibration_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None,
                              subject: str = "") -> list[Path]:
    """The figures of :data:`CALIBRATION_FIGURES` from a calibration folder, into ``out_dir``
    (default ``<calibration_dir>/figures``). A missing or unreadable table is one InputError."""
    return write_table_figures(calibration_dir, out_dir, CALIBRATION_FIGURES, "calibration table", subject)
