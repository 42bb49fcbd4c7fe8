# Helpers shared by all rules: config validation, subject table, input functions.
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(workflow.basedir) / "workflow"))  # kneeflow importable without install

from kneeflow.config import load_subjects, load_trials, select_subjects, validate_config
from kneeflow.errors import InputError

try:
    validate_config(config, Path(workflow.basedir) / "config/schemas/config.schema.yaml",
                    source="config (config/config.yaml and --configfile)")
    SUBJECTS_TABLE = Path(config["subjects"])
    if not SUBJECTS_TABLE.is_absolute() and not SUBJECTS_TABLE.exists():
        SUBJECTS_TABLE = Path(workflow.basedir) / SUBJECTS_TABLE  # the table shipped with the workflow
    SUBJECTS = load_subjects(SUBJECTS_TABLE, Path(workflow.basedir) / "config/schemas/subjects.schema.yaml")
    RUN_SUBJECTS = select_subjects(SUBJECTS, config.get("run_subjects"))
    TRIALS_TABLE = Path(config.get("trials", "config/trials.tsv"))
    if not TRIALS_TABLE.is_absolute() and not TRIALS_TABLE.exists():
        TRIALS_TABLE = Path(workflow.basedir) / TRIALS_TABLE
    TRIALS = load_trials(TRIALS_TABLE, Path(workflow.basedir) / "config/schemas/trials.schema.yaml", SUBJECTS)
except InputError as error:
    raise WorkflowError(f"kneeflow: {error}") from None

CAD_FIELDS = {
    "femoral_component": "cad_femoral_component",
    "tibial_tray": "cad_tibial_tray",
    "tibial_insert": "cad_tibial_insert",
    "patellar_component": "cad_patellar_component",
}
BONES = ["femur", "tibia", "patella", "fibula"]


def package_files(*relative):
    """Absolute paths of files of the kneeflow package (as rule inputs: Snakemake tracks a rule's
    script, not the modules it imports, so generators list their modules to rerun on a change)."""
    return [str(Path(workflow.basedir) / "workflow" / "kneeflow" / r) for r in relative]


#: the demo settings only the knee-extension trial reads (editing them reruns it and what follows,
#: not the demo's CT or motion trials)
DEMO_KNEE_EXTENSION_KEYS = ("knee_extension_step_deg", "knee_extension_max_flexion_deg")


def demo_settings(knee_extension=False):
    """The config's ``demo:`` section as a rule's params: without the knee-extension trial's keys,
    or (``knee_extension``) with them."""
    section = dict(config.get("demo", {}))
    return section if knee_extension else {k: v for k, v in section.items() if k not in DEMO_KNEE_EXTENSION_KEYS}


def subject(wildcards):
    return SUBJECTS[wildcards.subject]


def segment_inputs(wildcards):
    """Files the segmentation of one subject reads (optional ones only when given)."""
    row = subject(wildcards)
    files = {"image": row["image"]}
    for key in ("labels", "label_table"):
        if key in row:
            files[key] = row[key]
    for name, column in CAD_FIELDS.items():
        if column in row:
            files[f"cad_{name}"] = row[column]
    return files


MS_OUTPUTS = ["ik.csv", "id.csv", "muscle_forces.csv", "activations.csv", "joint_reactions.csv", "qc.json"]


def ms_inputs(wildcards):
    """Files the musculoskeletal stage of one trial reads (optional ones only when given)."""
    row = TRIALS[(wildcards.subject, wildcards.trial)]
    return {key: row[key] for key in ("model", "markers", "grf", "external_loads", "reserves", "secondary_table",
                                      "static") if key in row}


#: the demo's generated knee-extension measurement (rule demo_knee_extension)
DEMO_KNEE_EXTENSION = "resources/demo/trials/knee_extension_kinematics.csv"
#: the demo's generated lunge measurement (rule demo_lunge)
DEMO_LUNGE = "resources/demo/trials/lunge_knee_kinematics.csv"


def all_targets():
    targets = []
    for sid in RUN_SUBJECTS:
        if "image" in SUBJECTS[sid]:
            targets += expand("results/{subject}/meshes/{bone}.stl", subject=sid, bone=BONES)
            targets += expand("results/{subject}/segmentation/{name}",
                              subject=sid, name=["labels.nii.gz", "landmarks.json", "qc.json"])
            if "cad_femoral_component" in SUBJECTS[sid] and "cad_tibial_insert" in SUBJECTS[sid]:
                targets += expand("results/{subject}/knee/passive_flexion/{name}", subject=sid,
                                  name=["kinematics.csv", "forces.csv", "qc.json"])
        if "calibration_trial" in SUBJECTS[sid]:
            targets += expand("results/{subject}/calibration/{name}", subject=sid,
                              name=["doe.csv", "calibrated.yaml", "sensitivity.csv", "identifiability.csv",
                                    "identifiable_combinations.csv", "kinematics.csv", "qc.json"])
            if sid == "demo" and SUBJECTS[sid]["calibration_trial"] == DEMO_KNEE_EXTENSION:
                targets.append("results/demo/calibration/validation.json")
        if "prediction_trial" in SUBJECTS[sid]:
            trial = SUBJECTS[sid]["prediction_trial"]
            targets += expand("results/{subject}/prediction/{trial}/{name}", subject=sid, trial=trial,
                              name=["gains.csv", "kinematics.csv", "forces.csv", "pid.csv", "qc.json"])
            if sid == "demo" and SUBJECTS[sid]["prediction_targets"] == DEMO_LUNGE:
                targets.append("results/demo/prediction/lunge/validation.json")
        for (trial_subject, trial) in TRIALS:
            if trial_subject == sid:
                targets += expand("results/{subject}/ms/{trial}/{name}", subject=sid, trial=trial, name=MS_OUTPUTS)
    return targets
