"""Recovery of known true parameters by a calibration (the demo subject's validation).

Given the calibration's ``calibrated.yaml`` and ``sensitivity.csv`` and the truth (the demo
generator's ``ligament_properties.json``: true reference strains per bundle, the measurement
noise), :func:`calibration_recovery` reports

* the calibrated RMS per DOF against the measured kinematics as a multiple of the noise (a fit
  at the noise level gives ~1; the target is <= 1.2);
* per parameter: true and calibrated value, error, and whether the data can identify it, as
  the calibration's own linearised analysis (``identifiability.csv``,
  :mod:`kneeflow.calibrate.identifiability`) decides: the 95 % half-width of the estimate,
  correlations included, within the stated multiple of the parameter's sd. Identifiable
  parameters should be recovered within ``tolerance``; the others are reported as not
  identifiable, with their errors, and do not count against the recovery. The objective's rise
  at +-1 sd (``sensitivity.csv``) is reported beside it: a one-at-a-time view that misses
  parameters trading off against each other (the demo's PCLal and LCL);
* per parameter combination (``identifiable_combinations.csv``, where given): the error of the
  combination sum_j v_j theta_j / sd_j against the truth's, in sd, and whether an identifiable
  combination is recovered within ``tolerance`` (in the units of its parameters: the error in sd
  times the largest sd among the parameters it weighs).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from ..errors import InputError
from ..provenance import provenance, write_json
from .identifiability import COMBINATION_META_COLUMNS, COMBINATION_WEIGHT
from .trial import DOFS


def _read(path, what: str):
    path = Path(path)
    if not path.is_file():
        raise InputError(path, what, "an existing file", "no such file")
    if path.suffix == ".csv":
        return pd.read_csv(path)
    text = path.read_text()
    return json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)


def _true_value(name: str, entry: dict, truth: dict):
    bundle, prop = name.split(".", 1)
    if prop in ("reference_strain", "reference_stretch"):
        true = truth.get("reference_strain", {}).get(bundle)
        if true is None:
            return None
        return float(true) + (1.0 if prop == "reference_stretch" else 0.0)
    if prop == "stiffness":
        return float(entry["nominal"])          # the generator keeps the atlas stiffness
    return 0.0                                  # attachment offsets: the truth is not moved


def combination_recovery(calibrated: dict, combinations: pd.DataFrame, truth: dict, tolerance: float = 0.02) -> list[dict]:
    """Per row of ``identifiable_combinations.csv``: its coefficients, half-width, whether it is
    identifiable, and its error against the truth (module docstring; None where a parameter it
    involves has no known true value)."""
    out = []
    for _, row in combinations.iterrows():
        coefficients = {name: float(row[name]) for name in combinations.columns if name not in COMBINATION_META_COLUMNS}
        unknown = [name for name in coefficients if name not in calibrated["parameters"]]
        if unknown:
            raise InputError(None, f"identifiable_combinations.csv: {unknown[0]}", "a calibrated parameter", "unknown")
        error_sd = 0.0
        for name, c in coefficients.items():
            entry = calibrated["parameters"][name]
            true = _true_value(name, entry, truth)
            if true is None and abs(c) >= 1e-6:
                error_sd = None
                break
            if true is not None:
                error_sd += c * (float(entry["value"]) - true) / float(entry["sd"])
        weighed = [name for name, c in coefficients.items() if abs(c) >= COMBINATION_WEIGHT]
        scale = max(float(calibrated["parameters"][name]["sd"]) for name in weighed) if weighed else 0.0
        half = float(row["half_width_95_sd"])
        out.append({"combination": int(row["combination"]), "coefficients": coefficients,
                    "half_width_95_sd": half, "identifiable": bool(row["identifiable"]),
                    "note": "" if pd.isna(row["note"]) else str(row["note"]),
                    "error_sd": error_sd,
                    "error": None if error_sd is None else error_sd * scale,
                    "recovered": None if error_sd is None else bool(abs(error_sd) * scale <= tolerance),
                    "error_within_half_width": None if error_sd is None else bool(abs(error_sd) <= half)})
    return out


def calibration_recovery(calibrated: dict, sensitivity: pd.DataFrame, identifiability: pd.DataFrame, truth: dict,
                         tolerance: float = 0.02, rms_limit: float = 1.2,
                         combinations: pd.DataFrame | None = None) -> dict:
    """The recovery summary (see the module docstring)."""
    noise = truth["trial"]["noise"]
    sigma = {d: (noise["rotation_deg"] if DOFS[d][1] == "deg" else noise["translation_mm"]) for d in calibrated["dofs"]}
    fit = {}
    for d in calibrated["dofs"]:
        key = f"{d}_rms_{DOFS[d][1]}"
        rms = float(calibrated["rms"][key])
        fit[d] = {"rms": rms, "unit": DOFS[d][1], "noise": sigma[d], "ratio_to_noise": rms / sigma[d],
                  "within_limit": bool(rms / sigma[d] <= rms_limit)}
    table = identifiability.set_index("parameter")
    parameters = {}
    for name, entry in calibrated["parameters"].items():
        if name not in table.index:
            raise InputError(None, f"identifiability.csv: {name}", "a row per calibrated parameter", "missing")
        row = table.loc[name]
        true = _true_value(name, entry, truth)
        rows = sensitivity[(sensitivity["parameter"] == name) & (sensitivity["status"] == "ok")]
        moved = rows[np.abs(rows["value"] - float(entry["value"])) > 1e-12]
        error = None if true is None else float(entry["value"]) - true
        parameters[name] = {
            "true": true, "calibrated": float(entry["value"]), "nominal": float(entry["nominal"]),
            "lower": float(entry["lower"]) if "lower" in entry else None,
            "upper": float(entry["upper"]) if "upper" in entry else None,
            "error": error, "identifiable": bool(row["identifiable"]),
            "half_width_95": float(row["half_width_95"]), "standard_error": float(row["standard_error"]),
            "standard_error_alone": float(row["standard_error_alone"]),
            "strongest_correlation": None if pd.isna(row["strongest_correlation"]) else float(row["strongest_correlation"]),
            "correlated_with": "" if pd.isna(row["correlated_with"]) else str(row["correlated_with"]),
            "slope_change": (float(row["slope_change"]) if "slope_change" in row.index and not pd.isna(row["slope_change"])
                             else None),
            "note": "" if "note" not in row.index or pd.isna(row["note"]) else str(row["note"]),
            "objective_rise_at_1sd": [float(x) for x in moved["delta_objective"]], "sd": float(entry["sd"]),
            "recovered": None if error is None else bool(abs(error) <= tolerance),
            "error_within_half_width": None if error is None else bool(abs(error) <= float(row["half_width_95"])),
        }
    identified = {k: v for k, v in parameters.items() if v["identifiable"] and v["error"] is not None}
    within = float(identifiability["within_sd"].iloc[0]) if "within_sd" in identifiability.columns else None
    combined = combination_recovery(calibrated, combinations, truth, tolerance) if combinations is not None else []
    identified_combinations = [c for c in combined if c["identifiable"] and c["error"] is not None]
    return {
        "fit": fit,
        "fit_within_limit": all(v["within_limit"] for v in fit.values()),
        "rms_limit_x_noise": rms_limit,
        "parameters": parameters,
        "identifiable": sorted(identified),
        "not_identifiable": sorted(set(parameters) - set(identified)),
        "identifiable_recovered": all(v["recovered"] for v in identified.values()) if identified else None,
        "combinations": combined,
        "identifiable_combinations": [c["combination"] for c in identified_combinations],
        "identifiable_combinations_recovered": (all(c["recovered"] for c in identified_combinations)
                                                if identified_combinations else None),
        "tolerance": tolerance,
        "identifiability_rule": ("the calibration's linearised 95 % half-width (Fisher information of the "
                                 "+-1 sd runs, residual noise from the fit or calibration.measurement_noise, "
                                 "whichever is larger, correlations included) is at most "
                                 f"{within if within is not None else 'calibration.identifiable_within_sd'} x "
                                 "the parameter's sd (identifiability.csv); a parameter left at a bound is not "
                                 "identifiable, and where it has no effect there neither are the others "
                                 "(conditional on it); nor is one whose -1 sd and +1 sd slopes differ by more "
                                 "than half their mean (slope_change: not linear over +-1 sd); a combination "
                                 "(identifiable_combinations.csv: an eigen-direction of the information in "
                                 "units of sd) likewise, with its half-width in sd"),
    }


def write_recovery(calibrated_yaml, sensitivity_csv, identifiability_csv, truth_json, out_json,
                   tolerance: float = 0.02, combinations_csv=None) -> dict:
    """Read the four files (five with ``combinations_csv``, the calibration's
    ``identifiable_combinations.csv``), write the summary (with provenance) to ``out_json``;
    return it."""
    calibrated = _read(calibrated_yaml, "calibrated parameters")
    sensitivity = _read(sensitivity_csv, "sensitivity table")
    identifiability = _read(identifiability_csv, "identifiability table")
    truth = _read(truth_json, "true ligament properties")
    combinations = None
    if combinations_csv is not None:
        combinations = _read(combinations_csv, "identifiable combinations table")
        for column in COMBINATION_META_COLUMNS[:3]:           # the note may be empty
            if column not in combinations.columns:
                raise InputError(combinations_csv, column, "the calibration's identifiable_combinations.csv column",
                                 "missing")
    for key in ("parameters", "rms", "dofs"):
        if key not in (calibrated or {}):
            raise InputError(calibrated_yaml, key, "the calibration's calibrated.yaml", "missing")
    for column in ("parameter", "identifiable", "half_width_95"):
        if column not in identifiability.columns:
            raise InputError(identifiability_csv, column, "the calibration's identifiability.csv column", "missing")
    summary = calibration_recovery(calibrated, sensitivity, identifiability, truth, tolerance,
                                   combinations=combinations)
    summary["provenance"] = provenance({"tolerance": tolerance}, {
        "calibrated": calibrated_yaml, "sensitivity": sensitivity_csv, "identifiability": identifiability_csv,
        **({"combinations": combinations_csv} if combinations_csv is not None else {}), "truth": truth_json})
    write_json(out_json, summary)
    return summary
