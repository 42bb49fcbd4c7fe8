# kneeflow generic lower-limb model (pelvis, torso, both legs with 6-DOF knees and patellae).
#
# Read by kneeflow.ms.generic_model.load_generic_model(), which builds the same dataclasses as
# kneeflow.ms.osim.parse_osim(); write_osim() turns it into an OpenSim 4 .osim file.
#
# Units: SI (m, kg, N); angles in DEGREES in this file (joint-frame and wrap orientations, coordinate
# ranges and defaults of rotational coordinates, pennation angles), converted to radians on load.
# Exception: coupler polynomials map knee flexion in RADIANS to radians or metres (coefficients as
# published, constant term first).
# Frames (OpenSim convention): ground Y up; body frames X anterior, Y superior, Z to the right.
#
# Two kinds of numbers:
#  * GEOMETRY (joint frames, muscle and ligament path points, markers, wrap surfaces, coupled
#    translations) is given in the frames and units of the source model, Rajagopal et al. 2016
#    (generic model, stature 1.70 m). On load every location on a body is multiplied by that body's
#    `scale` (x, y, z), which maps the source model onto the reference subject (1.75 m): the femur
#    and tibia long axes so that thigh (hip-knee centres) and shank (knee-ankle centres) have de
#    Leva's (1996) mean male lengths scaled to 1.75 m (0.4244 m, 0.4362 m), every other length by
#    1.75/1.70. Optimal fibre and tendon slack lengths are then scaled by the ratio of each
#    muscle's musculotendon length after/before (OpenSim Scale tool rule).
#  * INERTIAL parameters (mass, mass_center, inertia about the centre of mass in the body frame:
#    Ixx Iyy Izz Ixy Ixz Iyz) are given for the reference subject itself (75 kg, 1.75 m), from de
#    Leva (1996); generic_model.de_leva_inertial_parameters() reproduces them (checked by the tests).
# Other subjects: uniform scaling, lengths x H/1.75, masses x M/75, inertias x (M/75)(H/1.75)^2.
#
# Only the right side and the central bodies are listed: the left side is generated on load as the
# mirror image (z -> -z); names ending in _r become _l, markers R.* become L.*.
#
# Secondary knee kinematics: the tibiofemoral joint and the patellofemoral joint each have six
# coordinates. `couplers` give the passive path of the source model (Walker et al. 1988 knee and
# the patellar path of Rajagopal et al. 2016, as polynomial fits of knee flexion from the MyoLeg
# conversion of that model); with secondary="coupled" (default) they are enforced and the
# coordinates in `locked_when_coupled` are locked, with secondary="free" nothing is constrained.
# Note: along the source model's patellar path the patellar-tendon strands shorten by about 10 %
# between 0 and 60 deg of flexion (they go slack): in coupled mode the couplers, not the tendon,
# carry the patella; in free mode a knee solver finds the patellar pose from the force balance.
#
# Ligament attachments, stiffnesses and reference strains are derived from the OpenSim-JAM
# lenhart2015 model (Apache-2.0; see the ligaments section); no data file of it is included.

name: kneeflow_generic_lower_limb
version: 1
reference_subject: {height_m: 1.75, mass_kg: 75.0, sex: male}
source_geometry:
  model: Rajagopal et al. 2016 generic full-body model (OpenSim Rajagopal2016.osim), lower limbs and pelvis
  height_m: 1.70
gravity: [0.0, -9.80665, 0.0]

references:
  deleva1996: "de Leva P (1996) Adjustments to Zatsiorsky-Seluyanov's segment inertia parameters. J Biomech 29:1223-1230 (Table 4, males)"
  riener_edrich1999: "Riener R, Edrich T (1999) Identification of passive elastic joint moments in the lower extremities. J Biomech 32:539-544 (passive hip, knee and ankle moments of ten relaxed subjects; the passive fibre curves below are fitted to them)"
  rajagopal2016: "Rajagopal A, Dembia CL, DeMers MS, Delp DD, Hicks JL, Delp SL (2016) Full-body musculoskeletal model for muscle-driven simulation of human gait. IEEE Trans Biomed Eng 63:2068-2079 (values of the distributed model Rajagopal2016.osim, opensim-org/opensim-models)"
  arnold2010: "Arnold EM, Ward SR, Lieber RL, Delp SL (2010) A model of the lower limb for analysis of human movement. Ann Biomed Eng 38:269-279 (muscle architecture used by Rajagopal et al. 2016)"
  ward2009: "Ward SR, Eng CM, Smallwood LH, Lieber RL (2009) Are current measurements of lower extremity muscle architecture accurate? Clin Orthop Relat Res 467:1074-1082 (fibre lengths, pennation)"
  delp1990: "Delp SL, Loan JP, Hoy MG, Zajac FE, Topp EL, Rosen JM (1990) An interactive graphics-based model of the lower extremity to study orthopaedic surgical procedures. IEEE Trans Biomed Eng 37:757-767 (joint definitions, ankle/subtalar/mtp axes, foot mass split)"
  inman1976: "Inman VT (1976) The Joints of the Ankle. Williams & Wilkins, Baltimore (ankle and subtalar axes used by Delp et al. 1990)"
  walker1988: "Walker PS, Rovick JS, Robertson DD (1988) The effects of knee brace hinge design and placement on joint mechanics. J Biomech 21:965-974 (tibiofemoral kinematics of the Rajagopal/Delp knee)"
  myoleg: "Wang H, Caggiano V, Durandau G, Sartori M, Kumar V (2022) MyoSim: fast and physiologically realistic MuJoCo models for musculoskeletal and exoskeletal studies. ICRA 2022 (MyoLeg conversion of Rajagopal2016, MyoHub/myo_sim, Apache-2.0: polynomial fits of the knee and patella couplings)"
  blankevoort1991: "Blankevoort L, Huiskes R (1991) Ligament-bone interaction in a three-dimensional model of the knee. J Biomech Eng 113:263-269 (ligament force-strain law, transition strain 0.06)"
  lenhart2015: "Lenhart RL, Kaiser J, Smith CR, Thelen DG (2015) Prediction and validation of load-dependent behavior of the tibiofemoral and patellofemoral joints during movement. Ann Biomed Eng 43:2675-2685 (ligament attachment sites, strand stiffnesses and reference strains of the OpenSim-JAM lenhart2015 model, Apache-2.0)"
  smith2016: "Smith CR, Vignos MF, Lenhart RL, Kaiser J, Thelen DG (2016) The influence of component alignment and ligament properties on tibiofemoral contact forces in total knee replacement. J Biomech Eng 138:021017 (ligament stiffness and reference strain values of the OpenSim-JAM knee)"
  shelburne2004: "Shelburne KB, Pandy MG, Anderson FC, Torry MR (2004) Pattern of anterior cruciate ligament force in normal walking. J Biomech 37:797-805 (ligament bundle model)"

