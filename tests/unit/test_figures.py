"""Reviewer figures of the calibration and the prediction (kneeflow.calibrate.figures,
kneeflow.predict.figures, kneeflow plot), on small synthetic tables in the stages' formats."""
import kneeflow  # noqa: F401  (first: kneeflow pins numpy's CPU dispatch before numpy loads)
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from kneeflow.calibrate.figures import _runs, calibration_space_figure, recovery_figure, write_calibration_figures
from kneeflow.errors import InputError
from kneeflow.figures import save_png
from kneeflow.knee.kinematics import GS_COLUMNS
from kneeflow.ms.figures import write_trial_overview
from kneeflow.predict.figures import force_groups, kinematics_figure, write_prediction_figures

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
RUNS = ("measured", "initial", "calibrated", "pcl_deficient")


def _drawn_pixels(path: Path) -> float:
    """Share of the image's pixels that are not white (something was drawn)."""
    import matplotlib.image

    image = matplotlib.image.imread(path)[..., :3]
    return float(np.mean(np.any(image < 0.95, axis=-1)))


def _calibration_folder(folder: Path) -> Path:
    flexion = np.radians(np.arange(0.0, 80.0, 5.0))
    kinematics = {"time_s": np.arange(len(flexion)) * 0.1, "flexion_deg": np.degrees(flexion)}
    for k, run in enumerate(RUNS):
        for column in GS_COLUMNS:
            kinematics[f"{run}_tf_{column}"] = flexion if column == "flexion_rad" else (k + 1) * 1e-3 * np.sin(flexion)
    pd.DataFrame(kinematics).to_csv(folder / "kinematics.csv", index=False)
    objective = np.r_[np.linspace(2.0, 1.0, 8), np.linspace(0.9, 0.7, 4)]
    doe = pd.DataFrame({"evaluation": np.arange(12), "phase": ["design"] * 8 + ["refinement"] * 4,
                        "objective": objective, "status": ["ok"] * 11 + ["failed"]})
    doe.to_csv(folder / "doe.csv", index=False)
    pd.DataFrame({"parameter": ["PCLal.reference_strain"] * 2 + ["MCLs.reference_strain"] * 2,
                  "step_sd": [-1, 1, -1, 1], "delta_ap_rms_mm": [0.1, 0.05, 0.0, 0.02],
                  "delta_ie_rms_deg": [0.2, -0.01, 0.03, 0.04]}).to_csv(folder / "sensitivity.csv", index=False)
    return folder


def _prediction_folder(folder: Path) -> Path:
    t = np.linspace(0.0, 1.0, 21)
    flexion = np.radians(20 + 40 * np.sin(np.pi * t))
    pd.DataFrame({"time_s": t, "target_flexion_rad": flexion, "flexion_rad": flexion + 1e-3,
                  "quadriceps_n": 800 * np.sin(np.pi * t), "quadriceps_saturated": t > 0.9,
                  "target_internal_rotation_rad": 0.01 * t, "internal_rotation_rad": 0.011 * t,
                  "rotation_torque_nm": -5 * t, "rotation_saturated": False}).to_csv(folder / "pid.csv", index=False)
    kinematics = {"time_s": t}
    kinematics.update({f"tf_{c}": 1e-3 * (k + 1) * np.cos(t) for k, c in enumerate(GS_COLUMNS)})
    pd.DataFrame(kinematics).to_csv(folder / "kinematics.csv", index=False)
    forces_table(t).to_csv(folder / "forces.csv", index=False)
    return folder


def forces_table(t: np.ndarray) -> pd.DataFrame:
    """A forces.csv in the stage's column order: bundles, contact pairs, muscles, PID actuators."""
    return pd.DataFrame({
        "time_s": t, "MCLd_N": 50 + 0 * t, "PT_N": 900 * t,
        "knee_contact_total_N": 1500 * t, "knee_contact_total_cop_x_m": 0 * t, "knee_contact_area_m2": 1e-4 + 0 * t,
        "knee_contact_medial_N": 900 * t, "knee_contact_lateral_N": 600 * t,
        "pf_contact_total_N": 1000 * t, "pf_contact_peak_pressure_pa": 1e6 * t,
        "vasmed_r_N": 300 * t, "semimem_r_N": 40 + 0 * t, "quadriceps_pid_N": 800 * t, "rotation_pid_Nm": -5 * t})


