"""The prediction stage as files (``results/<subject>/prediction/<trial>/``):

* ``gains.csv``: the controller-gain design (maximin Latin hypercube, scikit-optimize): one row
  per candidate, its gains, tracking RMS, status; ``qc.json`` names the best;
* ``kinematics.csv``: Grood & Suntay TF and PF coordinates and the ``.osim`` coordinates per step;
* ``kinematics.mot``: every coordinate of the knee's ``.osim`` per step, to play in OpenSim;
* ``forces.csv``: contact (TF medial, lateral, total; PF), every ligament bundle, every muscle,
  both PID actuators;
* ``pid.csv``: targets, outputs, errors and saturation of both controllers;
* ``pressure/<frame>_<pair>.ply`` at peak flexion and at peak TF contact force;
* ``stress.csv`` and ``stress/*.vtu`` (insert von Mises at those frames) with finite-element contact;
* ``qc.json``: tracking RMS, residuals, time per step, the gains, the loading assumptions.

Written to a staging folder and moved into place only when complete.
"""

from __future__ import annotations

import functools
import logging
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError
from ..knee.equilibrium import EquilibriumError, equilibrium_settings
from ..knee.spec import cached_knee, knee_spec_from_config
from ..provenance import provenance, staged_directory, to_jsonable, write_json
from .controllers import PIDGains
from .load_controlled import (QUADRICEPS_FLOOR_N, ControllerSettings, LoadControlledResult, simulate_load_controlled,
                              with_hip_medial_lateral_load)
from .trial import (Targets, TrialLoads, distal_inertia_from_model, loads_with_inertia, lowpass_targets, read_targets,
                    read_trial_loads, shank_length, shank_length_from_model)

log = logging.getLogger("kneeflow.predict")

SECTION_KEYS = {"time_step_s", "tuning_points", "seed", "quadriceps_limits_n", "rotation_limits_nm",
                "quadriceps_gain_bounds", "rotation_gain_bounds", "activation", "contact", "fe", "ef", "equilibrium",
                "damping_nm_s", "workers", "max_failed_fraction", "inertia_kgm2",
                "min_flexion_deg", "quadriceps_floor_n", "target_lowpass_hz", "feed_forward",
                "max_tracking_error_deg", "hip_medial_lateral_load_n", "shank_length_m"}
#: default gain bounds: (kp, ki, kd) ranges of the quadriceps (N/rad, N/(rad s), N s/rad) and of
#: the rotation torque (N m/rad, ...), spanning one decade around hand-tuned values on DM
QUADRICEPS_GAIN_BOUNDS = [[1000.0, 10000.0], [500.0, 10000.0], [0.0, 300.0]]
#: equilibrium tolerances under weight-bearing loads (~10^3 N through the joint): 0.5 N and
#: 0.05 N m are ~0.05 % of the loads, moving the secondary coordinates by ~0.005 mm / 0.005 deg
#: (the passive default, 0.1 N / 0.005 N m, is below the contact force's smoothness at such loads)
EQUILIBRIUM_TOLERANCES = {"force_tol_n": 0.5, "moment_tol_nm": 0.05}
#: the solver's robustness options under weight-bearing loads (elastic-foundation forces along the
#: casting normals are not the contact energy's gradient where the surfaces are not conforming, so
#: the potential can be stationary with a residual left; see kneeflow.knee.equilibrium). The
#: calibration keeps the defaults, so its published figures reproduce to the number.
EQUILIBRIUM_OPTIONS = {**EQUILIBRIUM_TOLERANCES, "residual_fallback": True, "retry_fresh": True}
#: the rotation controller acts implicitly (a spring about the target within each solve), so it
#: can be stiff: 100-3000 N m/rad holds 10 N m of torque change to 0.2-6 deg before the integral acts
ROTATION_GAIN_BOUNDS = [[100.0, 3000.0], [100.0, 10000.0], [0.0, 5.0]]
#: largest medial-lateral hip load (N) the config accepts: a stabiliser is small (a few per cent
#: of body weight), a larger one would be a load case of its own
HIP_LOAD_LIMIT_N = 100.0
#: the hip load lever's source when the config gives it
LEVER_FROM_CONFIG = "config (prediction.shank_length_m)"
#: the ``prediction:`` settings a config leaves out (:func:`checked_section` fills them in): the
#: workflow's (config/config.yaml), so ``kneeflow predict`` without ``--config`` runs as the
#: workflow does; the schema's defaults are the same (tests/unit/test_config.py checks)
DEFAULTS = {"time_step_s": 0.01, "tuning_points": 20, "seed": 0, "min_flexion_deg": 20.0,
            "quadriceps_limits_n": (-1000.0, 6000.0), "rotation_limits_nm": (-30.0, 30.0),
            "quadriceps_gain_bounds": QUADRICEPS_GAIN_BOUNDS, "rotation_gain_bounds": ROTATION_GAIN_BOUNDS,
            "target_lowpass_hz": 6.0, "feed_forward": True, "max_tracking_error_deg": 20.0,
            "hip_medial_lateral_load_n": 0.0, "activation": 0.02, "damping_nm_s": 0.0,
            "quadriceps_floor_n": QUADRICEPS_FLOOR_N, "max_failed_fraction": 0.5}


