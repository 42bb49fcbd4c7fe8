# Stage 3: knee-extension calibration of ligament properties (design of experiments, Bayesian
# refinement, sensitivity). Runs for subjects with a calibration_trial in config/subjects.tsv.


rule calibration_design:
    # one job per chunk of the maximin design (independent: --cores N runs N at once, a cluster
    # executor fans them out); every job makes the same seeded design and evaluates its share
    input:
        unpack(calibration_inputs),
    output:
        "results/{subject}/calibration/design/chunk_{chunk}.csv",
    wildcard_constraints:
        chunk=r"\d+",
    params:
        loads=calibration_loads,
        # what the design depends on (a change of the refinement's or the identifiability's
        # settings reruns calibrate only)
        section=lambda wc: {k: v for k, v in config.get("calibration", {}).items()
                            if k not in ("refinement_calls", "polish_iterations", "polish_starts", "batch",
                                          "identifiable_within_sd", "measurement_noise")},
        chunks=lambda wc: design_chunk_count(),
    log:
        "logs/{subject}/calibration_design_{chunk}.log",
    benchmark:
        "benchmarks/results/{subject}/calibration_design_{chunk}.tsv"
    threads: 1
    conda:
        "../envs/knee.yaml"
    script:
        "../workflow/scripts/calibration_design.py"


rule calibrate:
    input:
        unpack(calibration_inputs),
        design=design_chunk_files,
    output:
        doe="results/{subject}/calibration/doe.csv",
        calibrated="results/{subject}/calibration/calibrated.yaml",
        sensitivity="results/{subject}/calibration/sensitivity.csv",
        identifiability="results/{subject}/calibration/identifiability.csv",
        combinations="results/{subject}/calibration/identifiable_combinations.csv",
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


rule calibration_figures:
    # reviewer figures from the calibration's tables: the calibration space (measured, initial,
    # calibrated and cruciate-deficient kinematics), the convergence and the sensitivity
    input:
        kinematics="results/{subject}/calibration/kinematics.csv",
        doe="results/{subject}/calibration/doe.csv",
        sensitivity="results/{subject}/calibration/sensitivity.csv",
    output:
        space=report("results/{subject}/calibration/figures/calibration_space.png", category="Calibration",
                     caption="../workflow/report/calibration_space.rst"),
        convergence=report("results/{subject}/calibration/figures/convergence.png", category="Calibration",
                           caption="../workflow/report/calibration_convergence.rst"),
        sensitivity=report("results/{subject}/calibration/figures/sensitivity.png", category="Calibration",
                           caption="../workflow/report/calibration_sensitivity.rst"),
    params:
        subject="{subject}",
    log:
        "logs/{subject}/calibration_figures.log",
    benchmark:
        "benchmarks/results/{subject}/calibration_figures.tsv"
    threads: 1
    conda:
        "../envs/knee.yaml"
    script:
        "../workflow/scripts/calibration_figures.py"
