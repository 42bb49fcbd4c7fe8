"""Prediction errors against a known truth (the demo subject's validation of stage 4).

:func:`prediction_errors` compares a prediction's ``kinematics.csv`` and ``forces.csv`` with the
truth's Grood & Suntay kinematics (``tf_*_deg`` / ``tf_*_mm`` columns) and forces
(``knee_contact_total_N``), the truth interpolated at the prediction's times:

* RMS per tibiofemoral DOF (deg, mm): flexion and internal rotation (what the controllers track),
  anterior, medial-lateral, superior translation and varus-valgus (what the model predicts);
* the TF contact force RMS error as a fraction of the truth's peak.

Targets (issue, demo lunge): secondary kinematics within 1 mm (AP, ML, SI) and 1 deg (VV) RMS;
TF contact within 5 % of its peak; tracking within 1 deg (flexion, IE).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError
from ..provenance import provenance, write_json

#: DOF -> (prediction column, scale to the unit, truth column, unit)
DOFS = {
    "flexion": ("tf_flexion_rad", np.rad2deg(1.0), "tf_flexion_deg", "deg"),
    "internal_rotation": ("tf_internal_rotation_rad", np.rad2deg(1.0), "tf_internal_rotation_deg", "deg"),
    "varus_valgus": ("tf_adduction_rad", np.rad2deg(1.0), "tf_adduction_deg", "deg"),
    "anterior": ("tf_anterior_translation_m", 1e3, "tf_anterior_translation_mm", "mm"),
    "medial_lateral": ("tf_lateral_translation_m", 1e3, "tf_lateral_translation_mm", "mm"),
    "superior": ("tf_superior_translation_m", 1e3, "tf_superior_translation_mm", "mm"),
}


def _read(path, what: str) -> pd.DataFrame:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, what, "an existing CSV", "no such file")
    return pd.read_csv(path)


def prediction_errors(kinematics: pd.DataFrame, forces: pd.DataFrame, truth_kinematics: pd.DataFrame,
                      truth_forces: pd.DataFrame, translation_mm: float = 1.0, rotation_deg: float = 1.0,
                      contact_of_peak: float = 0.05) -> dict:
    """The error summary (module docstring) with the limits ``translation_mm`` and
    ``rotation_deg`` (RMS per DOF) and ``contact_of_peak`` (TF contact RMS / peak); the
    prediction's rows outside the truth's time span are left out."""
    for table, column, name in ((kinematics, "time_s", "prediction kinematics"), (forces, "time_s", "prediction forces"),
                                (truth_kinematics, "time_s", "truth kinematics"), (truth_forces, "time_s", "truth forces")):
        if column not in table.columns:
            raise InputError(None, f"{name}: {column}", "a time column", "missing")
    t = kinematics["time_s"].to_numpy(float)
    tt = truth_kinematics["time_s"].to_numpy(float)
    inside = (t >= tt[0] - 1e-9) & (t <= tt[-1] + 1e-9)
    if inside.sum() < 2:
        raise InputError(None, "prediction time_s", f"times within the truth's {tt[0]:g}-{tt[-1]:g} s",
                         f"{t[0]:g}-{t[-1]:g} s")
    out = {"frames": int(inside.sum()), "window_s": [float(t[inside][0]), float(t[inside][-1])], "dofs": {}}
    for dof, (column, scale, truth_column, unit) in DOFS.items():
        limit = rotation_deg if unit == "deg" else translation_mm
        predicted = kinematics[column].to_numpy(float)[inside] * scale
        true = np.interp(t[inside], tt, truth_kinematics[truth_column].to_numpy(float))
        rms = float(np.sqrt(np.mean((predicted - true) ** 2)))
        out["dofs"][dof] = {"rms": rms, "unit": unit, "limit": limit, "within_limit": bool(rms <= limit),
                            "max_abs": float(np.max(np.abs(predicted - true)))}
    tf = forces["knee_contact_total_N"].to_numpy(float)[inside]
    true_tf = np.interp(t[inside], truth_forces["time_s"].to_numpy(float),
                        truth_forces["knee_contact_total_N"].to_numpy(float))
    peak = float(np.max(true_tf))
    rms = float(np.sqrt(np.mean((tf - true_tf) ** 2)))
    out["tf_contact"] = {"rms_n": rms, "truth_peak_n": peak, "predicted_peak_n": float(np.max(tf)),
                         "rms_of_peak": rms / peak if peak > 0 else None, "limit_of_peak": contact_of_peak,
                         "within_limit": bool(peak > 0 and rms / peak <= contact_of_peak)}
    secondary = ("varus_valgus", "anterior", "medial_lateral", "superior")
    out["secondary_within_limits"] = all(out["dofs"][d]["within_limit"] for d in secondary)
    out["tracking_within_limits"] = all(out["dofs"][d]["within_limit"] for d in ("flexion", "internal_rotation"))
    return out


def write_prediction_validation(kinematics_csv, forces_csv, truth_kinematics_csv, truth_forces_csv, out_json,
                                translation_mm: float = 1.0, rotation_deg: float = 1.0,
                                contact_of_peak: float = 0.05) -> dict:
    """Read the four tables, write the summary (with provenance) to ``out_json``; return it."""
    limits = {"translation_mm": translation_mm, "rotation_deg": rotation_deg, "contact_of_peak": contact_of_peak}
    summary = prediction_errors(_read(kinematics_csv, "prediction kinematics"), _read(forces_csv, "prediction forces"),
                                _read(truth_kinematics_csv, "truth kinematics"), _read(truth_forces_csv, "truth forces"),
                                **limits)
    summary["provenance"] = provenance(limits, {"kinematics": kinematics_csv, "forces": forces_csv,
                                            "truth_kinematics": truth_kinematics_csv, "truth_forces": truth_forces_csv})
    write_json(out_json, summary)
    return summary