# Anthropometric assumptions used for the inertial values (see de_leva_inertial_parameters):
# Rajagopal's acromial (shoulder) joint centre in the torso frame, source geometry; the arms hang
# from it in the composite torso.
torso_shoulder_centre: [0.003155, 0.3715, 0.17]

bodies:
  pelvis:
    scale: [1.029412, 1.029412, 1.029412]   # 1.75 / 1.70
    mass: 8.3775
    mass_center: [-0.05793, -0.02390, 0.00000]
    inertia: [0.0545526, 0.0619139, 0.0679614, 0, 0, 0]
    source: "deleva1996 lower trunk (OMPH-MIDH, 11.17 %), CM 61.15 % from OMPH on the vertical through the mid-hip point; radii 61.5/55.1/58.7 % of 0.1465 m"
  torso:
    scale: [1.029412, 1.029412, 1.029412]
    mass: 36.8325
    mass_center: [0.00065, 0.24788, 0.00000]
    inertia: [1.73185, 0.539111, 1.66493, 0.00397815, 0, 0]
    source: "deleva1996 upper + middle trunk, head and neck, both arms hanging from torso_shoulder_centre; composite about its CM (parallel axes); lumbar joint (torso origin) taken at the omphalion level"
  femur_r:
    scale: [1.029412, 1.049343, 1.029412]   # y: de Leva thigh 0.4222 m x 1.75/1.741 over Rajagopal hip-knee 0.4044 m
    mass: 10.5338
    mass_center: [0.00000, -0.17378, -0.00053]
    inertia: [0.205349, 0.0421185, 0.205349, 0, 0, 0]
    source: "deleva1996 thigh (HJC-KJC, 14.16 % minus the patella), CM 40.95 % from HJC; radii 32.9/32.9/14.9 % of 0.4244 m"
    wrap_objects:
      Gastroc_at_condyles_r:   # rajagopal2016 (as converted in myoleg): gastrocnemii over the posterior femoral condyles
        type: WrapCylinder
        translation: [0.005, -0.41, 0.0]
        rotation: [0.0, 0.0, 0.0]    # axis along z (medio-lateral)
        radius: 0.025
        length: 0.1
        quadrant: all   # unconstrained (shorter side), as the MuJoCo cylinder without a side site
  patella_r:
    scale: [1.029412, 1.029412, 1.029412]
    mass: 0.0862
    mass_center: [0.0, 0.0, 0.0]
    inertia: [1.3792e-05, 1.3792e-05, 1.3792e-05, 0, 0, 0]
    source: "assumed: mass 0.0862 kg (taken out of the deleva1996 thigh), inertia of a solid sphere of radius 20 mm"
  tibia_r:
    scale: [1.029412, 1.090305, 1.029412]   # y: de Leva shank 0.4340 m x 1.75/1.741 over Rajagopal knee-ankle 0.4001 m
    mass: 3.2475
    mass_center: [-0.00459, -0.19447, 0.00000]
    inertia: [0.0383183, 0.00655664, 0.0401872, 0, 0, 0]
    source: "deleva1996 shank (KJC-LMAL, 4.33 %), CM 44.59 % from KJC towards the ankle centre; radii 25.5/24.9/10.3 % of 0.4362 m"
  talus_r:
    scale: [1.029412, 1.029412, 1.029412]
    mass: 0.0656
    mass_center: [0.0, 0.0, 0.0]
    inertia: [1.6397e-05, 1.6397e-05, 1.6397e-05, 0, 0, 0]
    source: "deleva1996 foot (1.37 %) split talus : calcaneus : toes = 0.1 : 1.25 : 0.2166 as in delp1990; solid sphere of radius 25 mm (assumed)"
  calcn_r:
    scale: [1.029412, 1.029412, 1.029412]
    mass: 0.8198
    mass_center: [0.07880, 0.02500, -0.01651]
    inertia: [0.000848461, 0.00331223, 0.00364464, 0, 0, 0]
    source: "deleva1996 foot (HEEL-TTIP 0.2594 m) share 1.25/1.5666; CM 44.15 % from the heel marker towards the toe marker; that share of the foot inertia (radii 25.7/24.5/12.4 %, long axis x)"
  toes_r:
    scale: [1.029412, 1.029412, 1.029412]
    mass: 0.1421
    mass_center: [0.0346, 0.006, -0.0175]   # delp1990 (gait2392) toes centre of mass
    inertia: [0.000147021, 0.000573943, 0.000631543, 0, 0, 0]
    source: "deleva1996 foot share 0.2166/1.5666 of mass and inertia"

