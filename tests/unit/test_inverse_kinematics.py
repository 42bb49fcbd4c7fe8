"""Inverse kinematics and scaling on a small hand-written leg model (synthetic markers)."""
import json
import math

import numpy as np
import pytest

from kneeflow.errors import InputError
from kneeflow.ms.inverse_kinematics import (IKResult, KinematicChain, knee_secondary_coordinates,
                                            match_marker_names, normalize_marker_name, solve_ik)
from kneeflow.ms.kinematics import body_transforms, marker_positions
from kneeflow.ms.motion_io import MarkerTrajectories, read_storage
from kneeflow.ms.osim import parse_osim
from kneeflow.ms.scaling import (apply_scale_factors, apply_scaling, default_marker_pairs,
                                 load_scaled_model, path_length, save_scaled_model, scale_model)

# A right leg: free pelvis, 3-DOF hip, 6-DOF knee (flexion + secondary coordinates, one
# translation a spline of flexion), a patellofemoral joint whose flexion is coupled to knee
# flexion, and an ankle written "backwards" (parent frame on the foot), so it is a reversed joint.
LEG = """<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000">
 <Model name="leg">
  <Ground name="ground"/>
  <gravity>0 -9.80665 0</gravity>
  <BodySet name="bodyset"><objects>
   <Body name="pelvis"><mass>10</mass><mass_center>-0.07 0 0</mass_center>
    <inertia>0.1 0.09 0.05 0 0 0</inertia></Body>
   <Body name="femur_r"><mass>8</mass><mass_center>0 -0.17 0</mass_center>
    <inertia>0.11 0.03 0.12 0.001 0 0</inertia>
    <attached_geometry><Mesh name="femur_mesh"><socket_frame>..</socket_frame><mesh_file>femur.stl</mesh_file></Mesh></attached_geometry>
    <WrapObjectSet><objects>
     <WrapCylinder name="femur_cyl"><xyz_body_rotation>0 0 0</xyz_body_rotation><translation>0.0 -0.39 0</translation>
      <radius>0.025</radius><length>0.1</length><quadrant>all</quadrant></WrapCylinder>
     <WrapEllipsoid name="femur_ell"><translation>0 -0.38 0</translation><dimensions>0.03 0.02 0.04</dimensions></WrapEllipsoid>
    </objects></WrapObjectSet>
   </Body>
   <Body name="tibia_r"><mass>3.5</mass><mass_center>0 -0.19 0</mass_center>
    <inertia>0.05 0.005 0.05 0 0 0</inertia></Body>
   <Body name="patella_r"><mass>0.1</mass><mass_center>0 0 0</mass_center>
    <inertia>1e-5 1e-5 1e-5 0 0 0</inertia></Body>
   <Body name="foot_r"><mass>1.2</mass><mass_center>0.1 0.03 0</mass_center>
    <inertia>0.001 0.004 0.004 0 0 0</inertia></Body>
  </objects></BodySet>
  <JointSet name="jointset"><objects>
   <CustomJoint name="gnd_pelvis">
    <socket_parent_frame>/ground</socket_parent_frame>
    <socket_child_frame>/bodyset/pelvis</socket_child_frame>
    <coordinates>
     <Coordinate name="pelvis_tilt"><range>-4.7 4.7</range></Coordinate>
     <Coordinate name="pelvis_list"><range>-4.7 4.7</range></Coordinate>
     <Coordinate name="pelvis_rot"><range>-4.7 4.7</range></Coordinate>
     <Coordinate name="pelvis_tx"><range>-10 10</range></Coordinate>
     <Coordinate name="pelvis_ty"><default_value>0.95</default_value><range>-10 10</range></Coordinate>
     <Coordinate name="pelvis_tz"><range>-10 10</range></Coordinate>
    </coordinates>
    <SpatialTransform>
     <TransformAxis name="rotation1"><coordinates>pelvis_tilt</coordinates><axis>0 0 1</axis></TransformAxis>
     <TransformAxis name="rotation2"><coordinates>pelvis_list</coordinates><axis>1 0 0</axis></TransformAxis>
     <TransformAxis name="rotation3"><coordinates>pelvis_rot</coordinates><axis>0 1 0</axis></TransformAxis>
     <TransformAxis name="translation1"><coordinates>pelvis_tx</coordinates><axis>1 0 0</axis></TransformAxis>
     <TransformAxis name="translation2"><coordinates>pelvis_ty</coordinates><axis>0 1 0</axis></TransformAxis>
     <TransformAxis name="translation3"><coordinates>pelvis_tz</coordinates><axis>0 0 1</axis></TransformAxis>
    </SpatialTransform>
   </CustomJoint>
   <CustomJoint name="hip_r">
    <socket_parent_frame>pelvis_offset</socket_parent_frame>
    <socket_child_frame>/bodyset/femur_r</socket_child_frame>
    <coordinates>
     <Coordinate name="hip_flex_r"><range>-1 2</range><clamped>true</clamped></Coordinate>
     <Coordinate name="hip_add_r"><range>-1 1</range><clamped>true</clamped></Coordinate>
     <Coordinate name="hip_rot_r"><range>-1 1</range><clamped>true</clamped></Coordinate>
    </coordinates>
    <frames><PhysicalOffsetFrame name="pelvis_offset"><socket_parent>/bodyset/pelvis</socket_parent>
     <translation>-0.07 -0.07 0.08</translation><orientation>0 0 0</orientation></PhysicalOffsetFrame></frames>
    <SpatialTransform>
     <TransformAxis name="rotation1"><coordinates>hip_flex_r</coordinates><axis>0 0 1</axis></TransformAxis>
     <TransformAxis name="rotation2"><coordinates>hip_add_r</coordinates><axis>1 0 0</axis></TransformAxis>
     <TransformAxis name="rotation3"><coordinates>hip_rot_r</coordinates><axis>0 1 0</axis></TransformAxis>
    </SpatialTransform>
   </CustomJoint>
   <CustomJoint name="knee_r">
    <socket_parent_frame>femur_offset</socket_parent_frame>
    <socket_child_frame>/bodyset/tibia_r</socket_child_frame>
    <coordinates>
     <Coordinate name="knee_flex_r"><default_value>0.1</default_value><range>-0.17 2.4</range><clamped>true</clamped></Coordinate>
     <Coordinate name="knee_add_r"><default_value>0.02</default_value><range>-0.5 0.5</range><clamped>true</clamped></Coordinate>
     <Coordinate name="knee_rot_r"><default_value>-0.03</default_value><range>-0.5 0.5</range><clamped>true</clamped></Coordinate>
     <Coordinate name="knee_ty_r"><default_value>0.0</default_value><range>-0.05 0.05</range><clamped>true</clamped></Coordinate>
     <Coordinate name="knee_tz_r"><default_value>0.0</default_value><range>-0.05 0.05</range><clamped>true</clamped></Coordinate>
    </coordinates>
    <frames><PhysicalOffsetFrame name="femur_offset"><socket_parent>/bodyset/femur_r</socket_parent>
     <translation>0 -0.40 0</translation><orientation>0 0 0.05</orientation></PhysicalOffsetFrame></frames>
    <SpatialTransform>
     <TransformAxis name="rotation1"><coordinates>knee_flex_r</coordinates><axis>0 0 -1</axis></TransformAxis>
     <TransformAxis name="rotation2"><coordinates>knee_add_r</coordinates><axis>1 0 0</axis></TransformAxis>
     <TransformAxis name="rotation3"><coordinates>knee_rot_r</coordinates><axis>0 1 0</axis></TransformAxis>
     <TransformAxis name="translation1"><coordinates>knee_flex_r</coordinates><axis>1 0 0</axis>
      <SimmSpline name="function"><x>-0.17 0 0.5 1.0 1.5 2.4</x><y>0.0 -0.003 -0.005 -0.003 0.001 0.006</y></SimmSpline></TransformAxis>
     <TransformAxis name="translation2"><coordinates>knee_ty_r</coordinates><axis>0 1 0</axis></TransformAxis>
     <TransformAxis name="translation3"><coordinates>knee_tz_r</coordinates><axis>0 0 1</axis></TransformAxis>
    </SpatialTransform>
   </CustomJoint>
   <CustomJoint name="pf_r">
    <socket_parent_frame>/bodyset/femur_r</socket_parent_frame>
    <socket_child_frame>/bodyset/patella_r</socket_child_frame>
    <coordinates>
     <Coordinate name="pf_flex_r"><range>-2 2</range></Coordinate>
     <Coordinate name="pf_tx_r"><default_value>0.05</default_value><range>-0.2 0.2</range></Coordinate>
     <Coordinate name="pf_ty_r"><default_value>-0.39</default_value><range>-0.6 0.6</range></Coordinate>
    </coordinates>
    <SpatialTransform>
     <TransformAxis name="rotation1"><coordinates>pf_flex_r</coordinates><axis>0 0 1</axis></TransformAxis>
     <TransformAxis name="rotation2"><coordinates></coordinates><axis>1 0 0</axis></TransformAxis>
     <TransformAxis name="rotation3"><coordinates></coordinates><axis>0 1 0</axis></TransformAxis>
     <TransformAxis name="translation1"><coordinates>pf_tx_r</coordinates><axis>1 0 0</axis></TransformAxis>
     <TransformAxis name="translation2"><coordinates>pf_ty_r</coordinates><axis>0 1 0</axis></TransformAxis>
    </SpatialTransform>
   </CustomJoint>
   <PinJoint name="ankle_r">
    <socket_parent_frame>foot_offset</socket_parent_frame>
    <socket_child_frame>tibia_offset</socket_child_frame>
    <coordinates><Coordinate name="ankle_angle_r"><range>-1 1</range><clamped>true</clamped></Coordinate></coordinates>
    <frames>
     <PhysicalOffsetFrame name="foot_offset"><socket_parent>/bodyset/foot_r</socket_parent>
      <translation>0.02 0.06 0</translation><orientation>0 0.1 0</orientation></PhysicalOffsetFrame>
     <PhysicalOffsetFrame name="tibia_offset"><socket_parent>/bodyset/tibia_r</socket_parent>
      <translation>0 -0.41 0</translation><orientation>0 0 0</orientation></PhysicalOffsetFrame>
    </frames>
   </PinJoint>
  </objects></JointSet>
  <ConstraintSet name="constraintset"><objects>
   <CoordinateCouplerConstraint name="pf_follows_knee">
    <isEnforced>true</isEnforced>
    <coupled_coordinates_function><LinearFunction name="function"><coefficients>-0.6 0.05</coefficients></LinearFunction></coupled_coordinates_function>
    <independent_coordinate_names>knee_flex_r</independent_coordinate_names>
    <dependent_coordinate_name>pf_flex_r</dependent_coordinate_name>
   </CoordinateCouplerConstraint>
  </objects></ConstraintSet>
  <ForceSet name="forceset"><objects>
   <Thelen2003Muscle name="vasti_r">
    <max_isometric_force>3000</max_isometric_force><optimal_fiber_length>0.09</optimal_fiber_length>
    <tendon_slack_length>0.15</tendon_slack_length>
    <GeometryPath name="path"><PathPointSet><objects>
     <PathPoint name="o"><socket_parent_frame>/bodyset/femur_r</socket_parent_frame><location>0.03 -0.2 0.02</location></PathPoint>
     <PathPoint name="i"><socket_parent_frame>/bodyset/patella_r</socket_parent_frame><location>0.01 0.02 0</location></PathPoint>
    </objects></PathPointSet></GeometryPath>
   </Thelen2003Muscle>
   <Thelen2003Muscle name="gastroc_r">
    <max_isometric_force>1500</max_isometric_force><optimal_fiber_length>0.06</optimal_fiber_length>
    <tendon_slack_length>0.38</tendon_slack_length>
    <GeometryPath name="path"><PathPointSet><objects>
     <PathPoint name="o"><socket_parent_frame>/bodyset/femur_r</socket_parent_frame><location>-0.02 -0.38 -0.02</location></PathPoint>
     <PathPoint name="v"><socket_parent_frame>/bodyset/tibia_r</socket_parent_frame><location>-0.03 -0.05 -0.02</location></PathPoint>
     <PathPoint name="i"><socket_parent_frame>/bodyset/foot_r</socket_parent_frame><location>0.0 0.03 0</location></PathPoint>
    </objects></PathPointSet></GeometryPath>
   </Thelen2003Muscle>
   <Blankevoort1991Ligament name="mcl_r">
    <GeometryPath><PathPointSet><objects>
     <PathPoint name="a"><socket_parent_frame>/bodyset/femur_r</socket_parent_frame><location>0 -0.38 -0.04</location></PathPoint>
     <PathPoint name="b"><socket_parent_frame>/bodyset/tibia_r</socket_parent_frame><location>0 -0.06 -0.03</location></PathPoint>
    </objects></PathPointSet></GeometryPath>
    <linear_stiffness>2000</linear_stiffness><slack_length>0.07</slack_length>
   </Blankevoort1991Ligament>
  </objects></ForceSet>
  <MarkerSet name="markerset"><objects>
   <Marker name="R.ASIS"><socket_parent_frame>/bodyset/pelvis</socket_parent_frame><location>0.02 0.0 0.12</location></Marker>
   <Marker name="L.ASIS"><socket_parent_frame>/bodyset/pelvis</socket_parent_frame><location>0.02 0.0 -0.12</location></Marker>
   <Marker name="R.PSIS"><socket_parent_frame>/bodyset/pelvis</socket_parent_frame><location>-0.15 0.03 0.045</location></Marker>
   <Marker name="L.PSIS"><socket_parent_frame>/bodyset/pelvis</socket_parent_frame><location>-0.15 0.03 -0.045</location></Marker>
   <Marker name="R.Thigh.Superior"><socket_parent_frame>/bodyset/femur_r</socket_parent_frame><location>0.03 -0.12 0.06</location></Marker>
   <Marker name="R.Thigh.Inferior"><socket_parent_frame>/bodyset/femur_r</socket_parent_frame><location>0.04 -0.3 0.05</location></Marker>
   <Marker name="R.Thigh.Lateral"><socket_parent_frame>/bodyset/femur_r</socket_parent_frame><location>-0.01 -0.22 0.08</location></Marker>
   <Marker name="R.Knee.Lateral"><socket_parent_frame>/bodyset/femur_r</socket_parent_frame><location>0.0 -0.4 0.05</location></Marker>
   <Marker name="R.Patella"><socket_parent_frame>/bodyset/patella_r</socket_parent_frame><location>0.02 0.0 0.0</location></Marker>
   <Marker name="R.Shank.Superior"><socket_parent_frame>/bodyset/tibia_r</socket_parent_frame><location>0.04 -0.1 0.04</location></Marker>
   <Marker name="R.Shank.Inferior"><socket_parent_frame>/bodyset/tibia_r</socket_parent_frame><location>0.03 -0.3 0.04</location></Marker>
   <Marker name="R.Shank.Lateral"><socket_parent_frame>/bodyset/tibia_r</socket_parent_frame><location>-0.01 -0.2 0.06</location></Marker>
   <Marker name="R.Ankle.Lateral"><socket_parent_frame>/bodyset/tibia_r</socket_parent_frame><location>0.0 -0.41 0.04</location></Marker>
   <Marker name="R.Heel"><socket_parent_frame>/bodyset/foot_r</socket_parent_frame><location>-0.03 0.03 0.0</location></Marker>
   <Marker name="R.Toe"><socket_parent_frame>/bodyset/foot_r</socket_parent_frame><location>0.2 0.01 0.01</location></Marker>
   <Marker name="R.Midfoot.Lateral"><socket_parent_frame>/bodyset/foot_r</socket_parent_frame><location>0.1 0.02 0.04</location></Marker>
  </objects></MarkerSet>
 </Model>
</OpenSimDocument>
"""

