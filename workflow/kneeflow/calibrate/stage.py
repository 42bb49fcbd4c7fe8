"""The calibration stage as files (``results/<subject>/calibration/``):

* ``doe.csv``: one row per evaluation (phase design or refinement, parameters, objective, RMS per
  DOF, wall time, status and message of a failed point);
* ``calibrated.yaml``: the best parameters with provenance (bounds, objective, RMS, evaluations);
* ``identifiability.csv``: linearised standard errors, correlations and identifiability of the
  parameters (:mod:`kneeflow.calibrate.identifiability`);
* ``identifiable_combinations.csv``: the parameter combinations the data identify (eigen-directions
  of the information in units of the parameters' sd), with their half-widths;
* ``sensitivity.csv``: the change of each DOF's RMS and of peak contact and bundle forces at +-1 sd
  of each parameter;
* ``kinematics.csv``: measured, initial (model values), calibrated, ACL- and PCL-deficient
  Grood & Suntay coordinates per frame;
* ``qc.json``: best objective, evaluations, failures, convergence history, timing, settings.

Written to a staging folder and moved into place only when the whole calibration succeeded.
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from ..errors import InputError
from ..knee.equilibrium import EquilibriumSettings, equilibrium_settings
from ..provenance import provenance, staged_directory, to_jsonable, write_json
from ..knee.spec import KneeSpec, cached_knee, knee_spec_from_config
from .calibrate import CalibrationSettings, calibrate, design_chunk
from .design import DesignFailed, Evaluation, InitialModelFailed, doe_table
from .measured import read_measured_kinematics
from .parameters import parameter_space
from .trial import DOFS, TrialLoads, read_muscle_forces

log = logging.getLogger("kneeflow.calibrate")

SECTION_KEYS = {"parameters", "design_points", "refinement_calls", "polish_iterations", "polish_starts", "batch",
                "seed", "workers", "dofs", "weights", "frame_stride", "max_failed_fraction", "identifiable_within_sd",
                "measurement_noise", "contact", "derived_meshes", "posture", "activation", "gravity", "equilibrium", "fe", "ef",
                "points_per_job"}            # the workflow's design chunking (rules/calibrate.smk)


def settings_from_config(section: dict) -> CalibrationSettings:
    """The search settings of a ``calibration:`` config section (checked: unknown keys, ranges)."""
    unknown = sorted(set(section) - SECTION_KEYS)
    if unknown:
        raise InputError(None, f"calibration config: {', '.join(unknown)}", f"only {', '.join(sorted(SECTION_KEYS))}")
    kwargs = {}
    for key, kind, low in (("design_points", int, 2), ("refinement_calls", int, 0), ("polish_iterations", int, 0),
                           ("polish_starts", int, 1), ("batch", int, 1), ("seed", int, 0), ("workers", int, 1)):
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
    if "identifiable_within_sd" in section:
        value = float(section["identifiable_within_sd"])
        if not 0 < value <= 10:
            raise InputError(None, "calibration.identifiable_within_sd", "a number in (0, 10]", value)
        kwargs["identifiable_within_sd"] = value
    if section.get("measurement_noise") is not None:
        noise = section["measurement_noise"]
        if not isinstance(noise, dict):
            raise InputError(None, "calibration.measurement_noise", "a mapping DOF -> noise sd (mm, deg)", repr(noise))
        kwargs["measurement_noise"] = {}
        for dof, value in noise.items():
            if dof not in DOFS:
                raise InputError(None, f"calibration.measurement_noise.{dof}", f"one of {', '.join(DOFS)}")
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 100:
                raise InputError(None, f"calibration.measurement_noise.{dof}", "a number in [0, 100] (mm or deg)",
                                 repr(value))
            kwargs["measurement_noise"][dof] = float(value)
    return CalibrationSettings(**kwargs)


def trial_loads_from_config(loads_path, section: dict) -> TrialLoads:
    """The trial's loads: a muscle_forces.csv, or 'none' (muscles at ``activation``)."""
    kwargs = {"activation": float(section.get("activation", TrialLoads.activation)),
              "gravity": bool(section.get("gravity", TrialLoads.gravity)), "posture": dict(section.get("posture") or {})}
    if loads_path is None or str(loads_path).lower() == "none":
        return TrialLoads(**kwargs)
    return read_muscle_forces(loads_path, **kwargs)


