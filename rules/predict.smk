# Stage 4: load-controlled prediction (PID quadriceps force and internal-external torque) of the
# subject's prediction_trial (config/subjects.tsv), with the calibrated knee when there is one.


rule predict:
    input:
        unpack(prediction_inputs),
    output:
        gains="results/{subject}/prediction/{trial}/gains.csv",
        kinematics="results/{subject}/prediction/{trial}/kinematics.csv",
        motion="results/{subject}/prediction/{trial}/kinematics.mot",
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


rule prediction_figures:
    # reviewer figures from the prediction's tables: PID tracking, secondary kinematics, forces
    input:
        pid="results/{subject}/prediction/{trial}/pid.csv",
        kinematics="results/{subject}/prediction/{trial}/kinematics.csv",
        forces="results/{subject}/prediction/{trial}/forces.csv",
    output:
        tracking=report("results/{subject}/prediction/{trial}/figures/tracking.png", category="Prediction",
                        caption="../workflow/report/prediction_tracking.rst"),
        kinematics=report("results/{subject}/prediction/{trial}/figures/kinematics.png", category="Prediction",
                          caption="../workflow/report/prediction_kinematics.rst"),
        loads=report("results/{subject}/prediction/{trial}/figures/loads.png", category="Prediction",
                     caption="../workflow/report/prediction_loads.rst"),
    params:
        trial="{subject} {trial}",
    log:
        "logs/{subject}/prediction_figures_{trial}.log",
    benchmark:
        "benchmarks/results/{subject}/prediction_figures_{trial}.tsv"
    threads: 1
    conda:
        "../envs/knee.yaml"
    script:
        "../workflow/scripts/prediction_figures.py"
