"""Benchmark: the generic model's passive muscle moments against Riener & Edrich (1999).

The static optimisation adds each muscle's passive fibre force to its active force, so a model
whose relaxed muscles pull too hard makes the antagonists fight them (the seated knee extension of
the demo had 2 kN of passive vasti at 90 deg of flexion, before the fit below). This script
evaluates the passive moments of the generic model's right-leg muscles
(:func:`kneeflow.ms.passive_moments.passive_muscle_moments`) about hip flexion, knee flexion and
ankle dorsiflexion on a grid of hip (0-90 deg), knee (0-110 deg) and ankle (-20..15 deg) angles and
compares them with the moments Riener & Edrich measured in ten relaxed subjects
(:func:`~kneeflow.ms.passive_moments.riener_edrich_passive_moments`; the knee's extension-limit
term left out, see there). It writes ``benchmarks/results/passive_moments.json``: RMS and largest
difference per joint, and the model's and measured moments at named postures (seated, long
sitting, standing, lunge).

``--fit`` also fits, per muscle group, where the passive curve starts (the Millard 2012
``FiberForceLengthCurve``'s ``strain_at_zero_force``, 0 in Rajagopal et al. 2016, with
``strain_at_one_norm_force`` kept 0.7 above it, so the curve's shape is Rajagopal's, shifted;
active properties untouched) to the same moments by least squares, with a weak pull towards 0
(0.5 N m of moment error per 0.1 of strain) so that groups the moments do not inform stay at 0.
It starts from the unfitted curves (strain_at_zero_force 0) whatever the file holds, and prints the
values to enter as ``fiber_force_length_curve`` in ``generic_lower_limb.yaml``. The figures are
of the model as the file has it.

Usage: ``.venv/bin/python benchmarks/passive_moments.py [--fit] [--out FILE]``
"""

from __future__ import annotations

import kneeflow  # noqa: F401  (first: kneeflow pins numpy's CPU dispatch before numpy loads)
import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from kneeflow.ms.generic_model import load_generic_model
from kneeflow.ms.muscle_model import RigidTendonMuscles, millard_fiber_force_length_curve
from kneeflow.ms.passive_moments import passive_muscle_moments, riener_edrich_passive_moments
from kneeflow.ms.paths import moment_arms, muscle_tendon_lengths
from kneeflow.provenance import blas_threads, cpu_dispatch

REPO = Path(__file__).resolve().parents[1]
COORDINATES = ("hip_flex_r", "knee_flex_r", "ankle_flex_r")
JOINTS = ("hip_flexion", "knee_flexion", "ankle_dorsiflexion")
HIP_DEG = np.arange(0.0, 91.0, 15.0)
KNEE_DEG = np.arange(0.0, 111.0, 10.0)
ANKLE_DEG = np.array([-20.0, -10.0, 0.0, 10.0, 15.0])
#: named postures (hip, knee, ankle deg): the demo's trials and the usual clinical positions
POSTURES = {"standing": (0, 0, 0), "seated, knee 90": (90, 90, 0), "long sitting (seated, knee 0)": (90, 0, 0),
            "lunge bottom (hip 60, knee 90)": (60, 90, 0), "supine, knee 90": (0, 90, 0),
            "deep squat (hip 90, knee 110, ankle 15)": (90, 110, 15)}
#: muscle groups whose passive curve the fit sets (right-leg names); the others keep 0.7
GROUPS = {"vasti": ("vasmed", "vaslat", "vasint"), "rectus_femoris": ("recfem",),
          "hamstrings": ("semimem", "semiten", "bflh"), "biceps_femoris_short": ("bfsh",),
          "gastrocnemius": ("gasmed", "gaslat"),
          "plantarflexors": ("soleus", "tibpost", "perbrev", "perlong", "fhl"),
          "dorsiflexors": ("tibant", "edl"),
          "gluteals": ("glmax1", "glmax2", "glmax3", "glmed1", "glmed2", "glmed3"),
          "iliopsoas": ("iliacus", "psoas"),
          "adductors": ("addmagProx", "addmagMid", "addmagDist", "addmagIsch", "addlong", "addbrev")}
DEFAULT_STRAIN = 0.7
PRIOR_NM = 0.5          # N m of moment error worth PRIOR_STRAIN of slack strain
PRIOR_STRAIN = 0.1
MAX_SLACK_STRAIN = 1.2


def curve_params(slack_strain: float) -> dict:
    """Millard passive curve shifted by ``slack_strain``: zero force up to 1 + slack_strain optimal
    fibre lengths, then Rajagopal's shape (one normalised force 0.7 further)."""
    return {"strain_at_zero_force": float(slack_strain),
            "strain_at_one_norm_force": float(slack_strain) + DEFAULT_STRAIN}


def grid():
    H, K, A = np.meshgrid(HIP_DEG, KNEE_DEG, ANKLE_DEG, indexing="ij")
    return H.ravel(), K.ravel(), A.ravel()


def pose(H, K, A):
    return {"hip_flex_r": np.radians(np.atleast_1d(H).astype(float)),
            "knee_flex_r": np.radians(np.atleast_1d(K).astype(float)),
            "ankle_flex_r": np.radians(np.atleast_1d(A).astype(float))}


def measured(H, K, A):
    m = riener_edrich_passive_moments(H, K, A)
    return np.stack([m.hip_flexion_Nm, m.knee_flexion_Nm, m.ankle_dorsiflexion_Nm], axis=1)


