"""The demo subject's measured lunge knee kinematics, from the knee with hidden true properties.

What the prediction stage is validated against (issue: "its lunge trial comes from the
generator's knee with the hidden true properties"):

1. the truth knee of :mod:`.knee_extension` (the demo's assembled knee, the hidden true reference
   strains, its finer finite-element insert and elastic-foundation patellofemoral contact);
2. the lunge's weight-bearing part (flexion >= ``min_flexion_deg``: the prediction's window) at
   ``time_step_s``, under the prediction's loads (:func:`kneeflow.predict.trial.read_trial_loads`:
   -tau of the musculoskeletal stage's inverse dynamics on the knee coordinates, its hamstring and
   gastrocnemius tensions; the shank-foot inertial moment taken out on flexion):
   * knee flexion prescribed: the musculoskeletal stage's (``ik.csv``);
   * tibial rotation held on the truth knee's passive rotation-flexion coupling (its unloaded
     knee extension, ``truth/knee_extension_kinematics.csv``, at the same flexion) by a stiff
     spring on the Grood & Suntay rotation (:data:`ROTATION_STIFFNESS_NM_RAD`), whose reaction is
     the true internal-external torque;
   * the quadriceps tension at every frame the one whose flexion moment gives the measured
     flexion acceleration (secant iteration on the tension), i.e. the knee follows the measured
     flexion in dynamic equilibrium, with the flexion inertia the prediction uses;
   * the other secondary coordinates by quasi-static equilibrium;
3. measured = truth + independent Gaussian noise, ``noise_deg`` on rotations (flexion included:
   it is measured too) and ``noise_mm`` on translations.

Outputs: the measured Grood & Suntay CSV (the prediction's targets), the noise-free truth CSV, and
the true forces (TF contact total, medial, lateral; PF contact; quadriceps; rotation torque).
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError
from ..provenance import provenance, write_json
from .knee_extension import GS_OUTPUT, TRUTH_CONTACT, TRUTH_FE, TRUTH_GRID_SPACING_M, truth_knee

log = logging.getLogger("kneeflow.demo")

#: stiffness of the spring holding the truth's tibial rotation on its coupling curve (N m/rad):
#: 20 N m of reaction moves it by 0.1 deg
ROTATION_STIFFNESS_NM_RAD = 1.0e4
#: the quadriceps tension is iterated until the flexion moment is within this of the wanted (N m)
MOMENT_TOLERANCE_NM = 0.05
#: largest change of the quadriceps tension per secant iteration (N)
MAX_TENSION_CHANGE_N = 500.0


def rotation_coupling(knee_extension_truth_csv) -> tuple[np.ndarray, np.ndarray]:
    """(flexion, internal rotation) in rad of the truth knee's passive extension, by flexion."""
    table = pd.read_csv(knee_extension_truth_csv)
    flexion = np.deg2rad(table["tf_flexion_deg"].to_numpy(float))
    rotation = np.deg2rad(table["tf_internal_rotation_deg"].to_numpy(float))
    order = np.argsort(flexion)
    return flexion[order], rotation[order]