@dataclass
class CalibrationProblem:
    """Everything a calibration run needs, read and checked from the files and the config."""

    spec: KneeSpec
    knee: object
    measured: object
    loads: TrialLoads
    parameters: list
    settings: CalibrationSettings
    equilibrium: EquilibriumSettings
    warnings: list


def calibration_problem(knee_path, trial_path, loads_path, section: dict, geometry_dir=None) -> CalibrationProblem:
    """Read the knee, the measured trial and the loads; check the config section."""
    settings = settings_from_config(section)
    knee_path = Path(knee_path)
    if not knee_path.is_file():
        raise InputError(knee_path, "--knee", "an existing .osim knee model", "no such file")
    spec = knee_spec_from_config(knee_path, section, geometry_dir)
    knee = cached_knee(spec)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        measured = read_measured_kinematics(trial_path, knee)
    read_warnings = [str(w.message) for w in caught] + list(measured.warnings)
    loads = trial_loads_from_config(loads_path, section)
    stride = int(section.get("frame_stride", 1))
    if stride < 1:
        raise InputError(None, "calibration.frame_stride", "an integer >= 1", stride)
    settings.frames = tuple(range(0, measured.n_frames, stride))
    parameters = parameter_space(section.get("parameters") or [], knee)
    equilibrium = equilibrium_settings(section.get("equilibrium"), "calibration.equilibrium")
    return CalibrationProblem(spec, knee, measured, loads, parameters, settings, equilibrium, read_warnings)


def run_design_chunk(knee_path, trial_path, loads_path, out_csv, chunk: int, chunks: int,
                     config_section: dict | None = None, geometry_dir=None) -> pd.DataFrame:
    """Evaluate design chunk ``chunk`` of ``chunks`` (:func:`~kneeflow.calibrate.calibrate.design_chunk`)
    and write its ``doe.csv`` rows (``evaluation``: the point's index in the whole design)."""
    problem = calibration_problem(knee_path, trial_path, loads_path, dict(config_section or {}), geometry_dir)
    done = design_chunk(problem.spec, problem.measured, problem.loads, problem.parameters, problem.settings,
                        chunk, chunks, problem.equilibrium)
    table = doe_table(done)
    table["evaluation"] = chunk + chunks * np.arange(len(table))
    out_csv = Path(out_csv)
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    partial = out_csv.with_name(f".{out_csv.name}.partial")
    table.to_csv(partial, index=False, float_format="%.17g")
    partial.replace(out_csv)
    return table


def read_design_chunks(paths, parameters, settings: CalibrationSettings) -> list[Evaluation]:
    """The design's evaluations from the chunk tables, in design order; every point checked
    against the design these settings make (a table from other bounds or seed is an error)."""
    from .design import latin_hypercube

    frames = []
    for path in paths:
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "design chunk", "a design chunk table (rule calibration_design)", "no such file")
        frames.append(pd.read_csv(path, keep_default_na=False, na_values=[""]))
    table = pd.concat(frames, ignore_index=True).sort_values("evaluation")
    names = [p.name for p in parameters]
    points = latin_hypercube(parameters, settings.design_points, settings.seed)
    if sorted(table["evaluation"]) != list(range(settings.design_points)) or not set(names) <= set(table.columns):
        raise InputError(paths[0], "design chunks", f"the {settings.design_points} design points of parameters "
                         f"{', '.join(names)}", f"{len(table)} rows, columns {', '.join(table.columns[:8])}")
    if not np.allclose(table[names].to_numpy(float), points[table["evaluation"].to_numpy(int)], rtol=1e-12, atol=0):
        raise InputError(paths[0], "design chunks", "points of the design the current bounds and seed make",
                         "other points (stale tables)")
    out = []
    for _, row in table.iterrows():
        ok = row["status"] == "ok"
        result = ({k: float(row[k]) for k in table.columns if k == "objective" or "_rms_" in k} if ok else {})
        out.append(Evaluation({n: float(row[n]) for n in names}, "design", result,
                              None if ok else str(row["message"]), float(row["wall_s"])))
    return out


