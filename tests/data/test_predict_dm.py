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
    # the motion for OpenSim: every DM.osim coordinate, rotations in degrees, equal to kinematics.csv
    from kneeflow.ms.motion_io import read_storage
    from kneeflow.ms.osim import parse_osim
    model = parse_osim(dm_dir / "DM.osim")
    motion = read_storage(out / "kinematics.mot")
    kinematics = pd.read_csv(out / "kinematics.csv")
    assert motion.in_degrees and motion.columns == list(model.coordinate_names)
    np.testing.assert_allclose(motion.time_s, kinematics["time_s"], rtol=0, atol=1e-12)
    for name in ("knee_flex_r", "knee_rot_r", "pf_tilt_r"):          # rotations: degrees
        np.testing.assert_allclose(motion.column(name), np.degrees(kinematics[name]), rtol=1e-7, atol=1e-9)
    for name in ("knee_ty_r", "pf_tx_r"):                           # translations: metres
        np.testing.assert_allclose(motion.column(name), kinematics[name], rtol=1e-7, atol=1e-12)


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
    assert {p.name for p in (tmp_path / "out" / "figures").iterdir()} == {"tracking.png", "kinematics.png", "loads.png"}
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


def test_controller_saturation_is_reported_in_qc_and_the_log(dm_dir, tmp_path, caplog):
    """The trial needs ~700 N of quadriceps at its end: at a 670 N limit the controller saturates
    there; qc.json counts the steps, pid.csv flags them, the log names their times."""
    from kneeflow.predict.stage import run_prediction
    trial = tmp_path / "trial"
    trial.mkdir()
    _trial(trial)
    with caplog.at_level("WARNING", logger="kneeflow.predict"):
        qc = run_prediction(dm_dir / "DM.osim", None, trial, trial, tmp_path / "out",
                            {"tuning_points": 1, "time_step_s": 0.05, "min_flexion_deg": 25.0,
                             "quadriceps_limits_n": [-1000, 670]}, workers=1)
    pid = pd.read_csv(tmp_path / "out" / "pid.csv")
    assert qc["quadriceps_saturated_steps"] >= 2 and qc["quadriceps_saturated_steps"] == pid["quadriceps_saturated"].sum()
    assert np.allclose(pid.loc[pid["quadriceps_saturated"], "quadriceps_n"], 670.0)
    saturated_s = pid.loc[pid["quadriceps_saturated"], "time_s"]
    assert "quadriceps controller saturated (limits -1000, 670" in caplog.text
    assert f"t = {saturated_s.min():.2f}-{saturated_s.max():.2f} s" in caplog.text    # the log names their times


def test_a_diverging_simulation_stops_with_its_last_state(dm_dir, tmp_path):
    """Quadriceps limited to 500 N against the 20 N m flexing load: the knee falls into flexion;
    the run stops once it is 20 deg from its target, with the time, the last state and residuals."""
    from kneeflow.errors import InputError
    from kneeflow.knee.spec import knee_spec_from_config
    from kneeflow.predict.load_controlled import SimulationDiverged
    from kneeflow.predict.stage import checked_section, run_controlled, run_prediction
    from kneeflow.predict.trial import read_targets, read_trial_loads
    trial = tmp_path / "trial"
    trial.mkdir()
    _trial(trial)
    section = checked_section({"time_step_s": 0.05, "min_flexion_deg": 25.0, "quadriceps_limits_n": [-1000, 500]})
    spec = knee_spec_from_config(dm_dir / "DM.osim", section, None)
    with pytest.raises(SimulationDiverged, match=r"diverged at t = .*more than 20 deg apart.*largest residual") as info:
        run_controlled(np.array([3000.0, 3000.0, 100.0]), spec, {}, read_targets(trial), read_trial_loads(trial),
                       section)
    assert 0 < info.value.time_s < 1.0 and info.value.state.q.shape == (11,)
    assert np.all(np.isfinite(info.value.residual))
    with pytest.raises(InputError, match="1 of 1 candidates failed: SimulationDiverged"):
        run_prediction(dm_dir / "DM.osim", None, trial, trial, tmp_path / "out",
                       {"tuning_points": 1, "time_step_s": 0.05, "min_flexion_deg": 25.0,
                        "quadriceps_limits_n": [-1000, 500]}, workers=1)
    assert not (tmp_path / "out").exists()


