"""Benchmark: the Lenhart knee's patellar tendon, model against the dynamic-MRI bone poses.

``calibration_lenhart.py`` misses the elastic trial's AP target, and ``lenhart_elastic_loading.py``
shows that no assumed extensor load brings it there: the calibrated model's quadriceps pull the
tibia anteriorly at every flexion of the trial, while the data have it about 4 mm posterior at
40-50 deg. This benchmark checks the one thing that sets the direction of that pull, the patellar
tendon's line of action, against the measurement, with the calibrated parameters of
``benchmarks/results/calibration_lenhart.json``:

* measured: the model's ``PT*`` strand attachments (patella and tibia) placed on the measured
  patella and tibia poses of the ``*_body_transformations.sto`` record;
* model: the same attachments on the calibrated model's solved poses of the same frames (loads
  as the calibration's JSON records them: 2 % activation, gravity off or supine).

Per frame: the tendon's sagittal angle in the tibial Grood & Suntay frame (deg; the mean of the
strands' patella-minus-tibia vectors, atan2(anterior, superior): positive when the tendon leans
anteriorly from its tibial insertion, so a tendon force pulls the tibia anteriorly), its straight
length (mm, mean over the strands), the patella's origin in the femoral GS frame, model minus
measured (mm), and the patellofemoral GS coordinates. Summary: mean and RMS angle difference,
mean lengths, the model's mean PT slack length.

The elastic record's patellar poses are implausible (``measured.warnings``); its measured columns
are reported but say nothing about the tendon.

Writes ``benchmarks/results/lenhart_patellar_tendon.json``.

Usage: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/lenhart_patellar_tendon.py [--stride 3] [--trials passive elastic]``
"""

from __future__ import annotations

import kneeflow  # noqa: F401  (first: kneeflow pins numpy's CPU dispatch before numpy loads)
import argparse
import sys
import time
import warnings

import numpy as np

from figures import write_figures
from lenhart_setup import LENHART, REPO, add_calibration_argument, available, calibrated_knee, calibrated_values

CARTILAGE_MM = 2.0          # calibration_lenhart.py's
TENDON_PREFIX = "PT"


def tendon_attachments(knee) -> list[tuple[tuple[str, np.ndarray], tuple[str, np.ndarray]]]:
    """Each patellar-tendon strand's (patella body, point), (tibia body, point), homogeneous, in
    the bodies' frames (m): its first and last path points."""
    out = []
    for name in knee.strands.names:
        if not name.startswith(TENDON_PREFIX):
            continue
        points = knee.osim.ligaments[name].path.points
        ends = [(p.body, p.frame_in_body @ np.r_[p.location, 1.0]) for p in (points[0], points[-1])]
        if ends[0][0] == knee.tibia:
            ends.reverse()
        if ends[0][0] != knee.patella or ends[1][0] != knee.tibia:
            raise ValueError(f"{name}: expected a strand from {knee.patella} to {knee.tibia}, "
                             f"got {ends[0][0]} to {ends[1][0]}")
        out.append((ends[0], ends[1]))
    if not out:
        raise ValueError(f"no {TENDON_PREFIX}* strands in {knee.source}")
    return out


def tendon_geometry(knee, attachments, poses: dict) -> tuple[np.ndarray, np.ndarray]:
    """Sagittal angle (deg, positive leaning anteriorly) and mean straight length (mm) of the
    tendon per frame, for ground poses {body: (n, 4, 4)}, in the tibial GS frame."""
    to_tibia = np.linalg.inv(poses[knee.tibia] @ knee.tibia_frame)
    vectors = []
    for (patella, p_point), (tibia, t_point) in attachments:
        top = np.einsum("nij,j->ni", poses[patella], p_point)
        bottom = np.einsum("nij,j->ni", poses[tibia], t_point)
        vectors.append(np.einsum("nij,nj->ni", to_tibia, top - bottom)[:, :3])
    vectors = np.asarray(vectors)                                   # strands x frames x 3
    mean = vectors.mean(axis=0)
    angle = np.rad2deg(np.arctan2(mean[:, 0], mean[:, 1]))         # X anterior, Y superior
    return angle, 1e3 * np.linalg.norm(vectors, axis=2).mean(axis=0)