DEG = math.pi / 180


@pytest.fixture(scope="module")
def leg_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("leg") / "leg.osim"
    path.write_text(LEG)
    return path


@pytest.fixture(scope="module")
def leg(leg_path):
    return parse_osim(leg_path)


FREE = ["pelvis_tilt", "pelvis_list", "pelvis_rot", "pelvis_tx", "pelvis_ty", "pelvis_tz",
        "hip_flex_r", "hip_add_r", "hip_rot_r", "knee_flex_r", "ankle_angle_r"]


def _trajectory(n=30, facing=math.pi * 0.93):
    """Smooth coordinate trajectories (dict of (n,) arrays); pelvis turned about vertical."""
    t = np.linspace(0, 1, n)
    w = 2 * math.pi * t
    return {
        "pelvis_tilt": 0.10 + 0.05 * np.sin(w), "pelvis_list": 0.03 * np.cos(w),
        "pelvis_rot": facing + 0.1 * np.sin(w), "pelvis_tx": 0.3 + 0.8 * t,
        "pelvis_ty": 0.93 + 0.02 * np.sin(2 * w), "pelvis_tz": 0.45 - 0.05 * t,
        "hip_flex_r": 0.3 + 0.4 * np.sin(w), "hip_add_r": -0.05 + 0.05 * np.cos(w),
        "hip_rot_r": 0.08 * np.sin(w), "knee_flex_r": 0.6 + 0.5 * np.sin(w + 1.0),
        "ankle_angle_r": 0.1 + 0.2 * np.sin(w - 0.5),
    }


