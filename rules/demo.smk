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
        demo=demo_settings(),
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
        demo=demo_settings(),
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
        demo=demo_settings(knee_extension=True),
    log:
        "logs/demo/demo_knee_extension.log",
    benchmark:
        "benchmarks/results/demo/demo_knee_extension.tsv"
    # the truth knee's distance grids (built once, then cached) on both cores; the simulation
    # single-threaded (workflow/scripts/demo_knee_extension.py)
    threads: 2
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
        combinations="results/demo/calibration/identifiable_combinations.csv",
        truth="resources/demo/truth/ligament_properties.json",
    output:
        summary=report("results/demo/calibration/validation.json", category="Calibration",
                       caption="../workflow/report/calibration_validation.rst"),
        figure=report("results/demo/calibration/figures/recovery.png", category="Calibration",
                      caption="../workflow/report/calibration_recovery.rst"),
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


rule demo_lunge:
    # the demo's measured lunge knee kinematics: the truth knee (hidden properties) driven
    # through the musculoskeletal stage's lunge (kneeflow.demo.lunge)
    input:
        generator=package_files("demo/lunge.py", "demo/knee_extension.py"),
        knee="results/demo/knee/knee.osim",
        ik="results/demo/ms/lunge/ik.csv",
        id="results/demo/ms/lunge/id.csv",
        muscle_forces="results/demo/ms/lunge/muscle_forces.csv",
        coupling="resources/demo/truth/knee_extension_kinematics.csv",
    output:
        measured="resources/demo/trials/lunge_knee_kinematics.csv",
        truth="resources/demo/truth/lunge_knee_kinematics.csv",
        forces="resources/demo/truth/lunge_knee_forces.csv",
        summary="resources/demo/truth/lunge.json",
    params:
        demo=demo_settings(),
        time_step_s=config.get("prediction", {}).get("time_step_s", 0.01),
        min_flexion_deg=config.get("prediction", {}).get("min_flexion_deg", 20),
    log:
        "logs/demo/demo_lunge.log",
    benchmark:
        "benchmarks/results/demo/demo_lunge.tsv"
    threads: 1
    conda:
        "../envs/knee.yaml"
    script:
        "../workflow/scripts/demo_lunge.py"


rule demo_prediction_validation:
    # the demo lunge's prediction against the truth: the only prediction rule that reads it
    input:
        kinematics="results/demo/prediction/lunge/kinematics.csv",
        forces="results/demo/prediction/lunge/forces.csv",
        truth_kinematics="resources/demo/truth/lunge_knee_kinematics.csv",
        truth_forces="resources/demo/truth/lunge_knee_forces.csv",
    output:
        summary=report("results/demo/prediction/lunge/validation.json", category="Prediction",
                       caption="../workflow/report/prediction_validation.rst"),
        figure=report("results/demo/prediction/lunge/figures/validation.png", category="Prediction",
                      caption="../workflow/report/prediction_validation_figure.rst"),
    params:
        # the issue's limits: RMS of AP, ML, SI (mm) and VV, flexion, IE (deg); TF contact / peak
        translation_mm=1.0,
        rotation_deg=1.0,
        contact_of_peak=0.05,
    log:
        "logs/demo/demo_prediction_validation.log",
    benchmark:
        "benchmarks/results/demo/demo_prediction_validation.tsv"
    threads: 1
    conda:
        "../envs/knee.yaml"
    script:
        "../workflow/scripts/demo_prediction_validation.py"
