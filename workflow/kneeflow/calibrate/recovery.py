"""Recovery of known true parameters by a calibration (the demo subject's validation).

Given the calibration's ``calibrated.yaml`` and ``sensitivity.csv`` and the truth (the demo
generator's ``ligament_properties.json``: true reference strains per bundle, the measurement
noise), :func:`calibration_recovery` reports

* the calibrated RMS per DOF against the measured kinematics as a multiple of the noise (a fit
  at the noise level gives ~1; the target is <= 1.2);
* per parameter: true and calibrated value, error, and whether the data can identify it: the
  sensitivity analysis must show that a +-1 sd step raises the objective by more than twice the
  objective's own sampling scatter, ``sqrt(sum_d (w_d sigma_d)^2 / (2 n))`` for n frames of
  Gaussian noise sigma_d (the SD of an RMS estimate of n residuals is ~ sigma / sqrt(2 n)).
  Identifiable parameters should be recovered within ``tolerance``; the others are reported as
  not identifiable, with their errors, and do not count against the recovery.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from ..errors import InputError
from ..provenance import provenance, write_json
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


def calibration_recovery(calibrated: dict, sensitivity: pd.DataFrame, truth: dict, tolerance: float = 0.02,
                         rms_limit: float = 1.2) -> dict:
    """The recovery summary (see the module docstring)."""
    noise = truth["trial"]["noise"]
    n = int(truth["trial"]["frames"])
    sigma = {d: (noise["rotation_deg"] if DOFS[d][1] == "deg" else noise["translation_mm"]) for d in calibrated["dofs"]}
    weights = {d: float((calibrated.get("weights") or {}).get(d, 1.0)) for d in calibrated["dofs"]}
    scatter = float(np.sqrt(sum((weights[d] * sigma[d]) ** 2 for d in sigma) / (2 * n)))
    threshold = 2.0 * scatter
    fit = {}
    for d in calibrated["dofs"]:
        key = f"{d}_rms_{DOFS[d][1]}"
        rms = float(calibrated["rms"][key])
        fit[d] = {"rms": rms, "unit": DOFS[d][1], "noise": sigma[d], "ratio_to_noise": rms / sigma[d],
                  "within_limit": bool(rms / sigma[d] <= rms_limit)}
    parameters = {}
    for name, entry in calibrated["parameters"].items():
        true = _true_value(name, entry, truth)
        rows = sensitivity[(sensitivity["parameter"] == name) & (sensitivity["status"] == "ok")]
        moved = rows[np.abs(rows["value"] - float(entry["value"])) > 1e-12]
        rises = [float(x) for x in moved["delta_objective"]]
        identifiable = bool(rises) and min(rises) >= threshold
        error = None if true is None else float(entry["value"]) - true
        parameters[name] = {
            "true": true, "calibrated": float(entry["value"]), "nominal": float(entry["nominal"]),
            "error": error, "identifiable": identifiable,
            "objective_rise_at_1sd": rises, "sd": float(entry["sd"]),
            "recovered": None if error is None else bool(abs(error) <= tolerance),
        }
    identified = {k: v for k, v in parameters.items() if v["identifiable"] and v["error"] is not None}
    return {
        "fit": fit,
        "fit_within_limit": all(v["within_limit"] for v in fit.values()),
        "rms_limit_x_noise": rms_limit,
        "parameters": parameters,
        "identifiable": sorted(identified),
        "not_identifiable": sorted(set(parameters) - set(identified)),
        "identifiable_recovered": all(v["recovered"] for v in identified.values()) if identified else None,
        "tolerance": tolerance,
        "identifiability_rule": (f"a +-1 sd step raises the objective by >= {threshold:.4g} (2 x the objective's "
                                 f"sampling scatter {scatter:.4g} for {n} frames of the stated noise)"),
    }


def write_recovery(calibrated_yaml, sensitivity_csv, truth_json, out_json, tolerance: float = 0.02) -> dict:
    """Read the three files, write the summary (with provenance) to ``out_json``; return it."""
    calibrated = _read(calibrated_yaml, "calibrated parameters")
    sensitivity = _read(sensitivity_csv, "sensitivity table")
    truth = _read(truth_json, "true ligament properties")
    for key in ("parameters", "rms", "dofs"):
        if key not in (calibrated or {}):
            raise InputError(calibrated_yaml, key, "the calibration's calibrated.yaml", "missing")
    summary = calibration_recovery(calibrated, sensitivity, truth, tolerance)
    summary["provenance"] = provenance({"tolerance": tolerance}, {"calibrated": calibrated_yaml,
                                                                  "sensitivity": sensitivity_csv, "truth": truth_json})
    write_json(out_json, summary)
    return summary