def _trial(model, q, names=None, rate=120.0, noise=0.0, seed=0):
    """Model marker positions at ``q`` as a MarkerTrajectories with TRC-style names."""
    X = marker_positions(model, q)
    if noise:
        X = X + np.random.default_rng(seed).normal(0, noise, X.shape)
    names = names or [n.replace(".", "_") for n in model.markers]
    n = X.shape[0]
    return MarkerTrajectories(time_s=np.arange(n) / rate, names=names, positions_m=X, rate_hz=rate,
                              source="synthetic.trc")


def _full(model, q):
    """All coordinates (defaults + couplers) for a dict of free values."""
    from kneeflow.ms.kinematics import coordinate_values
    values, _ = coordinate_values(model, q)
    return np.column_stack([values[n] for n in model.coordinate_names])


# --------------------------------------------------------------------------------------------
# names and the secondary-coordinate rule
# --------------------------------------------------------------------------------------------

def test_marker_names_match_ignoring_separators_and_case():
    assert normalize_marker_name("R_Knee_Lateral") == normalize_marker_name("R.Knee.Lateral") == "rkneelateral"
    mapping, missing, unused = match_marker_names(["R.Knee.Lateral", "Sacral", "L.Heel"],
                                                  ["r_knee_lateral", "Sacral", "Oglobal"])
    assert mapping == {"R.Knee.Lateral": "r_knee_lateral", "Sacral": "Sacral"}
    assert missing == ["L.Heel"] and unused == ["Oglobal"]
    with pytest.raises(InputError, match="several"):
        match_marker_names(["R.Heel"], ["R_Heel", "r-heel"])
    # an exact name wins over a normalised one
    mapping, _, _ = match_marker_names(["R_Heel"], ["R.Heel", "R_Heel"])
    assert mapping == {"R_Heel": "R_Heel"}