def run_calibration(knee_path, trial_path, loads_path, out_dir, config_section: dict | None = None,
                    geometry_dir=None, design_chunks=None) -> dict:
    """Calibrate the knee at ``knee_path`` (.osim) to the trial; write the files into ``out_dir``.
    ``design_chunks``: the design's evaluations as chunk tables (:func:`run_design_chunk`), else
    the design is evaluated here."""
    section = dict(config_section or {})
    knee_path, out_dir = Path(knee_path), Path(out_dir)
    t0 = time.perf_counter()
    problem = calibration_problem(knee_path, trial_path, loads_path, section, geometry_dir)
    settings, parameters, loads, read_warnings = problem.settings, problem.parameters, problem.loads, problem.warnings
    design = read_design_chunks(design_chunks, parameters, settings) if design_chunks else None
    try:
        result = calibrate(problem.spec, problem.measured, loads, parameters, settings, problem.equilibrium,
                           design=design)
    except InitialModelFailed as exc:
        raise InputError(trial_path, "calibration", "a knee that simulates the trial with its own ligament "
                         f"properties before any is calibrated (check the loads, --loads {loads_path}, and the "
                         "posture, gravity and contact settings of --config)", str(exc)) from None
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
        # the model the properties were fitted on: each pair's contact and the knee's assumptions
        "contact": {pair.name: pair.kind for pair in problem.knee.contacts},
        "knee_assumptions": problem.knee.validation.get("assumptions", []),
        "evaluations": len(result.evaluations),
        # the flexion the calibration saw (the frames in its objective): predictions beyond it
        # extrapolate the calibrated properties (kneeflow.predict warns with the frames)
        "flexion_range_deg": [float(np.rad2deg(problem.measured.flexion_rad[list(settings.frames)].min())),
                              float(np.rad2deg(problem.measured.flexion_rad[list(settings.frames)].max()))],
        "provenance": provenance(section, {"knee": knee_path, "trial": trial_path,
                                           **({"loads": loads.source} if loads.source else {})}),
    }
    qc = {"best_objective": found.result["objective"], "initial": result.initial,
          "evaluations": len(result.evaluations), "failed": int((doe["status"] == "failed").sum()),
          "history_best_objective": result.history, "wall_s": wall,
          "frames": list(settings.frames), "warnings": read_warnings,
          "design_from_jobs": bool(design_chunks), "contact": calibrated["contact"],
          "identifiable": [r.parameter for r in result.identifiability.itertuples() if r.identifiable],
          "not_identifiable": [r.parameter for r in result.identifiability.itertuples() if not r.identifiable],
          "residual_sd": result.identifiability.attrs.get("residual_sd"),
          "identifiable_combinations": int(result.combinations["identifiable"].sum()),
          "design_wall_s_sum": float(sum(e.wall_s for e in result.evaluations if e.phase == "design")),
          "settings": to_jsonable({k: getattr(settings, k) for k in settings.__dataclass_fields__}),
          "provenance": calibrated["provenance"]}
    with staged_directory(out_dir) as tmp:
        doe.to_csv(tmp / "doe.csv", index=False, float_format="%.9g")
        (tmp / "calibrated.yaml").write_text(yaml.safe_dump(to_jsonable(calibrated), sort_keys=False))
        result.sensitivity.to_csv(tmp / "sensitivity.csv", index=False, float_format="%.6g")
        result.identifiability.to_csv(tmp / "identifiability.csv", index=False, float_format="%.6g")
        result.combinations.to_csv(tmp / "identifiable_combinations.csv", index=False, float_format="%.6g")
        result.kinematics.to_csv(tmp / "kinematics.csv", index=False, float_format="%.9g")
        write_json(tmp / "qc.json", qc)
    return qc