def test_force_columns_are_grouped_by_kind():
    groups = force_groups(forces_table(np.linspace(0, 1, 3)))
    assert groups["contact"] == ["knee_contact_total_N", "knee_contact_medial_N", "knee_contact_lateral_N",
                                 "pf_contact_total_N"]
    assert groups["ligaments"] == ["MCLd_N", "PT_N"]
    assert groups["muscles"] == ["vasmed_r_N", "semimem_r_N"]
    assert groups["actuators"] == ["quadriceps_pid_N", "rotation_pid_Nm"]


def test_calibration_runs_are_read_from_the_column_names(tmp_path):
    frame = pd.read_csv(_calibration_folder(tmp_path) / "kinematics.csv")
    assert _runs(frame) == list(RUNS)


def test_calibration_figures_are_written(tmp_path):
    folder = _calibration_folder(tmp_path)
    written = write_calibration_figures(folder, subject="synthetic")
    assert [p.name for p in written] == ["calibration_space.png", "convergence.png", "sensitivity.png"]
    for path in written:
        assert path.parent == folder / "figures" and path.read_bytes()[:8] == PNG_SIGNATURE
        assert _drawn_pixels(path) > 0.02, path.name
    assert not list((folder / "figures").glob(".*"))            # no partial files left behind


def test_prediction_figures_are_written_and_the_truth_drawn(tmp_path):
    folder = _prediction_folder(tmp_path)
    written = write_prediction_figures(folder, tmp_path / "out", trial="synthetic lunge")
    assert [p.name for p in written] == ["tracking.png", "kinematics.png", "loads.png"]
    for path in written:
        assert path.read_bytes()[:8] == PNG_SIGNATURE and _drawn_pixels(path) > 0.02, path.name
    kinematics = pd.read_csv(folder / "kinematics.csv")
    truth = pd.DataFrame({"time_s": kinematics["time_s"], "tf_anterior_translation_mm": 5.0,
                          "tf_internal_rotation_deg": 1.0, "tf_adduction_deg": 0.5,
                          "tf_lateral_translation_mm": 0.2, "tf_superior_translation_mm": -20.0})
    alone, against = tmp_path / "alone.png", tmp_path / "against.png"
    kinematics_figure(kinematics, alone)
    kinematics_figure(kinematics, against, truth=truth)
    assert _drawn_pixels(against) > _drawn_pixels(alone)         # the truth's lines and the RMS titles