def test_knee_secondary_coordinates(leg):
    assert knee_secondary_coordinates(leg) == ["knee_add_r", "knee_rot_r", "knee_ty_r", "knee_tz_r",
                                               "pf_flex_r", "pf_tx_r", "pf_ty_r"]


# --------------------------------------------------------------------------------------------
# the compiled chain: positions and analytic Jacobian
# --------------------------------------------------------------------------------------------

def test_chain_positions_and_jacobian_match_kinematics_and_finite_differences(leg):
    assert leg.joints["ankle_r"].reversed
    free = FREE + ["knee_add_r", "knee_rot_r", "knee_ty_r", "knee_tz_r", "pf_tx_r"]
    names = list(leg.markers)
    chain = KinematicChain(leg, names, free)
    rng = np.random.default_rng(4)
    for _ in range(3):
        x = np.array([leg.coordinates[n].default_value for n in free]) + rng.normal(0, 0.3, len(free))
        X, J = chain.evaluate(x)
        q = chain.full_coordinates(x)
        assert np.allclose(X, marker_positions(leg, q), atol=1e-13)
        h = 1e-6
        Jn = np.empty_like(J)
        for k in range(len(free)):
            xp, xm = x.copy(), x.copy()
            xp[k] += h
            xm[k] -= h
            Jn[:, :, k] = (chain.evaluate(xp, jacobian=False) - chain.evaluate(xm, jacobian=False)) / (2 * h)
        assert np.abs(J - Jn).max() < 1e-8
    # the coupler: pf_flex_r follows knee flexion
    assert q[leg.coordinate_names.index("pf_flex_r")] == pytest.approx(
        -0.6 * q[leg.coordinate_names.index("knee_flex_r")] + 0.05)