# Joints: OpenSim CustomJoint semantics. `axes` are rotation1, rotation2, rotation3 (body-fixed
# sequence, each about its axis in the frame rotated by the previous ones) then translation1-3
# (along the axes of the parent frame). An axis with a `coordinate` is driven by it with `slope`
# (default 1); an axis without one is fixed (value 0). Frames: location (source geometry, m) and
# orientation (body-fixed X-Y-Z, deg) in the parent/child body; a missing frame is the body itself.
joints:
  ground_pelvis:
    parent: ground
    child: pelvis
    axes:
      - {coordinate: pelvis_tilt, axis: [0, 0, 1]}
      - {coordinate: pelvis_list, axis: [1, 0, 0]}
      - {coordinate: pelvis_rot, axis: [0, 1, 0]}
      - {coordinate: pelvis_tx, axis: [1, 0, 0]}
      - {coordinate: pelvis_ty, axis: [0, 1, 0]}
      - {coordinate: pelvis_tz, axis: [0, 0, 1]}
    coordinates:
      pelvis_tilt: {range: [-90, 90]}
      pelvis_list: {range: [-90, 90]}
      pelvis_rot: {range: [-90, 90]}
      pelvis_tx: {range: [-5, 5]}
      pelvis_ty: {range: [-1, 2], default: ground_contact}   # set on load: lowest calcaneus origin on the ground
      pelvis_tz: {range: [-5, 5]}
  lumbar:
    parent: pelvis
    child: torso
    parent_frame: {location: [-0.1007, 0.0815, 0.0]}   # delp1990 / rajagopal2016 back joint
    axes:
      - {coordinate: lumbar_ext, axis: [0, 0, 1]}
      - {coordinate: lumbar_latbend, axis: [1, 0, 0]}
      - {coordinate: lumbar_rot, axis: [0, 1, 0]}
      - {axis: [1, 0, 0]}
      - {axis: [0, 1, 0]}
      - {axis: [0, 0, 1]}
    coordinates:
      lumbar_ext: {range: [-90, 90]}
      lumbar_latbend: {range: [-90, 90]}
      lumbar_rot: {range: [-90, 90]}
  hip_r:
    parent: pelvis
    child: femur_r
    parent_frame: {location: [-0.056276, -0.07849, 0.07726]}   # rajagopal2016 hip centre
    axes:
      - {coordinate: hip_flex_r, axis: [0, 0, 1]}
      - {coordinate: hip_add_r, axis: [1, 0, 0]}
      - {coordinate: hip_rot_r, axis: [0, 1, 0]}
      - {axis: [1, 0, 0]}
      - {axis: [0, 1, 0]}
      - {axis: [0, 0, 1]}
    coordinates:
      hip_flex_r: {range: [-30, 120]}
      hip_add_r: {range: [-50, 30]}
      hip_rot_r: {range: [-40, 40]}
  knee_r:   # 6-DOF tibiofemoral joint (OpenSim-JAM coordinate names); frame = Rajagopal's knee frame
    parent: femur_r
    child: tibia_r
    # rajagopal2016 knee centre at full extension; orientation: the knee axes of rajagopal2016
    # (flexion axis tilted 4.05 deg about x, 7.14 deg about z from the femur frame; myoleg axes)
    parent_frame: {location: [-4.6e-07, -0.404425, -0.00126526], orientation: [-4.054947, 0.0, 7.139934]}
    child_frame: {location: [0.0, 0.0, 0.0], orientation: [-4.054947, 0.0, 7.139934]}
    axes:
      - {coordinate: knee_flex_r, axis: [0, 0, 1], slope: -1}   # positive = flexion
      - {coordinate: knee_add_r, axis: [1, 0, 0]}                # positive = adduction (varus)
      - {coordinate: knee_rot_r, axis: [0, 1, 0]}                # positive = internal rotation
      - {coordinate: knee_tx_r, axis: [1, 0, 0]}                 # anterior
      - {coordinate: knee_ty_r, axis: [0, 1, 0]}                 # superior
      - {coordinate: knee_tz_r, axis: [0, 0, 1]}                 # lateral
    coordinates:
      knee_flex_r: {range: [-10, 120]}
      knee_add_r: {range: [-20, 20]}
      knee_rot_r: {range: [-40, 40]}
      knee_tx_r: {range: [-0.05, 0.05]}
      knee_ty_r: {range: [-0.05, 0.05]}
      knee_tz_r: {range: [-0.05, 0.05]}
  pf_r:   # 6-DOF patellofemoral joint (OpenSim-JAM coordinate names)
    parent: femur_r
    child: patella_r
    parent_frame: {location: [-0.00809, -0.40796, 0.0]}   # rajagopal2016 patellofemoral reference point
    axes:
      - {coordinate: pf_flex_r, axis: [0, 0, 1], slope: -1}     # positive = patellar flexion
      - {coordinate: pf_rot_r, axis: [1, 0, 0]}
      - {coordinate: pf_tilt_r, axis: [0, 1, 0]}
      - {coordinate: pf_tx_r, axis: [1, 0, 0]}
      - {coordinate: pf_ty_r, axis: [0, 1, 0]}
      - {coordinate: pf_tz_r, axis: [0, 0, 1]}
    coordinates:
      pf_flex_r: {range: [-30, 150]}
      pf_rot_r: {range: [-30, 30]}
      pf_tilt_r: {range: [-30, 30]}
      pf_tx_r: {range: [-0.1, 0.1]}
      pf_ty_r: {range: [-0.1, 0.1]}
      pf_tz_r: {range: [-0.1, 0.1]}
  ankle_r:
    parent: tibia_r
    child: talus_r
    parent_frame: {location: [-0.01, -0.4, 0.0]}   # rajagopal2016 ankle centre
    axes:
      - {coordinate: ankle_flex_r, axis: [-0.105014, -0.174022, 0.979126]}   # inman1976 / delp1990 talocrural axis; positive = dorsiflexion
      - {axis: [1, 0, 0]}
      - {axis: [0, 1, 0]}
      - {axis: [1, 0, 0]}
      - {axis: [0, 1, 0]}
      - {axis: [0, 0, 1]}
    coordinates:
      ankle_flex_r: {range: [-40, 30]}
  subtalar_r:
    parent: talus_r
    child: calcn_r
    parent_frame: {location: [-0.04877, -0.04195, 0.00792]}   # rajagopal2016 / delp1990
    axes:
      - {coordinate: subt_angle_r, axis: [0.78718, 0.604747, -0.120949]}   # inman1976 / delp1990 subtalar axis; positive = inversion
      - {axis: [0, 1, 0]}
      - {axis: [0, 0, 1]}
      - {axis: [1, 0, 0]}
      - {axis: [0, 1, 0]}
      - {axis: [0, 0, 1]}
    coordinates:
      subt_angle_r: {range: [-20, 20]}
  mtp_r:
    parent: calcn_r
    child: toes_r
    parent_frame: {location: [0.1788, -0.002, 0.00108]}   # rajagopal2016 / delp1990
    axes:
      - {coordinate: mtp_angle_r, axis: [0.580954, 0.0, -0.813936]}   # delp1990 metatarsophalangeal axis
      - {axis: [0, 1, 0]}
      - {axis: [0, 0, 1]}
      - {axis: [1, 0, 0]}
      - {axis: [0, 1, 0]}
      - {axis: [0, 0, 1]}
    coordinates:
      mtp_angle_r: {range: [-30, 30]}

