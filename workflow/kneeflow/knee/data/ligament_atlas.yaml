# Ligament atlas of kneeflow.knee.assemble: attachment sites in landmark-normalised coordinates.
#
# Derived (kneeflow.knee.assemble.derive_atlas_from_jam) from the OpenSim-JAM lenhart2015 knee
# (Lenhart et al. 2015; Apache-2.0, opensim-jam-org/jam-resources), every strand of the bundles
# below, at that model's default pose (full extension).
#   origin / insertion: [body, x, y, z] with body femur, tibia or patella and (x, y, z) the site in
#   the body's landmark frame (OpenSim axes: X anterior, Y superior, Z right; right knee) divided by
#   a width: femur -- femoral frame (origin knee centre, Z flexion axis), / epicondylar width;
#   patella -- femoral axes at the patella's centroid, / epicondylar width; tibia -- tibial frame
#   (origin plateau centre, Y long axis), / plateau width (ML extent of the tibia within 15 mm of
#   its top). The source epicondylar width is the ML distance between the mean femoral attachments
#   of the superficial MCL and of the LCL, which LaPrade et al. 2007 (MCL) and LaPrade et al. 2003
#   (LCL) place within about 5 mm of the medial and lateral epicondyles.
#   bundles: stiffness_n = the bundle's total linear stiffness (N per unit strain, split evenly over
#   its strands) and reference_strain = the mean strand strain at the default pose, both from
#   lenhart2015 (the values of Smith et al. 2016 / Lenhart et al. 2015; DM.osim, a TKR, uses lower
#   stiffnesses, listed under dm2016_stiffness_n for comparison).
# The assembly maps each site into the subject's landmark frames, scales by the subject's widths and
# moves it to the nearest point of the subject's bone surface (at most 15 mm).
references:
  lenhart2015: 'Lenhart RL, Kaiser J, Smith CR, Thelen DG (2015) Prediction and validation of load-dependent behavior of the tibiofemoral and patellofemoral joints during movement. Ann Biomed Eng 43:2675-2685
    (OpenSim-JAM lenhart2015 model: attachment sites, stiffness, reference strain)'
  smith2016: Smith CR, Vignos MF, Lenhart RL, Kaiser J, Thelen DG (2016) The influence of component alignment and ligament properties on tibiofemoral contact forces in total knee replacement. J Biomech
    Eng 138:021017 (DM.osim ligament properties)
  laprade2007: LaPrade RF, Engebretsen AH, Ly TV, Johansen S, Wentorf FA, Engebretsen L (2007) The anatomy of the medial part of the knee. J Bone Joint Surg Am 89:2000-2010 (MCL attachments relative to
    the medial epicondyle)
  laprade2003: 'LaPrade RF, Ly TV, Wentorf FA, Engebretsen L (2003) The posterolateral attachments of the knee: a qualitative and quantitative morphologic analysis of the fibular collateral ligament, popliteus
    tendon, popliteofibular ligament, and lateral gastrocnemius tendon. Am J Sports Med 31:854-860 (LCL attachment relative to the lateral epicondyle)'
  amis2003: Amis AA, Gupte CM, Bull AMJ, Edwards A (2006) Anatomy of the posterior cruciate ligament and the meniscofemoral ligaments. Knee Surg Sports Traumatol Arthrosc 14:257-263 (PCL anterolateral /
    posteromedial bundles)
  blankevoort1991: Blankevoort L, Huiskes R (1991) Ligament-bone interaction in a three-dimensional model of the knee. J Biomech Eng 113:263-269 (force-strain law, transition strain 0.06)
source: lenhart2015.osim (OpenSim-JAM), default pose
source_widths_m:
  epicondylar: 0.07611
  plateau: 0.07199
