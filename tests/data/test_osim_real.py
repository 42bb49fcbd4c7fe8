"""Data-driven: the OpenSim-JAM models DM.osim and lenhart2015.osim read and posed in numpy.

``default_pose.json`` holds OpenSim 4.6's ground transforms of the knee frames at DM's default
coordinates; ``body_transforms`` must reproduce them to 1e-6 m and 1e-6 rad.
"""
import json

import numpy as np
import pytest

from kneeflow.ms.kinematics import (body_transforms, default_coordinates, frame_transform,
                                    marker_positions, path_point_positions)
from kneeflow.ms.osim import parse_force_set, parse_marker_set, parse_osim

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def dm(dm_dir):
    return parse_osim(dm_dir / "DM.osim")


@pytest.fixture(scope="module")
def lenhart(dm_dir):
    path = dm_dir.parent / "lenhart2015" / "lenhart2015.osim"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    return parse_osim(path)


def _rotation_angle(Ra, Rb):
    """Angle (rad) of Ra^T Rb, from its skew part (accurate for tiny angles)."""
    dR = Ra.T @ Rb
    skew = 0.5 * np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
    return float(np.arctan2(np.linalg.norm(skew), 0.5 * (np.trace(dR) - 1.0)))


def test_dm_counts_and_jam_classes(dm):
    s = dm.summary()
    assert s["bodies"] == 23
    assert s["coordinates"] == 52
    assert s["muscles"] == 44 and s["muscles_by_type"] == {"Millard2012EquilibriumMuscle": 44}
    assert s["ligaments"] == 149
    assert s["wrap_objects"] == 40 and s["wrap_objects_by_type"] == {"WrapEllipsoid": 32, "WrapCylinder": 8}
    assert s["markers"] == 64
    assert s["contact_meshes"] == 3 and s["contact_forces"] == 2
    assert dm.skipped == []
    for joint in ("knee_r", "pf_r"):
        assert len(dm.joints[joint].coordinates) == 6
    assert dm.joints["knee_r"].coordinates == ["knee_flex_r", "knee_add_r", "knee_rot_r",
                                               "knee_tx_r", "knee_ty_r", "knee_tz_r"]
    insert = dm.contact_meshes["tibia_implant"]
    assert insert.mesh_file == "Tibial_Insert_contact.stl" and insert.frame == "/bodyset/tibia_r/tibia_implant"
    assert (insert.elastic_modulus, insert.poissons_ratio, insert.thickness) == (46.3e6, 0.46, 0.005)
    assert dm.contact_forces["knee_contact"].casting_mesh == "tibia_implant"
    lig = next(iter(dm.ligaments.values()))
    assert lig.linear_stiffness > 0 and lig.slack_length > 0 and len(lig.path.points) >= 2


def test_dm_default_pose_matches_opensim(dm, dm_dir):
    ref = json.loads((dm_dir / "default_pose.json").read_text())
    poses = body_transforms(dm, default_coordinates(dm))
    worst_t = worst_r = 0.0
    for name, T_ref in ref["frames"].items():
        T_ref = np.asarray(T_ref)
        T = frame_transform(dm, name if name.startswith("/") else f"/bodyset/{name}", poses=poses)
        worst_t = max(worst_t, float(np.abs(T[:3, 3] - T_ref[:3, 3]).max()))
        worst_r = max(worst_r, _rotation_angle(T[:3, :3], T_ref[:3, :3]))
    assert worst_t < 1e-6, worst_t
    assert worst_r < 1e-6, worst_r


def test_dm_mesh_frames_match_the_reference(dm, dm_dir):
    ref = json.loads((dm_dir / "default_pose.json").read_text())["mesh_frames"]
    frames = {g.mesh_file: g.frame for b in dm.bodies.values() for g in b.geometry if g.mesh_file}
    frames.update({m.mesh_file: m.frame for m in dm.contact_meshes.values()})
    for mesh, frame in ref.items():
        assert frames[mesh] == frame, mesh
        assert (dm_dir / "geometry" / mesh).is_file(), mesh


def test_dm_kinematics_sweep_is_vectorised_and_finite(dm):
    q0 = default_coordinates(dm)
    flex = np.linspace(0.0, 1.5, 16)
    batch = body_transforms(dm, {**q0, "knee_flex_r": flex})
    assert batch["tibia_r"].shape == (16, 4, 4)
    one = body_transforms(dm, {**q0, "knee_flex_r": flex[5]})
    assert np.allclose(batch["tibia_r"][5], one["tibia_r"], atol=1e-14)
    # flexing the knee turns the tibia by exactly the flexion change (about the femoral z axis,
    # conjugated by the fixed ab/adduction and rotation), moves the foot, and leaves the femur
    assert np.allclose(batch["femur_r"], batch["femur_r"][0])
    assert abs(_rotation_angle(batch["tibia_r"][0][:3, :3], batch["tibia_r"][-1][:3, :3]) - 1.5) < 1e-12
    assert np.linalg.norm(batch["talus_r"][-1][:3, 3] - batch["talus_r"][0][:3, 3]) > 0.2
    markers = marker_positions(dm, q0)
    assert markers.shape == (64, 3) and np.all(np.isfinite(markers))
    pts, active = path_point_positions(dm, next(iter(dm.ligaments.values())).path, q0)
    assert np.all(np.isfinite(pts)) and active.all()


def test_dm_stand_alone_files(dm, dm_dir):
    markers = parse_marker_set(dm_dir / "DM_markers.xml", dm)
    assert len(markers) == 72 and all(m.body in dm.bodies or m.body == "ground" for m in markers.values())
    reserves = parse_force_set(dm_dir / "DM_reserve_actuators.xml", dm)
    assert len(reserves) == 49 and {r.type for r in reserves.values()} == {"CoordinateActuator"}


def test_lenhart_parses(lenhart):
    s = lenhart.summary()
    print(json.dumps(s))
    assert s["bodies"] == 25 and s["coordinates"] == 52
    assert s["muscles"] == 44 and s["ligaments"] == 76
    assert s["wrap_objects"] == 39 and s["markers"] == 39
    assert s["contact_meshes"] == 3 and s["contact_forces"] == 2
    assert lenhart.skipped == []
    assert lenhart.joints["knee_r"].child_body == "tibia_proximal_r"
    cart = lenhart.contact_meshes["tibia_cartilage"]
    assert cart.use_variable_thickness and cart.elastic_modulus == 5e6
    poses = body_transforms(lenhart, default_coordinates(lenhart))
    assert all(np.all(np.isfinite(T)) for T in poses.values())
    # welded bodies follow their partners exactly
    rel = np.linalg.inv(poses["tibia_proximal_r"]) @ poses["tibia_r"]
    assert np.allclose(rel[:3, :3], np.eye(3), atol=1e-12)
