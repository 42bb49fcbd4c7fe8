# kneeflow defaults. Lengths in mm, angles in deg, intensities in HU (converted to SI inside).
# Edit here, or pass a file with `snakemake --configfile my.yaml`; every rule reruns only
# when the values it depends on change.

subjects: config/subjects.tsv   # one row per subject (see config/README.md)
trials: config/trials.tsv       # one row per motion trial (musculoskeletal stage)

demo:                           # the generated demo subject (resources/demo/)
  seed: 0
  spacing_mm: 0.5               # CT voxel size
  noise_hu: 20.0                # Gaussian image noise (SD)
  psf_sigma_mm: 0.4             # Gaussian point-spread (SD)
  knee_extension_step_deg: 5.0  # one frame of the measured knee extension per this much flexion (0-75 deg: 16)
  knee_extension_max_flexion_deg: 75.0   # the knee extension's last flexion (the truth knee has no
                                # equilibrium past ~79.5 deg with FE contact; config/README.md)

segment:
  image_units: mm               # spatial units the NIfTI header must declare (mm or m)
  cad_units: m                  # units of implant CAD meshes (m or mm)
  bone_threshold_hu: 200.0      # bone mask for labelling (surfaces use a half-maximum level)
  metal_threshold_hu: 2000.0
  metal_exclusion_mm: 1.0       # bone voxels this close to metal are metal blooming
  separation_depth_mm: 2.5      # watershed markers: bone cores this deep
  taubin_iterations: 10
  face_count:                   # decimation targets (faces; 0: not decimated)
    femur: 20000
    tibia: 20000
    patella: 8000
    fibula: 8000
  icp:
    max_iterations: 100
    trim_fraction: 0.9
    samples: 5000
  qc_samples: 20000             # points per surface for distance QC
  qc_metal_exclusion_mm: 3.0    # bone surface this close to metal is not compared
  seed: 0

ms:                             # musculoskeletal stage (kneeflow ms)
  max_gap_s: 0.1                # marker gaps up to this long are filled by spline; longer: error
  marker_cutoff_hz: 6.0         # zero-lag Butterworth low-pass of markers (null: none)
  coordinate_cutoff_hz: 6.0     # low-pass of IK coordinates before differentiation (as OpenSim ID)
  far_marker_threshold_mm: 30.0 # markers farther than this from the model on average are flagged
  reserve_optimal_force: 1.0    # N m (N) per coordinate without a reserve in the reserve file
  reserve_weight: 1.0
  volume_weighted: false        # activations weighted by muscle volume (COMAK)
  skip_unsupported: false       # skip .osim elements kneeflow cannot import (listed in qc.json)

calibration:                    # knee-extension calibration (subjects with a calibration_trial)
  design_points: 64             # maximin Latin hypercube size
  refinement_calls: 30          # Gaussian-process / expected-improvement evaluations after it
  polish_iterations: 4          # Levenberg-Marquardt steps after the refinement (0: none; see config/README.md)
  polish_starts: 2              # ... from each of this many distinct good points (>= 3 sd apart)
  points_per_job: 8             # design points per workflow job (independent jobs: cores / cluster)
  batch: 2                      # refinement points asked at a time (= cores)
  seed: 0
  dofs: [ap, ie]                # DOFs in the objective: sum of weight x RMS (mm, deg)
  weights: {ap: 1.0, ie: 1.0}
  measurement_noise: {ap: 0.3, ie: 0.3}   # the trial's stated noise sd (mm, deg): floor of the identifiability's
                                # residual noise (the demo trial's, kneeflow.demo.knee_extension)
  contact: {tibiofemoral: fe, patellofemoral: ef}   # ef | fe | per pair role or pair name; with an FE
                                # pair, elastic foundation pushes along the femoral normal (conservative)
  activation: 0.10              # knee muscles without a tension in the loads (the demo trial's co-activation)
  gravity: true
  parameters:                   # the demo's cruciate-retaining TKR: PCL, MCL and LCL reference strains,
                                # +-0.06 about the atlas (Lenhart et al. 2015) values; a native knee
                                # adds ACLam/ACLpl (reference_stretch 0.85-1.15, Ali et al. 2020)
    - {bundle: PCLal, property: reference_strain, relative: [-0.06, 0.06], sd: 0.02}
    - {bundle: PCLpm, property: reference_strain, relative: [-0.06, 0.06], sd: 0.02}
    - {bundle: MCLs, property: reference_strain, relative: [-0.06, 0.06], sd: 0.02}
    - {bundle: MCLd, property: reference_strain, relative: [-0.06, 0.06], sd: 0.02}
    - {bundle: LCL, property: reference_strain, relative: [-0.06, 0.06], sd: 0.02}

prediction:                     # load-controlled prediction (subjects with a prediction_trial)
  time_step_s: 0.01             # 100 Hz
  tuning_points: 20             # Latin hypercube of the two controllers' (kp, ki, kd)
  seed: 0
  min_flexion_deg: 20           # the weight-bearing window: from the first to the last time flexion reaches this
  quadriceps_limits_n: [-1000, 6000]   # below 0: the hamstrings take the flexion actuator's output
  rotation_limits_nm: [-30, 30]
  target_lowpass_hz: 6          # the measured targets are low-passed (zero phase) before use
  feed_forward: true            # computed-torque feed-forward of the quadriceps from the last step
  max_tracking_error_deg: 20    # a flexion further than this from its target stops the run (diverged)
  hip_medial_lateral_load_n: 0  # a small medial-lateral hip load stabilising varus-valgus (N, + medial); 0: none
  contact: {tibiofemoral: fe, patellofemoral: ef}   # the calibration's: the model it calibrated