def fit_strains(model, H, K, A):
    """Least-squares fit of each group's shift of the passive curve (``strain_at_zero_force``).
    Lengths, moment arms and fibre kinematics do not depend on it and are computed once; only the
    curve is evaluated per trial shift."""
    names = list(model.muscles)
    q = pose(H, K, A)
    lengths = muscle_tendon_lengths(model, q)
    arms, _ = moment_arms(model, q, coordinate_names=list(COORDINATES))
    muscles = RigidTendonMuscles(model.muscles)
    kin = muscles.fiber_kinematics(lengths, np.zeros_like(lengths))
    scale = np.where(kin.at_minimum, 0.0, muscles.max_isometric_force * kin.cos_pennation)
    columns = {g: [names.index(f"{m}_r") for m in ms] for g, ms in GROUPS.items()}
    fixed = [j for j, n in enumerate(names) if n.endswith("_r") and not any(j in c for c in columns.values())]
    target = measured(H, K, A)
    curve0 = millard_fiber_force_length_curve(curve_params(0.0))
    base = np.einsum("nm,nmc->nc", scale[:, fixed] * curve0(kin.norm_fiber_length[:, fixed]), arms[:, fixed, :])

    def moments(x):
        total = base.copy()
        for (g, cols), e0 in zip(columns.items(), x):
            curve = millard_fiber_force_length_curve(curve_params(e0))
            total += np.einsum("nm,nmc->nc", scale[:, cols] * curve(kin.norm_fiber_length[:, cols]), arms[:, cols, :])
        return total

    def residuals(x):
        return np.concatenate([(moments(x) - target).ravel(), PRIOR_NM * x / PRIOR_STRAIN])

    sol = least_squares(residuals, np.full(len(GROUPS), 0.1), bounds=(0.0, MAX_SLACK_STRAIN), diff_step=1e-4)
    rms0 = float(np.sqrt(np.mean((moments(np.zeros(len(GROUPS))) - target) ** 2)))
    rms1 = float(np.sqrt(np.mean((moments(sol.x) - target) ** 2)))
    return {g: round(float(e), 2) for g, e in zip(GROUPS, sol.x)}, rms0, rms1, bool(sol.success)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "passive_moments.json"))
    parser.add_argument("--fit", action="store_true",
                        help="also fit each group's shift of the passive curve (strain_at_zero_force) and print it")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    model = load_generic_model()
    H, K, A = grid()
    M = passive_muscle_moments(model, pose(H, K, A), COORDINATES)
    target = measured(H, K, A)
    per_joint = {}
    for j, joint in enumerate(JOINTS):
        d = M[:, j] - target[:, j]
        k = int(np.argmax(np.abs(d)))
        per_joint[joint] = {"rms_difference_Nm": float(np.sqrt(np.mean(d ** 2))),
                            "largest_difference_Nm": float(d[k]),
                            "at_hip_knee_ankle_deg": [float(H[k]), float(K[k]), float(A[k])]}
    angles = np.array(list(POSTURES.values()), float)             # every posture in one evaluation
    model_at = passive_muscle_moments(model, pose(*angles.T), COORDINATES)
    measured_at = measured(*angles.T)
    postures = {label: {"hip_knee_ankle_deg": list(hka),
                        **{f"{joint}_Nm": {"model": round(float(m[j]), 2), "riener_edrich_1999": round(float(r[j]), 2)}
                           for j, joint in enumerate(JOINTS)}}
                for (label, hka), m, r in zip(POSTURES.items(), model_at, measured_at)}
    strains = {g: sorted({tuple(model.muscles[f"{m}_r"].curves.get("FiberForceLengthCurve", curve_params(0.0)).values())
                          for m in ms}) for g, ms in GROUPS.items()}
    result = {"model": "kneeflow generic lower limb (75 kg, 1.75 m reference), right leg, rigid tendon, relaxed",
              "measured": "Riener & Edrich 1999, J Biomech 32:539-544 (ten healthy subjects, relaxed), "
                          "knee extension-limit term left out",
              "grid_deg": {"hip_flexion": HIP_DEG.tolist(), "knee_flexion": KNEE_DEG.tolist(),
                           "ankle_dorsiflexion": ANKLE_DEG.tolist()},
              "fiber_force_length_curve_strains_at_zero_and_one_norm_force": strains,
              "per_joint": per_joint, "postures": postures}
    if args.fit:
        fitted, rms0, rms1, ok = fit_strains(model, H, K, A)
        result["fit"] = {"strain_at_zero_force": fitted, "strain_at_one_norm_force": "strain_at_zero_force + 0.7",
                         "rms_all_joints_before_Nm": rms0, "rms_all_joints_after_Nm": rms1, "converged": ok,
                         "prior": f"{PRIOR_NM} N m per {PRIOR_STRAIN} of strain_at_zero_force, towards 0",
                         "from": "strain_at_zero_force 0 for every group"}
        print(json.dumps(result["fit"], indent=1))
    result["wall_s"] = time.perf_counter() - t0
    result["cpu"] = cpu_dispatch()
    result["blas_threads"] = blas_threads()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    for joint, v in per_joint.items():
        print(f"{joint}: RMS {v['rms_difference_Nm']:.2f} N m, largest {v['largest_difference_Nm']:+.1f} N m "
              f"at hip/knee/ankle {v['at_hip_knee_ankle_deg']} deg")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
