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
        # the knee-extension motion's true coordinates (rule demo_knee_extension reads its flexion)
        knee_extension_truth="resources/demo/trials/knee_extension_truth.sto",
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


rule demo_knee_extension:
    # the demo's measured knee-extension kinematics: its assembled knee with hidden true ligament
    # properties, finer contact, measurement noise (kneeflow.demo.knee_extension)
    input:
        generator=package_files("demo/knee_extension.py"),
        knee="results/demo/knee/knee.osim",
        truth_motion="resources/demo/trials/knee_extension_truth.sto",
    output:
        measured="resources/demo/trials/knee_extension_kinematics.csv",
        truth="resources/demo/truth/knee_extension_kinematics.csv",
        properties="resources/demo/truth/ligament_properties.json",
    params:
        demo=config.get("demo", {}),
    log:
        "logs/demo/demo_knee_extension.log",
    benchmark:
        "benchmarks/results/demo/demo_knee_extension.tsv"
    threads: 1
    conda:
        "../envs/knee.yaml"
    script:
        "../workflow/scripts/demo_knee_extension.py"


rule demo_calibration_validation:
    # recovery of the hidden truth by the calibration: the only rule that reads the truth
    input:
        calibrated="results/demo/calibration/calibrated.yaml",
        sensitivity="results/demo/calibration/sensitivity.csv",
        identifiability="results/demo/calibration/identifiability.csv",
        truth="resources/demo/truth/ligament_properties.json",
    output:
        report("results/demo/calibration/validation.json", category="Calibration",
               caption="../workflow/report/calibration_validation.rst"),
    params:
        tolerance=0.02,
    log:
        "logs/demo/demo_calibration_validation.log",
    benchmark:
        "benchmarks/results/demo/demo_calibration_validation.tsv"
    threads: 1
    conda:
        "../envs/knee.yaml"
    script:
        "../workflow/scripts/demo_calibration_validation.py"