# --------------------------------------------------------------------------------------------
# solve_ik
# --------------------------------------------------------------------------------------------

def test_ik_recovers_coordinates_from_noise_free_markers(leg):
    traj = _trajectory()
    trial = _trial(leg, _full(leg, traj))
    res = solve_ik(leg, trial)
    assert isinstance(res, IKResult)
    assert res.free_coordinates == FREE
    assert res.marker_mapping["R.Knee.Lateral"] == "R_Knee_Lateral"
    for name, values in traj.items():
        assert np.abs(res.coordinate(name) - values).max() < 1e-6, name
    # secondary coordinates locked at their defaults, pf_flex_r follows its coupler
    assert np.allclose(res.coordinate("knee_add_r"), 0.02)
    assert res.locked_coordinates["knee_rot_r"] == pytest.approx(-0.03)
    assert res.dependent_coordinates == {"pf_flex_r": "knee_flex_r"}
    assert np.allclose(res.coordinate("pf_flex_r"), -0.6 * traj["knee_flex_r"] + 0.05)
    assert res.marker_rms.max() < 1e-7 and res.marker_max.max() < 1e-7
    assert res.success.all() and res.flag_far_markers() == []
    assert set(res.per_marker_rms) == set(leg.markers)
    summary = res.summary()
    json.dumps(summary)
    assert summary["marker_mapping"]["R.ASIS"] == "R_ASIS"


def test_ik_with_noise_within_expected_tolerance(leg):
    traj = _trajectory(40)
    sigma = 0.002
    trial = _trial(leg, _full(leg, traj), noise=sigma, seed=1)
    res = solve_ik(leg, trial)
    for name, values in traj.items():
        err = res.coordinate(name) - values
        rms = float(np.sqrt(np.mean(err ** 2)))
        if leg.coordinates[name].motion_type == "rotational":
            assert rms < 2.5 * DEG, (name, rms / DEG)
        else:
            assert rms < 0.004, (name, rms)
    # residual RMS close to the noise level: sigma * sqrt(3) * sqrt(1 - n_free / n_obs)
    expected = sigma * math.sqrt(3) * math.sqrt(1 - 11 / 48)
    assert 0.7 * expected < float(np.mean(res.marker_rms)) < 1.3 * expected
    assert res.flag_far_markers() == []


def test_missing_markers_error_allow_list_and_dropped_samples(leg):
    traj = _trajectory(10)
    trial = _trial(leg, _full(leg, traj))
    keep = [n for n in trial.names if n not in ("R_Heel", "R_Patella")]
    partial = trial.select(keep)
    with pytest.raises(InputError) as info:
        solve_ik(leg, partial)
    msg = str(info.value)
    assert "R.Heel" in msg and "R.Patella" in msg and "synthetic.trc" in msg
    res = solve_ik(leg, partial, allow_missing_markers=["R_Heel", "R.Patella"])
    assert "R.Heel" not in res.marker_names and res.missing_markers == ["R.Patella", "R.Heel"]
    assert np.abs(res.coordinate("knee_flex_r") - traj["knee_flex_r"]).max() < 1e-6
    # weight 0 removes a marker from the problem (and from the missing check)
    res = solve_ik(leg, partial, weights={"R.Heel": 0, "R_Patella": 0.0})
    assert "R.Heel" not in res.marker_names
    # a marker with no valid sample: warned and dropped; NaN samples dropped frame by frame
    pos = trial.positions_m.copy()
    pos[:, trial.names.index("R_Toe")] = np.nan
    pos[3:6, trial.names.index("R_Shank_Lateral")] = np.nan
    holes = trial.with_positions(pos)
    holes.all_zero_markers = ["R_Toe"]
    with pytest.warns(UserWarning, match="R_Toe"):
        res = solve_ik(leg, holes)
    assert "R.Toe" not in res.marker_names
    j = res.marker_names.index("R.Shank.Lateral")
    assert np.isnan(res.marker_error[3:6, j]).all() and np.isfinite(res.marker_error[:3, j]).all()
    assert np.abs(res.coordinate("ankle_angle_r") - traj["ankle_angle_r"]).max() < 1e-6
    # unknown names in weights / locked / free are input errors
    with pytest.raises(InputError, match="weights"):
        solve_ik(leg, trial, weights={"nope": 1.0})
    with pytest.raises(InputError, match="locked"):
        solve_ik(leg, trial, locked={"nope": 0.0})
    with pytest.raises(InputError, match="free"):
        solve_ik(leg, trial, free_coordinates=["pf_flex_r"])


