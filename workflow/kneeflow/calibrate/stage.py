"""The calibration stage as files (``results/<subject>/calibration/``):

* ``doe.csv``: one row per evaluation (phase design or refinement, parameters, objective, RMS per
  DOF, wall time, status and message of a failed point);
* ``calibrated.yaml``: the best parameters with provenance (bounds, objective, RMS, evaluations);
* ``sensitivity.csv``: the change of each DOF's RMS and of peak contact and bundle forces at +-1 sd
  of each parameter;
* ``kinematics.csv``: measured, initial (model values), calibrated, ACL- and PCL-deficient
  Grood & Suntay coordinates per frame;
* ``qc.json``: best objective, evaluations, failures, convergence history, timing, settings.

Written to a staging folder and moved into place only when the whole calibration succeeded.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np
import yaml

from ..errors import InputError
from ..knee.equilibrium import EquilibriumSettings
from ..provenance import provenance, staged_directory, to_jsonable, write_json
from .calibrate import CalibrationSettings, KneeSpec, cached_knee, calibrate
from .design import DesignFailed, doe_table
from .measured import read_measured_kinematics
from .parameters import parameter_space
from .trial import TrialLoads, read_muscle_forces

SECTION_KEYS = {"parameters", "design_points", "refinement_calls", "batch", "seed", "workers", "dofs", "weights",
                "frame_stride", "max_failed_fraction", "contact", "derived_meshes", "posture", "activation",
                "gravity", "equilibrium", "fe"}


def _settings(section: dict) -> CalibrationSettings:
    unknown = sorted(set(section) - SECTION_KEYS)
    if unknown:
        raise InputError(None, f"calibration config: {', '.join(unknown)}", f"only {', '.join(sorted(SECTION_KEYS))}")
    kwargs = {}
    for key, kind, low in (("design_points", int, 2), ("refinement_calls", int, 0), ("batch", int, 1),
                           ("seed", int, 0), ("workers", int, 1)):
        if key in section:
            value = section[key]
            if not isinstance(value, int) or value < low:
                raise InputError(None, f"calibration.{key}", f"an integer >= {low}", repr(value))
            kwargs[key] = value
    if "dofs" in section:
        kwargs["dofs"] = tuple(section["dofs"])
    if "weights" in section:
        kwargs["weights"] = {k: float(v) for k, v in dict(section["weights"]).items()}
    if "max_failed_fraction" in section:
        value = float(section["max_failed_fraction"])
        if not 0 <= value < 1:
            raise InputError(None, "calibration.max_failed_fraction", "a fraction in [0, 1)", value)
        kwargs["max_failed_fraction"] = value
    return CalibrationSettings(**kwargs)


def _knee_spec(knee_path: Path, section: dict, geometry_dir) -> KneeSpec:
    derived = tuple((m, d["offset_of"], float(d["offset_m"])) for m, d in (section.get("derived_meshes") or {}).items())
    contact = section.get("contact", "ef")
    contact = tuple(sorted(contact.items())) if isinstance(contact, dict) else contact
    fe = tuple(sorted((section.get("fe") or {}).items()))
    return KneeSpec(str(knee_path), contact, str(geometry_dir) if geometry_dir else None, derived, fe)


def _trial_loads(loads_path, section: dict) -> TrialLoads:
    """The trial's loads: a muscle_forces.csv, or 'none' (muscles at ``activation``)."""
    kwargs = {"activation": float(section.get("activation", 0.02)), "gravity": bool(section.get("gravity", True)),
              "posture": dict(section.get("posture") or {})}
    if loads_path is None or str(loads_path).lower() == "none":
        return TrialLoads(**kwargs)
    return read_muscle_forces(loads_path, **kwargs)


