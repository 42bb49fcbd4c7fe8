"""Bad command-line input is one clear message before any work: --config files checked against
the workflow's schema, out-of-range options, an --out that is a file, equilibrium settings."""
import kneeflow  # noqa: F401  (first: kneeflow pins numpy's CPU dispatch before numpy loads)

import pytest
import yaml

from kneeflow.cli import _read_config, main
from kneeflow.errors import InputError
from kneeflow.knee.equilibrium import EquilibriumSettings, equilibrium_settings
from kneeflow.knee.stage import _knee_section


def _config(tmp_path, content: dict):
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(content))
    return str(path)


@pytest.mark.parametrize("content, message", [
    ({"ms": {"max_gap_s": "abc"}}, "ms.max_gap_s: expected type number (found 'abc')"),
    ({"ms": 5}, "ms: expected type object"),
    ({"ms": {"marker_cuttoff_hz": 6}}, "'marker_cuttoff_hz' was unexpected"),
    ({"prediction": {"tuning_points": 0}}, "prediction.tuning_points: expected >= 1"),
    ({"calibration": {"dofs": ["flexion"]}}, "calibration.dofs.0: expected one of"),
    ({"segment": {"image_units": "inch"}}, "segment.image_units: expected one of ['mm', 'm']"),
    ({"predicton": {"tuning_points": 4}}, "'predicton' was unexpected"),
])
def test_a_config_value_against_the_schema_names_the_file_and_field(tmp_path, content, message):
    path = _config(tmp_path, content)
    with pytest.raises(InputError) as error:
        _read_config(path)
    assert str(error.value).startswith(f"{path}: ") and message in str(error.value)


def test_a_partial_config_and_the_knee_commands_sections_are_accepted(tmp_path):
    content = {"prediction": {"tuning_points": 4}, "knee": {"step_deg": 5.0}, "calibration": {"workers": 2}}
    assert _read_config(_config(tmp_path, content)) == content


@pytest.mark.parametrize("section, message", [
    ({"activation": "high"}, "knee.activation: expected a muscle activation"),
    ({"activation": 5}, "knee.activation"),
    ({"step_deg": 0}, "knee.step_deg"),
    ({"grid_spacing_m": 0.5}, "knee.grid_spacing_m: expected a distance-grid spacing in metres"),
    ({"gravity": "yes"}, "knee.gravity: expected true or false"),
    ({"contact": "rigid"}, "knee.contact: expected one of ef, fe, none"),          # named as the config's key,
    ({"contact": {"tibiofemoral": "rigid"}}, "knee.contact: expected one of"),     # not blamed on the model
])
def test_the_knee_commands_section_is_checked(section, message):
    with pytest.raises(InputError, match=message.replace(".", r"\.")):
        _knee_section(section)


def test_equilibrium_settings_from_a_config():
    assert equilibrium_settings(None) == EquilibriumSettings()
    settings = equilibrium_settings({"max_iterations": 30, "slack_margin": None}, force_tol_n=0.5)
    assert (settings.max_iterations, settings.slack_margin, settings.force_tol_n) == (30, None, 0.5)
    for options, message in (({"max_iter": 5}, r"calibration\.equilibrium: max_iter: expected settings of"),
                             ({"max_iterations": 2.5}, r"max_iterations: expected a non-negative integer"),
                             ({"force_tol_n": -1.0}, r"force_tol_n: expected a non-negative number"),
                             ({"geometric_stiffness": "yes"}, r"geometric_stiffness: expected true or false")):
        with pytest.raises(InputError, match=message):
            equilibrium_settings(options, "calibration.equilibrium")