# Coupled secondary knee kinematics (dependent = polynomial of the independent, constant term first,
# argument in radians): the Walker et al. 1988 knee and the patellar path of rajagopal2016, as the
# polynomial fits of the myoleg conversion of Rajagopal2016 (equality constraints
# knee_angle_translation1/2, knee_angle_rotation2/3, knee_angle_beta_translation1/2 and
# knee_angle_beta_rotation1 of myolegs_assets.xml). Translations are scaled on load by the scale
# factor [body, axis] given in length_scale. pf_flex is the negative of myoleg's
# knee_angle_beta_rotation1 (rotation about +z) because pf_flex drives its axis with slope -1.
couplers:
  knee_add_r: {independent: knee_flex_r, polynomial: [-1.47325e-08, 0.0791, -0.0328478, -0.0252183, 0.0108321]}
  knee_rot_r: {independent: knee_flex_r, polynomial: [1.08939e-08, 0.369499, -0.169478, 0.0251643, 3.50498e-07]}
  knee_tx_r: {independent: knee_flex_r, polynomial: [7.69254e-11, 0.00587971, -0.00125622, -2.61846e-06, 6.24355e-07], length_scale: [femur_r, x]}
  knee_ty_r: {independent: knee_flex_r, polynomial: [9.53733e-08, 0.00312879, -0.00230804, 0.000561561, 5.68366e-07], length_scale: [femur_r, y]}
  pf_flex_r: {independent: knee_flex_r, polynomial: [-0.010506, -0.0247615, 1.31647, -0.716337, 0.138302]}
  pf_tx_r: {independent: knee_flex_r, polynomial: [0.0524192, -0.0150188, -0.0340522, 0.0133393, -0.000879151], length_scale: [femur_r, x]}
  pf_ty_r: {independent: knee_flex_r, polynomial: [-0.0108281, -0.0487847, 0.00927644, 0.0131673, -0.00349673], length_scale: [femur_r, y]}
locked_when_coupled: [knee_tz_r, pf_rot_r, pf_tilt_r, pf_tz_r]

