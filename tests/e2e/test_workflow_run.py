"""End to end: `snakemake --cores 2` on the demo subject in a fresh folder, every stage, with the
default config except a small calibration design and gain tuning (``quick_config.yaml``: the
CI run; the default sizes and the calibration and lunge acceptance on them are in
``test_workflow_default_run.py``, marked slow).

Checks the acceptance on the demo: surfaces within 0.2 mm mean / 0.6 mm p95 of the
truth, implants within 0.5 mm / 0.5 deg (automatic and from 5 mm / 5 deg perturbed starts);
that a second run has nothing to do, and that editing one segmentation value reruns the
segmentation only; that the calibration and the prediction run through and write what they
should.
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import QUICK_CONFIG as QUICK, SNAKEMAKE, run_quick_workflow


@pytest.fixture(scope="module")
def workdir(quick_workdir):
    run_quick_workflow(quick_workdir)
    return quick_workdir


def test_outputs_exist(workdir):
    for name in ("femur", "tibia", "patella", "fibula", "femoral_component", "tibial_tray", "tibial_insert"):
        assert (workdir / "results" / "demo" / "meshes" / f"{name}.stl").is_file(), name
    for name in ("labels.nii.gz", "labels.tsv", "labels.ctbl", "landmarks.json", "implant_poses.json", "qc.json", "overview.png"):
        assert (workdir / "results" / "demo" / "segmentation" / name).is_file(), name
    assert (workdir / "logs" / "demo" / "segment.log").is_file()
    assert (workdir / "benchmarks" / "results" / "demo" / "segment.tsv").is_file()


def test_demo_surfaces_within_limits(workdir):
    qc = json.loads((workdir / "results" / "demo" / "segmentation" / "qc.json").read_text())
    for name in ("femur", "tibia", "patella"):
        structure = qc["structures"][name]
        assert structure["watertight"]
        distance = structure["surface_distance_to_reference"]
        assert distance["mean_mm"] <= 0.2, (name, distance)
        assert distance["p95_mm"] <= 0.6, (name, distance)


def test_demo_implants_within_limits(workdir):
    from kneeflow.meshio import load_mesh
    from kneeflow.segment.register import icp, perturbed_poses, pose_error

    qc = json.loads((workdir / "results" / "demo" / "segmentation" / "qc.json").read_text())
    for name, error in qc["pose_error_to_reference"].items():
        assert error["translation_mm"] <= 0.5 and error["rotation_deg"] <= 0.5, (name, error)
    truth = json.loads((workdir / "resources" / "demo" / "truth" / "poses.json").read_text())
    truth = truth.get("poses", truth)
    for name in ("femoral_component", "tibial_tray"):
        cad = load_mesh(workdir / "resources" / "demo" / "cad" / f"{name}.stl")
        target = load_mesh(workdir / "results" / "demo" / "segmentation" / f"segmented_{name}.stl")
        true_pose = np.asarray(truth[name])
        centre = true_pose[:3, :3] @ cad.center_mass + true_pose[:3, 3]
        for start in perturbed_poses(true_pose, centre, 2, seed=3):
            error = pose_error(icp(cad, target, start).pose, true_pose, cad)
            assert error["translation_m"] <= 0.5e-3 and error["rotation_deg"] <= 0.5, (name, error)


def _dry_run(repo, workdir, tmp_path=None, override: str | None = None) -> str:
    """`snakemake -n` of the quick run's folder (``override``: extra config YAML text); its output."""
    configs = [str(QUICK)]
    if override is not None:
        configs.append(str(tmp_path / "override.yaml"))
        (tmp_path / "override.yaml").write_text(override)
    run = subprocess.run([str(SNAKEMAKE), "-s", str(repo / "Snakefile"), "-d", str(workdir), "-n",
                          "--configfile", *configs], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stdout + run.stderr


def test_second_run_has_nothing_to_do(repo, workdir):
    assert "Nothing to be done" in _dry_run(repo, workdir)


def test_editing_a_segment_value_reruns_segment_only(repo, workdir, tmp_path):
    out = _dry_run(repo, workdir, tmp_path, "segment:\n  taubin_iterations: 12\n")
    assert "segment" in out and "demo_subject" not in out.split("Job stats")[-1]


def test_editing_the_demo_knee_extension_step_reruns_that_trial_not_the_demo_ct(repo, workdir, tmp_path):
    stats = _dry_run(repo, workdir, tmp_path, "demo:\n  knee_extension_step_deg: 2.5\n").split("Job stats")[-1]
    assert "demo_knee_extension" in stats and "calibrate" in stats
    for upstream in ("demo_subject", "demo_trials", "segment", "knee_assemble"):
        assert upstream not in stats, upstream


def test_user_label_map_round_trip(workdir, tmp_path):
    """The stage's own label map, given back as a user label map (as from 3D Slicer), gives the same surfaces."""
    kneeflow = Path(sys.executable).parent / "kneeflow"
    seg = workdir / "results" / "demo" / "segmentation"
    demo = workdir / "resources" / "demo"
    run = subprocess.run([str(kneeflow), "-q", "segment", str(demo / "ct.nii.gz"), "--out", str(tmp_path / "out"),
                          "--labels", str(seg / "labels.nii.gz"), "--label-table", str(seg / "labels.tsv"),
                          "--cad", f"femoral_component={demo / 'cad' / 'femoral_component.stl'}",
                          "--cad", f"tibial_tray={demo / 'cad' / 'tibial_tray.stl'}",
                          "--reference", str(demo / "truth")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    qc = json.loads((tmp_path / "out" / "segmentation" / "qc.json").read_text())
    for name in ("femur", "tibia", "patella"):
        distance = qc["structures"][name]["surface_distance_to_reference"]
        assert distance["mean_mm"] <= 0.2 and distance["p95_mm"] <= 0.6, (name, distance)


def test_demo_trials_through_the_musculoskeletal_stage(workdir):
    """The demo's three trials run in the default workflow; IK within 2 deg RMS of the generator's truth."""
    from kneeflow.ms.motion_io import read_storage

    for trial in ("static", "knee_extension", "lunge"):
        out = workdir / "results" / "demo" / "ms" / trial
        for name in ("ik.csv", "id.csv", "muscle_forces.csv", "activations.csv", "joint_reactions.csv", "qc.json",
                     "figures/overview.png"):
            assert (out / name).is_file(), (trial, name)
        ik = pd.read_csv(out / "ik.csv")
        truth = read_storage(workdir / "resources" / "demo" / "trials" / "truth" / f"{trial}_coordinates.sto")
        for coordinate in ("knee_flex_r", "hip_flex_r", "ankle_flex_r"):
            column = next(c for c in ik.columns if c.startswith(coordinate + "_"))
            n = min(len(ik), len(truth.time_s))
            error = ik[column].to_numpy()[:n] - truth.values[:n, truth.columns.index(coordinate)]
            assert np.degrees(np.sqrt(np.mean(error ** 2))) <= 2.0, (trial, coordinate)


def test_demo_scaling_recovers_the_subject_size(workdir):
    """The generic template (1.75 m) scaled from the demo's static trial: segment scale within 2 % of the truth."""
    truth = json.loads((workdir / "resources" / "demo" / "trials" / "truth" / "segment_lengths.json").read_text())
    qc = json.loads((workdir / "results" / "demo" / "ms" / "lunge" / "qc.json").read_text())
    factors = qc["scaling"]["scale_factors"]
    expected = truth["height_m"] / 1.75   # the generator scales the template uniformly by height
    for body in ("femur_r", "tibia_r", "pelvis"):
        assert abs(factors[body][1] / expected - 1.0) <= 0.02, (body, factors[body], expected)


def test_demo_calibration_runs_through_and_lowers_the_objective(workdir):
    """The calibration of the quick run: the configured design, refinement and polish; the best
    objective below the model's initial one; every reference strain rated identifiable or not;
    the validation against the hidden truth written."""
    out = workdir / "results" / "demo" / "calibration"
    for name in ("doe.csv", "calibrated.yaml", "sensitivity.csv", "identifiability.csv",
                 "identifiable_combinations.csv", "kinematics.csv", "qc.json",
                 "figures/calibration_space.png", "figures/convergence.png", "figures/sensitivity.png",
                 "figures/recovery.png"):
        assert (out / name).is_file(), name
    qc = json.loads((out / "qc.json").read_text())
    assert qc["best_objective"] < qc["initial"]["objective"], qc
    assert qc["contact"] == {"knee_contact": "fe", "pf_contact": "ef"}     # the default: the FE insert
    combos = pd.read_csv(out / "identifiable_combinations.csv")
    # one per parameter with a usable sensitivity (5 unless both of a parameter's steps failed)
    assert 1 <= len(combos) <= 5 and list(combos["combination"]) == list(range(1, len(combos) + 1))
    assert combos["half_width_95_sd"].is_monotonic_increasing
    phases = list(pd.read_csv(out / "doe.csv")["phase"])
    assert phases.count("design") == 16 and phases.count("refinement") == 4
    assert 0 < phases.count("polish") <= 1 + 1 * 7
    validation = json.loads((out / "validation.json").read_text())
    assert set(validation["identifiable"]) | set(validation["not_identifiable"]) == set(validation["parameters"])
    assert set(validation["fit"]) == {"ap", "ie"}
    assert [c["combination"] for c in validation["combinations"]] == list(combos["combination"])


def test_demo_lunge_prediction_runs_through(workdir):
    """The lunge prediction of the quick run: every output file, the tuning as configured,
    saturation reported, flexion tracked (within 1 deg RMS) and the validation written."""
    out = workdir / "results" / "demo" / "prediction" / "lunge"
    for name in ("gains.csv", "kinematics.csv", "kinematics.mot", "forces.csv", "pid.csv", "qc.json",
                 "validation.json", "stress.csv", "figures/tracking.png", "figures/kinematics.png", "figures/loads.png", "figures/validation.png"):
        assert (out / name).is_file(), name                     # stress.csv: the default FE insert contact
    assert list((out / "pressure").glob("*.ply")) and list((out / "stress").glob("*.vtu"))
    qc = json.loads((out / "qc.json").read_text())
    assert qc["tuning_candidates"] == 4
    assert qc["contact"] == {"knee_contact": "fe", "pf_contact": "ef"}     # the calibration's model
    assert "quadriceps_saturated_steps" in qc and "rotation_saturated_steps" in qc
    # TF medial, lateral and total contact, with the FE insert as with elastic foundation
    forces = pd.read_csv(out / "forces.csv")
    np.testing.assert_allclose(forces["knee_contact_medial_N"] + forces["knee_contact_lateral_N"],
                               forces["knee_contact_total_N"], rtol=0.05)
    validation = json.loads((out / "validation.json").read_text())
    assert {"tracking_within_limits", "secondary_within_limits", "tf_contact"} <= set(validation)
    assert validation["dofs"]["flexion"]["rms"] <= 1.0, validation["dofs"]
    # the issue-6 limits hold with the small design too (at e8b46fa: AP 0.15 mm, IE 0.14 deg RMS)
    assert validation["tracking_within_limits"] and validation["secondary_within_limits"], validation["dofs"]
    assert validation["tf_contact"]["within_limit"], validation["tf_contact"]