def time_spans(times_s: np.ndarray, step_s: float) -> str:
    """Consecutive times (s) as spans, ``"0.50-0.62 s, 0.90 s"`` (a gap wider than 1.5 steps splits)."""
    times_s = np.asarray(times_s, float)
    if not len(times_s):
        return ""
    breaks = np.flatnonzero(np.diff(times_s) > 1.5 * step_s)
    starts = np.r_[0, breaks + 1]
    ends = np.r_[breaks, len(times_s) - 1]
    return ", ".join(f"{times_s[a]:.2f}" if a == b else f"{times_s[a]:.2f}-{times_s[b]:.2f}"
                     for a, b in zip(starts, ends)) + " s"


def outside_calibrated_range(targets: Targets, section: dict, flexion_range_deg: tuple[float, float] | None,
                             source="") -> dict | None:
    """The steps of the prediction whose target flexion lies outside the flexion the calibration
    was fitted over (``calibrated.yaml``'s ``flexion_range_deg``): a warning naming them (the
    calibrated ligament properties are extrapolated there), and their record for ``qc.json``.
    None when the range is not known (no calibration, or an older calibrated.yaml)."""
    if flexion_range_deg is None:
        return None
    low, high = flexion_range_deg
    step = float(section["time_step_s"])
    t, flexion, _ = step_targets(targets, section)
    degrees = np.rad2deg(flexion)
    outside = np.flatnonzero((degrees < low - 1e-6) | (degrees > high + 1e-6))
    record = {"calibrated_range_deg": [low, high], "steps": outside.tolist(), "time_s": t[outside].tolist()}
    if len(outside):
        message = (f"{targets.source}: the knee flexion leaves the calibrated range {low:.1f}-{high:.1f} deg "
                   f"({source}) at {len(outside)} of {len(t)} steps, t = {time_spans(t[outside], step)} (flexion "
                   f"{degrees[outside].min():.1f}-{degrees[outside].max():.1f} deg): the calibrated ligament "
                   "properties are extrapolated there")
        warnings.warn(message, stacklevel=2)
        log.warning(message)
    return record


def checked_section(config_section: dict | None) -> dict:
    """The ``prediction`` config section checked (unknown keys, step, gain bounds, limits), bounds as
    arrays, with :data:`DEFAULTS` for the settings it leaves out."""
    given = dict(config_section or {})
    unknown = sorted(set(given) - SECTION_KEYS)
    if unknown:
        raise InputError(None, f"prediction config: {', '.join(unknown)}", f"only {', '.join(sorted(SECTION_KEYS))}")
    section = {**DEFAULTS, **given}
    step = float(section["time_step_s"])
    if not 1e-4 <= step <= 0.1:
        raise InputError(None, "prediction.time_step_s", "a time step between 0.0001 and 0.1 s", step)
    for key in ("quadriceps_gain_bounds", "rotation_gain_bounds"):
        bounds = np.asarray(section[key], float)
        if bounds.shape != (3, 2) or np.any(bounds[:, 0] > bounds[:, 1]) or np.any(bounds < 0):
            raise InputError(None, f"prediction.{key}", "[[kp_lo, kp_hi], [ki_lo, ki_hi], [kd_lo, kd_hi]], "
                             "0 <= lower <= upper", bounds.tolist())
        section[key] = bounds
    for key in ("quadriceps_limits_n", "rotation_limits_nm"):
        low, high = map(float, section[key])
        if not low < high:
            raise InputError(None, f"prediction.{key}", "[lower, upper] with lower < upper", [low, high])
        section[key] = (low, high)
    hip_load = section["hip_medial_lateral_load_n"]
    if not isinstance(hip_load, (int, float)) or not np.isfinite(hip_load) or abs(hip_load) > HIP_LOAD_LIMIT_N:
        raise InputError(None, "prediction.hip_medial_lateral_load_n",
                         f"a small medial-lateral hip load in N, |load| <= {HIP_LOAD_LIMIT_N:g} (positive medial)",
                         hip_load)
    section["hip_medial_lateral_load_n"] = float(hip_load)
    equilibrium_settings(section.get("equilibrium"), "prediction.equilibrium", **EQUILIBRIUM_OPTIONS)   # checked now
    shank = section.get("shank_length_m")
    if shank is not None and not (isinstance(shank, (int, float)) and 0.2 <= shank <= 0.7):
        raise InputError(None, "prediction.shank_length_m", "the knee-to-ankle distance in m, 0.2-0.7", shank)
    return section


