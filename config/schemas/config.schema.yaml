$schema: "https://json-schema.org/draft/2020-12/schema"
title: kneeflow workflow configuration
type: object
additionalProperties: false
required: [subjects, segment]
properties:
  subjects:
    type: string
    description: path of the subject table (TSV)
  trials:
    type: string
    description: path of the trial table (TSV); empty table = no musculoskeletal trials
  run_subjects:
    type: array
    items: {type: string}
    description: subject ids to run (default every row of the table)
  demo:
    type: object
    additionalProperties: false
    properties:
      seed: {type: integer, minimum: 0, default: 0}
      spacing_mm: {type: number, exclusiveMinimum: 0.05, maximum: 3.0, default: 0.5}
      noise_hu: {type: number, minimum: 0, maximum: 500, default: 20.0}
      psf_sigma_mm: {type: number, minimum: 0, maximum: 5, default: 0.4}
      knee_extension_step_deg: {type: number, minimum: 0.5, maximum: 15, default: 5.0}
      knee_extension_max_flexion_deg: {type: number, minimum: 30, maximum: 90, default: 75.0, description: "the demo knee extension's last flexion (deg); it must cover the demo lunge's"}
  segment:
    type: object
    additionalProperties: false
    properties:
      image_units: {enum: [mm, m], default: mm}
      cad_units: {enum: [mm, m], default: m}
      bone_threshold_hu: {type: number, minimum: -200, maximum: 1500, default: 200.0}
      metal_threshold_hu: {type: number, minimum: 1000, maximum: 10000, default: 2000.0}
      metal_exclusion_mm: {type: number, minimum: 0, maximum: 5, default: 1.0}
      separation_depth_mm: {type: number, exclusiveMinimum: 0, maximum: 10, default: 2.5}
      taubin_iterations: {type: integer, minimum: 0, maximum: 200, default: 10}
      face_count:
        type: object
        description: "decimation target (faces) per structure; 0: not decimated"
        additionalProperties:
          anyOf:
            - {const: 0}
            - {type: integer, minimum: 500, maximum: 2000000}
      icp:
        type: object
        additionalProperties: false
        properties:
          max_iterations: {type: integer, minimum: 1, maximum: 1000, default: 100}
          trim_fraction: {type: number, exclusiveMinimum: 0.3, maximum: 1.0, default: 0.9}
          samples: {type: integer, minimum: 100, maximum: 200000, default: 5000}
      qc_samples: {type: integer, minimum: 100, maximum: 1000000, default: 20000}
      qc_metal_exclusion_mm: {type: number, minimum: 0, maximum: 20, default: 3.0}
      seed: {type: integer, minimum: 0, default: 0}
  ms:
    type: object
    additionalProperties: false
    properties:
      max_gap_s: {type: number, minimum: 0, maximum: 5, default: 0.1}
      marker_cutoff_hz: {type: [number, "null"], exclusiveMinimum: 0, maximum: 100, default: 6.0}
      coordinate_cutoff_hz: {type: number, exclusiveMinimum: 0, maximum: 100, default: 6.0}
      far_marker_threshold_mm: {type: number, exclusiveMinimum: 0, maximum: 500, default: 30.0}
      reserve_optimal_force: {type: number, exclusiveMinimum: 0, default: 1.0}
      reserve_weight: {type: number, exclusiveMinimum: 0, default: 1.0}
      volume_weighted: {type: boolean, default: false}
      skip_unsupported: {type: boolean, default: false}
      marker_weights:
        type: object
        additionalProperties: {type: number, minimum: 0}
      time_range_s:
        type: array
        items: {type: number}
        minItems: 2
        maxItems: 2
      so_coordinates:
        type: array
        items: {type: string}
  calibration:
    type: object
    additionalProperties: false
    description: knee-extension calibration (kneeflow.calibrate; subjects with a calibration_trial)
    properties:
      parameters:
        type: array
        minItems: 1
        items:
          type: object
          additionalProperties: false
          required: [bundle, property]
          properties:
            bundle: {type: string}
            property: {enum: [stiffness, reference_strain, reference_stretch, femoral_offset_ap_mm, tibial_offset_ap_mm]}
            lower: {type: number}
            upper: {type: number}
            relative: {type: array, items: {type: number}, minItems: 2, maxItems: 2}
            sd: {type: number, exclusiveMinimum: 0}
      design_points: {type: integer, minimum: 2, maximum: 10000, default: 64}
      refinement_calls: {type: integer, minimum: 0, maximum: 10000, default: 30}
      polish_iterations: {type: integer, minimum: 0, maximum: 100, default: 4}
      polish_starts: {type: integer, minimum: 1, maximum: 64, default: 2}
      points_per_job: {type: integer, minimum: 1, maximum: 10000, default: 8, description: "design points per workflow job (rule calibration_design)"}
      batch: {type: integer, minimum: 1, maximum: 64, default: 2}
      seed: {type: integer, minimum: 0, default: 0}
      dofs:
        type: array
        items: {enum: [ap, ml, si, ie, vv]}
        minItems: 1
      weights:
        type: object
        additionalProperties: {type: number, minimum: 0}
      frame_stride: {type: integer, minimum: 1, default: 1}
      max_failed_fraction: {type: number, minimum: 0, exclusiveMaximum: 1, default: 0.25}
      workers: {type: integer, minimum: 1, description: "processes of kneeflow calibrate (its --workers overrides it); the workflow uses the rules' threads"}
      identifiable_within_sd: {type: number, exclusiveMinimum: 0, maximum: 10, default: 1.0, description: "a parameter is identifiable when its linearised 95 % half-width is at most this many literature sd"}
      measurement_noise:
        description: "the measured kinematics' noise sd per DOF (mm, deg): the identifiability's noise estimate is at least this"
        type: [object, "null"]
        propertyNames: {enum: [ap, ml, si, ie, vv]}
        additionalProperties: {type: number, minimum: 0, maximum: 100}
      contact:
        description: "ef or fe for every contact pair, or per pair role or name ({tibiofemoral: fe, patellofemoral: ef}, {knee_contact: fe, pf_contact: ef})"
        oneOf:
          - {enum: [ef, fe]}
          - {type: object, additionalProperties: {enum: [ef, fe, none]}}
        default: {tibiofemoral: fe, patellofemoral: ef}
      fe:
        type: object
        description: finite-element contact settings (mesh_size_m, contact_mesh_size_m, order)
        properties:
          mesh_size_m: {type: number, exclusiveMinimum: 0, maximum: 0.02}
          contact_mesh_size_m: {type: number, exclusiveMinimum: 0, maximum: 0.02}
          order: {enum: [P1, P2]}
      ef:
        type: object
        additionalProperties: false
        description: "elastic-foundation contact settings: force_direction casting (OpenSim-JAM's, default) or target (along the target's normal, conservative), grid_spacing_m"
        properties:
          force_direction: {enum: [casting, target]}
          grid_spacing_m: {type: number, exclusiveMinimum: 0, maximum: 0.005}
      derived_meshes:
        type: object
        additionalProperties:
          type: object
          additionalProperties: false
          required: [offset_of, offset_m]
          properties:
            offset_of: {type: string}
            offset_m: {type: number, exclusiveMinimum: 0, maximum: 0.02}
      posture:
        type: object
        additionalProperties: {type: number}
      activation: {type: number, minimum: 0, maximum: 1, default: 0.02}
      gravity: {type: boolean, default: true}
      equilibrium: {type: object}
  prediction:
    type: object
    additionalProperties: false
    description: load-controlled prediction (kneeflow.predict; subjects with a prediction_trial)
    properties:
      time_step_s: {type: number, minimum: 0.0001, maximum: 0.1, default: 0.01}
      tuning_points: {type: integer, minimum: 1, maximum: 1000, default: 20, description: "Latin hypercube of controller gains"}
      seed: {type: integer, minimum: 0, default: 0}
      min_flexion_deg: {type: number, minimum: 0, maximum: 120, default: 20, description: "the weight-bearing window starts and ends here"}
      quadriceps_limits_n: {type: array, items: {type: number}, minItems: 2, maxItems: 2, default: [-1000, 6000], description: "[lower, upper] N; below 0 the hamstrings"}
      rotation_limits_nm: {type: array, items: {type: number}, minItems: 2, maxItems: 2, default: [-30, 30], description: "[lower, upper] N m of the internal-external torque"}
      quadriceps_gain_bounds: {type: array, items: {type: array, items: {type: number, minimum: 0}, minItems: 2, maxItems: 2}, minItems: 3, maxItems: 3, default: [[1000, 10000], [500, 10000], [0, 300]], description: "[[kp], [ki], [kd]] bounds, N/rad ..."}
      rotation_gain_bounds: {type: array, items: {type: array, items: {type: number, minimum: 0}, minItems: 2, maxItems: 2}, minItems: 3, maxItems: 3, default: [[100, 3000], [100, 10000], [0, 5]], description: "[[kp], [ki], [kd]] bounds, N m/rad ..."}
      quadriceps_floor_n: {type: number, minimum: 0, maximum: 2000, default: 100, description: "quadriceps tone kept when the controller asks for hamstrings, N"}
      target_lowpass_hz: {type: number, minimum: 0, maximum: 50, default: 6, description: "0: the measured targets unfiltered"}
      max_tracking_error_deg: {type: number, exclusiveMinimum: 0, maximum: 180, default: 20, description: "a flexion further than this from its target stops the simulation as diverged"}
      feed_forward: {type: boolean, default: true}
      activation: {type: number, minimum: 0, maximum: 1, default: 0.02, description: "muscles without a tension in the loads"}
      damping_nm_s: {type: number, minimum: 0, default: 0}
      inertia_kgm2: {type: number, exclusiveMinimum: 0}
      hip_medial_lateral_load_n: {type: number, minimum: -100, maximum: 100, default: 0, description: "a small medial-lateral hip load stabilising varus-valgus, N, positive medial (applied as its reaction at the ankle); 0: none"}
      shank_length_m: {type: number, minimum: 0.2, maximum: 0.7, description: "the hip load's lever, knee to ankle centre (default: from the loads' scaled model)"}
      contact:
        description: "as calibration.contact"
        oneOf:
          - {enum: [ef, fe]}
          - {type: object, additionalProperties: {enum: [ef, fe, none]}}
        default: {tibiofemoral: fe, patellofemoral: ef}
      fe: {type: object}
      ef:
        type: object
        additionalProperties: false
        properties:
          force_direction: {enum: [casting, target]}
          grid_spacing_m: {type: number, exclusiveMinimum: 0, maximum: 0.005}
      equilibrium: {type: object}
      max_failed_fraction: {type: number, minimum: 0, exclusiveMaximum: 1, default: 0.5, description: "share of the gain candidates that may fail"}
      workers: {type: integer, minimum: 1}
