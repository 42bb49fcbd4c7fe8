"""`kneeflow calibrate` on the Lenhart passive dynamic-MRI trial, a tiny design: every output
file, the best point no worse than the initial model, clear errors for bad bounds."""

import json

import numpy as np
import pandas as pd
import pytest
import yaml

pytestmark = pytest.mark.realdata

CONFIG = {"calibration": {
    "derived_meshes": None,                        # the lenhart_derived fixture
    "parameters": [{"bundle": "ACLam", "property": "reference_strain", "relative": [-0.04, 0.04], "sd": 0.02}],
    "design_points": 3, "refinement_calls": 1, "polish_iterations": 1, "polish_starts": 1, "batch": 1, "workers": 1, "frame_stride": 20,
    "dofs": ["ap", "ie"]}}


@pytest.fixture(scope="module")
def lenhart(lenhart_dir, lenhart_derived):
    CONFIG["calibration"]["derived_meshes"] = lenhart_derived
    return lenhart_dir


def test_calibrate_writes_every_file(lenhart, tmp_path):
    from kneeflow.cli import main

    config = tmp_path / "config.yaml"
    config.write_text(yaml.safe_dump(CONFIG))
    out = tmp_path / "calibration"
    code = main(["--quiet", "calibrate", "--knee", str(lenhart / "lenhart2015.osim"),
                 "--trial", str(lenhart / "dynamic_mri" / "passive_body_transformations.sto"), "--loads", "none",
                 "--out", str(out), "--config", str(config)])
    assert code == 0
    assert sorted(p.name for p in (out / "figures").iterdir()) == ["calibration_space.png", "convergence.png",
                                                                    "sensitivity.png"]
    doe = pd.read_csv(out / "doe.csv")
    phases = list(doe["phase"])
    # one polish step of the one parameter: the best point again, its Jacobian column, two trial steps
    assert phases[:4] == ["design"] * 3 + ["refinement"] and 1 <= phases.count("polish") <= 4
    assert len(phases) == 4 + phases.count("polish")
    assert {"ACLam.reference_strain", "objective", "ap_rms_mm", "ie_rms_deg", "wall_s", "status"} <= set(doe.columns)
    calibrated = yaml.safe_load((out / "calibrated.yaml").read_text())
    assert calibrated["objective"] == pytest.approx(doe["objective"].min())
    assert calibrated["provenance"]["inputs"]["trial"]["sha256"]
    low, high = calibrated["flexion_range_deg"]           # the passive trial's ~6-50 deg
    assert 3 < low < 15 and 40 < high < 55
    qc = json.loads((out / "qc.json").read_text())
    assert qc["best_objective"] <= qc["initial"]["objective"] + 1e-9 or qc["evaluations"] == 4
    sensitivity = pd.read_csv(out / "sensitivity.csv")
    assert list(sensitivity["step_sd"]) == [-1.0, 1.0]
    identifiability = pd.read_csv(out / "identifiability.csv")
    assert list(identifiability["parameter"]) == ["ACLam.reference_strain"]
    row = identifiability.iloc[0]
    assert row["standard_error"] > 0 and row["half_width_95"] == pytest.approx(1.959964 * row["standard_error"], rel=1e-5)
    # the rules of kneeflow.calibrate.identifiability: half-width within 1 sd, linear over +-1 sd
    # (slope_change NaN where a step was clipped), not left at a bound
    linear = not row["slope_change"] > 0.5
    at_bound = "bound" in str(row["note"])
    assert bool(row["identifiable"]) == bool(row["half_width_95"] <= row["prior_sd"] and linear and not at_bound)
    # knee simulate without --config: the calibration's own settings (calibrated.yaml's provenance),
    # so the calibrated parameters on the calibration trial give the calibration's objective
    again = tmp_path / "again"
    assert main(["--quiet", "knee", "simulate", "--knee", str(lenhart / "lenhart2015.osim"),
                 "--params", str(out / "calibrated.yaml"),
                 "--trial", str(lenhart / "dynamic_mri" / "passive_body_transformations.sto"), "--loads", "none",
                 "--out", str(again)]) == 0
    simulated = json.loads((again / "qc.json").read_text())
    assert simulated["error"]["objective"] == pytest.approx(calibrated["objective"], rel=1e-9)
    assert qc["identifiable"] + qc["not_identifiable"] == ["ACLam.reference_strain"]
    kin = pd.read_csv(out / "kinematics.csv")
    assert {"measured_tf_anterior_translation_m", "initial_tf_anterior_translation_m",
            "calibrated_tf_anterior_translation_m", "acl_deficient_tf_anterior_translation_m",
            "pcl_deficient_tf_anterior_translation_m"} <= set(kin.columns)


