# Stage 2: markers (+ ground reactions) -> IK, ID, muscle forces, per trial of config/trials.tsv.


rule musculoskeletal:
    input:
        unpack(ms_inputs),
    output:
        ik="results/{subject}/ms/{trial}/ik.csv",
        id="results/{subject}/ms/{trial}/id.csv",
        forces="results/{subject}/ms/{trial}/muscle_forces.csv",
        activations="results/{subject}/ms/{trial}/activations.csv",
        reactions="results/{subject}/ms/{trial}/joint_reactions.csv",
        qc=report("results/{subject}/ms/{trial}/qc.json", category="Musculoskeletal",
                  caption="../workflow/report/ms_qc.rst"),
    params:
        ms=config.get("ms", {}),
        geometry=lambda wc: TRIALS[(wc.subject, wc.trial)].get("geometry"),
        out=lambda wc: f"results/{wc.subject}/ms/{wc.trial}",
        mass_kg=lambda wc: subject(wc)["mass_kg"],
    log:
        "logs/{subject}/ms_{trial}.log",
    benchmark:
        "benchmarks/results/{subject}/ms_{trial}.tsv"
    threads: 1
    conda:
        "../envs/musculoskeletal.yaml"
    script:
        "../workflow/scripts/musculoskeletal.py"


rule ms_figures:
    # reviewer figure of one trial from its tables: sagittal angles and moments, muscles, knee reaction
    input:
        ik="results/{subject}/ms/{trial}/ik.csv",
        id="results/{subject}/ms/{trial}/id.csv",
        forces="results/{subject}/ms/{trial}/muscle_forces.csv",
        reactions="results/{subject}/ms/{trial}/joint_reactions.csv",
    output:
        report("results/{subject}/ms/{trial}/figures/overview.png", category="Musculoskeletal",
               caption="../workflow/report/ms_overview.rst"),
    params:
        side=lambda wc: subject(wc)["side"],
        title="{subject} {trial}: kinematics, moments, muscle forces, knee reaction",
    log:
        "logs/{subject}/ms_figures_{trial}.log",
    benchmark:
        "benchmarks/results/{subject}/ms_figures_{trial}.tsv"
    threads: 1
    conda:
        "../envs/musculoskeletal.yaml"
    script:
        "../workflow/scripts/ms_figures.py"
