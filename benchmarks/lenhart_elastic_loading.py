"""Benchmark: can an extensor load explain the Lenhart knee's elastic dynamic-MRI trial?

``calibration_lenhart.py`` calibrates on the passive trial and predicts the elastic one under the
passive trial's loading (the band's resistance and the quadriceps force it drew were not
measured); its elastic AP misses the 2 mm target. This benchmark keeps those calibrated
parameters (read from ``benchmarks/results/calibration_lenhart.json``) and simulates the elastic
trial under assumed extensor loads, to show how far loading can move the prediction:

* ``quadriceps_only``: no band; at each frame the quadriceps tension (shared by maximum isometric
  force) that zeroes the net flexion moment at the measured flexion (the passive structures'
  moment held by the quadriceps), found by secant steps on
  :func:`kneeflow.knee.equilibrium.flexion_generalized_force` with the secondary equilibrium
  solved at each tension;
* ``band_moment_ramp_<M>``: an elastic band as a flexing moment rising linearly as the knee
  extends, 0 at the trial's most flexed frame to M N m at its most extended, balanced likewise
  by the quadriceps;
* ``band_moment_<M>``: a pre-stretched band, a constant flexing moment M;
* ``ankle_force_<F>``: the band as a force F (N) on the shank 0.4 m below the knee, perpendicular
  to the tibia in the sagittal plane, pulling it posteriorly (direction from the measured
  flexion), its flexing moment balanced by the quadriceps;
* ``flexor_band_ramp_<M>``, ``flexor_band_<M>``: the opposite hypothesis, a band resisting
  flexion (an extending moment rising linearly as the knee flexes, 0 at the trial's most extended
  frame to M N m at its most flexed, or constant M) held by the hamstrings (semimembranosus,
  semitendinosus, biceps femoris long and short heads, sharing the tension by maximum isometric
  force; the quadriceps stay at the trial's 2 % activation) instead of the quadriceps: what a
  flexor-dominated trial would do to AP and IE. The data's README describes the elastic trial as
  the opposite (a band resisting extension, quadriceps loaded), so these loadings are a test of
  what kind of load the measured shift looks like, not a candidate protocol.

Also written: the measured elastic-minus-passive AP and IE in 5 deg flexion bins (the loading
effect the data show). Elsewhere the calibration's loading (its JSON's ``loads``: 2 % activation,
gravity off or supine).
Writes ``benchmarks/results/lenhart_elastic_loading.json``.

Usage: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/lenhart_elastic_loading.py [--stride 3]``
"""

from __future__ import annotations

import kneeflow  # noqa: F401  (first: kneeflow pins numpy's CPU dispatch before numpy loads)
import argparse
import sys
import time
import warnings
from dataclasses import replace

import numpy as np

from figures import write_figures
from lenhart_setup import LENHART, REPO, add_calibration_argument, available, calibrated_knee, calibrated_values

CARTILAGE_MM = 2.0
SHANK_LEVER_M = 0.4
#: the loadings compared: (name, kind, magnitude)
LOADINGS = (("passive_loading", "none", 0.0), ("quadriceps_only", "moment_ramp", 0.0),
            ("band_moment_ramp_10", "moment_ramp", 10.0), ("band_moment_ramp_20", "moment_ramp", 20.0),
            ("band_moment_10", "moment", 10.0), ("band_moment_20", "moment", 20.0),
            ("ankle_force_25", "ankle_force", 25.0), ("ankle_force_50", "ankle_force", 50.0),
            ("flexor_band_ramp_5", "flexor_moment_ramp", 5.0), ("flexor_band_ramp_10", "flexor_moment_ramp", 10.0),
            ("flexor_band_5", "flexor_moment", 5.0), ("flexor_band_10", "flexor_moment", 10.0))
#: the muscles that balance each kind of band (their tension shared by maximum isometric force)
BALANCING = {"flexor_moment_ramp": "hamstrings", "flexor_moment": "hamstrings"}


