"""Knee-extension calibration: design of experiments, Bayesian refinement, sensitivity, and the
cruciate-deficient calibration space (stage 3; DESIGN.md "Calibration").

:func:`calibrate` takes a knee (rebuilt in each worker process from a :class:`KneeSpec`), a
measured trial, its loads and the parameter space, and returns a :class:`CalibrationResult`:

1. a maximin Latin hypercube of ``design_points`` points, each a simulation of the trial
   (:func:`~kneeflow.calibrate.trial.simulate_trial`) scored by the weighted RMS of the chosen DOFs;
2. ``refinement_calls`` Gaussian-process / expected-improvement evaluations seeded with the design,
   then ``polish_iterations`` Levenberg-Marquardt steps from each of the ``polish_starts`` best
   distinct points (:func:`~kneeflow.calibrate.design.polish`; the lowest local minimum reached);
3. sensitivity: the best point re-run at +-1 sd of each parameter (clipped to its bounds), the
   change of each DOF's RMS and of the peak contact and bundle forces;
4. the calibration space: the best point with the ACL bundles and with the PCL bundles removed
   (stiffness 0), bounding the anterior-posterior translation the data must fall inside.
"""

from __future__ import annotations

import functools
import logging
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from ..knee.equilibrium import EquilibriumSettings
from ..knee.spec import KneeSpec, cached_knee
from .identifiability import identifiable_combinations, one_sided_slopes, parameter_identifiability, sensitivity_jacobian
from .design import (DesignFailed, Evaluation, InitialModelFailed, best, check_failures, distinct_best,
                     evaluate_points, latin_hypercube, polish, refine, timed_call)
from .measured import MeasuredKinematics
from .parameters import Parameter, apply_parameters
from .trial import DOFS, TrialLoads, kinematic_error, model_kinematics, simulate_trial

log = logging.getLogger("kneeflow.calibrate")


@dataclass
class CalibrationSettings:
    design_points: int = 64
    refinement_calls: int = 30
    polish_iterations: int = 4                       # Levenberg-Marquardt steps after the refinement (0: none)
    polish_starts: int = 2                           # ... from this many distinct good points
    batch: int = 2
    seed: int = 0
    workers: int = 1
    dofs: tuple = ("ap", "ie")
    weights: dict = field(default_factory=dict)      # DOF -> weight per mm or deg (default 1)
    frames: tuple | None = None                      # measured frames used (default all)
    max_failed_fraction: float = 0.25
    acl_bundles: tuple = ("ACLam", "ACLpl")
    pcl_bundles: tuple = ("PCLal", "PCLpm")
    identifiable_within_sd: float = 1.0              # 95 % half-width <= this x the parameter's sd
    measurement_noise: dict = field(default_factory=dict)  # DOF -> stated noise sd (mm, deg): sigma_d's floor


def evaluate(values: dict, spec: KneeSpec, measured: MeasuredKinematics, loads: TrialLoads,
             settings: CalibrationSettings, equilibrium: EquilibriumSettings | None = None,
             residuals: bool = False) -> dict:
    """Objective and RMS per DOF of the trial simulated with ``values`` (module level: picklable);
    with ``residuals`` also the weighted residual vector the polish works on."""
    knee = apply_parameters(cached_knee(spec), values)
    result = simulate_trial(knee, measured, loads, equilibrium, frames=settings.frames)
    return kinematic_error(knee, result, measured, settings.frames, settings.dofs, settings.weights or None,
                           residuals=residuals)


@dataclass
class CalibrationResult:
    parameters: list[Parameter]
    evaluations: list[Evaluation]
    best: Evaluation
    initial: dict
    sensitivity: pd.DataFrame
    kinematics: pd.DataFrame
    history: list[float]
    identifiability: pd.DataFrame | None = None
    combinations: pd.DataFrame | None = None        # identifiable parameter combinations (.identifiability)


def _peaks(knee, result) -> dict:
    out = {}
    for pair in knee.contacts:
        out[f"{pair.name}_peak_N"] = max(float(np.linalg.norm(s.contacts[pair.name].force_n)) for s in result.states)
    for b, idx in knee.strands.bundles.items():
        out[f"{b}_peak_N"] = max(float(s.strand_force_n[idx].sum()) for s in result.states)
    return out


def trial_outputs(job: tuple, spec: KneeSpec, measured: MeasuredKinematics, loads: TrialLoads,
                  settings: CalibrationSettings, equilibrium: EquilibriumSettings | None = None) -> dict:
    """One trial with ``job = (values, removed bundles)``: the error, the peak contact and bundle
    forces and the model's kinematics (module level and plain data: runs in a worker process)."""
    values, removed = job
    knee = apply_parameters(cached_knee(spec), values)
    if removed:
        knee = apply_parameters(knee, {f"{b}.stiffness": 0.0 for b in removed})
    result = simulate_trial(knee, measured, loads, equilibrium, frames=settings.frames)
    return {"error": kinematic_error(knee, result, measured, settings.frames, settings.dofs, settings.weights or None),
            "peaks": _peaks(knee, result), "kinematics": model_kinematics(knee, result)}