def hip_load_lever(knee, scaled_model_json: Path | None) -> tuple[float, str]:
    """The hip load's lever (m), knee to ankle centre, and where it came from: the loads' scaled
    musculoskeletal model when there is one, else the knee's own ``.osim`` (a whole-leg model such
    as DM.osim); an InputError naming ``prediction.shank_length_m`` when neither has an ankle."""
    side = "r" if knee.side == "right" else "l"
    if scaled_model_json is not None and Path(scaled_model_json).is_file():
        return shank_length_from_model(scaled_model_json, side), str(scaled_model_json)
    try:
        return shank_length(knee.osim, side), f"the knee model's joints knee_{side}, ankle_{side}"
    except InputError:
        raise InputError(None, "prediction.shank_length_m", "the knee-to-ankle distance (m) for the hip load's lever: "
                         "given, or from the loads' scaled_model.json or the knee model's ankle joint",
                         "none of them") from None


def hip_load_record(section: dict, lever_source: str = LEVER_FROM_CONFIG) -> str | dict:
    """qc.json's record of the medial-lateral hip load: its size, lever (and its source) and how it is applied."""
    force = float(section["hip_medial_lateral_load_n"])
    if not force:
        return "none (prediction.hip_medial_lateral_load_n 0: varus-valgus held by contact and ligaments)"
    lever = float(section["shank_length_m"])
    return {"force_n": force, "direction": "medial" if force > 0 else "lateral",
            "shank_length_m": lever, "shank_length_source": lever_source,
            "valgus_moment_at_extension_nm": force * lever,
            "applied": "its reaction at the ankle (the femur held): the force laterally on the tibia at the ankle "
                       "centre, the shank length below the tibial GS origin along the tibia's long axis"}


def weight_bearing_window(targets: Targets, min_flexion_deg: float) -> tuple[float, float]:
    """The span (s) from the first to the last time the target flexion reaches ``min_flexion_deg``:
    the flexed, weight-bearing part of the activity, where the quadriceps carry the flexion moment
    (near extension a lunge's knee is loaded into extension, which a quadriceps controller cannot
    hold and the knee model, without a posterior capsule, does not stop)."""
    above = np.flatnonzero(targets.flexion_rad >= np.deg2rad(min_flexion_deg))
    if len(above) < 2:
        raise InputError(targets.source, "knee flexion", f"a trial flexed beyond {min_flexion_deg:g} deg "
                         "(prediction.min_flexion_deg)", f"at most {np.rad2deg(targets.flexion_rad.max()):.1f} deg")
    return float(targets.time_s[above[0]]), float(targets.time_s[above[-1]])


