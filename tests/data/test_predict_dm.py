"""Load-controlled prediction (kneeflow.predict) on DM.osim with a synthetic weight-bearing trial:
an inverse-dynamics table of a constant flexing load (20 N m, 300 N axial), hamstring tensions,
and a knee-flexion target from 30 to 50 deg; the quadriceps PID must hold it."""

import json

import numpy as np
import pandas as pd
import pytest

pytestmark = pytest.mark.realdata


def _trial(folder, duration_s=1.0):
    t = np.arange(0.0, duration_s + 1e-9, 0.01)
    flexion = np.deg2rad(30 + 20 * (1 - np.cos(np.pi * t / duration_s)) / 2)
    pd.DataFrame({"time_s": t, "knee_flex_r_rad": flexion}).to_csv(folder / "ik.csv", index=False)
    n = len(t)
    pd.DataFrame({"time_s": t, "knee_flex_r_moment_Nm": np.full(n, -20.0), "knee_add_r_moment_Nm": np.zeros(n),
                  "knee_rot_r_moment_Nm": np.zeros(n), "knee_tx_r_force_N": np.zeros(n),
                  "knee_ty_r_force_N": np.full(n, -300.0), "knee_tz_r_force_N": np.zeros(n)}).to_csv(
        folder / "id.csv", index=False)
    pd.DataFrame({"time_s": t, "semimem_r_N": np.full(n, 40.0), "vaslat_r_N": np.full(n, 999.0)}).to_csv(
        folder / "muscle_forces.csv", index=False)
    return t, flexion


def test_quadriceps_pid_holds_a_weight_bearing_flexion(dm_dir, tmp_path):
    from kneeflow.predict.stage import run_prediction
    trial = tmp_path / "trial"
    trial.mkdir()
    _trial(trial)
    out = tmp_path / "prediction"
    qc = run_prediction(dm_dir / "DM.osim", None, trial, trial, out,
                        {"tuning_points": 3, "time_step_s": 0.05, "min_flexion_deg": 25.0}, workers=1)
    for name in ("gains.csv", "kinematics.csv", "forces.csv", "pid.csv", "qc.json"):
        assert (out / name).is_file(), name
    assert qc["pressure_maps"] and (out / "pressure" / qc["pressure_maps"][0]).is_file()
    assert qc["tracking"]["flexion_rms_deg"] < 2.0, qc["tracking"]
    pid = pd.read_csv(out / "pid.csv")
    forces = pd.read_csv(out / "forces.csv")
    # the quadriceps balance the 20 N m flexing load: several hundred newtons, none saturated
    assert 200 < pid["quadriceps_n"].iloc[-1] < 3000 and not pid["quadriceps_saturated"].any()
    assert "vaslat_r_N" in forces and forces["knee_contact_total_N"].min() > 200     # the axial load is carried
    np.testing.assert_allclose(forces["quadriceps_pid_N"], pid["quadriceps_n"], rtol=1e-5)
    # the stage's own tension for the quadriceps, not the musculoskeletal stage's (999 N ignored)
    assert not np.allclose(forces["vaslat_r_N"], 999.0)
    table = pd.read_csv(out / "gains.csv")
    assert len(table) == 3 and {"quadriceps_kp", "criterion_deg", "status"} <= set(table.columns)
    saved = json.loads((out / "qc.json").read_text())
    assert saved["rotation_tracked"] is False and saved["gains"]["quadriceps_kp"] > 0


def test_bad_input(dm_dir, tmp_path):
    from kneeflow.errors import InputError
    from kneeflow.predict.stage import run_prediction
    trial = tmp_path / "trial"
    trial.mkdir()
    _trial(trial)
    with pytest.raises(InputError, match="prediction.time_step_s"):
        run_prediction(dm_dir / "DM.osim", None, trial, trial, tmp_path / "o", {"time_step_s": 1.0})
    with pytest.raises(InputError, match="flexed beyond 60"):
        run_prediction(dm_dir / "DM.osim", None, trial, trial, tmp_path / "o", {"min_flexion_deg": 60.0,
                                                                                 "tuning_points": 1})
    (trial / "id.csv").write_text("time_s,knee_flex_r_moment_Nm\n0,1\n1,1\n")
    with pytest.raises(InputError, match="knee_add_r_moment_Nm"):
        run_prediction(dm_dir / "DM.osim", None, trial, trial, tmp_path / "o", {})
    assert not (tmp_path / "o").exists()


def test_cli_runs_and_reports_bad_input(dm_dir, tmp_path, capsys):
    from kneeflow.cli import main
    trial = tmp_path / "trial"
    trial.mkdir()
    _trial(trial, duration_s=0.5)
    config = tmp_path / "config.yaml"
    config.write_text("prediction: {tuning_points: 2, time_step_s: 0.05, min_flexion_deg: 25.0}\n")
    assert main(["-q", "predict", "--knee", str(dm_dir / "DM.osim"), "--params", "none", "--trial", str(trial),
                 "--loads", str(trial), "--out", str(tmp_path / "out"), "--config", str(config)]) == 0
    assert (tmp_path / "out" / "pid.csv").is_file()
    assert main(["-q", "predict", "--knee", str(tmp_path / "no.osim"), "--params", "none", "--trial", str(trial),
                 "--loads", str(trial), "--out", str(tmp_path / "out2")]) == 2
    assert "no.osim" in capsys.readouterr().err


def test_rotation_pid_follows_a_measured_internal_rotation(dm_dir, tmp_path):
    """A Grood & Suntay target with rotation: the implicit rotation PID follows it within 1 deg."""
    from kneeflow.predict.stage import run_prediction
    trial = tmp_path / "trial"
    trial.mkdir()
    t, flexion = _trial(trial)
    rotation_deg = 2.0 + 3.0 * (np.rad2deg(flexion) - 30.0) / 20.0          # 2 -> 5 deg with flexion
    pd.DataFrame({"time_s": t, "tf_flexion_deg": np.rad2deg(flexion), "tf_internal_rotation_deg": rotation_deg,
                  "tf_anterior_translation_mm": np.zeros_like(t)}).to_csv(trial / "targets.csv", index=False)
    out = tmp_path / "prediction"
    qc = run_prediction(dm_dir / "DM.osim", None, trial / "targets.csv", trial, out,
                        {"tuning_points": 2, "time_step_s": 0.05, "min_flexion_deg": 25.0}, workers=1)
    assert qc["rotation_tracked"]
    assert qc["tracking"]["internal_rotation_rms_deg"] < 1.0 and qc["tracking"]["flexion_rms_deg"] < 1.0, qc["tracking"]
    pid = pd.read_csv(out / "pid.csv")
    assert np.abs(pid["rotation_torque_nm"]).max() > 0.05          # the controller did work