def design_chunk(spec: KneeSpec, measured: MeasuredKinematics, loads: TrialLoads, parameters: list[Parameter],
                 settings: CalibrationSettings, chunk: int, chunks: int,
                 equilibrium: EquilibriumSettings | None = None, progress=None) -> list[Evaluation]:
    """Design points ``chunk`` of ``chunks`` (every chunks-th point from ``chunk``: the same maximin
    design, seeded, split so that independent jobs can evaluate it), in this process."""
    if not 0 <= chunk < chunks:
        raise ValueError(f"chunk {chunk} not in 0..{chunks - 1}")
    points = latin_hypercube(parameters, settings.design_points, settings.seed)[chunk::chunks]
    function = functools.partial(evaluate, spec=spec, measured=measured, loads=loads, settings=settings,
                                 equilibrium=equilibrium)
    return evaluate_points(function, parameters, points, "design", 1, progress or _log_progress)


def _quiet_frames() -> None:
    """Worker processes: per-frame equilibrium messages off (the main process logs each evaluation)."""
    logging.getLogger("kneeflow.knee").setLevel(logging.WARNING)


def _log_progress(evaluation: Evaluation, done: int, total: int) -> None:
    if evaluation.ok:
        parts = ", ".join(f"{k} {v:.3g}" for k, v in evaluation.result.items() if k != "objective")
        log.info("%s %d/%d: objective %.4g (%s), %.1f s", evaluation.phase, done, total,
                 evaluation.result["objective"], parts, evaluation.wall_s)
    else:
        log.warning("%s %d/%d failed: %s", evaluation.phase, done, total, (evaluation.error or "")[:300])


def calibrate(spec: KneeSpec, measured: MeasuredKinematics, loads: TrialLoads, parameters: list[Parameter],
              settings: CalibrationSettings | None = None, equilibrium: EquilibriumSettings | None = None,
              progress=_log_progress, design: list[Evaluation] | None = None) -> CalibrationResult:
    """The whole calibration (module docstring). ``design``: the design's evaluations when they
    were run elsewhere (the workflow's design jobs, :func:`design_chunk`), else evaluated here."""
    settings = settings or CalibrationSettings()
    knee = cached_knee(spec)       # built before the pool: workers of a fork-started pool (Linux) inherit it
    function = functools.partial(evaluate, spec=spec, measured=measured, loads=loads, settings=settings,
                                 equilibrium=equilibrium)
    outputs = functools.partial(trial_outputs, spec=spec, measured=measured, loads=loads, settings=settings,
                                equilibrium=equilibrium)
    pool = (ProcessPoolExecutor(max_workers=settings.workers, initializer=_quiet_frames)
            if settings.workers > 1 else None)
    try:
        # the initial (nominal) model first: its trial is one of the runs after the search, and
        # the calibration fails if it fails, so a setup that no parameter set can simulate (loads,
        # posture, contact) stops here, not after the whole design has failed point by point
        initial_job = ({p.name: p.nominal for p in parameters}, ())
        initial_run = timed_call(outputs, initial_job)
        if initial_run[1]:
            raise InitialModelFailed(f"the initial (nominal) model's trial failed: {initial_run[1]}")
        if design is None:
            points = latin_hypercube(parameters, settings.design_points, settings.seed)
            evaluations = evaluate_points(function, parameters, points, "design", settings.workers, progress, pool)
        else:
            evaluations = list(design)
        check_failures(evaluations, settings.max_failed_fraction)
        if settings.refinement_calls:
            evaluations += refine(function, parameters, evaluations, settings.refinement_calls, settings.batch,
                                  settings.seed, settings.workers, progress, pool)
            check_failures(evaluations, settings.max_failed_fraction)
        if settings.polish_iterations:
            starts = distinct_best(evaluations, parameters, settings.polish_starts)
            evaluations += polish(functools.partial(function, residuals=True), parameters, starts,
                                  settings.polish_iterations, settings.workers, progress, pool)
            check_failures(evaluations, settings.max_failed_fraction)
        found = best(evaluations)
        # the runs after the search, in the same pool: the initial (nominal) and calibrated models,
        # +-1 sd of each parameter, and the cruciate-deficient calibration space
        jobs = {"calibrated": (dict(found.values), ())}
        for p in parameters:
            for sign in (-1.0, 1.0):
                values = dict(found.values)
                values[p.name] = float(np.clip(values[p.name] + sign * p.sd, p.lower, p.upper))
                jobs[(p.name, sign)] = (values, ())
        for label, bundles in (("acl_deficient", settings.acl_bundles), ("pcl_deficient", settings.pcl_bundles)):
            present = tuple(b for b in bundles if b in knee.strands.bundles)
            if present:
                jobs[label] = (dict(found.values), present)
        log.info("calibrated model, sensitivity and calibration space: %d runs", len(jobs))
        if pool is not None:
            ran = dict(zip(jobs, pool.map(timed_call, [outputs] * len(jobs), jobs.values())))
        else:
            ran = {key: timed_call(outputs, job) for key, job in jobs.items()}
        ran["initial"] = initial_run
    finally:
        if pool is not None:
            pool.shutdown()
    if ran["calibrated"][1]:
        raise DesignFailed(f"the calibrated model's trial failed: {ran['calibrated'][1]}")
    initial, calibrated = ran["initial"][0], ran["calibrated"][0]

    # sensitivity at +-1 sd of each parameter
    rows = []
    for p in parameters:
        for sign in (-1.0, 1.0):
            (run, error, _), value = ran[(p.name, sign)], jobs[(p.name, sign)][0][p.name]
            if error:                            # reported, not hidden
                rows.append({"parameter": p.name, "step_sd": sign, "value": value, "status": "failed",
                             "message": error})
                continue
            row = {"parameter": p.name, "step_sd": sign, "value": value, "status": "ok", "message": ""}
            row.update({f"delta_{k}": v - calibrated["error"][k] for k, v in run["error"].items()})
            row.update({f"delta_{k}": v - calibrated["peaks"][k] for k, v in run["peaks"].items()})
            rows.append(row)
    sensitivity = pd.DataFrame(rows)
    identifiability, combinations = _identifiability(parameters, found, calibrated, ran, jobs, measured, settings)

    # kinematics: measured, initial, calibrated, ACL- and PCL-deficient
    frames = np.arange(measured.n_frames) if settings.frames is None else np.asarray(settings.frames)
    table = {"time_s": measured.time_s[frames], "flexion_deg": np.rad2deg(measured.flexion_rad[frames])}
    for column, values in measured.tibiofemoral.items():
        table[f"measured_tf_{column}"] = values[frames]
    for label in ("initial", "calibrated", "acl_deficient", "pcl_deficient"):
        if label not in ran:
            continue
        run, error, _ = ran[label]
        if error:
            log.warning("%s run failed: %s", label, error)
            continue
        for column, values in run["kinematics"].items():
            table[f"{label}_tf_{column}"] = values
    history = list(np.minimum.accumulate([float(e.result["objective"]) if e.ok else np.inf for e in evaluations]))
    return CalibrationResult(parameters, evaluations, found, dict(initial["error"]), sensitivity,
                             pd.DataFrame(table), history, identifiability, combinations)