def run_calibration(knee_path, trial_path, loads_path, out_dir, config_section: dict | None = None,
                    geometry_dir=None) -> dict:
    """Calibrate the knee at ``knee_path`` (.osim) to the trial; write the files into ``out_dir``."""
    section = dict(config_section or {})
    settings = _settings(section)
    knee_path, out_dir = Path(knee_path), Path(out_dir)
    if not knee_path.is_file():
        raise InputError(knee_path, "--knee", "an existing .osim knee model", "no such file")
    spec = _knee_spec(knee_path, section, geometry_dir)
    t0 = time.perf_counter()
    knee = cached_knee(spec)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        measured = read_measured_kinematics(trial_path, knee)
    read_warnings = [str(w.message) for w in caught] + list(measured.warnings)
    loads = _trial_loads(loads_path, section)
    stride = int(section.get("frame_stride", 1))
    if stride < 1:
        raise InputError(None, "calibration.frame_stride", "an integer >= 1", stride)
    settings.frames = tuple(range(0, measured.n_frames, stride))
    parameters = parameter_space(section.get("parameters") or [], knee)
    equilibrium = EquilibriumSettings(**section.get("equilibrium", {}))
    try:
        result = calibrate(spec, measured, loads, parameters, settings, equilibrium)
    except DesignFailed as exc:
        raise InputError(trial_path, "calibration", "design points whose simulations converge", str(exc)) from None
    wall = time.perf_counter() - t0
    doe = doe_table(result.evaluations)
    found = result.best
    calibrated = {
        "parameters": {p.name: {"value": found.values[p.name], "nominal": p.nominal, "lower": p.lower,
                                "upper": p.upper, "sd": p.sd} for p in result.parameters},
        "objective": found.result["objective"],
        "rms": {k: v for k, v in found.result.items() if k != "objective"},
        "initial": result.initial,
        "dofs": list(settings.dofs), "weights": settings.weights,
        "evaluations": len(result.evaluations),
        "provenance": provenance(section, {"knee": knee_path, "trial": trial_path,
                                           **({"loads": loads_path} if loads.source else {})}),
    }
    qc = {"best_objective": found.result["objective"], "initial": result.initial,
          "evaluations": len(result.evaluations), "failed": int((doe["status"] == "failed").sum()),
          "history_best_objective": result.history, "wall_s": wall,
          "frames": list(settings.frames), "warnings": read_warnings,
          "settings": to_jsonable({k: getattr(settings, k) for k in settings.__dataclass_fields__}),
          "provenance": calibrated["provenance"]}
    with staged_directory(out_dir) as tmp:
        doe.to_csv(tmp / "doe.csv", index=False, float_format="%.9g")
        (tmp / "calibrated.yaml").write_text(yaml.safe_dump(to_jsonable(calibrated), sort_keys=False))
        result.sensitivity.to_csv(tmp / "sensitivity.csv", index=False, float_format="%.6g")
        result.kinematics.to_csv(tmp / "kinematics.csv", index=False, float_format="%.9g")
        write_json(tmp / "qc.json", qc)
    return qc


def read_calibrated(path) -> dict[str, float]:
    """{parameter name: value} from a ``calibrated.yaml``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "--params", "an existing calibrated.yaml", "no such file")
    try:
        data = yaml.safe_load(path.read_text()) or {}
        return {name: float(entry["value"]) for name, entry in data["parameters"].items()}
    except (yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError):
        raise InputError(path, "parameters", "the calibration's calibrated.yaml (parameters: {name: {value: ...}})",
                         "unreadable") from None


def run_trial_simulation(knee_path, params_path, trial_path, loads_path, out_dir, config_section: dict | None = None,
                         geometry_dir=None) -> dict:
    """Any trial with given parameters (``kneeflow knee simulate``): the knee stage's files
    (kinematics.csv with the measured columns alongside, forces.csv, pressure maps, qc.json with
    the RMS per DOF)."""
    from ..knee.stage import forces_table, kinematics_table, write_pressure_maps
    from .parameters import apply_parameters
    from .trial import DOFS, kinematic_error, simulate_trial

    section = dict(config_section or {})
    knee_path = Path(knee_path)
    if not knee_path.is_file():
        raise InputError(knee_path, "--knee", "an existing .osim knee model", "no such file")
    knee = _knee_spec(knee_path, section, geometry_dir).build()
    values = read_calibrated(params_path) if params_path and str(params_path).lower() != "none" else {}
    knee = apply_parameters(knee, values)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        measured = read_measured_kinematics(trial_path, knee)
    loads = _trial_loads(loads_path, section)
    stride = int(section.get("frame_stride", 1))
    frames = np.arange(0, measured.n_frames, stride)
    result = simulate_trial(knee, measured, loads, EquilibriumSettings(**section.get("equilibrium", {})), frames)
    dofs = tuple(d for d in section.get("dofs", tuple(DOFS)) if DOFS[d][0] in measured.tibiofemoral)
    error = kinematic_error(knee, result, measured, frames, dofs)
    kin = kinematics_table(knee, result)
    for column, v in measured.tibiofemoral.items():
        kin[f"measured_tf_{column}"] = v[frames]
    qc = {"simulation": "trial", "frames": len(frames), "converged": [bool(s.converged) for s in result.states],
          "error": error, "parameters": values, "warnings": [str(w.message) for w in caught] + measured.warnings,
          "seconds_per_frame": result.seconds,
          "provenance": provenance(section, {"knee": knee_path, "trial": trial_path,
                                             **({"params": params_path} if values else {}),
                                             **({"loads": loads_path} if loads.source else {})})}
    with staged_directory(out_dir, subdirs=("pressure",)) as tmp:
        kin.to_csv(tmp / "kinematics.csv", index=False, float_format="%.9g")
        forces_table(knee, result).to_csv(tmp / "forces.csv", index=False, float_format="%.6g")
        qc["pressure_maps"] = write_pressure_maps(knee, result, [len(frames) - 1], tmp / "pressure")
        write_json(tmp / "qc.json", qc)
    return qc
