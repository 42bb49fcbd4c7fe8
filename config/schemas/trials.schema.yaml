$schema: "https://json-schema.org/draft/2020-12/schema"
title: one row of the trial table (config/trials.tsv)
type: object
required: [subject_id, trial, model, markers]
properties:
  subject_id: {type: string, description: "a subject of config/subjects.tsv"}
  trial: {type: string, pattern: "^[A-Za-z0-9][A-Za-z0-9_.-]*$", description: "folder name under results/<subject>/ms/"}
  model: {type: string, description: "OpenSim model (.osim)"}
  markers: {type: string, description: "marker trajectories (.trc or .c3d)"}
  grf: {type: string, description: "ground reactions (.sto/.mot)"}
  external_loads: {type: string, description: "OpenSim external-loads XML"}
  reserves: {type: string, description: "reserve actuators (OpenSim ForceSet)"}
  secondary_table: {type: string, description: "knee secondary coordinates over flexion (CSV)"}
  geometry: {type: string, description: "folder of the model's contact meshes (derives the patellofemoral coupling)"}
  static: {type: string, description: "static trial to scale the model from (the subject's mass is used)"}