def read_calibrated(path) -> dict[str, float]:
    """{parameter name: value} from a ``calibrated.yaml``; a value outside the bounds it records
    (``lower``, ``upper``) is an InputError."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "--params", "an existing calibrated.yaml", "no such file")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise InputError(path, "--params", "valid YAML", " ".join(str(exc).split())) from None
    entries = data.get("parameters") if isinstance(data, dict) else None
    if not isinstance(entries, dict):
        raise InputError(path, "parameters", "the calibration's calibrated.yaml (parameters: {name: {value: ...}})",
                         "missing")
    values = {}
    for name, entry in entries.items():
        try:
            value = float(entry["value"])
            low, high = float(entry.get("lower", -np.inf)), float(entry.get("upper", np.inf))
        except (KeyError, TypeError, ValueError, AttributeError):
            raise InputError(path, f"parameters.{name}.value", "a number",
                             repr(entry.get("value") if isinstance(entry, dict) else entry)) from None
        if not (np.isfinite(value) and low - 1e-12 <= value <= high + 1e-12):
            raise InputError(path, f"parameters.{name}.value", f"a number within its bounds [{low:g}, {high:g}]",
                             repr(entry["value"]))
        values[name] = value
    return values


def calibrated_config(path) -> dict | None:
    """The calibration settings a ``calibrated.yaml`` was made with (its provenance), or None."""
    data = yaml.safe_load(Path(path).read_text()) or {}
    config = (data.get("provenance") or {}).get("config") if isinstance(data, dict) else None
    return dict(config) if isinstance(config, dict) else None


def read_calibrated_flexion_range(path) -> tuple[float, float] | None:
    """(lowest, highest) knee flexion (deg) of the frames a ``calibrated.yaml`` was fitted to, or
    None when the file does not record it (written before the range was)."""
    data = yaml.safe_load(Path(path).read_text()) or {}
    span = data.get("flexion_range_deg")
    return (float(span[0]), float(span[1])) if span else None


def run_trial_simulation(knee_path, params_path, trial_path, loads_path, out_dir, config_section: dict | None = None,
                         geometry_dir=None) -> dict:
    """Any trial with given parameters (``kneeflow knee simulate``): the knee stage's files
    (kinematics.csv with the measured columns alongside, kinematics.mot, forces.csv, pressure
    maps, qc.json with the RMS per DOF). Without ``config_section`` (None), the settings the
    parameters were calibrated with (``calibrated.yaml``'s provenance: contact, loads, posture,
    gravity, ...)."""
    from ..knee.equilibrium import EquilibriumError
    from ..knee.stage import OPTIONAL_OUTPUTS, forces_table, kinematics_table, write_motion, write_pressure_maps
    from .parameters import apply_parameters
    from .trial import DOFS, kinematic_error, simulate_trial

    knee_path = Path(knee_path)
    if not knee_path.is_file():
        raise InputError(knee_path, "--knee", "an existing .osim knee model", "no such file")
    given = params_path and str(params_path).lower() != "none"
    values = read_calibrated(params_path) if given else {}
    if config_section is None and given and calibrated_config(params_path) is not None:
        config_section = calibrated_config(params_path)
        log.info("settings of the calibration recorded in %s (no --config given)", params_path)
    section = dict(config_section or {})
    knee = knee_spec_from_config(knee_path, section, geometry_dir).build()
    knee = apply_parameters(knee, values, params_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        measured = read_measured_kinematics(trial_path, knee)
    loads = trial_loads_from_config(loads_path, section)
    stride = int(section.get("frame_stride", 1))
    frames = np.arange(0, measured.n_frames, stride)
    try:
        result = simulate_trial(knee, measured, loads,
                                equilibrium_settings(section.get("equilibrium"), "calibration.equilibrium"), frames)
    except EquilibriumError as exc:
        raise InputError(trial_path, "equilibrium", "converged secondary coordinates at every frame of the trial "
                         "(check the loads, posture and contact settings: --config)", str(exc)) from None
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
                                             **({"loads": loads.source} if loads.source else {})})}
    with staged_directory(out_dir, subdirs=("pressure",), owned=OPTIONAL_OUTPUTS) as tmp:
        kin.to_csv(tmp / "kinematics.csv", index=False, float_format="%.9g")
        write_motion(knee, result, tmp / "kinematics.mot")
        forces_table(knee, result).to_csv(tmp / "forces.csv", index=False, float_format="%.6g")
        qc["pressure_maps"] = write_pressure_maps(knee, result, [len(frames) - 1], tmp / "pressure")
        write_json(tmp / "qc.json", qc)
    return qc