def test_flexion_outside_the_calibrated_range_is_warned_with_its_frames(dm_dir, tmp_path):
    """A calibration fitted over 0-40 deg, a trial to 50 deg: a warning with the times beyond 40 deg."""
    import yaml

    from kneeflow.predict.stage import run_prediction
    trial = tmp_path / "trial"
    trial.mkdir()
    t, flexion = _trial(trial)
    params = tmp_path / "calibrated.yaml"
    params.write_text(yaml.safe_dump({"parameters": {"PCLal.reference_strain": {"value": -0.02}},
                                      "flexion_range_deg": [0.0, 40.0]}))
    with pytest.warns(UserWarning, match=r"leaves the calibrated range 0\.0-40\.0 deg .* t = 0\.[45]\d-1\.00 s"):
        qc = run_prediction(dm_dir / "DM.osim", params, trial, trial, tmp_path / "out",
                            {"tuning_points": 1, "time_step_s": 0.05, "min_flexion_deg": 25.0}, workers=1)
    record = qc["outside_calibrated_range"]
    assert record["calibrated_range_deg"] == [0.0, 40.0]
    first_beyond = t[np.flatnonzero(np.rad2deg(flexion) > 40.0)[0]]
    assert record["time_s"][0] == pytest.approx(first_beyond, abs=0.051) and record["time_s"][-1] == pytest.approx(1.0)


def test_a_medial_hip_load_moves_the_knee_into_valgus_and_is_reported(dm_dir, tmp_path):
    """A 25 N medial hip load (its reaction at the ankle, 0.4 m below the knee: a 10 N m valgus
    moment near extension, less with flexion) moves the tibia into valgus (adduction falls) and
    shifts load from the medial to the lateral compartment; qc.json records its size, lever and
    moment."""
    from kneeflow.knee.spec import knee_spec_from_config
    from kneeflow.predict.stage import checked_section, prediction_tables, run_controlled, run_prediction
    from kneeflow.predict.trial import read_targets, read_trial_loads
    from kneeflow.calibrate.parameters import apply_parameters
    from kneeflow.knee.spec import cached_knee
    trial = tmp_path / "trial"
    trial.mkdir()
    _trial(trial)
    gains = np.array([3000.0, 3000.0, 100.0])
    runs = {}
    for load in (0.0, 25.0):
        section = checked_section({"time_step_s": 0.05, "min_flexion_deg": 25.0, "contact": "ef",
                                   "hip_medial_lateral_load_n": load, "shank_length_m": 0.4})
        spec = knee_spec_from_config(dm_dir / "DM.osim", section, None)
        result = run_controlled(gains, spec, {}, read_targets(trial), read_trial_loads(trial), section)
        runs[load] = prediction_tables(apply_parameters(cached_knee(spec), {}), result)[1:3]
    (kin0, forces0), (kin1, forces1) = runs[0.0], runs[25.0]
    assert np.rad2deg(kin1["tf_adduction_rad"] - kin0["tf_adduction_rad"]).max() < -0.05      # valgus throughout
    assert (forces1["knee_contact_lateral_N"] - forces0["knee_contact_lateral_N"]).min() > 20.0
    assert (forces1["knee_contact_medial_N"] - forces0["knee_contact_medial_N"]).max() < -20.0
    qc = run_prediction(dm_dir / "DM.osim", None, trial, trial, tmp_path / "out",
                        {"tuning_points": 1, "time_step_s": 0.05, "min_flexion_deg": 25.0, "contact": "ef",
                         "hip_medial_lateral_load_n": 25.0, "shank_length_m": 0.4}, workers=1)
    record = qc["loading"]["medial-lateral hip load"]
    assert record["force_n"] == 25.0 and record["direction"] == "medial"
    assert record["valgus_moment_at_extension_nm"] == pytest.approx(10.0)


def test_a_hip_load_out_of_range_or_without_a_lever_is_an_error(dm_dir, tmp_path):
    from types import SimpleNamespace

    from kneeflow.errors import InputError
    from kneeflow.knee.spec import cached_knee, knee_spec_from_config
    from kneeflow.predict.stage import checked_section, hip_load_lever
    with pytest.raises(InputError, match=r"prediction.hip_medial_lateral_load_n.*\|load\| <= 100"):
        checked_section({"hip_medial_lateral_load_n": 1000.0})
    with pytest.raises(InputError, match="prediction.shank_length_m.*0.2-0.7"):
        checked_section({"hip_medial_lateral_load_n": 50.0, "shank_length_m": 4.0})
    # no scaled model beside the loads: DM.osim's own knee and ankle joints give the lever
    knee = cached_knee(knee_spec_from_config(dm_dir / "DM.osim", {"contact": "ef"}, None))
    lever, source = hip_load_lever(knee, tmp_path / "no_scaled_model.json")
    assert 0.3 < lever < 0.5 and "knee_r, ankle_r" in source
    # a knee model without an ankle and no scaled model: the lever must be given
    no_ankle = SimpleNamespace(side="right", osim=SimpleNamespace(joints={"knee_r": knee.osim.joints["knee_r"]}))
    with pytest.raises(InputError, match="prediction.shank_length_m.*scaled_model.json or the knee model's ankle"):
        hip_load_lever(no_ankle, None)