def test_far_markers_are_flagged_with_their_distance(leg):
    traj = _trajectory(20)
    q = _full(leg, traj)
    trial = _trial(leg, q)
    pos = trial.positions_m.copy()
    # a thigh marker 77 mm off its model place (fixed in the thigh frame), and two swapped markers
    poses = body_transforms(leg, q)["femur_r"]
    j = trial.names.index("R_Thigh_Lateral")
    pos[:, j] += np.einsum("nij,j->ni", poses[:, :3, :3], [0.0, 0.077, 0.0])
    a, b = trial.names.index("R_Toe"), trial.names.index("R_Heel")
    pos[:, [a, b]] = pos[:, [b, a]]
    # (the swapped pair weighted low, as one would once suspected, so the foot follows the others)
    res = solve_ik(leg, trial.with_positions(pos), weights={"R.Toe": 0.05, "R_Heel": 0.05})
    flags = {f["marker"]: f for f in res.flag_far_markers(0.03)}
    assert {"R.Thigh.Lateral", "R.Toe", "R.Heel"} <= set(flags)
    assert 0.05 < flags["R.Thigh.Lateral"]["mean_error_m"] < 0.1
    assert flags["R.Toe"]["nearest_model_marker"] == "R.Heel"
    assert flags["R.Heel"]["nearest_model_marker"] == "R.Toe"
    assert flags["R.Toe"]["trial_name"] == "R_Toe"
    worst = [f["mean_error_m"] for f in res.flag_far_markers(0.03)]
    assert worst == sorted(worst, reverse=True)


def test_locked_free_and_secondary_function(leg):
    def secondary(kf):
        return {"knee_add_r": 0.02 + 0.03 * kf, "knee_ty_r": -0.004 * kf * kf, "knee_tz_r": 0.002 * kf}
    traj = _trajectory(15)
    flex = traj["knee_flex_r"]
    q = dict(traj)
    q.update({"knee_add_r": 0.02 + 0.03 * flex, "knee_ty_r": -0.004 * flex ** 2, "knee_tz_r": 0.002 * flex})
    trial = _trial(leg, _full(leg, q))
    res = solve_ik(leg, trial, secondary=secondary)
    for name in traj:
        assert np.abs(res.coordinate(name) - traj[name]).max() < 1e-6, name
    assert np.allclose(res.coordinate("knee_ty_r"), -0.004 * flex ** 2, atol=1e-9)
    assert res.dependent_coordinates["knee_add_r"] == "knee_flex_r"
    # locked at a given value, and an explicit list of free coordinates
    res = solve_ik(leg, trial, locked={"hip_rot_r": 0.1}, secondary=secondary)
    assert np.allclose(res.coordinate("hip_rot_r"), 0.1) and "hip_rot_r" not in res.free_coordinates
    res = solve_ik(leg, trial, free_coordinates=FREE[:6] + ["hip_flex_r", "knee_flex_r"], frames=slice(0, 5))
    assert res.free_coordinates == FREE[:6] + ["hip_flex_r", "knee_flex_r"]
    assert np.allclose(res.coordinate("ankle_angle_r"), 0.0)


def test_bounds_frames_and_mot_output(leg, tmp_path):
    traj = _trajectory(12)
    traj["knee_flex_r"] = np.full(12, 2.6)          # beyond the range (max 2.4)
    trial = _trial(leg, _full(leg, traj))
    res = solve_ik(leg, trial, frames=slice(2, 10))
    assert res.n_frames == 8 and np.allclose(res.time_s, trial.time_s[2:10])
    assert np.allclose(res.coordinate("knee_flex_r"), 2.4)
    res_free = solve_ik(leg, trial, frames=slice(2, 10), bounds=None)
    assert np.allclose(res_free.coordinate("knee_flex_r"), 2.6, atol=1e-6)
    res = solve_ik(leg, trial, time_range=(trial.time_s[3], trial.time_s[5]))
    assert res.n_frames == 3
    # a time range outside the trial: named as the option, with the trial's span
    with pytest.raises(InputError, match=r"time range \(--time-range, ms.time_range_s\): expected times within the "
                                         r"trial's 0-.* s \(found 10-20 s: no frame\)"):
        solve_ik(leg, trial, time_range=(10.0, 20.0))
    out = res.write_mot(tmp_path / "ik.mot", leg)
    sto = read_storage(out)
    assert sto.in_degrees
    assert np.allclose(sto.column("knee_flex_r"), np.degrees(res.coordinate("knee_flex_r")))
    assert np.allclose(sto.column("pelvis_tx"), res.coordinate("pelvis_tx"))