def band_load(kind: str, magnitude: float, flexion_rad: float, flexion_span: tuple[float, float]) -> dict:
    """The band's load at one frame as KneeLoads fields (femoral GS frame; flexing positive)."""
    low, high = flexion_span
    if kind == "moment_ramp":
        return {"flexing_moment_nm": magnitude * (high - flexion_rad) / (high - low)}
    if kind == "moment":
        return {"flexing_moment_nm": magnitude}
    if kind == "flexor_moment_ramp":
        return {"flexing_moment_nm": -magnitude * (flexion_rad - low) / (high - low)}
    if kind == "flexor_moment":
        return {"flexing_moment_nm": -magnitude}
    if kind == "ankle_force":
        # the tibia's posterior axis in the femoral GS frame at this flexion: Rz(-flexion) (-X)
        c, s = np.cos(flexion_rad), np.sin(flexion_rad)
        return {"tibia_force_n": magnitude * np.array([-c, s, 0.0]),
                "tibia_moment_nm": np.array([0.0, 0.0, -SHANK_LEVER_M * magnitude])}   # about -e1: flexing
    return {}


def balanced_frame(knee, flexion_rad, q, frozen, loads, shares, settings, tension_n, tolerance_nm=0.02):
    """The tension of the muscles in ``shares`` (the quadriceps, or the hamstrings) zeroing the
    flexion moment at this flexion (secant steps from ``tension_n``) and the equilibrium there."""
    from kneeflow.knee.equilibrium import flexion_generalized_force, solve_equilibrium
    from kneeflow.predict.load_controlled import with_quadriceps

    def moment(tension, q, frozen):
        frame_loads = with_quadriceps(loads, shares, tension)
        state = solve_equilibrium(knee, flexion_rad, q, frame_loads, settings, frozen_paths=frozen)
        return flexion_generalized_force(knee, flexion_rad, state.q, frame_loads, settings), state

    t1, (m1, s1) = tension_n, moment(tension_n, q, frozen)
    t2 = t1 + 50.0
    m2, s2 = moment(t2, s1.q, s1.frozen_paths)
    for _ in range(8):
        if abs(m2) < tolerance_nm or m2 == m1:
            break
        t3 = max(t2 - m2 * (t2 - t1) / (m2 - m1), 0.0)
        t1, m1, s1 = t2, m2, s2
        t2 = t3
        m2, s2 = moment(t2, s1.q, s1.frozen_paths)
    return s2, t2, m2


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stride", type=int, default=3, help="every k-th measured frame (calibration_lenhart's)")
    add_calibration_argument(parser)
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "lenhart_elastic_loading.json"))
    args = parser.parse_args(argv)
    if not available("lenhart_elastic_loading"):
        return 0
    warnings.simplefilter("ignore")
    t_start = time.perf_counter()
    found = calibrated_knee(args.calibration, "lenhart_elastic_loading", CARTILAGE_MM)
    if found is None:
        return 0
    calibration, knee, trial_loads = found
    calibrated = calibrated_values(calibration)
    from kneeflow.calibrate.measured import read_measured_kinematics
    from kneeflow.calibrate.trial import kinematic_error, model_kinematics, simulate_trial
    from kneeflow.knee.simulate import SimulationResult
    from kneeflow.knee.equilibrium import EquilibriumSettings
    from kneeflow.predict.load_controlled import HAMSTRING_PREFIXES, quadriceps_shares

    trials = {t: read_measured_kinematics(LENHART / "dynamic_mri" / f"{t}_body_transformations.sto", knee)
              for t in ("passive", "elastic")}
    elastic = trials["elastic"]
    frames = np.arange(0, elastic.n_frames, args.stride)
    flexion = elastic.flexion_rad[frames]
    span = (float(flexion.min()), float(flexion.max()))
    settings = EquilibriumSettings()
    shares = {"quadriceps": quadriceps_shares(knee), "hamstrings": quadriceps_shares(knee, HAMSTRING_PREFIXES)}
    base = simulate_trial(knee, elastic, trial_loads, settings, frames=frames)
    dofs = ("ap", "ie", "vv", "ml", "si")
    results = {}
    for name, kind, magnitude in LOADINGS:
        t0 = time.perf_counter()
        if kind == "none":
            result, tensions, residuals = base, None, None
        else:
            states, tensions, residuals = [], [], []
            q, frozen, tension = base.states[0].q, base.states[0].frozen_paths, 50.0
            balancing = BALANCING.get(kind, "quadriceps")
            for k, f in zip(frames, flexion):
                band = band_load(kind, magnitude, float(f), span)
                loads = trial_loads.at(float(elastic.time_s[k]), knee.muscles)
                loads = replace(loads, generalized_n={knee.flexion: band.pop("flexing_moment_nm", 0.0)},
                                **{key: value for key, value in band.items()})
                state, tension, residual = balanced_frame(knee, float(f), q, frozen, loads, shares[balancing], settings,
                                                          tension)
                states.append(state)
                tensions.append(tension)
                residuals.append(residual)
                q, frozen = state.q, state.frozen_paths
            result = SimulationResult(base.name, states, base.labels, base.seconds)
        error = kinematic_error(knee, result, elastic, frames, dofs)
        model = model_kinematics(knee, result)
        results[name] = {
            "kind": kind, "magnitude": magnitude, **{k: v for k, v in error.items() if k != "objective"},
            "meets_elastic_targets": error["ap_rms_mm"] <= 2.0 and error["ie_rms_deg"] <= 3.0,
            "balanced_by": None if tensions is None else balancing,
            "balancing_tension_n": None if tensions is None else [float(min(tensions)), float(max(tensions))],
            "max_abs_flexion_moment_residual_nm": None if residuals is None else float(np.max(np.abs(residuals))),
            "model_ap_mm": (model["anterior_translation_m"] * 1e3).tolist(), "wall_s": time.perf_counter() - t0}
        print(f"{name}: AP {error['ap_rms_mm']:.2f} mm, IE {error['ie_rms_deg']:.2f} deg, "
              f"{results[name]['balanced_by']} {results[name]['balancing_tension_n']} N", flush=True)
    bins = []
    passive = trials["passive"]
    for low in range(5, 55, 5):
        inside = {t: (np.rad2deg(m.flexion_rad) >= low) & (np.rad2deg(m.flexion_rad) < low + 5) for t, m in trials.items()}
        if inside["passive"].any() and inside["elastic"].any():
            mean = {t: {c: float(np.mean(trials[t].tibiofemoral[c][inside[t]])) for c in
                        ("anterior_translation_m", "internal_rotation_rad", "superior_translation_m")} for t in trials}
            bins.append({"flexion_deg": [low, low + 5], "frames": {t: int(inside[t].sum()) for t in trials},
                         "ap_mm": 1e3 * (mean["elastic"]["anterior_translation_m"] - mean["passive"]["anterior_translation_m"]),
                         "ie_deg": float(np.rad2deg(mean["elastic"]["internal_rotation_rad"]
                                                    - mean["passive"]["internal_rotation_rad"])),
                         "si_mm": 1e3 * (mean["elastic"]["superior_translation_m"] - mean["passive"]["superior_translation_m"])})
    write_figures(args.out, {
        "about": "the elastic trial simulated with calibration_lenhart.json's calibrated parameters under assumed "
                 "extensor loads (the band and quadriceps force were not measured)",
        "parameters": calibrated, "frames": int(len(frames)), "flexion_deg": np.rad2deg(span).tolist(),
        "measured_ap_mm": (elastic.tibiofemoral["anterior_translation_m"][frames] * 1e3).tolist(),
        "loadings": results, "measured_elastic_minus_passive": bins,
        "targets": {"ap_rms_mm": 2.0, "ie_rms_deg": 3.0}, "wall_s": time.perf_counter() - t_start,
        "command": "OMP_NUM_THREADS=1 .venv/bin/python benchmarks/lenhart_elastic_loading.py " + " ".join(argv or sys.argv[1:]),
    }, echo=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