def patella_in_femur_mm(knee, poses: dict) -> np.ndarray:
    """The patella's GS origin in the femoral GS frame (n, 3; mm: anterior X, superior Y, Z right)."""
    femur = poses[knee.femur] @ knee.femur_frame
    patella = poses[knee.patella] @ knee.patella_frame
    return 1e3 * np.einsum("nij,nj->ni", np.linalg.inv(femur), patella[:, :, 3])[:, :3]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stride", type=int, default=3, help="every k-th measured frame (calibration_lenhart's)")
    parser.add_argument("--trials", nargs="+", default=["passive", "elastic"], choices=("passive", "elastic"))
    add_calibration_argument(parser)
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "lenhart_patellar_tendon.json"))
    args = parser.parse_args(argv)
    if not available("lenhart_patellar_tendon"):
        return 0
    warnings.simplefilter("ignore")
    t_start = time.perf_counter()
    found = calibrated_knee(args.calibration, "lenhart_patellar_tendon", CARTILAGE_MM)
    if found is None:
        return 0
    calibration, knee, trial_loads = found
    calibrated = calibrated_values(calibration)
    from kneeflow.calibrate.measured import read_body_poses, read_measured_kinematics
    from kneeflow.calibrate.trial import simulate_trial

    attachments = tendon_attachments(knee)
    indices = [i for i, n in enumerate(knee.strands.names) if n.startswith(TENDON_PREFIX)]
    report = {}
    for trial in args.trials:
        path = LENHART / "dynamic_mri" / f"{trial}_body_transformations.sto"
        measured = read_measured_kinematics(path, knee)
        frames = np.arange(0, measured.n_frames, args.stride)
        recorded = {b: v[frames] for b, v in read_body_poses(path, (knee.femur, knee.tibia, knee.patella)).items()}
        result = simulate_trial(knee, measured, trial_loads, frames=tuple(frames))
        solved = {b: np.stack([s.poses[b] for s in result.states]) for b in (knee.femur, knee.tibia, knee.patella)}
        angle_measured, length_measured = tendon_geometry(knee, attachments, recorded)
        angle_model, length_model = tendon_geometry(knee, attachments, solved)
        offset = patella_in_femur_mm(knee, solved) - patella_in_femur_mm(knee, recorded)
        model_gs = knee.grood_suntay(solved)
        rows = []
        for k, f in enumerate(frames):
            row = {"frame": int(f), "flexion_deg": float(np.rad2deg(measured.flexion_rad[f])),
                   "tendon_angle_deg": {"measured": angle_measured[k], "model": angle_model[k]},
                   "tendon_length_mm": {"measured": length_measured[k], "model": length_model[k]},
                   "patella_origin_model_minus_measured_mm": dict(zip(("anterior", "superior", "right"), offset[k])),
                   "tendon_force_n": float(result.states[k].strand_force_n[indices].sum())}
            for column, values in measured.patellofemoral.items():
                scale = 1e3 if column.endswith("_m") else np.rad2deg(1.0)
                unit = "mm" if column.endswith("_m") else "deg"
                row[f"pf_{column.rsplit('_', 1)[0]}_{unit}"] = {"measured": float(values[f] * scale),
                                                                 "model": float(model_gs[f"pf_{column}"][k] * scale)}
            rows.append(row)
        difference = angle_model - angle_measured
        report[trial] = {
            "frames": int(len(frames)), "warnings": measured.warnings,
            "tendon_angle_model_minus_measured_deg": {"mean": float(difference.mean()),
                                                      "rms": float(np.sqrt(np.mean(difference ** 2))),
                                                      "max_abs": float(np.abs(difference).max())},
            "tendon_angle_deg_range": {"measured": [float(angle_measured.min()), float(angle_measured.max())],
                                       "model": [float(angle_model.min()), float(angle_model.max())]},
            "tendon_length_mm_mean": {"measured": float(length_measured.mean()), "model": float(length_model.mean())},
            "tendon_length_mm_sd": {"measured": float(length_measured.std()), "model": float(length_model.std())},
            "patella_origin_model_minus_measured_mm_mean": dict(zip(("anterior", "superior", "right"),
                                                                    offset.mean(axis=0).tolist())),
            "per_frame": rows}
        summary = report[trial]
        print(f"{trial}: tendon angle model - measured {summary['tendon_angle_model_minus_measured_deg']['mean']:+.2f} "
              f"deg (rms {summary['tendon_angle_model_minus_measured_deg']['rms']:.2f}); tendon length measured "
              f"{summary['tendon_length_mm_mean']['measured']:.1f} mm, model {summary['tendon_length_mm_mean']['model']:.1f}"
              f" mm; patella model - measured {np.round(offset.mean(axis=0), 1)} mm", flush=True)
    write_figures(args.out, {
        "about": "the patellar tendon's line of action and length, calibrated model (calibration_lenhart.json) "
                 "against the model's tendon attachments on the dynamic-MRI bone poses",
        "parameters": calibrated,
        "tendon_slack_length_mm_mean": float(1e3 * knee.strands.slack_length_m[indices].mean()),
        "tendon_strands": [knee.strands.names[i] for i in indices],
        "angle_convention": "atan2(anterior, superior) of the patella-minus-tibia attachment vector in the tibial GS "
                            "frame: positive leans anteriorly (a tendon force pulls the tibia anteriorly)",
        "loads": calibration.get("loads", "2 % activation, gravity off"),
        "trials": report, "wall_s": time.perf_counter() - t_start,
        "command": "OMP_NUM_THREADS=1 .venv/bin/python benchmarks/lenhart_patellar_tendon.py " + " ".join(argv or sys.argv[1:]),
    }, echo=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