def test_bad_bounds_are_one_clear_error(lenhart, tmp_path, capsys):
    from kneeflow.cli import main

    bad = {"calibration": dict(CONFIG["calibration"], parameters=[
        {"bundle": "ACLam", "property": "stiffness", "lower": 5000, "upper": 1000}])}
    config = tmp_path / "bad.yaml"
    config.write_text(yaml.safe_dump(bad))
    code = main(["calibrate", "--knee", str(lenhart / "lenhart2015.osim"),
                 "--trial", str(lenhart / "dynamic_mri" / "passive_body_transformations.sto"), "--loads", "none",
                 "--out", str(tmp_path / "out"), "--config", str(config)])
    assert code == 2
    assert "calibration.parameters[0]: expected lower < upper" in capsys.readouterr().err
    assert not (tmp_path / "out" / "doe.csv").exists()


def test_loads_no_parameter_set_can_balance_stop_before_the_design(lenhart, tmp_path, capsys):
    """Loads under which the knee with its own properties has no equilibrium: one message naming
    the loads, from the initial model's trial, before the design (all of it failed point by point,
    143 s on the demo, and the message blamed the design points)."""
    from kneeflow.cli import main

    config = tmp_path / "config.yaml"
    config.write_text(yaml.safe_dump(CONFIG))
    loads = tmp_path / "muscle_forces.csv"
    pd.DataFrame({"time_s": [0.0, 100.0], "semimem_r_N": [1e5, 1e5]}).to_csv(loads, index=False)
    code = main(["calibrate", "--knee", str(lenhart / "lenhart2015.osim"),
                 "--trial", str(lenhart / "dynamic_mri" / "passive_body_transformations.sto"), "--loads", str(loads),
                 "--out", str(tmp_path / "out"), "--config", str(config)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert f"check the loads, --loads {loads}" in err and "the initial (nominal) model's trial failed" in err
    assert "design 1/" not in err and not (tmp_path / "out").exists()


def test_workers_flag_overrides_the_config_and_is_checked(lenhart, tmp_path, capsys):
    from kneeflow.cli import main

    config = tmp_path / "config.yaml"
    config.write_text(yaml.safe_dump(CONFIG))                     # workers: 1
    with pytest.raises(SystemExit) as stopped:                    # argparse: a usage error, before any work
        main(["calibrate", "--knee", str(lenhart / "lenhart2015.osim"),
              "--trial", str(lenhart / "dynamic_mri" / "passive_body_transformations.sto"), "--loads", "none",
              "--workers", "0", "--out", str(tmp_path / "out"), "--config", str(config)])
    assert stopped.value.code == 2
    assert "argument --workers: expected a number of processes, 1 to 256 (found '0')" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    config.write_text(yaml.safe_dump({"calibration": {**CONFIG["calibration"], "workers": 0}}))
    code = main(["calibrate", "--knee", str(lenhart / "lenhart2015.osim"),
                 "--trial", str(lenhart / "dynamic_mri" / "passive_body_transformations.sto"), "--loads", "none",
                 "--out", str(tmp_path / "out"), "--config", str(config)])
    assert code == 2 and "calibration.workers: expected >= 1" in capsys.readouterr().err   # the config's, by schema


def test_knee_simulate_with_calibrated_parameters(lenhart, tmp_path):
    """`kneeflow knee simulate` runs another trial (elastic) with a calibrated.yaml; its loads given
    as a musculoskeletal-stage trial folder (a 1 N semimembranosus), whose muscle_forces.csv the
    provenance checksums."""
    from kneeflow.cli import main

    config = tmp_path / "config.yaml"
    config.write_text(yaml.safe_dump(CONFIG))
    params = tmp_path / "calibrated.yaml"
    params.write_text(yaml.safe_dump({"parameters": {"ACLam.reference_strain": {"value": 0.01}}}))
    ms_trial = tmp_path / "ms" / "elastic"
    ms_trial.mkdir(parents=True)
    pd.DataFrame({"time_s": [0.0, 100.0], "semimem_r_N": [1.0, 1.0]}).to_csv(ms_trial / "muscle_forces.csv", index=False)
    out = tmp_path / "elastic"
    code = main(["--quiet", "knee", "simulate", "--knee", str(lenhart / "lenhart2015.osim"), "--params", str(params),
                 "--trial", str(lenhart / "dynamic_mri" / "elastic_body_transformations.sto"), "--loads", str(ms_trial),
                 "--out", str(out), "--config", str(config)])
    assert code == 0
    qc = json.loads((out / "qc.json").read_text())
    assert qc["provenance"]["inputs"]["loads"]["path"] == str(ms_trial / "muscle_forces.csv")
    assert qc["parameters"] == {"ACLam.reference_strain": 0.01} and all(qc["converged"])
    assert {"ap_rms_mm", "ie_rms_deg"} <= set(qc["error"])
    assert any("pf_internal_rotation_rad" in w for w in qc["warnings"])     # the elastic trial's patella
    kin = pd.read_csv(out / "kinematics.csv")
    assert "measured_tf_anterior_translation_m" in kin.columns and "knee_add_r" in kin.columns
    from kneeflow.ms.motion_io import read_storage
    motion = read_storage(out / "kinematics.mot")                    # the trial over time, for OpenSim
    assert motion.in_degrees and motion.n_rows == len(kin)
    np.testing.assert_allclose(motion.column("knee_add_r"), np.degrees(kin["knee_add_r"]), rtol=1e-7, atol=1e-9)
