"""Config and subject-table validation: one clear message naming the field."""

import pytest
import yaml

from kneeflow.config import load_subjects, select_subjects, validate_config
from kneeflow.errors import InputError


@pytest.fixture()
def schemas(repo):
    return repo / "config" / "schemas"


def _default_config(repo):
    return yaml.safe_load((repo / "config" / "config.yaml").read_text())


def test_default_config_and_subjects_are_valid(repo, schemas):
    config = validate_config(_default_config(repo), schemas / "config.schema.yaml")
    assert config["segment"]["image_units"] == "mm"
    subjects = load_subjects(repo / "config" / "subjects.tsv", schemas / "subjects.schema.yaml")
    assert subjects["demo"]["side"] == "right"
    assert subjects["demo"]["height_m"] == pytest.approx(1.80)


def test_wrong_type_names_the_field(repo, schemas):
    config = _default_config(repo)
    config["segment"]["bone_threshold_hu"] = "high"
    with pytest.raises(InputError, match=r"segment\.bone_threshold_hu: expected type number"):
        validate_config(config, schemas / "config.schema.yaml")


def test_out_of_range_value_names_the_field(repo, schemas):
    config = _default_config(repo)
    config["segment"]["icp"]["trim_fraction"] = 1.5
    with pytest.raises(InputError, match=r"segment\.icp\.trim_fraction: expected <= 1\.0"):
        validate_config(config, schemas / "config.schema.yaml")


def test_alternatives_are_said_in_words(repo, schemas):
    """anyOf / oneOf fields name each alternative (the message showed the schema's raw anyOf)."""
    config = _default_config(repo)
    config["segment"]["face_count"]["femur"] = "many"
    with pytest.raises(InputError, match=r"segment\.face_count\.femur: expected 0 or an integer in \[500, 2000000\] "
                                         r"\(found 'many'\)"):
        validate_config(config, schemas / "config.schema.yaml")
    config = _default_config(repo)
    config["calibration"]["contact"] = "rigid"
    with pytest.raises(InputError, match=r"calibration\.contact: expected one of 'ef', 'fe' or a mapping with "
                                         r"values 'ef', 'fe', 'none'"):
        validate_config(config, schemas / "config.schema.yaml")


def test_unknown_config_key_is_rejected(repo, schemas):
    config = _default_config(repo)
    config["segment"]["bone_treshold_hu"] = 200
    with pytest.raises(InputError, match="bone_treshold_hu"):
        validate_config(config, schemas / "config.schema.yaml")



def test_elastic_foundation_settings_reach_the_knee_spec(repo, schemas):
    """``calibration.ef`` (and ``prediction.ef``): the force direction is checked by the schema
    and carried to the knee build (a spec, so that worker processes build the same knee)."""
    from kneeflow.knee.spec import knee_spec_from_config

    config = _default_config(repo)
    config["calibration"]["ef"] = {"force_direction": "target"}
    config["prediction"]["ef"] = {"force_direction": "casting", "grid_spacing_m": 0.25e-3}
    validate_config(config, schemas / "config.schema.yaml")
    spec = knee_spec_from_config("knee.osim", config["calibration"])
    assert dict(spec.ef_settings) == {"force_direction": "target"}
    assert knee_spec_from_config("knee.osim", {}).ef_settings == ()
    config["calibration"]["ef"] = {"force_direction": "femur"}
    with pytest.raises(InputError, match=r"calibration\.ef\.force_direction"):
        validate_config(config, schemas / "config.schema.yaml")

def _write_table(tmp_path, rows):
    header = "subject_id\tside\tmass_kg\theight_m\timage\n"
    path = tmp_path / "subjects.tsv"
    path.write_text(header + "".join("\t".join(r) + "\n" for r in rows))
    return path


def test_missing_required_field(tmp_path, schemas):
    path = _write_table(tmp_path, [["s1", "right", "70", "", "ct.nii.gz"]])
    with pytest.raises(InputError, match=r"row 2 \('s1'\)\.height_m: expected a value \(required field\)"):
        load_subjects(path, schemas / "subjects.schema.yaml")


def test_height_in_centimetres_is_caught(tmp_path, schemas):
    path = _write_table(tmp_path, [["s1", "right", "70", "172", "ct.nii.gz"]])
    with pytest.raises(InputError, match=r"height_m: expected <= 2\.3 \(metres"):
        load_subjects(path, schemas / "subjects.schema.yaml")


def test_non_numeric_mass(tmp_path, schemas):
    path = _write_table(tmp_path, [["s1", "right", "seventy", "1.7", "ct.nii.gz"]])
    with pytest.raises(InputError, match=r"mass_kg: expected a number"):
        load_subjects(path, schemas / "subjects.schema.yaml")