def test_first_frame_alignment_finds_any_heading(leg):
    for facing in (-2.0, 0.4, 3.0):
        traj = _trajectory(3, facing=facing)
        res = solve_ik(leg, _trial(leg, _full(leg, traj)))
        err = (res.coordinate("pelvis_rot") - traj["pelvis_rot"] + math.pi) % (2 * math.pi) - math.pi
        assert np.abs(err).max() < 1e-6 and res.marker_rms.max() < 1e-7


# --------------------------------------------------------------------------------------------
# scaling
# --------------------------------------------------------------------------------------------

def test_uniform_scaling_of_geometry_mass_and_muscles(leg):
    scaled, details = apply_scale_factors(leg, {b: 1.1 for b in leg.bodies}, mass_kg=30.0)
    for n, mk in leg.markers.items():
        assert np.allclose(scaled.markers[n].location_in_body, 1.1 * mk.location_in_body)
    assert np.allclose(scaled.joints["knee_r"].parent_offset[:3, 3], 1.1 * leg.joints["knee_r"].parent_offset[:3, 3])
    assert np.allclose(scaled.frames["/jointset/hip_r/pelvis_offset"].translation, [-0.077, -0.077, 0.088])
    # the spline translation of the knee is scaled (by the femur's factor), coordinates are not
    kn, ko = scaled.joints["knee_r"].axes[3].function, leg.joints["knee_r"].axes[3].function
    assert kn.evaluate(0.7) == pytest.approx(1.1 * ko.evaluate(0.7))
    assert scaled.joints["knee_r"].axes[4].function is not None
    assert scaled.joints["knee_r"].axes[4].function.evaluate(0.01) == pytest.approx(0.01)
    # masses sum to the subject mass, in proportion to the model masses (uniform scale)
    total = sum(b.mass for b in leg.bodies.values())
    assert sum(b.mass for b in scaled.bodies.values()) == pytest.approx(30.0)
    for n, b in leg.bodies.items():
        k = 30.0 / total
        assert scaled.bodies[n].mass == pytest.approx(k * b.mass)
        assert np.allclose(scaled.bodies[n].inertia, k * 1.1 ** 2 * b.inertia, rtol=1e-9, atol=1e-15)
        assert np.allclose(scaled.bodies[n].mass_center, 1.1 * b.mass_center)
    # muscle-tendon lengths scale with the model, so do fibre and slack lengths
    # (the gastrocnemius path scales exactly; the patella sits at coordinate-driven translations,
    # which are not scaled, so the vasti ratio differs from 1.1)
    assert path_length(scaled, scaled.muscles["gastroc_r"].path) == pytest.approx(
        1.1 * path_length(leg, leg.muscles["gastroc_r"].path))
    assert details["muscle_length_ratios"]["gastroc_r"] == pytest.approx(1.1)
    for n, mu in leg.muscles.items():
        ratio = path_length(scaled, scaled.muscles[n].path) / path_length(leg, mu.path)
        assert details["muscle_length_ratios"][n] == pytest.approx(ratio)
        assert scaled.muscles[n].optimal_fiber_length == pytest.approx(ratio * mu.optimal_fiber_length)
        assert scaled.muscles[n].tendon_slack_length == pytest.approx(ratio * mu.tendon_slack_length)
    assert scaled.ligaments["mcl_r"].slack_length == pytest.approx(1.1 * 0.07)
    w = scaled.wrap_objects
    assert w["femur_cyl"].dimensions["radius"] == pytest.approx(0.0275)
    assert np.allclose(w["femur_ell"].dimensions["radii"], [0.033, 0.022, 0.044])
    assert np.allclose(w["femur_cyl"].transform[:3, 3], [0, -0.429, 0])
    assert np.allclose(scaled.bodies["femur_r"].geometry[0].scale_factors, 1.1)
    # the source model is untouched
    assert leg.markers["R.Toe"].location_in_body[0] == pytest.approx(0.2)


def test_anisotropic_inertia_scaling_of_an_ellipsoid():
    from kneeflow.ms.scaling import _scale_inertia
    m, a, b, c = 2.0, 0.1, 0.2, 0.3
    def ell(m, a, b, c):
        return m / 5 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    s = np.array([1.2, 0.9, 1.1])
    out = _scale_inertia(ell(m, a, b, c), m, 3.0, s)
    assert np.allclose(out, ell(3.0, a * 1.2, b * 0.9, c * 1.1))


def _static(model, n=20, seed=None, noise=0.0):
    q = {"pelvis_rot": np.full(n, 0.3), "pelvis_ty": np.full(n, 0.97), "pelvis_tx": np.full(n, 0.2),
         "hip_flex_r": np.full(n, 0.05), "knee_flex_r": np.full(n, 0.08), "ankle_angle_r": np.full(n, 0.03)}
    return _trial(model, _full(model, q), noise=noise, seed=seed or 0), q