# Muscles: Millard2012EquilibriumMuscle. max_isometric_force (N), optimal_fiber_length (m),
# tendon_slack_length (m), pennation_angle (deg) and path points [body, x, y, z] (source geometry)
# of rajagopal2016 (its architecture: arnold2010 / ward2009). Straight lines between the points;
# wraps only where listed. The quadriceps end on the patella (Rajagopal's last point, on the tibial
# tuberosity, is the patellar tendon here), so their tendon slack length is Rajagopal's minus that
# patella-to-tibia segment at full extension. Values as in Rajagopal2016.osim (forces rounded to
# 0.1 N, pennation to 0.01 deg), except the passive fibre force-length curves where a muscle has a
# fiber_force_length_curve: with Rajagopal's curve (strain 0 at zero force, 0.7 at one normalised
# force) the relaxed muscles gave 5-15 times the passive hip and knee moments of riener_edrich1999
# (knee -100 N m at hip 0, knee 90 deg, measured -6 N m; RMS 59 N m over hip 0-90, knee 0-110,
# ankle -20..15 deg), and the static optimisation fought them with antagonists (2.3 kN of passive
# vasti in a seated knee extension). Per muscle group the curve is shifted (its shape kept,
# strain_at_one_norm_force = strain_at_zero_force + 0.7), the shift fitted to those moments by
# benchmarks/passive_moments.py --fit (RMS 4.9 N m after); groups the fit leaves at 0 keep
# Rajagopal's curve. Active properties are unchanged.
muscles:
  vasmed_r:   # vastus medialis
    max_isometric_force: 2747.8
    optimal_fiber_length: 0.0968
    tendon_slack_length: 0.145324   # Rajagopal 0.199904 minus its patella-to-tibia segment 0.054580 (now the patellar tendon)
    pennation_angle: 24.19
    source: "rajagopal2016; insertion on the patella (this model)"
    fiber_force_length_curve: {strain_at_zero_force: 0.26, strain_at_one_norm_force: 0.96}   # riener_edrich1999 fit
    path: [[femur_r, 0.014, -0.2099, 0.0188], [femur_r, 0.0356, -0.2769, 0.0009], [patella_r, 0.0063, 0.0445, -0.017], [patella_r, 0.005, 0.00247, -0.0085]]
  vaslat_r:   # vastus lateralis
    max_isometric_force: 5148.8
    optimal_fiber_length: 0.0994
    tendon_slack_length: 0.166292   # Rajagopal 0.220601 minus its patella-to-tibia segment 0.054309 (now the patellar tendon)
    pennation_angle: 14.49
    source: "rajagopal2016; insertion on the patella (this model)"
    fiber_force_length_curve: {strain_at_zero_force: 0.26, strain_at_one_norm_force: 0.96}   # riener_edrich1999 fit
    path: [[femur_r, 0.0048, -0.1854, 0.0349], [femur_r, 0.0269, -0.2591, 0.0409], [patella_r, 0.0103, 0.0423, 0.0141], [patella_r, 0.005, 0.00247, 0.00733]]
  vasint_r:   # vastus intermedius
    max_isometric_force: 1697.4
    optimal_fiber_length: 0.0993
    tendon_slack_length: 0.148192   # Rajagopal 0.202211 minus its patella-to-tibia segment 0.054018 (now the patellar tendon)
    pennation_angle: 3.62
    source: "rajagopal2016; insertion on the patella (this model)"
    fiber_force_length_curve: {strain_at_zero_force: 0.26, strain_at_one_norm_force: 0.96}   # riener_edrich1999 fit
    path: [[femur_r, 0.029, -0.1924, 0.031], [femur_r, 0.0335, -0.2084, 0.0285], [patella_r, 0.0058, 0.048, -0.0006], [patella_r, 0.005, 0.00247, -0.00039]]
  recfem_r:   # rectus femoris
    max_isometric_force: 2191.7
    optimal_fiber_length: 0.0759
    tendon_slack_length: 0.394533   # Rajagopal 0.448494 minus its patella-to-tibia segment 0.053960 (now the patellar tendon)
    pennation_angle: 12.43
    source: "rajagopal2016; insertion on the patella (this model)"
    fiber_force_length_curve: {strain_at_zero_force: 0.44, strain_at_one_norm_force: 1.14}   # riener_edrich1999 fit
    path: [[pelvis, -0.024, -0.0388, 0.0933], [patella_r, 0.01, 0.049, 0.0007], [patella_r, 0.0121, 0.0437, -0.001], [patella_r, 0.005, 0.00247, 3.0e-05]]
  bflh_r:   # biceps femoris long head
    max_isometric_force: 1313.2
    optimal_fiber_length: 0.0976
    tendon_slack_length: 0.325227
    pennation_angle: 10.08
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.50, strain_at_one_norm_force: 1.20}   # riener_edrich1999 fit
    path: [[pelvis, -0.104, -0.1191, 0.0586], [tibia_r, -0.0337, -0.035, 0.0253], [tibia_r, -0.0287, -0.0455, 0.0303]]
  bfsh_r:   # biceps femoris short head
    max_isometric_force: 557.1
    optimal_fiber_length: 0.1103
    tendon_slack_length: 0.105817
    pennation_angle: 15.14
    source: rajagopal2016
    path: [[femur_r, 0.005, -0.2111, 0.0234], [tibia_r, -0.0301, -0.0419, 0.0318]]
  semimem_r:   # semimembranosus
    max_isometric_force: 2201.0
    optimal_fiber_length: 0.069
    tendon_slack_length: 0.347586
    pennation_angle: 14.59
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.50, strain_at_one_norm_force: 1.20}   # riener_edrich1999 fit
    path: [[pelvis, -0.0987, -0.114, 0.0614], [tibia_r, -0.029, -0.0417, -0.0196]]
  semiten_r:   # semitendinosus
    max_isometric_force: 591.3
    optimal_fiber_length: 0.193
    tendon_slack_length: 0.247199
    pennation_angle: 13.83
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.50, strain_at_one_norm_force: 1.20}   # riener_edrich1999 fit
    path: [[pelvis, -0.1038, -0.1253, 0.0515], [tibia_r, -0.0312, -0.0508, -0.0229], [tibia_r, 0.0019, -0.0773, -0.0117]]
  gasmed_r:   # gastrocnemius medial head
    max_isometric_force: 3115.5
    optimal_fiber_length: 0.051
    tendon_slack_length: 0.398716
    pennation_angle: 9.49
    source: rajagopal2016
    path: [[femur_r, 0.008, -0.3788, -0.0208], [calcn_r, 0.0044, 0.031, -0.0053]]
    wraps: [Gastroc_at_condyles_r]
  gaslat_r:   # gastrocnemius lateral head
    max_isometric_force: 1575.1
    optimal_fiber_length: 0.0588
    tendon_slack_length: 0.376070
    pennation_angle: 12.05
    source: rajagopal2016
    path: [[femur_r, -0.003, -0.3814, 0.0277], [calcn_r, 0.0044, 0.031, -0.0053]]
    wraps: [Gastroc_at_condyles_r]
  soleus_r:   # soleus
    max_isometric_force: 6194.8
    optimal_fiber_length: 0.044
    tendon_slack_length: 0.276756
    pennation_angle: 21.85
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.14, strain_at_one_norm_force: 0.84}   # riener_edrich1999 fit
    path: [[tibia_r, -0.0076, -0.0916, 0.0098], [calcn_r, 0.0044, 0.031, -0.0053]]
  tibant_r:   # tibialis anterior
    max_isometric_force: 1227.5
    optimal_fiber_length: 0.0683
    tendon_slack_length: 0.240461
    pennation_angle: 11.18
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.08, strain_at_one_norm_force: 0.78}   # riener_edrich1999 fit
    path: [[tibia_r, 0.0154, -0.1312, 0.0162], [tibia_r, 0.0251, -0.1906, 0.0128], [tibia_r, 0.0233, -0.3659, -0.0132], [calcn_r, 0.1166, 0.0178, -0.0305]]
  tibpost_r:   # tibialis posterior
    max_isometric_force: 1730.2
    optimal_fiber_length: 0.0378
    tendon_slack_length: 0.280780
    pennation_angle: 12.98
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.14, strain_at_one_norm_force: 0.84}   # riener_edrich1999 fit
    path: [[tibia_r, -0.0041, -0.1304, 0.0103], [tibia_r, -0.0164, -0.3655, -0.0175], [calcn_r, 0.0417, 0.0334, -0.0286], [calcn_r, 0.0772, 0.0159, -0.0281]]
  perbrev_r:   # peroneus brevis
    max_isometric_force: 521.2
    optimal_fiber_length: 0.0454
    tendon_slack_length: 0.147528
    pennation_angle: 11.76
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.14, strain_at_one_norm_force: 0.84}   # riener_edrich1999 fit
    path: [[tibia_r, -0.0243, -0.2532, 0.0251], [tibia_r, -0.0339, -0.3893, 0.0249], [tibia_r, -0.0285, -0.4004, 0.0255], [calcn_r, 0.0471, 0.027, 0.0233], [calcn_r, 0.0677, 0.0219, 0.0343]]
  perlong_r:   # peroneus longus
    max_isometric_force: 1115.4
    optimal_fiber_length: 0.0508
    tendon_slack_length: 0.332221
    pennation_angle: 14.21
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.14, strain_at_one_norm_force: 0.84}   # riener_edrich1999 fit
    path: [[tibia_r, -0.02, -0.1373, 0.0282], [tibia_r, -0.0317, -0.39, 0.0237], [tibia_r, -0.0272, -0.4014, 0.024], [calcn_r, 0.0438, 0.023, 0.0221], [calcn_r, 0.0681, 0.0106, 0.0284], [calcn_r, 0.0852, 0.0069, 0.0118], [calcn_r, 0.1203, 0.0085, -0.0184]]
  edl_r:   # extensor digitorum longus
    max_isometric_force: 603.5
    optimal_fiber_length: 0.0693
    tendon_slack_length: 0.368875
    pennation_angle: 12.51
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.08, strain_at_one_norm_force: 0.78}   # riener_edrich1999 fit
    path: [[tibia_r, -0.016, -0.1157, 0.0205], [tibia_r, 0.0164, -0.376, 0.0112], [calcn_r, 0.0919, 0.036, 0.0008], [calcn_r, 0.1616, 0.0055, 0.013], [toes_r, 0.0003, 0.0047, 0.0153], [toes_r, 0.0443, -0.0004, 0.025]]
  fhl_r:   # flexor hallucis longus
    max_isometric_force: 907.8
    optimal_fiber_length: 0.0527
    tendon_slack_length: 0.354340
    pennation_angle: 14.78
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.14, strain_at_one_norm_force: 0.84}   # riener_edrich1999 fit
    path: [[tibia_r, -0.031, -0.2163, 0.02], [tibia_r, -0.0242, -0.3671, -0.0076], [calcn_r, 0.0374, 0.0276, -0.0241], [calcn_r, 0.1038, 0.0068, -0.0256], [calcn_r, 0.1726, -0.0053, -0.0269], [toes_r, 0.0155, -0.0064, -0.0265], [toes_r, 0.0562, -0.0102, -0.0181]]
  glmax1_r:   # gluteus maximus (superior)
    max_isometric_force: 983.8
    optimal_fiber_length: 0.147
    tendon_slack_length: 0.048841
    pennation_angle: 20.28
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.46, strain_at_one_norm_force: 1.16}   # riener_edrich1999 fit
    path: [[pelvis, -0.1231, 0.0345, 0.0563], [pelvis, -0.1257, -0.0242, 0.0779], [femur_r, -0.0444, -0.0326, 0.0302], [femur_r, -0.0277, -0.0566, 0.047]]
  glmax2_r:   # gluteus maximus (middle)
    max_isometric_force: 1406.0
    optimal_fiber_length: 0.157
    tendon_slack_length: 0.067887
    pennation_angle: 21.05
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.46, strain_at_one_norm_force: 1.16}   # riener_edrich1999 fit
    path: [[pelvis, -0.1317, 0.0087, 0.0462], [pelvis, -0.1344, -0.0609, 0.0813], [femur_r, -0.045, -0.0584, 0.0252], [femur_r, -0.0156, -0.1016, 0.0419]]
  glmax3_r:   # gluteus maximus (inferior)
    max_isometric_force: 947.8
    optimal_fiber_length: 0.167
    tendon_slack_length: 0.069717
    pennation_angle: 21.91
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.46, strain_at_one_norm_force: 1.16}   # riener_edrich1999 fit
    path: [[pelvis, -0.13, -0.0525, 0.009], [pelvis, -0.1273, -0.1263, 0.0435], [femur_r, -0.0281, -0.1125, 0.0094], [femur_r, -0.006, -0.1419, 0.0411]]
  glmed1_r:   # gluteus medius (anterior)
    max_isometric_force: 1093.5
    optimal_fiber_length: 0.073
    tendon_slack_length: 0.055817
    pennation_angle: 18.14
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.46, strain_at_one_norm_force: 1.16}   # riener_edrich1999 fit
    path: [[pelvis, -0.0445, 0.0245, 0.1172], [femur_r, -0.0218, -0.0117, 0.0555]]
  glmed2_r:   # gluteus medius (middle)
    max_isometric_force: 765.1
    optimal_fiber_length: 0.073
    tendon_slack_length: 0.065249
    pennation_angle: 18.14
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.46, strain_at_one_norm_force: 1.16}   # riener_edrich1999 fit
    path: [[pelvis, -0.085, 0.0316, 0.0675], [femur_r, -0.0258, -0.0058, 0.0527]]
  glmed3_r:   # gluteus medius (posterior)
    max_isometric_force: 871.2
    optimal_fiber_length: 0.073
    tendon_slack_length: 0.045233
    pennation_angle: 18.14
    source: rajagopal2016
    fiber_force_length_curve: {strain_at_zero_force: 0.46, strain_at_one_norm_force: 1.16}   # riener_edrich1999 fit
    path: [[pelvis, -0.1152, -0.0073, 0.0526], [femur_r, -0.0309, -0.0047, 0.0518]]
  iliacus_r:   # iliacus
    max_isometric_force: 1021.1
    optimal_fiber_length: 0.1066
    tendon_slack_length: 0.096121
    pennation_angle: 16.04
    source: rajagopal2016
    path: [[pelvis, -0.0605, 0.0309, 0.0843], [pelvis, -0.0135, -0.0557, 0.0756], [femur_r, -0.0023, -0.0565, 0.0139], [femur_r, -0.0122, -0.0637, 0.0196]]
  psoas_r:   # psoas
    max_isometric_force: 1426.8
    optimal_fiber_length: 0.1169
    tendon_slack_length: 0.099543
    pennation_angle: 12.35
    source: rajagopal2016
    path: [[pelvis, -0.0606, 0.062, 0.039], [pelvis, -0.0205, -0.0654, 0.0656], [femur_r, -0.0132, -0.0467, 0.0046], [femur_r, -0.0235, -0.0524, 0.0088]]
  addmagProx_r:   # adductor magnus (proximal)
    max_isometric_force: 597.3
    optimal_fiber_length: 0.1056
    tendon_slack_length: 0.040324
    pennation_angle: 17.85
    source: rajagopal2016
    path: [[pelvis, -0.03098, -0.10755, 0.01365], [femur_r, -0.01527, -0.07886, 0.03202]]
  addmagMid_r:   # adductor magnus (middle)
    max_isometric_force: 597.3
    optimal_fiber_length: 0.1377
    tendon_slack_length: 0.046628
    pennation_angle: 11.88
    source: rajagopal2016
    path: [[pelvis, -0.05266, -0.12075, 0.02854], [femur_r, 0.00242, -0.1624, 0.02922]]
  addmagDist_r:   # adductor magnus (distal)
    max_isometric_force: 597.3
    optimal_fiber_length: 0.1772
    tendon_slack_length: 0.087381
    pennation_angle: 11.16
    source: rajagopal2016
    path: [[pelvis, -0.07404, -0.12767, 0.03982], [femur_r, 0.01125, -0.2625, 0.0193]]
  addmagIsch_r:   # adductor magnus (ischial)
    max_isometric_force: 597.3
    optimal_fiber_length: 0.1562
    tendon_slack_length: 0.216343
    pennation_angle: 9.63
    source: rajagopal2016
    path: [[pelvis, -0.08962, -0.12976, 0.04171], [femur_r, 0.00481, -0.38797, -0.03273]]
  addlong_r:   # adductor longus
    max_isometric_force: 916.8
    optimal_fiber_length: 0.1082
    tendon_slack_length: 0.131799
    pennation_angle: 7.89
    source: rajagopal2016
    path: [[pelvis, -0.00758, -0.0889, 0.01888], [femur_r, 0.01126, -0.23937, 0.01583]]
  addbrev_r:   # adductor brevis
    max_isometric_force: 625.8
    optimal_fiber_length: 0.1031
    tendon_slack_length: 0.035450
    pennation_angle: 6.58
    source: rajagopal2016
    path: [[pelvis, -0.0191, -0.094, 0.0154], [femur_r, -0.002, -0.118, 0.0249]]
  sart_r:   # sartorius
    max_isometric_force: 249.4
    optimal_fiber_length: 0.403
    tendon_slack_length: 0.124000
    pennation_angle: 1.50
    source: rajagopal2016
    path: [[pelvis, -0.0195, -0.0156, 0.1056], [femur_r, -0.003, -0.3568, -0.0421], [tibia_r, -0.0251, -0.0401, -0.0365], [tibia_r, -0.0159, -0.0599, -0.0264], [tibia_r, 0.0136, -0.081, -0.0026]]
  grac_r:   # gracilis
    max_isometric_force: 281.3
    optimal_fiber_length: 0.2278
    tendon_slack_length: 0.172014
    pennation_angle: 9.85
    source: rajagopal2016
    path: [[pelvis, -0.0474, -0.1293, 0.0246], [tibia_r, -0.0184, -0.0476, -0.0296], [tibia_r, 0.00178, -0.06962, -0.01573]]
  tfl_r:   # tensor fasciae latae
    max_isometric_force: 411.2
    optimal_fiber_length: 0.095
    tendon_slack_length: 0.449497
    pennation_angle: 3.00
    source: rajagopal2016
    path: [[pelvis, -0.0311, 0.0214, 0.1241], [femur_r, 0.0294, -0.0995, 0.0597], [femur_r, 0.0107, -0.405, 0.0324], [tibia_r, 0.0108, -0.041, 0.0346]]

