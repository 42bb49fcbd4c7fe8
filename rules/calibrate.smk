# Stage 3: knee-extension calibration of ligament properties (design of experiments, Bayesian
# refinement, sensitivity). Runs for subjects with a calibration_trial in config/subjects.tsv.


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


rule calibrate:
    input:
        unpack(calibration_inputs),
    output:
        doe="results/{subject}/calibration/doe.csv",
        calibrated="results/{subject}/calibration/calibrated.yaml",
        sensitivity="results/{subject}/calibration/sensitivity.csv",
        kinematics="results/{subject}/calibration/kinematics.csv",
        qc=report("results/{subject}/calibration/qc.json", category="Calibration",
                  caption="../workflow/report/calibration_qc.rst"),
    params:
        out="results/{subject}/calibration",
        loads=calibration_loads,
        section=lambda wc: config.get("calibration", {}),
    log:
        "logs/{subject}/calibrate.log",
    benchmark:
        "benchmarks/results/{subject}/calibrate.tsv"
    threads: 2
    conda:
        "../envs/knee.yaml"
    script:
        "../workflow/scripts/calibrate.py"