def test_recovery_figure_draws_each_parameter_on_its_own_axis(tmp_path):
    """Strains and a stiffness (N) in one summary: one row each; a summary without parameters is an error."""
    import matplotlib.image

    recovery = {"tolerance": 0.02, "parameters": {
        "PCLal.reference_strain": {"true": 0.01, "calibrated": 0.0, "nominal": -0.02, "lower": -0.08, "upper": 0.04,
                                   "identifiable": True, "half_width_95": 0.01},
        "MCLs.reference_strain": {"true": 0.03, "calibrated": 0.002, "nominal": 0.05, "lower": -0.01, "upper": 0.11,
                                  "identifiable": False, "half_width_95": 0.87},
        "LCL.stiffness": {"true": None, "calibrated": 2600.0, "nominal": 2400.0, "lower": 1000.0, "upper": 4000.0,
                          "identifiable": False, "half_width_95": None}}}
    one = recovery_figure({"tolerance": 0.02, "parameters": dict(list(recovery["parameters"].items())[:1])},
                          tmp_path / "one.png")
    three = recovery_figure(recovery, tmp_path / "three.png")
    assert matplotlib.image.imread(three).shape[0] > matplotlib.image.imread(one).shape[0]     # a row per parameter
    with pytest.raises(InputError, match="parameters"):
        recovery_figure({"parameters": {}}, tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()


def test_a_missing_column_names_the_file(tmp_path):
    folder = _calibration_folder(tmp_path)
    pd.read_csv(folder / "doe.csv").drop(columns="objective").to_csv(folder / "doe.csv", index=False)
    with pytest.raises(InputError, match=r"doe\.csv.*objective"):
        write_calibration_figures(folder)
    (folder / "kinematics.csv").write_text("time_s,something\n0,1\n")
    with pytest.raises(InputError, match=r"kinematics\.csv: calibration kinematics: expected columns flexion_deg"):
        write_calibration_figures(folder)
    with pytest.raises(InputError, match="found columns time_s, something"):    # the function alone: no file
        calibration_space_figure(pd.read_csv(folder / "kinematics.csv"), tmp_path / "x.png")
    _calibration_folder(tmp_path)
    (folder / "sensitivity.csv").unlink()
    with pytest.raises(InputError, match=r"sensitivity\.csv.*no such file"):
        write_calibration_figures(folder)


def test_a_failed_save_leaves_no_file(tmp_path):
    import matplotlib.figure

    figure = matplotlib.figure.Figure()
    figure.add_subplot().plot([0, 1], [0, 1])
    target = tmp_path / "figures" / "plot.png"
    (tmp_path / "figures").mkdir()
    original = figure.savefig

    def failing(path, **kwargs):
        original(path, **kwargs)
        raise OSError("disk full")

    figure.savefig = failing
    with pytest.raises(OSError):
        save_png(figure, target)
    assert list((tmp_path / "figures").iterdir()) == []


def test_plot_command(tmp_path):
    kneeflow_cli = Path(sys.executable).parent / "kneeflow"
    folder = _prediction_folder(tmp_path)
    run = subprocess.run([str(kneeflow_cli), "-q", "plot", str(folder)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert sorted(p.name for p in (folder / "figures").iterdir()) == ["kinematics.png", "loads.png", "tracking.png"]
    empty = tmp_path / "empty"
    empty.mkdir()
    run = subprocess.run([str(kneeflow_cli), "plot", str(empty)], capture_output=True, text=True)
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert run.stderr.strip().count("\n") == 0 and "none of doe.csv, pid.csv, ik.csv" in run.stderr


def _ms_trial_folder(folder: Path) -> Path:
    t = np.linspace(0.0, 1.0, 11)
    pd.DataFrame({"time_s": t, "hip_flex_r_rad": 0.5 * t, "knee_flex_r_rad": t, "ankle_flex_r_rad": -0.2 * t,
                  "knee_flex_l_rad": 0 * t}).to_csv(folder / "ik.csv", index=False)
    pd.DataFrame({"time_s": t, "hip_flex_r_moment_Nm": -30 * t, "knee_flex_r_moment_Nm": 40 * t,
                  "ankle_flex_r_moment_Nm": -20 * t}).to_csv(folder / "id.csv", index=False)
    pd.DataFrame({"time_s": t, "vasmed_r_N": 300 * t, "soleus_r_N": 500 * t, "vasmed_l_N": 900 * t}).to_csv(
        folder / "muscle_forces.csv", index=False)
    pd.DataFrame({"time_s": t, "tf_total_N": 1500 * t, "tf_medial_N": 900 * t, "tf_lateral_N": 600 * t}).to_csv(
        folder / "joint_reactions.csv", index=False)
    return folder


def test_musculoskeletal_overview(tmp_path):
    folder = _ms_trial_folder(tmp_path)
    path = write_trial_overview(folder, tmp_path / "figures" / "overview.png", side="right", title="synthetic")
    assert path.read_bytes()[:8] == PNG_SIGNATURE and _drawn_pixels(path) > 0.02
    with pytest.raises(InputError, match="side"):
        write_trial_overview(folder, tmp_path / "x.png", side="both")
    (folder / "joint_reactions.csv").write_text("t,x\n0,1\n")
    with pytest.raises(InputError, match=r"joint_reactions\.csv: column time_s"):
        write_trial_overview(folder, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()