# Ligaments: Blankevoort1991Ligament strands (blankevoort1991 law: F = k e^2 / (2 et) for
# 0 < e < et, k (e - et/2) beyond; et = transition_strain = 0.06; damping 0.003 N s).
# linear_stiffness k (N per unit strain) per strand = the bundle total of lenhart2015 / smith2016
# divided among the strands; reference_strain = strain at the default pose (full extension), the
# mean over the bundle's strands in lenhart2015; on load slack_length = l_ref / (1 + reference_strain)
# with l_ref the straight-line strand length at the default pose.
# Attachments: lenhart2015 strands averaged into 2-3 strands per bundle, expressed about the knee
# centre (femur) / tibia origin (tibia) and enlarged 5 % (assumed ratio of the source model's male
# knee to the lenhart2015 female knee, tibial plateau width 72 mm); the patellar tendon strands are
# rajagopal2016's quadriceps patella-to-tibial-tuberosity segments.
ligaments:
  ACLam1_r: {bundle: ACLam, linear_stiffness: 2460, reference_strain: -0.1117, source: "lenhart2015; smith2016", path: [[femur_r, -0.00054, -0.40187, 0.00327], [tibia_r, 0.01507, -0.02177, -0.00284]]}
  ACLam2_r: {bundle: ACLam, linear_stiffness: 2460, reference_strain: -0.1117, source: "lenhart2015; smith2016", path: [[femur_r, 0.00051, -0.40235, 0.00268], [tibia_r, 0.01797, -0.0226, -0.00295]]}
  ACLpl1_r: {bundle: ACLpl, linear_stiffness: 2460, reference_strain: -0.0300, source: "lenhart2015; smith2016", path: [[femur_r, -0.00323, -0.40627, 0.00594], [tibia_r, 0.01134, -0.02209, 0.00184]]}
  ACLpl2_r: {bundle: ACLpl, linear_stiffness: 2460, reference_strain: -0.0300, source: "lenhart2015; smith2016", path: [[femur_r, -0.00157, -0.40744, 0.00531], [tibia_r, 0.01434, -0.02283, 0.00371]]}
  PCLal1_r: {bundle: PCLal, linear_stiffness: 2250, reference_strain: -0.0200, source: "lenhart2015; smith2016", path: [[femur_r, 0.00381, -0.40814, -0.01051], [tibia_r, -0.0137, -0.03219, 0.00055]]}
  PCLal2_r: {bundle: PCLal, linear_stiffness: 2250, reference_strain: -0.0200, source: "lenhart2015; smith2016", path: [[femur_r, 0.00618, -0.40737, -0.0074], [tibia_r, -0.01163, -0.02824, 0.00312]]}
  PCLpm1_r: {bundle: PCLpm, linear_stiffness: 750, reference_strain: -0.0940, source: "lenhart2015; smith2016", path: [[femur_r, 0.00476, -0.4128, -0.01122], [tibia_r, -0.01683, -0.03439, -0.00449]]}
  PCLpm2_r: {bundle: PCLpm, linear_stiffness: 750, reference_strain: -0.0940, source: "lenhart2015; smith2016", path: [[femur_r, 0.00334, -0.41055, -0.01164], [tibia_r, -0.01425, -0.03223, -0.00527]]}
  MCLs1_r: {bundle: MCLs, linear_stiffness: 1000, reference_strain: 0.0388, source: "lenhart2015; smith2016", path: [[femur_r, -0.00082, -0.39149, -0.0424], [tibia_r, 0.00404, -0.06841, -0.02041]]}
  MCLs2_r: {bundle: MCLs, linear_stiffness: 1000, reference_strain: 0.0388, source: "lenhart2015; smith2016", path: [[femur_r, 0.0018, -0.39132, -0.04373], [tibia_r, 0.01002, -0.06642, -0.01886]]}
  MCLs3_r: {bundle: MCLs, linear_stiffness: 1000, reference_strain: 0.0388, source: "lenhart2015; smith2016", path: [[femur_r, 0.00578, -0.39203, -0.04392], [tibia_r, 0.01762, -0.0696, -0.01386]]}
  MCLd1_r: {bundle: MCLd, linear_stiffness: 1250, reference_strain: 0.0160, source: "lenhart2015; smith2016", path: [[femur_r, -0.00065, -0.40244, -0.04123], [tibia_r, 0.00081, -0.03418, -0.03298]]}
  MCLd2_r: {bundle: MCLd, linear_stiffness: 1250, reference_strain: 0.0160, source: "lenhart2015; smith2016", path: [[femur_r, 0.00355, -0.40285, -0.04173], [tibia_r, 0.00544, -0.03354, -0.03299]]}
  LCL1_r: {bundle: LCL, linear_stiffness: 1200, reference_strain: 0.0600, source: "lenhart2015; smith2016", path: [[femur_r, -0.00229, -0.40016, 0.03607], [tibia_r, -0.01473, -0.052, 0.04658]]}
  LCL2_r: {bundle: LCL, linear_stiffness: 1200, reference_strain: 0.0600, source: "lenhart2015; smith2016", path: [[femur_r, -0.00021, -0.39889, 0.03707], [tibia_r, -0.01238, -0.05449, 0.04816]]}
  PT1_r: {bundle: PT, linear_stiffness: 6000, reference_strain: 0.0115, source: "geometry rajagopal2016 (vasmed P4-P5); stiffness and reference strain lenhart2015", path: [[patella_r, 0.005, 0.00247, -0.0085], [tibia_r, 0.0319, -0.06357, -0.00678]]}
  PT2_r: {bundle: PT, linear_stiffness: 6000, reference_strain: 0.0115, source: "geometry rajagopal2016 (vasint P4-P5); stiffness and reference strain lenhart2015", path: [[patella_r, 0.005, 0.00247, -0.00039], [tibia_r, 0.03257, -0.0632, 0.00043]]}
  PT3_r: {bundle: PT, linear_stiffness: 6000, reference_strain: 0.0115, source: "geometry rajagopal2016 (vaslat P4-P5); stiffness and reference strain lenhart2015", path: [[patella_r, 0.005, 0.00247, 0.00733], [tibia_r, 0.03254, -0.06338, 0.00511]]}