def _solve_tension(knee, theta: float, previous, loads, tension: float, wanted_nm: float, shares, flexors,
                   equilibrium, floor_n: float):
    """The quadriceps tension whose equilibrium flexion moment at ``theta`` is ``wanted_nm``
    (secant from ``tension`` and ``tension`` + 100 N; ``previous``: the last frame's state), with
    that state."""
    from ..knee.equilibrium import flexion_generalized_force
    from ..predict.load_controlled import step_equilibrium, with_quadriceps

    from ..knee.equilibrium import EquilibriumError

    def moment(T, state):
        L = with_quadriceps(loads, shares, T, flexors, floor_n)
        solved = step_equilibrium(knee, state, L, theta, L, equilibrium)
        return flexion_generalized_force(knee, theta, solved.q, L, equilibrium) - wanted_nm, solved

    T0, (f0, s0) = tension, moment(tension, previous)
    if abs(f0) <= MOMENT_TOLERANCE_NM:
        return T0, s0
    slope = -0.04                              # N m per N: a typical quadriceps moment arm to start
    T1, f1, s1 = T0, f0, s0
    for _ in range(16):
        change = float(np.clip(-f1 / slope, -MAX_TENSION_CHANGE_N, MAX_TENSION_CHANGE_N))
        for _ in range(5):                     # a failed solve: half the change
            try:
                f2, s2 = moment(T1 + change, s1)
                break
            except EquilibriumError:
                change *= 0.5
        else:
            raise
        T0, f0, (T1, f1, s1) = T1, f1, (T1 + change, f2, s2)
        if abs(f1) <= MOMENT_TOLERANCE_NM:
            return T1, s1
        secant = (f1 - f0) / (T1 - T0)
        if secant < 0:                         # more tension must extend; else keep the last slope
            slope = secant
    raise RuntimeError(f"truth lunge: no quadriceps tension balances the flexion at {np.rad2deg(theta):.1f} deg "
                       f"(last moment error {f1:.3g} N m at {T1:.0f} N)")


