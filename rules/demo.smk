# The generated demo subject: a synthetic right TKR knee (CT, implant CAD, ground truth).


rule demo_subject:
    input:
        # the generator's own code: Snakemake tracks the script, not the modules it imports
        generator=package_files("demo/generate.py", "demo/anatomy.py", "demo/implants.py", "imaging/phantom.py"),
    output:
        ct="resources/demo/ct.nii.gz",
        cad=expand("resources/demo/cad/{part}.stl",
                   part=["femoral_component", "tibial_tray", "tibial_insert", "patellar_button"]),
        truth=expand("resources/demo/truth/{part}.stl", part=BONES),
        poses="resources/demo/truth/poses.json",
        subject="resources/demo/subject.json",
    params:
        demo=config.get("demo", {}),
    log:
        "logs/demo/demo_subject.log",
    benchmark:
        "benchmarks/results/demo/demo_subject.tsv"
    threads: 1
    conda:
        "../envs/segment.yaml"
    script:
        "../workflow/scripts/demo_subject.py"


rule demo_trials:
    input:
        generator=package_files("demo/trials.py", "ms/generic_model.py", "ms/data/generic_lower_limb.yaml"),
    output:
        model="resources/demo/generic_lower_limb.osim",
        trials=expand("resources/demo/trials/{name}",
                      name=["static.trc", "knee_extension.trc", "lunge.trc", "lunge_grf.mot",
                            "lunge_external_loads.xml"]),
    params:
        demo=config.get("demo", {}),
        mass_kg=SUBJECTS["demo"]["mass_kg"] if "demo" in SUBJECTS else 75.0,
        height_m=SUBJECTS["demo"]["height_m"] if "demo" in SUBJECTS else 1.75,
    log:
        "logs/demo/demo_trials.log",
    benchmark:
        "benchmarks/results/demo/demo_trials.tsv"
    threads: 1
    conda:
        "../envs/musculoskeletal.yaml"
    script:
        "../workflow/scripts/demo_trials.py"