def test_scaling_recovers_a_uniform_scale_and_round_trips(leg, leg_path, tmp_path, monkeypatch):
    truth, _ = apply_scale_factors(leg, {b: 1.1 for b in leg.bodies})
    static, q = _static(truth)
    pairs = default_marker_pairs(leg)
    assert set(pairs) == {"pelvis", "femur_r", "tibia_r", "foot_r"}      # patella: one marker
    scaled, report = scale_model(leg, static, frame_window=(0.0, 0.1), mass_kg=33.0)
    for body in ("pelvis", "femur_r", "tibia_r", "foot_r"):
        assert np.allclose(report["scale_factors"][body], 1.1, atol=1e-3)
    assert report["inherited"]["patella_r"] == "femur_r"
    assert np.allclose(report["scale_factors"]["patella_r"], 1.1, atol=1e-3)
    assert report["rms_after_m"] < 1e-5 < report["rms_unscaled_m"]
    assert report["mass"]["scaled_total_kg"] == pytest.approx(33.0)
    assert report["static_pose"]["knee_flex_r"] == pytest.approx(0.08, abs=1e-4)
    assert all(abs(v) < 1e-4 for d in report["marker_offsets_m"].values() for v in d)
    json.dumps(report)
    # saved and reloaded: parse_osim(source) + apply_scaling gives the same model
    out = save_scaled_model(scaled, tmp_path / "scaled_model.json", report=report)
    saved = json.loads(out.read_text())
    assert saved["format"] == "kneeflow.scaled_model" and saved["source_model"]["path"] == str(leg_path)
    assert "provenance" in saved and saved["mass_kg"] == 33.0
    again, params = load_scaled_model(out)
    assert np.allclose(marker_positions(again), marker_positions(scaled), atol=1e-12)
    for n in leg.bodies:
        assert again.bodies[n].mass == pytest.approx(scaled.bodies[n].mass)
    for n in leg.muscles:
        assert again.muscles[n].tendon_slack_length == pytest.approx(scaled.muscles[n].tendon_slack_length)
    rebuilt = apply_scaling(parse_osim(leg_path), params)
    assert np.allclose(marker_positions(rebuilt), marker_positions(scaled), atol=1e-12)
    # the prediction's lever of a hip load: knee to ankle centre in the tibia, scaled with it
    from kneeflow.predict.trial import shank_length_from_model
    assert shank_length_from_model(out) == pytest.approx(1.1 * 0.41, rel=1e-9)
    # a source recorded relative to the folder the stage ran in (the workflow's root), as the
    # workflow writes it, is found from any current folder (under the folders above the JSON)
    import shutil

    root = tmp_path / "root"
    (root / "models").mkdir(parents=True)
    shutil.copy(leg_path, root / "models" / "leg.osim")
    trial = root / "results" / "s" / "ms" / "t"
    trial.mkdir(parents=True)
    saved["source_model"]["path"] = "models/leg.osim"
    (trial / "scaled_model.json").write_text(json.dumps(saved))
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    moved, _ = load_scaled_model(trial / "scaled_model.json")
    assert np.allclose(marker_positions(moved), marker_positions(scaled), atol=1e-12)
    saved["source_model"]["path"] = "models/absent.osim"
    (trial / "scaled_model.json").write_text(json.dumps(saved))
    with pytest.raises(InputError, match=r"source_model\.path.*models/absent\.osim \(not found\)"):
        load_scaled_model(trial / "scaled_model.json")


def test_marker_placement_offsets_are_bounded(leg):
    static, q = _static(leg)
    pos = static.positions_m.copy()
    femur = body_transforms(leg, _full(leg, q))["femur_r"]
    j = static.names.index("R_Thigh_Lateral")
    pos[:, j] += np.einsum("nij,j->ni", femur[:, :3, :3], [0.008, -0.005, 0.025])
    moved = static.with_positions(pos)
    scaled, report = scale_model(leg, moved, manual_scale={b: 1.0 for b in leg.bodies}, placement_iterations=3)
    off = np.array(report["marker_offsets_m"]["R.Thigh.Lateral"])
    assert np.abs(off).max() <= 0.015 + 1e-12
    assert off[2] == pytest.approx(0.015)
    # the pose absorbs part of the displacement; the rest goes into the offset
    assert 0.004 < off[0] < 0.0095 and -0.0065 < off[1] < -0.003
    assert report["marker_offsets_at_limit"] == ["R.Thigh.Lateral"]
    assert report["rms_after_m"] < report["rms_before_placement_m"]


def test_scaling_bad_input(leg, tmp_path):
    static, _ = _static(leg)
    with pytest.raises(InputError, match="frame_window"):
        scale_model(leg, static, frame_window=(5.0, 6.0))
    with pytest.raises(InputError, match="marker_pairs"):
        scale_model(leg, static, marker_pairs={"femur_r": [("R.Thigh.Lateral", "nope")]})
    with pytest.raises(InputError, match="scale factors"):
        apply_scale_factors(leg, {"femur_r": -1.0})
    with pytest.raises(InputError, match="scale_model"):
        save_scaled_model(leg, tmp_path / "x.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "something else"}')
    with pytest.raises(InputError, match="format"):
        load_scaled_model(bad)