def step_targets(targets: Targets, section: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The simulation's times (s), target flexion and rotation (rad, or None): the targets over
    their weight-bearing window (``min_flexion_deg``) resampled at ``time_step_s`` (linear)."""
    window = weight_bearing_window(targets, float(section["min_flexion_deg"]))
    t = np.arange(window[0], window[1] + 1e-9, float(section["time_step_s"]))
    flexion = np.interp(t, targets.time_s, targets.flexion_rad)
    rotation = (np.interp(t, targets.time_s, targets.internal_rotation_rad)
                if targets.internal_rotation_rad is not None else None)
    return t, flexion, rotation


def _controller_settings(section: dict, vector: np.ndarray) -> ControllerSettings:
    return ControllerSettings(inertia_kgm2=section.get("inertia_kgm2"),quadriceps_gains=PIDGains(*map(float, vector[:3])),
                              quadriceps_limits_n=section["quadriceps_limits_n"],
                              rotation_gains=PIDGains(*map(float, vector[3:6])) if len(vector) > 3 else
                              PIDGains(0.0), rotation_limits_nm=section["rotation_limits_nm"],
                              damping_nm_s=float(section["damping_nm_s"]),
                              quadriceps_floor_n=float(section["quadriceps_floor_n"]),
                              feed_forward=bool(section["feed_forward"]),
                              max_tracking_error_rad=np.deg2rad(float(section["max_tracking_error_deg"])))


def run_controlled(vector, spec, values, targets, loads, section) -> LoadControlledResult:
    """One load-controlled run with the gains ``vector`` (quadriceps kp, ki, kd[, rotation kp, ki,
    kd]) of the knee ``spec`` with parameters ``values`` over the trial's weight-bearing window."""
    from ..calibrate.parameters import apply_parameters
    from .load_controlled import flexion_inertia
    knee = apply_parameters(cached_knee(spec), values)
    t, flexion, rotation = step_targets(targets, section)
    settings = _controller_settings(section, np.asarray(vector, float))
    settings.inertia_kgm2 = settings.inertia_kgm2 or flexion_inertia(knee, flexion[0])
    trial_loads_at = loads_with_inertia(knee, loads, targets, settings.inertia_kgm2)
    hip_load = float(section["hip_medial_lateral_load_n"])

    def loads_at(time_s: float):
        return with_hip_medial_lateral_load(trial_loads_at(time_s), knee, hip_load, section.get("shank_length_m"))
    rate0 = float(np.interp(t[0], targets.time_s, np.gradient(targets.flexion_rad, targets.time_s)))
    return simulate_load_controlled(knee, t, flexion, loads_at, rotation, settings,
                                    equilibrium_settings(section.get("equilibrium"), "prediction.equilibrium", **EQUILIBRIUM_OPTIONS),
                                    initial_flexion_rate_rad_s=rate0)


def _tracking(vector, spec, values, targets, loads, section) -> dict:
    """The tracking RMS (deg) of one gain vector (module level: runs in a worker process)."""
    start = time.perf_counter()
    try:
        rms = run_controlled(vector, spec, values, targets, loads, section).tracking_rms()
        return {"status": "ok", "message": "", **rms, "criterion_deg": float(sum(rms.values())),
                "wall_s": time.perf_counter() - start}
    except (EquilibriumError, ValueError, FloatingPointError) as exc:
        return {"status": "failed", "message": f"{type(exc).__name__}: {exc}"[:500], "criterion_deg": np.inf,
                "wall_s": time.perf_counter() - start}


def tune_gains(spec, values, targets: Targets, loads: TrialLoads, section: dict, n: int, seed: int = 0,
               workers: int = 1) -> pd.DataFrame:
    """Maximin Latin hypercube (scikit-optimize ``Lhs``) of the controllers' (kp, ki, kd), each
    candidate a whole simulation scored by its tracking RMS (flexion + rotation, deg)."""
    from skopt.sampler import Lhs
    from skopt.space import Space

    bounds = np.vstack([section["quadriceps_gain_bounds"]]
                       + ([section["rotation_gain_bounds"]] if targets.internal_rotation_rad is not None else []))
    space = Space([(float(lo), float(hi) if hi > lo else float(lo) + 1e-12) for lo, hi in bounds])
    design = np.asarray(Lhs(criterion="maximin", iterations=1000).generate(space.dimensions, n, random_state=seed))
    function = functools.partial(_tracking, spec=spec, values=values, targets=targets, loads=loads, section=section)
    names = ["quadriceps_kp", "quadriceps_ki", "quadriceps_kd", "rotation_kp", "rotation_ki", "rotation_kd"]
    rows = []

    def record(k, result):                  # logged as each candidate completes (in design order)
        rows.append({"candidate": k, **dict(zip(names, map(float, design[k]))), **result})
        log.info("gains %d/%d: %s (%.0f s)", k + 1, n, f"{result['criterion_deg']:.3g} deg" if result["status"] == "ok"
                 else result["message"][:200], result["wall_s"])

    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for k, result in enumerate(pool.map(function, design)):
                record(k, result)
    else:
        for k, vector in enumerate(design):
            record(k, function(vector))
    return pd.DataFrame(rows)


def prediction_tables(knee, result: LoadControlledResult):
    """(simulation result, kinematics, forces, pid tables) of a run, as the stage writes them."""
    from ..knee.simulate import SimulationResult
    from ..knee.stage import forces_table, kinematics_table

    labels = [{"time_s": float(t)} for t in result.time_s]
    sim = SimulationResult("prediction", result.states, labels, result.seconds)
    kinematics = kinematics_table(knee, sim)
    forces = forces_table(knee, sim)
    forces["quadriceps_pid_N"] = result.quadriceps_n
    forces["rotation_pid_Nm"] = result.rotation_torque_nm
    pid = pd.DataFrame({
        "time_s": result.time_s,
        "target_flexion_rad": result.target_flexion_rad, "flexion_rad": result.flexion_rad,
        "flexion_error_rad": result.flexion_rad - result.target_flexion_rad,
        "flexion_rate_rad_s": result.flexion_rate_rad_s, "flexion_moment_nm": result.flexion_moment_nm,
        "quadriceps_n": result.quadriceps_n, "quadriceps_saturated": result.quadriceps_saturated,
        "target_internal_rotation_rad": result.target_internal_rotation_rad,
        "internal_rotation_rad": result.internal_rotation_rad,
        "internal_rotation_error_rad": result.internal_rotation_rad - result.target_internal_rotation_rad,
        "rotation_torque_nm": result.rotation_torque_nm, "rotation_saturated": result.rotation_saturated})
    return sim, kinematics, forces, pid


def run_prediction(knee_path, params_path, trial_path, loads_path, out_dir, config_section: dict | None = None,
                   geometry_dir=None, workers: int = 1) -> dict:
    """Tune the gains, run the best, write the files into ``out_dir``; return the QC summary."""
    from ..calibrate.stage import read_calibrated, read_calibrated_flexion_range
    from ..knee.stage import OPTIONAL_OUTPUTS, write_motion, write_pressure_maps, write_stress

    section = checked_section(config_section)
    t0 = time.perf_counter()
    knee_path = Path(knee_path)
    if not knee_path.is_file():
        raise InputError(knee_path, "--knee", "an existing .osim knee model", "no such file")
    spec = knee_spec_from_config(knee_path, section, geometry_dir)
    values = read_calibrated(params_path) if params_path and str(params_path).lower() != "none" else {}
    if values:                                                # names checked against the knee, before tuning
        from ..calibrate.parameters import split_parameters
        split_parameters(cached_knee(spec), values, params_path)
    targets = lowpass_targets(read_targets(trial_path), float(section["target_lowpass_hz"]))
    loads = read_trial_loads(loads_path, float(section["activation"]))
    # the flexion inertia of the shank and foot from the musculoskeletal model (the knee model's
    # bodies may be truncated by the CT's field of view)
    scaled = Path(loads_path) / "scaled_model.json" if loads.source else None
    if section.get("inertia_kgm2") is None and scaled is not None and scaled.is_file():
        section["inertia_kgm2"] = distal_inertia_from_model(scaled)
    lever_source = LEVER_FROM_CONFIG
    if section["hip_medial_lateral_load_n"] and section.get("shank_length_m") is None:
        section["shank_length_m"], lever_source = hip_load_lever(cached_knee(spec), scaled)
    if loads.source and (targets.time_s[0] < loads.time_s[0] - 1e-6 or targets.time_s[-1] > loads.time_s[-1] + 1e-6):
        raise InputError(trial_path, "time_s", f"times within the loads' {loads.time_s[0]:g}-{loads.time_s[-1]:g} s",
                         f"{targets.time_s[0]:g}-{targets.time_s[-1]:g} s")
    outside = outside_calibrated_range(targets, section, read_calibrated_flexion_range(params_path) if values
                                       else None, params_path)
    n = int(section["tuning_points"])
    table = tune_gains(spec, values, targets, loads, section, n, int(section["seed"]), workers)
    ok = table[table["status"] == "ok"]
    if ok.empty or len(ok) < (1 - float(section["max_failed_fraction"])) * n:
        raise InputError(trial_path, "prediction", "controller gains with which the simulation runs through",
                         f"{n - len(ok)} of {n} candidates failed: "
                         + "; ".join(sorted(set(table.loc[table['status'] != 'ok', 'message'].str[:600]))[:3]))
    best = ok.loc[ok["criterion_deg"].idxmin()]
    gain_columns = [c for c in ("quadriceps_kp", "quadriceps_ki", "quadriceps_kd", "rotation_kp", "rotation_ki",
                                "rotation_kd") if c in table.columns]
    vector = best[gain_columns].to_numpy(float)
    from ..calibrate.parameters import apply_parameters
    knee = apply_parameters(cached_knee(spec), values)
    result = run_controlled(vector, spec, values, targets, loads, section)
    step = float(section["time_step_s"])
    for name, flags, limits in (("quadriceps", result.quadriceps_saturated, section["quadriceps_limits_n"]),
                                ("internal-external torque", result.rotation_saturated, section["rotation_limits_nm"])):
        if flags.any():
            log.warning("%s: the %s controller saturated (limits %g, %g from prediction config) at %d of %d steps, "
                        "t = %s", targets.source, name, *limits, int(flags.sum()), len(flags),
                        time_spans(result.time_s[flags], step))
    sim, kinematics, forces, pid = prediction_tables(knee, result)
    tf_total = forces[[c for c in forces.columns if c.startswith("knee_contact_total_N")]].sum(axis=1)
    frames = sorted({int(np.argmax(result.flexion_rad)), int(tf_total.idxmax())})
    qc = {
        "trial": str(trial_path), "steps": len(result.time_s),
        "window_s": [float(result.time_s[0]), float(result.time_s[-1])],
        "min_flexion_deg": float(section["min_flexion_deg"]), "time_step_s": float(section["time_step_s"]),
        "tracking": result.tracking_rms(), "rotation_tracked": targets.internal_rotation_rad is not None,
        "gains": dict(zip(gain_columns, map(float, vector))), "tuning_candidates": n,
        "tuning_failed": int(n - len(ok)),
        "quadriceps_saturated_steps": int(result.quadriceps_saturated.sum()),
        "rotation_saturated_steps": int(result.rotation_saturated.sum()),
        "outside_calibrated_range": outside,
        "max_abs_residual": [float(np.abs(s.residual).max()) for s in result.states],
        "seconds_per_step": {"mean": float(np.mean(result.seconds)), "max": float(np.max(result.seconds))},
        "pressure_frames": frames, "parameters": values,
        "contact": {pair.name: pair.kind for pair in knee.contacts},
        "knee_assumptions": knee.validation.get("assumptions", []),
        "equilibrium_settings": {**EQUILIBRIUM_OPTIONS, **section.get("equilibrium", {})},
        "flexion_inertia_kgm2": section.get("inertia_kgm2"),
        "loading": {"distal loads": "-tau of the inverse dynamics on the knee coordinates (id.csv), gravity in tau"
                    if loads.source else "none: gravity on, muscles at the activation",
                    "passengers": sorted(loads.muscle_tension_n), "quadriceps": "PID",
                    "rotation": "PID torque about the femoral GS Y axis" if targets.internal_rotation_rad is not None
                    else "free (no measured rotation in the trial)",
                    "medial-lateral hip load": hip_load_record(section, lever_source)},
        "wall_s": time.perf_counter() - t0,
        "provenance": provenance({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in section.items()},
                                 {"knee": knee_path, "trial": targets.source,
                                  **({"params": params_path} if values else {}),
                                  **({"loads_id": Path(loads_path) / "id.csv",
                                      "loads_muscles": Path(loads_path) / "muscle_forces.csv"} if loads.source else {})}),
    }
    with staged_directory(out_dir, subdirs=("pressure",), owned=OPTIONAL_OUTPUTS) as tmp:
        table.to_csv(tmp / "gains.csv", index=False, float_format="%.6g")
        kinematics.to_csv(tmp / "kinematics.csv", index=False, float_format="%.9g")
        write_motion(knee, sim, tmp / "kinematics.mot")
        forces.to_csv(tmp / "forces.csv", index=False, float_format="%.6g")
        pid.to_csv(tmp / "pid.csv", index=False, float_format="%.9g")
        qc["pressure_maps"] = write_pressure_maps(knee, sim, frames, tmp / "pressure")
        if any(p.kind == "fe" for p in knee.contacts):
            (tmp / "stress").mkdir(exist_ok=True)
            write_stress(knee, sim, frames, tmp / "stress").to_csv(tmp / "stress.csv", index=False, float_format="%.6g")
        write_json(tmp / "qc.json", to_jsonable(qc))
    return qc