bundles:
  MCLd:
    stiffness_n: 2500.0
    reference_strain: 0.016
    dm2016_stiffness_n: 2800.0
  MCLs:
    stiffness_n: 3000.0
    reference_strain: 0.0467
    dm2016_stiffness_n: 2200.0
  ACLpl:
    stiffness_n: 4920.0
    reference_strain: -0.03
  ACLam:
    stiffness_n: 4920.0
    reference_strain: -0.1117
  PCLal:
    stiffness_n: 4500.0
    reference_strain: -0.02
    dm2016_stiffness_n: 5700.0
  PCLpm:
    stiffness_n: 1500.0
    reference_strain: -0.094
    dm2016_stiffness_n: 2400.0
  LCL:
    stiffness_n: 2400.0
    reference_strain: 0.06
    dm2016_stiffness_n: 1800.0
  PT:
    stiffness_n: 18000.0
    reference_strain: 0.0117
    dm2016_stiffness_n: 14700.0
  lPFL:
    stiffness_n: 1200.0
    reference_strain: -0.0375
    dm2016_stiffness_n: 800.0
  mPFL:
    stiffness_n: 900.0
    reference_strain: -0.0183
    dm2016_stiffness_n: 1000.0
strands:
  - {name: MCLd1, bundle: MCLd, origin: [femur, -0.02293, -0.00601, -0.48966], insertion: [tibia, -0.08406, -0.1225, -0.47983]}
  - {name: MCLd2, bundle: MCLd, origin: [femur, 0.03797, -0.00886, -0.49972], insertion: [tibia, -0.01237, -0.11429, -0.47983]}
  - {name: MCLd3, bundle: MCLd, origin: [femur, 0.05094, 0.04838, -0.51284], insertion: [tibia, -0.00579, -0.13325, -0.48105]}
  - {name: MCLd4, bundle: MCLd, origin: [femur, 0.01264, 0.01896, -0.50236], insertion: [tibia, -0.04485, -0.13029, -0.48049]}
  - {name: MCLd5, bundle: MCLd, origin: [femur, -0.01422, 0.0616, -0.50805], insertion: [tibia, -0.08237, -0.14381, -0.48045]}
  - {name: MCLs1, bundle: MCLs, origin: [femur, 0.07057, 0.10957, -0.53408], insertion: [tibia, 0.11788, -0.52919, -0.25879]}
  - {name: MCLs2, bundle: MCLs, origin: [femur, 0.074, 0.20069, -0.53336], insertion: [tibia, 0.1861, -0.67236, -0.19594]}
  - {name: MCLs3, bundle: MCLs, origin: [femur, -0.00532, 0.21732, -0.5108], insertion: [tibia, -0.06464, -0.45055, -0.34319]}
  - {name: MCLs4, bundle: MCLs, origin: [femur, -0.01512, 0.10633, -0.51874], insertion: [tibia, 0.00945, -0.71946, -0.28483]}
  - {name: MCLs5, bundle: MCLs, origin: [femur, 0.03286, 0.15154, -0.53374], insertion: [tibia, 0.08449, -0.59352, -0.27237]}
  - {name: MCLs6, bundle: MCLs, origin: [femur, 0.01209, 0.17636, -0.52904], insertion: [tibia, 0.01849, -0.5239, -0.31456]}
  - {name: ACLpl1, bundle: ACLpl, origin: [femur, -0.0504, -0.00041, 0.09303], insertion: [tibia, 0.05972, 0.03545, -0.04898]}
  - {name: ACLpl2, bundle: ACLpl, origin: [femur, -0.05077, -0.04004, 0.09508], insertion: [tibia, 0.05882, 0.02378, 0.01044]}
  - {name: ACLpl3, bundle: ACLpl, origin: [femur, -0.01653, -0.00807, 0.07591], insertion: [tibia, 0.1151, 0.01724, -0.02405]}
  - {name: ACLpl4, bundle: ACLpl, origin: [femur, -0.00653, -0.06365, 0.08136], insertion: [tibia, 0.11771, 0.0218, 0.02321]}
  - {name: ACLpl5, bundle: ACLpl, origin: [femur, -0.02004, -0.02875, 0.08244], insertion: [tibia, 0.0884, 0.02403, -0.02017]}
  - {name: ACLpl6, bundle: ACLpl, origin: [femur, -0.03599, -0.0416, 0.08937], insertion: [tibia, 0.09299, 0.0147, 0.01616]}
  - {name: ACLam1, bundle: ACLam, origin: [femur, 0.01535, 0.04191, 0.03437], insertion: [tibia, 0.14724, 0.03289, -0.11644]}
  - {name: ACLam2, bundle: ACLam, origin: [femur, -0.01536, 0.01396, 0.06846], insertion: [tibia, 0.12689, 0.01934, -0.05188]}
  - {name: ACLam3, bundle: ACLam, origin: [femur, -0.0123, 0.04858, 0.05476], insertion: [tibia, 0.08476, 0.0474, -0.09739]}
  - {name: ACLam4, bundle: ACLam, origin: [femur, 0.01115, 0.01347, 0.05325], insertion: [tibia, 0.17614, 0.01217, -0.06971]}
  - {name: ACLam5, bundle: ACLam, origin: [femur, 0.00742, 0.03346, 0.04684], insertion: [tibia, 0.14301, 0.02923, -0.09513]}
  - {name: ACLam6, bundle: ACLam, origin: [femur, -0.00753, 0.02264, 0.06055], insertion: [tibia, 0.14655, 0.01798, -0.06264]}
  - {name: PCLal1, bundle: PCLal, origin: [femur, 0.01397, -0.03476, -0.1407], insertion: [tibia, -0.27622, -0.11607, -0.00316]}
  - {name: PCLal2, bundle: PCLal, origin: [femur, 0.09343, -0.06215, -0.06106], insertion: [tibia, -0.22136, -0.03648, -0.00395]}
  - {name: PCLal3, bundle: PCLal, origin: [femur, 0.06127, -0.01166, -0.0925], insertion: [tibia, -0.24853, -0.07088, -0.00152]}
  - {name: PCLal4, bundle: PCLal, origin: [femur, 0.06323, -0.05949, -0.10708], insertion: [tibia, -0.25742, -0.10768, -0.07537]}
  - {name: PCLal5, bundle: PCLal, origin: [femur, 0.06592, -0.04508, -0.09925], insertion: [tibia, -0.25346, -0.09409, -0.03151]}
  - {name: PCLpm1, bundle: PCLpm, origin: [femur, 0.05983, -0.0722, -0.11858], insertion: [tibia, -0.27439, -0.12142, -0.09027]}
  - {name: PCLpm2, bundle: PCLpm, origin: [femur, 0.02907, -0.1086, -0.13994], insertion: [tibia, -0.31794, -0.13535, -0.13558]}
  - {name: PCLpm3, bundle: PCLpm, origin: [femur, 0.02384, -0.08099, -0.14103], insertion: [tibia, -0.26482, -0.09143, -0.13696]}
  - {name: PCLpm4, bundle: PCLpm, origin: [femur, 0.08551, -0.10307, -0.10578], insertion: [tibia, -0.30696, -0.14459, -0.06385]}
  - {name: PCLpm5, bundle: PCLpm, origin: [femur, 0.06407, -0.1028, -0.1279], insertion: [tibia, -0.28643, -0.12519, -0.11044]}
  - {name: LCL1, bundle: LCL, origin: [femur, -0.02853, 0.0273, 0.46596], insertion: [tibia, -0.26467, -0.35053, 0.55552]}
  - {name: LCL2, bundle: LCL, origin: [femur, -0.02879, 0.07942, 0.46828], insertion: [tibia, -0.28724, -0.38528, 0.58896]}
  - {name: LCL3, bundle: LCL, origin: [femur, -0.00494, 0.05233, 0.47986], insertion: [tibia, -0.24611, -0.38298, 0.58714]}
  - {name: LCL4, bundle: LCL, origin: [femur, -0.0004, 0.08622, 0.4794], insertion: [tibia, -0.24367, -0.41869, 0.59918]}
  - {name: PT1, bundle: PT, origin: [patella, 0.04286, -0.12678, 0.20206], insertion: [tibia, 0.37474, -0.32751, 0.23358]}
  - {name: PT2, bundle: PT, origin: [patella, 0.05678, -0.1521, -0.14986], insertion: [tibia, 0.38629, -0.37163, 0.02114]}
  - {name: PT3, bundle: PT, origin: [patella, 0.09254, -0.11574, 0.05159], insertion: [tibia, 0.43349, -0.37552, 0.15853]}
  - {name: PT4, bundle: PT, origin: [patella, 0.0486, -0.21673, 0.04931], insertion: [tibia, 0.401, -0.32111, 0.13674]}
  - {name: PT5, bundle: PT, origin: [patella, 0.05439, -0.16512, 0.14414], insertion: [tibia, 0.40629, -0.34838, 0.20479]}
  - {name: PT6, bundle: PT, origin: [patella, 0.08806, -0.16785, -0.04297], insertion: [tibia, 0.41835, -0.35199, 0.09439]}
  - {name: lPFL1, bundle: lPFL, origin: [femur, 0.26277, 0.13139, 0.46584], insertion: [patella, -0.00889, 0.14121, 0.25096]}
  - {name: lPFL2, bundle: lPFL, origin: [femur, 0.30219, 0.00657, 0.45197], insertion: [patella, 0.01002, -0.11488, 0.2331]}
  - {name: lPFL3, bundle: lPFL, origin: [femur, 0.23126, 0.07236, 0.47309], insertion: [patella, -0.02912, 0.03131, 0.28763]}
  - {name: lPFL4, bundle: lPFL, origin: [femur, 0.32846, 0.09235, 0.44517], insertion: [patella, 0.02358, 0.0517, 0.2836]}
  - {name: lPFL5, bundle: lPFL, origin: [femur, 0.24963, 0.10511, 0.46761], insertion: [patella, -0.02223, 0.0788, 0.28519]}
  - {name: lPFL6, bundle: lPFL, origin: [femur, 0.24963, 0.03942, 0.4669], insertion: [patella, -0.02078, -0.06215, 0.27775]}
  - {name: lPFL7, bundle: lPFL, origin: [femur, 0.30219, 0.12482, 0.44671], insertion: [patella, 3e-05, 0.10295, 0.27806]}
  - {name: lPFL8, bundle: lPFL, origin: [femur, 0.30876, 0.05582, 0.45985], insertion: [patella, 0.0107, -0.01155, 0.28984]}
  - {name: mPFL1, bundle: mPFL, origin: [femur, 0.19471, 0.19512, -0.49725], insertion: [patella, 0.01442, 0.10112, -0.2407]}
  - {name: mPFL2, bundle: mPFL, origin: [femur, 0.18624, 0.07418, -0.51969], insertion: [patella, 0.02579, -0.12805, -0.20838]}
  - {name: mPFL3, bundle: mPFL, origin: [femur, 0.14957, 0.13568, -0.52766], insertion: [patella, 0.01557, -0.01544, -0.26559]}
  - {name: mPFL4, bundle: mPFL, origin: [femur, 0.24857, 0.13764, -0.482], insertion: [patella, 0.05404, -0.00163, -0.26457]}
  - {name: mPFL5, bundle: mPFL, origin: [femur, 0.20206, 0.16392, -0.50409], insertion: [patella, 0.02308, 0.03567, -0.26461]}
  - {name: mPFL6, bundle: mPFL, origin: [femur, 0.19031, 0.1122, -0.51616], insertion: [patella, 0.03271, -0.06048, -0.25661]}