def _identifiability(parameters, found: Evaluation, calibrated: dict, ran: dict, jobs: dict,
                     measured: MeasuredKinematics, settings: CalibrationSettings) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The linearised identifiability of the parameters and of their combinations
    (:mod:`.identifiability`) from the calibrated run and the +-1 sd runs, over the objective's
    DOFs (mm, deg)."""
    frames = np.arange(measured.n_frames) if settings.frames is None else np.asarray(settings.frames)
    residuals, model = {}, {}
    for d in settings.dofs:
        column, _, scale = DOFS[d]
        model[d] = np.asarray(calibrated["kinematics"][column], float) * scale
        residuals[d] = model[d] - measured.tibiofemoral[column][frames] * scale
    jacobians, one_sided = {}, {}
    for p in parameters:
        # a failed step is left out (one-sided from the other; none when both failed)
        steps = [(jobs[(p.name, s)][0][p.name], ran[(p.name, s)]) for s in (-1.0, 1.0) if not ran[(p.name, s)][1]]
        per_dof, sides = {}, {}
        for d in settings.dofs:
            column, _, scale = DOFS[d]
            runs = [(v, np.asarray(run["kinematics"][column], float) * scale) for v, (run, _, _) in steps]
            per_dof[d] = sensitivity_jacobian(found.values[p.name], model[d], runs)
            sides[d] = one_sided_slopes(found.values[p.name], model[d], runs)
        jacobians[p.name] = per_dof if all(v is not None for v in per_dof.values()) else None
        one_sided[p.name] = sides if all(v is not None for v in sides.values()) else None
    at_bound = {}
    for p in parameters:
        tolerance = 1e-6 * (p.upper - p.lower)
        value = float(found.values[p.name])
        if value <= p.lower + tolerance or value >= p.upper - tolerance:
            at_bound[p.name] = "lower" if value <= p.lower + tolerance else "upper"
    names = [p.name for p in parameters]
    table = parameter_identifiability(names, found.values, {p.name: p.sd for p in parameters},
                                      residuals, jacobians, settings.identifiable_within_sd,
                                      noise_floor=settings.measurement_noise, at_bound=at_bound,
                                      one_sided=one_sided)
    return table, identifiable_combinations(table)
