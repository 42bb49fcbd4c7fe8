# Stage 4: load-controlled prediction (PID quadriceps force and internal-external torque) of the
# subject's prediction_trial (config/subjects.tsv), with the calibrated knee when there is one.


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


PREDICTION_OUTPUTS = ["gains.csv", "kinematics.csv", "forces.csv", "pid.csv", "qc.json"]


rule predict:
    input:
        unpack(prediction_inputs),
    output:
        gains="results/{subject}/prediction/{trial}/gains.csv",
        kinematics="results/{subject}/prediction/{trial}/kinematics.csv",
        forces="results/{subject}/prediction/{trial}/forces.csv",
        pid="results/{subject}/prediction/{trial}/pid.csv",
        qc=report("results/{subject}/prediction/{trial}/qc.json", category="Prediction",
                  caption="../workflow/report/prediction_qc.rst"),
    params:
        section=lambda wc: config.get("prediction", {}),
        loads=prediction_loads_dir,
        out="results/{subject}/prediction/{trial}",
    log:
        "logs/{subject}/predict_{trial}.log",
    benchmark:
        "benchmarks/results/{subject}/predict_{trial}.tsv"
    threads: 2
    conda:
        "../envs/knee.yaml"
    script:
        "../workflow/scripts/predict.py"
