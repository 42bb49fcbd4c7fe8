"""Diagnostic: what the knee's flexion moment is made of along the DM gait prediction.

Reads the outputs of ``benchmarks/predict_dm_gait.py`` (``benchmarks/results/predict_dm_gait/``:
the predicted poses and forces) and evaluates, at every ``--stride``-th frame, the generalized
force on knee flexion (N m, positive flexes; ``kneeflow.knee.equilibrium.flexion_generalized_force``,
virtual work along flexion with the secondary coordinates held) of

* the contact (the knee with and without its contacts): the tibiofemoral pair's; the
  patellofemoral pair adds nothing here, as the patella's coordinates are held in the femur's
  frame (its load reaches the tibia through the patellar tendon);
* the ligaments, the patellar tendon included (it carries the quadriceps tension to the tibia);
* the hamstrings, gastrocnemius, gracilis and sartorius at the prediction's tensions;

and the contact's lever: its moment over the TF contact force (m). A rigid-joint inverse
dynamics and static optimisation (the musculoskeletal stage) take the joint's compressive load
through the flexion axis; in the 6-DOF knee it goes through the contact, and its moment about
the axis is what the flexion PID's quadriceps then also has to hold. Writes
``benchmarks/results/dm_gait_flexion_moments.json`` (per frame, and means by phase).

Usage: ``.venv/bin/python benchmarks/dm_gait_flexion_moments.py [--stride 2]``
"""

from __future__ import annotations

import kneeflow  # noqa: F401  (first: kneeflow pins numpy's CPU dispatch before numpy loads)
import argparse
import dataclasses
import json
import sys

import numpy as np
import pandas as pd
from dm_trials import DM, REPO, dm_available
from figures import write_figures

RESULTS = REPO / "benchmarks" / "results"
FLEXORS = ("bflh_r", "bfsh_r", "semimem_r", "semiten_r", "gaslat_r", "gasmed_r", "grac_r", "sart_r")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default=str(RESULTS / "predict_dm_gait"), help="predict_dm_gait.py's folder")
    parser.add_argument("--stride", type=int, default=2, help="every n-th frame")
    parser.add_argument("--out", default=str(RESULTS / "dm_gait_flexion_moments.json"))
    args = parser.parse_args(argv)
    if not dm_available("dm_gait_flexion_moments"):
        return 0
    prediction = RESULTS / "predict_dm_gait.json"
    kinematics_csv = f"{args.work}/prediction/kinematics.csv"
    try:
        kinematics, forces = pd.read_csv(kinematics_csv), pd.read_csv(f"{args.work}/prediction/forces.csv")
        toe_off_percent = json.loads(prediction.read_text())["toe_off"]["percent"]
    except FileNotFoundError as missing:
        print(f"dm_gait_flexion_moments: run benchmarks/predict_dm_gait.py first ({missing.filename} not found)",
              file=sys.stderr)
        return 1
    from kneeflow.knee.equilibrium import KneeLoads, flexion_generalized_force
    from kneeflow.knee.model import knee_from_osim

    knee = knee_from_osim(DM / "DM.osim", contact="ef", geometry_dir=DM / "geometry")   # the benchmark's model
    without_contact = dataclasses.replace(knee, contacts=[])
    no_loads = KneeLoads(gravity=False)
    start, end = kinematics["time_s"].iloc[0], kinematics["time_s"].iloc[-1]
    frames = []
    for i in range(0, len(kinematics), args.stride):
        flexion = float(kinematics.at[i, knee.flexion])
        q = kinematics.loc[i, knee.secondary].to_numpy(float)
        passive = flexion_generalized_force(knee, flexion, q, no_loads)
        ligaments = flexion_generalized_force(without_contact, flexion, q, no_loads)
        tensions = {m: float(forces.at[i, f"{m}_N"]) for m in FLEXORS if f"{m}_N" in forces}
        flexors = flexion_generalized_force(without_contact, flexion, q,
                                            KneeLoads(muscle_tension_n=tensions, gravity=False)) - ligaments
        tf_n = float(forces.at[i, "knee_contact_total_N"])
        frames.append({"percent": 100.0 * (kinematics.at[i, "time_s"] - start) / (end - start),
                       "flexion_deg": float(np.degrees(flexion)), "tf_contact_n": tf_n,
                       "quadriceps_pid_n": float(forces.at[i, "quadriceps_pid_N"]),
                       "contact_nm": passive - ligaments, "ligaments_nm": ligaments, "flexors_nm": flexors,
                       "contact_lever_m": (passive - ligaments) / tf_n if tf_n > 100 else None})
    table = pd.DataFrame(frames)
    phases = {}
    for phase, mask in (("stance", table["percent"] < toe_off_percent), ("swing", table["percent"] >= toe_off_percent)):
        part = table[mask]
        phases[phase] = {column: float(part[column].mean()) for column in
                         ("tf_contact_n", "quadriceps_pid_n", "contact_nm", "ligaments_nm", "flexors_nm")}
        phases[phase]["contact_lever_m"] = float(part["contact_lever_m"].dropna().mean())
    figures = {"source": str(args.work), "model": "DM.osim, elastic-foundation contact (as predict_dm_gait.py)",
               "sign": "generalized force on knee flexion, N m, positive flexes", "toe_off_percent": toe_off_percent,
               "by_phase": phases, "frames": frames}
    write_figures(args.out, figures, echo=False)
    print(json.dumps({"by_phase": phases}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