# Markers [body, x, y, z] (source geometry), names as in the Grand Challenge (DM) marker set where
# one exists. rajagopal2016 model markers unless marked "assumed" (plausible anatomical positions).
markers:
  Sacral: [pelvis, -0.165, 0.03, 0.0]          # assumed: between the PSIS, 1 cm behind them
  Neck: [torso, -0.065, 0.42, 0.0]             # assumed: C7 spinous process
  Sternum: [torso, 0.06, 0.37, 0.0]            # assumed: jugular notch
  R.Shoulder: [torso, -0.01, 0.41, 0.17]       # assumed: acromion
  R.Asis: [pelvis, 0.0095, 0.0181, 0.1285]     # rajagopal2016 ASI
  R.Psis: [pelvis, -0.155, 0.035, 0.045]       # rajagopal2016 PSI
  R.Thigh.Superior: [femur_r, 0.018, -0.15, 0.064]   # rajagopal2016 TH1
  R.Thigh.Anterior: [femur_r, 0.08, -0.23, 0.0047]   # rajagopal2016 TH2
  R.Thigh.Inferior: [femur_r, 0.01, -0.3, 0.06]      # rajagopal2016 TH3
  R.Knee.Lateral: [femur_r, 0.0, -0.404, 0.05]       # rajagopal2016 LFC (lateral epicondyle)
  R.Knee.Medial: [femur_r, 0.0, -0.404, -0.05]       # rajagopal2016 MFC (medial epicondyle)
  R.Patella: [patella_r, 0.03, 0.025, 0.0]           # assumed: anterior surface of the patella
  R.Shank.Superior: [tibia_r, -0.0017, -0.1565, 0.0492]   # rajagopal2016 TB1
  R.Shank.Anterior: [tibia_r, 0.037, -0.2301, -0.0039]    # rajagopal2016 TB2
  R.Shank.Inferior: [tibia_r, 0.0114, -0.2952, 0.0554]    # rajagopal2016 TB3
  R.Ankle.Lateral: [tibia_r, -0.005, -0.3888, 0.053]      # rajagopal2016 LMAL
  R.Ankle.Medial: [tibia_r, 0.006, -0.3888, -0.038]       # rajagopal2016 MMAL
  R.Heel: [calcn_r, -0.025, 0.02, -0.005]                 # rajagopal2016 CAL
  R.Toe: [calcn_r, 0.205, 0.0297, -0.03]                  # rajagopal2016 TOE
  R.Midfoot.Lateral: [calcn_r, 0.145, 0.0249, 0.059]      # rajagopal2016 MT5 (fifth metatarsal head)