def generate_lunge(knee_osim, ms_trial_dir, knee_extension_truth_csv, measured_csv, truth_csv, forces_csv,
                   summary_json, seed: int = 0, time_step_s: float = 0.01, min_flexion_deg: float = 20.0,
                   noise_mm: float = 0.3, noise_deg: float = 0.3) -> dict:
    """Simulate the truth knee through the lunge (module docstring); write the files."""
    from ..knee.equilibrium import EquilibriumSettings, GSLoad
    from ..knee.simulate import SimulationResult
    from ..knee.stage import forces_table
    from ..predict.load_controlled import (IE_COORDINATE, QUADRICEPS_FLOOR_N, internal_rotation, loaded_start,
                                           quadriceps_shares, HAMSTRING_PREFIXES)
    from ..predict.stage import EQUILIBRIUM_OPTIONS, weight_bearing_window
    from ..predict.trial import distal_inertia_from_model, loads_with_inertia, read_targets, read_trial_loads

    t0 = time.perf_counter()
    ms_trial_dir = Path(ms_trial_dir)
    knee, truth = truth_knee(knee_osim)
    targets = read_targets(ms_trial_dir)
    loads = read_trial_loads(ms_trial_dir, 0.02)
    inertia = distal_inertia_from_model(ms_trial_dir / "scaled_model.json")
    start_s, end_s = weight_bearing_window(targets, min_flexion_deg)
    times = np.arange(start_s, end_s + 1e-9, time_step_s)
    flexion = np.interp(times, targets.time_s, targets.flexion_rad)
    acceleration = np.interp(times, targets.time_s,
                             np.gradient(np.gradient(targets.flexion_rad, targets.time_s), targets.time_s))
    coupling = rotation_coupling(knee_extension_truth_csv)
    beyond = (flexion < coupling[0][0] - 1e-9) | (flexion > coupling[0][-1] + 1e-9)
    if beyond.any():
        raise InputError(knee_extension_truth_csv, "tf_flexion_deg",
                         f"the truth knee extension over the lunge's flexion, "
                         f"{np.rad2deg(flexion.min()):.1f}-{np.rad2deg(flexion.max()):.1f} deg (its rotation coupling; "
                         "raise demo.knee_extension_max_flexion_deg)",
                         f"{np.rad2deg(coupling[0][0]):.1f}-{np.rad2deg(coupling[0][-1]):.1f} deg")
    rotation = np.interp(flexion, *coupling)
    loads_at = loads_with_inertia(knee, loads, targets, inertia)
    equilibrium = EquilibriumSettings(**EQUILIBRIUM_OPTIONS)
    shares = quadriceps_shares(knee)
    flexors = quadriceps_shares(knee, HAMSTRING_PREFIXES)

    def spring(k):
        return {IE_COORDINATE: GSLoad(ROTATION_STIFFNESS_NM_RAD, float(rotation[k]))}

    first_loads = replace(loads_at(float(times[0])), gs_loads={})
    state, tension, _, _ = loaded_start(knee, float(flexion[0]), first_loads, shares, flexors, (-1000.0, 6000.0),
                                        equilibrium, rotation_rad=float(rotation[0]))
    log.info("truth lunge: %d frames, %.2f-%.2f s, flexion %.0f-%.0f deg", len(times), times[0], times[-1],
             np.rad2deg(flexion.min()), np.rad2deg(flexion.max()))
    states, tensions, torques, seconds = [], [], [], []
    for k, t in enumerate(times):
        start = time.perf_counter()
        base = replace(loads_at(float(t)), gs_loads=spring(k))
        tension, state = _solve_tension(knee, float(flexion[k]), state, base, tension,
                                        inertia * float(acceleration[k]), shares, flexors, equilibrium,
                                        QUADRICEPS_FLOOR_N)
        states.append(state)
        tensions.append(tension)
        torques.append(spring(k)[IE_COORDINATE].force(internal_rotation(knee, state)))
        seconds.append(time.perf_counter() - start)
        log.info("truth lunge frame %d/%d: flexion %.1f deg, quadriceps %.0f N, rotation torque %.2f N m, %.2f s",
                 k + 1, len(times), np.rad2deg(flexion[k]), tension, torques[-1], seconds[-1])
    sim = SimulationResult("truth_lunge", states, [{"time_s": float(t)} for t in times], seconds)
    gs = knee.grood_suntay({b: np.stack([s.poses[b] for s in states]) for b in states[0].poses})
    rng = np.random.default_rng([seed, 4])
    clean, noisy = {"time_s": times}, {"time_s": times}
    for column, unit in GS_OUTPUT:
        stem = column.rsplit("_", 1)[0]
        values = gs[f"tf_{column}"] * (np.rad2deg(1.0) if unit == "deg" else 1e3)
        clean[f"tf_{stem}_{unit}"] = values
        noisy[f"tf_{stem}_{unit}"] = values + rng.normal(0.0, noise_deg if unit == "deg" else noise_mm, len(values))
    forces = forces_table(knee, sim)
    forces["quadriceps_N"] = tensions
    forces["rotation_torque_Nm"] = torques
    for path, table in ((measured_csv, pd.DataFrame(noisy)), (truth_csv, pd.DataFrame(clean)), (forces_csv, forces)):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        table.to_csv(path, index=False, float_format="%.6f")
    summary = {
        "about": "the demo's true lunge knee mechanics; the measured kinematics are these plus noise",
        "frames": len(times), "time_step_s": time_step_s, "window_s": [float(times[0]), float(times[-1])],
        "min_flexion_deg": min_flexion_deg, "flexion_inertia_kgm2": inertia,
        "rotation": "held on the truth knee's passive rotation-flexion coupling by a "
                    f"{ROTATION_STIFFNESS_NM_RAD:g} N m/rad spring (its reaction: rotation_torque_Nm)",
        "quadriceps": "the tension whose flexion moment gives the measured flexion acceleration",
        "contact": TRUTH_CONTACT, "fe": TRUTH_FE, "grid_spacing_m": TRUTH_GRID_SPACING_M, "reference_strain": truth,
        "peak_tf_contact_N": float(forces["knee_contact_total_N"].max()),
        "peak_quadriceps_N": float(np.max(tensions)),
        "noise": {"translation_mm": noise_mm, "rotation_deg": noise_deg, "seed": seed,
                  "distribution": "independent Gaussian per frame and coordinate (flexion included)"},
        "seconds": time.perf_counter() - t0,
        "provenance": provenance({"seed": seed, "time_step_s": time_step_s, "min_flexion_deg": min_flexion_deg,
                                  "noise_mm": noise_mm, "noise_deg": noise_deg},
                                 {"knee": knee_osim, "ik": ms_trial_dir / "ik.csv", "id": ms_trial_dir / "id.csv",
                                  "muscle_forces": ms_trial_dir / "muscle_forces.csv",
                                  "knee_extension_truth": knee_extension_truth_csv}),
    }
    write_json(summary_json, summary)
    return summary
