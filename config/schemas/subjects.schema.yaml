$schema: "https://json-schema.org/draft/2020-12/schema"
title: one row of config/subjects.tsv
type: object
required: [subject_id, side, mass_kg, height_m]
dependentRequired:
  prediction_trial: [prediction_targets, prediction_loads]
properties:
  subject_id: {type: string, pattern: "^[A-Za-z0-9][A-Za-z0-9_-]*$", description: "folder name under results/"}
  side: {enum: [right, left]}
  mass_kg: {type: number, minimum: 20, maximum: 250}
  height_m: {type: number, minimum: 1.0, maximum: 2.3, description: "metres (not cm)"}
  image: {type: string, minLength: 1, description: "CT volume, NIfTI (subjects without one skip segmentation)"}
  labels: {type: string, description: "optional label map on the image grid"}
  label_table: {type: string, description: "label names for the label map"}
  cad_femoral_component: {type: string}
  cad_tibial_tray: {type: string}
  cad_tibial_insert: {type: string, description: "insert CAD in the tray's CAD frame"}
  cad_patellar_component: {type: string, description: "metal-backed patellar component only"}
  reference_meshes: {type: string, description: "folder of reference <structure>.stl (+ poses.json) for QC"}
  knee_model: {type: string, description: "an OpenSim-JAM .osim knee to calibrate instead of the assembled knee"}
  calibration_trial: {type: string, description: "measured knee-extension kinematics (.csv of Grood & Suntay columns or .sto of body transforms)"}
  calibration_loads: {type: string, description: "muscle_forces.csv of that trial, ms:<trial> (the musculoskeletal stage's), or none"}
  prediction_trial: {type: string, pattern: "^[A-Za-z0-9][A-Za-z0-9_-]*$", description: "name of the predicted trial (results/<subject>/prediction/<name>/)"}
  prediction_targets: {type: string, description: "measured knee kinematics to follow: a Grood & Suntay .csv, or ms:<trial> (its ik.csv: flexion only)"}
  prediction_loads: {type: string, pattern: "^ms:", description: "ms:<trial>: the musculoskeletal stage's inverse dynamics and muscle forces of that trial"}