@pytest.mark.parametrize("argv, message", [
    (["knee", "passive-flexion", "--model", "m.osim", "--max-flexion", "-30"], "--max-flexion: expected knee flexion"),
    (["knee", "passive-flexion", "--model", "m.osim", "--max-flexion", "nan"], "--max-flexion"),
    (["knee", "passive-flexion", "--model", "m.osim", "--max-flexion", "30", "--step", "0"], "--step"),
    (["knee", "laxity", "--model", "m.osim", "--test", "anterior_drawer", "--flexion", "30", "--loads", "0", "inf"],
     "--loads: expected a load in N or N m"),
    (["ms", "--model", "m.osim", "--markers", "t.trc", "--mass-kg", "7500"], "--mass-kg: expected a body mass in kg"),
    (["predict", "--knee", "k", "--params", "none", "--trial", "t", "--loads", "none", "--workers", "0"],
     "--workers: expected a number of processes"),
    # the option as typed, in its unit (the phantom said 'spacing_m: expected a voxel spacing > 0 (m)')
    (["phantom-ct", "--mesh", "bone.stl:bone", "--spacing-mm", "0"], "--spacing-mm: expected a voxel spacing in mm"),
    (["phantom-ct", "--mesh", "bone.stl:bone", "--noise-hu", "-5"], "--noise-hu: expected a noise sd in HU"),
])
def test_out_of_range_options_are_usage_errors(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as stopped:
        main([*argv, "--out", str(tmp_path / "out")])
    assert stopped.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_an_out_that_is_a_file_is_refused_before_any_work(tmp_path, capsys):
    existing = tmp_path / "notes.txt"
    existing.write_text("mine")
    assert main(["ms", "--model", "absent.osim", "--markers", "absent.trc", "--out", str(existing)]) == 2
    assert "--out: expected an output folder (created when absent) (found an existing file)" in capsys.readouterr().err
    assert existing.read_text() == "mine"
    assert main(["phantom-ct", "--mesh", "absent.stl:bone", "--out", str(tmp_path / "volume.txt")]) == 2
    assert "--out: expected a NIfTI file name" in capsys.readouterr().err


def test_calibrated_parameters_are_read_within_their_bounds(tmp_path):
    from kneeflow.calibrate.stage import read_calibrated

    path = tmp_path / "calibrated.yaml"
    entry = {"value": -0.02, "lower": -0.08, "upper": 0.04}
    path.write_text(yaml.safe_dump({"parameters": {"PCLal.reference_strain": entry}}))
    assert read_calibrated(path) == {"PCLal.reference_strain": -0.02}
    path.write_text(yaml.safe_dump({"parameters": {"PCLal.reference_strain": {**entry, "value": 5.0}}}))
    with pytest.raises(InputError, match=r"PCLal\.reference_strain\.value: expected a number within its bounds "
                                         r"\[-0\.08, 0\.04\] \(found 5\.0\)"):
        read_calibrated(path)
    path.write_text(yaml.safe_dump({"parameters": {"PCLal.reference_strain": {**entry, "value": "abc"}}}))
    with pytest.raises(InputError, match=r"value: expected a number \(found 'abc'\)"):
        read_calibrated(path)
    path.write_text("parameters: [\n  value: 1\n")
    with pytest.raises(InputError, match=r"--params: expected valid YAML \(found .*line"):
        read_calibrated(path)


def test_measured_kinematics_need_rows(tmp_path):
    from kneeflow.calibrate.measured import read_kinematics_csv

    path = tmp_path / "trial.csv"
    path.write_text("time_s,tf_flexion_deg,tf_anterior_translation_mm\n")
    with pytest.raises(InputError, match=r"trial\.csv: measured kinematics: expected at least two rows"):
        read_kinematics_csv(path)


def test_staged_outputs_replace_an_earlier_runs_own_files_only(tmp_path):
    """A rerun into the same folder: the stage's files are replaced, an earlier run's contact-field
    files this run does not write are removed (a finite-element run's stress beside a later
    elastic-foundation run's results would look like its own), the user's files stay; a failed
    run changes nothing."""
    from kneeflow.knee.stage import OPTIONAL_OUTPUTS
    from kneeflow.provenance import staged_directory

    out = tmp_path / "out"
    (out / "stress").mkdir(parents=True)
    (out / "pressure").mkdir()
    for name in ("qc.json", "stress.csv", "stress/frame_3.vtu", "pressure/frame_3_knee.ply", "pressure/frame_9_knee.ply",
                 "notes.txt", "stress/mine.txt"):
        (out / name).write_text("old")
    with pytest.raises(RuntimeError):
        with staged_directory(out, subdirs=("pressure",), owned=OPTIONAL_OUTPUTS) as tmp:
            (tmp / "qc.json").write_text("partial")
            raise RuntimeError("failed")
    assert (out / "qc.json").read_text() == "old" and (out / "stress.csv").exists()
    with staged_directory(out, subdirs=("pressure",), owned=OPTIONAL_OUTPUTS) as tmp:
        (tmp / "qc.json").write_text("new")
        (tmp / "pressure" / "frame_9_knee.ply").write_text("new")
    assert (out / "qc.json").read_text() == "new" and (out / "pressure" / "frame_9_knee.ply").read_text() == "new"
    assert not (out / "stress.csv").exists() and not (out / "stress" / "frame_3.vtu").exists()
    assert not (out / "pressure" / "frame_3_knee.ply").exists()
    assert (out / "notes.txt").read_text() == "old" and (out / "stress" / "mine.txt").read_text() == "old"
    assert not [p for p in out.iterdir() if p.name.startswith(".staging")]


@pytest.mark.parametrize("argv, message", [
    (["ms", "--model", "m.osim", "--markers", "t.trc", "--mass-kg", "70"], "--mass-kg: expected --static as well"),
    (["ms", "--model", "m.osim", "--markers", "t.trc", "--time-range", "1.5", "0.5"],
     "--time-range: expected START_S < END_S (found 1.5 0.5)"),
    (["knee", "passive-flexion", "--model", "m.osim", "--max-flexion", "30", "--geometry", "no_such_folder"],
     "no_such_folder: --geometry: expected an existing folder"),
    (["segment", "ct.nii.gz", "--reference", "no_such_folder"], "no_such_folder: --reference: expected an existing folder"),
    (["segment", "ct.nii.gz", "--cad", "femur_component=f.stl"], "CAD name femur_component: expected one of"),
])
def test_options_that_would_be_ignored_or_misread_are_errors(tmp_path, capsys, argv, message):
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_measured_translations_in_metres_under_mm_columns_are_named(tmp_path):
    from kneeflow.calibrate.measured import read_kinematics_csv

    path = tmp_path / "trial.csv"
    path.write_text("time_s,tf_flexion_deg,tf_anterior_translation_mm,tf_superior_translation_mm\n"
                    "0,0,0.0187,-0.0267\n1,10,0.0175,-0.0261\n")
    with pytest.raises(InputError, match=r"columns tf_anterior_translation_mm, tf_superior_translation_mm: "
                                         r"expected translations in millimetres.*are they in metres"):
        read_kinematics_csv(path)
    path.write_text("time_s,tf_flexion_deg,tf_anterior_translation_mm,tf_superior_translation_mm\n"
                    "0,0,18.7,-26.7\n1,10,17.5,-26.1\n")
    assert read_kinematics_csv(path).tibiofemoral["anterior_translation_m"][0] == pytest.approx(0.0187)


def test_a_folder_given_for_a_file_is_named_as_such(tmp_path, capsys):
    assert main(["osim", str(tmp_path)]) == 2
    assert "found a folder, not a file" in capsys.readouterr().err
    assert main(["osim", str(tmp_path / "absent.osim")]) == 2
    assert "found no such file" in capsys.readouterr().err


def test_a_stage_check_of_a_config_value_names_the_config_file(tmp_path, capsys):
    config = _config(tmp_path, {"knee": {"activation": 5}})
    assert main(["knee", "passive-flexion", "--model", "absent.osim", "--max-flexion", "30", "--config", config,
                 "--out", str(tmp_path / "out")]) == 2
    assert f"kneeflow: error: {config}: knee.activation: expected a muscle activation" in capsys.readouterr().err


@pytest.mark.parametrize("config, option, expected", [
    ({"prediction": {"workers": 2}}, [], 2),                 # the config's prediction.workers
    ({"prediction": {"workers": 2}}, ["--workers", "3"], 3),  # --workers overrides it
    ({}, [], 1),
])
def test_predict_workers_from_the_config_or_the_option(tmp_path, monkeypatch, config, option, expected):
    """prediction.workers (in the schema) was accepted and then ignored: --workers defaulted to 1."""
    import kneeflow.predict.stage as stage
    from kneeflow.cli import main

    seen = {}

    def fake_prediction(*args, workers=1, **kwargs):
        seen["workers"] = workers
        raise InputError(None, "stop", "nothing")

    monkeypatch.setattr(stage, "run_prediction", fake_prediction)
    args = ["-q", "predict", "--knee", "k", "--params", "none", "--trial", "t", "--loads", "none",
            "--out", str(tmp_path / "out"), "--config", str(_config(tmp_path, config)), *option]
    assert main(args) == 2 and seen == {"workers": expected}


@pytest.mark.parametrize("config, option, expected", [
    ({"demo": {"seed": 7}}, [], 7),
    ({"demo": {"seed": 7}}, ["--seed", "3"], 3),              # the option given overrides the config (it did not)
    ({}, [], 0),
])
def test_demo_seed_from_the_option_or_the_config(tmp_path, monkeypatch, config, option, expected):
    import kneeflow.demo.generate as generate
    from kneeflow.cli import main

    seen = {}

    def fake_generate(out, seed=0, **kwargs):
        seen["seed"] = seed
        return {}

    monkeypatch.setattr(generate, "generate_demo_subject", fake_generate)
    assert main(["-q", "demo", "--out", str(tmp_path / "demo"), "--config", str(_config(tmp_path, config)),
                 *option]) == 0
    assert seen == {"seed": expected}
