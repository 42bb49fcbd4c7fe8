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

segment:
  image_units: mm               # spatial units the NIfTI header must declare (mm or m)
  cad_units: m                  # units of implant CAD meshes (m or mm)
  bone_threshold_hu: 200.0      # bone mask for labelling (surfaces use a half-maximum level)
  metal_threshold_hu: 2000.0
  metal_exclusion_mm: 1.0       # bone voxels this close to metal are metal blooming
  separation_depth_mm: 2.5      # watershed markers: bone cores this deep
  taubin_iterations: 10
  face_count:                   # decimation targets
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
