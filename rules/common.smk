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
    """Absolute paths of files of the kneeflow package, as inputs of a rule: Snakemake tracks a
    rule's script, not the modules it imports, so generators list their modules to rerun on a
    change."""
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
                                    "identifiable_combinations.csv", "kinematics.csv", "qc.json",
                                    "figures/calibration_space.png", "figures/convergence.png",
                                    "figures/sensitivity.png"])
            if sid == "demo" and SUBJECTS[sid]["calibration_trial"] == DEMO_KNEE_EXTENSION:
                targets += ["results/demo/calibration/validation.json", "results/demo/calibration/figures/recovery.png"]
        if "prediction_trial" in SUBJECTS[sid]:
            trial = SUBJECTS[sid]["prediction_trial"]
            targets += expand("results/{subject}/prediction/{trial}/{name}", subject=sid, trial=trial,
                              name=["gains.csv", "kinematics.csv", "kinematics.mot", "forces.csv", "pid.csv",
                                    "qc.json", "figures/tracking.png", "figures/kinematics.png", "figures/loads.png"])
            if sid == "demo" and SUBJECTS[sid]["prediction_targets"] == DEMO_LUNGE:
                targets += ["results/demo/prediction/lunge/validation.json",
                            "results/demo/prediction/lunge/figures/validation.png"]
        for (trial_subject, trial) in TRIALS:
            if trial_subject == sid:
                targets += expand("results/{subject}/ms/{trial}/{name}", subject=sid, trial=trial,
                                  name=MS_OUTPUTS + ["figures/overview.png"])
    return targets


# --- inputs of the calibration's rules (rules/calibrate.smk)


def calibration_inputs(wildcards):
    """The knee (the subject's knee_model .osim, else the assembled knee), the measured trial and,
    when the loads come from a file or the musculoskeletal stage, that file."""
    row = subject(wildcards)
    files = {"knee": row.get("knee_model") or f"results/{wildcards.subject}/knee/knee.osim",
             "trial": row["calibration_trial"]}
    loads = calibration_loads(wildcards)
    if loads != "none":
        files["loads"] = loads
    return files


def calibration_loads(wildcards):
    """'none', a muscle_forces.csv, or 'ms:<trial>' for the musculoskeletal stage's output."""
    loads = subject(wildcards).get("calibration_loads", "none")
    if loads.startswith("ms:"):
        return f"results/{wildcards.subject}/ms/{loads[3:]}/muscle_forces.csv"
    return loads


def design_chunk_count():
    """Design jobs: ceil(design_points / points_per_job) (config ``calibration:``)."""
    section = config.get("calibration", {})
    points, per_job = int(section.get("design_points", 64)), int(section.get("points_per_job", 8))
    return -(-points // per_job)


def design_chunk_files(wildcards):
    return expand("results/{subject}/calibration/design/chunk_{chunk}.csv", subject=wildcards.subject,
                  chunk=range(design_chunk_count()))


# --- inputs of the prediction's rule (rules/predict.smk)


def prediction_targets(wildcards):
    targets = subject(wildcards)["prediction_targets"]
    return f"results/{wildcards.subject}/ms/{targets[3:]}/ik.csv" if targets.startswith("ms:") else targets


def prediction_loads_dir(wildcards):
    return f"results/{wildcards.subject}/ms/{subject(wildcards)['prediction_loads'][3:]}"


def prediction_inputs(wildcards):
    """The knee (knee_model .osim, else the assembled knee), the calibrated parameters when the
    subject is calibrated, the targets, and the musculoskeletal stage's files of the loads' trial."""
    row = subject(wildcards)
    files = {"knee": row.get("knee_model") or f"results/{wildcards.subject}/knee/knee.osim",
             "targets": prediction_targets(wildcards)}
    if "calibration_trial" in row:
        files["params"] = f"results/{wildcards.subject}/calibration/calibrated.yaml"
    loads = prediction_loads_dir(wildcards)
    files["id"] = f"{loads}/id.csv"
    files["muscle_forces"] = f"{loads}/muscle_forces.csv"
    return files