def test_bad_side(tmp_path, schemas):
    path = _write_table(tmp_path, [["s1", "both", "70", "1.7", "ct.nii.gz"]])
    with pytest.raises(InputError, match=r"side: expected one of \['right', 'left'\]"):
        load_subjects(path, schemas / "subjects.schema.yaml")


def test_unknown_subject_is_named():
    with pytest.raises(InputError, match=r"run_subjects: .*found nobody"):
        select_subjects({"demo": {}}, ["nobody"])


def test_snakemake_reports_bad_config_in_one_message(repo, tmp_path):
    """The Snakefile itself refuses a bad config with the field named."""
    import subprocess
    import sys
    from pathlib import Path

    bad = tmp_path / "bad.yaml"
    bad.write_text("segment:\n  metal_threshold_hu: 50\n")
    snakemake = Path(sys.executable).parent / "snakemake"
    result = subprocess.run([str(snakemake), "-n", "--configfile", str(bad)], cwd=repo,
                            capture_output=True, text=True)
    assert result.returncode != 0
    assert "segment.metal_threshold_hu: expected >= 1000" in (result.stdout + result.stderr)


def test_trial_of_unknown_subject(tmp_path, schemas):
    from kneeflow.config import load_trials

    path = tmp_path / "trials.tsv"
    path.write_text("subject_id\ttrial\tmodel\tmarkers\nnobody\twalk\tm.osim\tw.trc\n")
    with pytest.raises(InputError, match=r"subject_id: expected a subject of the subject table: demo"):
        load_trials(path, schemas / "trials.schema.yaml", {"demo": {}})


def test_trial_with_grf_but_no_external_loads(tmp_path, schemas):
    from kneeflow.config import load_trials

    path = tmp_path / "trials.tsv"
    path.write_text("subject_id\ttrial\tmodel\tmarkers\tgrf\ndemo\twalk\tm.osim\tw.trc\tg.sto\n")
    with pytest.raises(InputError, match=r"external_loads: expected grf and external_loads given together"):
        load_trials(path, schemas / "trials.schema.yaml", {"demo": {}})


def test_snakemake_lint_is_clean(repo, tmp_path):
    """The workflow follows the Snakemake catalog's conventions (`snakemake --lint`: log and
    benchmark on every rule, no hard-coded path params, helpers in rules/common.smk)."""
    import subprocess
    import sys
    from pathlib import Path

    snakemake = Path(sys.executable).parent / "snakemake"
    result = subprocess.run([str(snakemake), "--lint", "-d", str(tmp_path), "-s", str(repo / "Snakefile")],
                            capture_output=True, text=True)
    assert result.returncode == 0 and "Congratulations" in result.stdout + result.stderr, result.stdout[-3000:]


def _schema_defaults(schemas, section: str) -> dict:
    schema = yaml.safe_load((schemas / "config.schema.yaml").read_text())
    return {k: v["default"] for k, v in schema["properties"][section]["properties"].items() if "default" in v}


def test_schema_defaults_are_the_stages_defaults(schemas):
    """What a config leaves out is the same in the workflow (the schema fills it in) and in the
    commands and Python API (the stage's own default), so a command without --config runs as the
    workflow does: the prediction's time step was 0.01 s in the schema and 0.02 s in the stage."""
    import dataclasses

    import numpy as np

    from kneeflow.calibrate.calibrate import CalibrationSettings
    from kneeflow.calibrate.trial import TrialLoads
    from kneeflow.knee.spec import DEFAULT_CONTACT
    from kneeflow.predict.stage import DEFAULTS, checked_section

    calibration = {f.name: f.default for f in dataclasses.fields(CalibrationSettings)
                   if f.default is not dataclasses.MISSING}
    calibration.update(activation=TrialLoads.activation, gravity=TrialLoads.gravity, frame_stride=1,
                       contact=DEFAULT_CONTACT)
    schema = _schema_defaults(schemas, "calibration")
    schema.pop("points_per_job")              # the workflow's design chunking: no command reads it
    assert set(schema) <= set(calibration), set(schema) - set(calibration)
    for key, value in schema.items():
        assert value == calibration[key], (f"calibration.{key}", value, calibration[key])

    schema = _schema_defaults(schemas, "prediction")
    assert set(DEFAULTS) <= set(schema) <= set(DEFAULTS) | {"contact"}, set(DEFAULTS) ^ set(schema)
    filled = checked_section({})
    for key, value in DEFAULTS.items():
        np.testing.assert_array_equal(np.asarray(schema[key], float), np.asarray(value, float), err_msg=key)
        np.testing.assert_array_equal(np.asarray(filled[key], float), np.asarray(value, float), err_msg=key)
    assert schema["contact"] == DEFAULT_CONTACT
