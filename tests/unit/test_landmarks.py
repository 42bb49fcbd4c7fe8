"""Knee landmarks and joint frames from bone/implant meshes (kneeflow.segment.landmarks)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from kneeflow.errors import InputError
from kneeflow.segment.landmarks import KneeLandmarks, knee_landmarks

MM = 1e-3
BONES = ["Femur", "Tibia", "Patella", "Fibula"]
IMPLANTS = ["Femoral_Component_decimated", "Tibial_Tray_decimated"]

#: An oblique "scan" orientation: arbitrary rotation and offset of every mesh.
OBLIQUE = np.eye(4)
OBLIQUE[:3, :3] = Rotation.from_rotvec([1.1, -0.7, 2.3]).as_matrix()
OBLIQUE[:3, 3] = [0.30, -0.10, 0.70]
MIRROR_Z = np.diag([1.0, 1.0, -1.0, 1.0])


def angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def numbers(landmarks: KneeLandmarks) -> np.ndarray:
    """Every number of the landmarks, in a fixed order."""
    lm = landmarks
    return np.concatenate([np.ravel(lm.femur_frame), np.ravel(lm.tibia_frame), lm.condyle_axis_point,
                           lm.condyle_axis_direction, [lm.condyle_radius_m, lm.condyle_fit_rms_m],
                           lm.medial_epicondyle, lm.lateral_epicondyle, lm.knee_centre,
                           lm.tibial_plateau_centre, lm.tibial_plateau_normal])


def moved(meshes: dict, transform: np.ndarray) -> dict:
    return {k: m.copy().apply_transform(transform) for k, m in meshes.items()}


def run(meshes: dict, side="right", implants=True) -> KneeLandmarks:
    extra = [meshes[k] for k in IMPLANTS] if implants else []
    return knee_landmarks(*[meshes[k] for k in BONES], side, *extra)


# ----------------------------------------------------------------------------- DM (real data)

@pytest.fixture(scope="module")
def dm(dm_dir):
    """DM knee meshes placed in OpenSim ground at the default pose, and the ground frames."""
    pose = json.loads((dm_dir / "default_pose.json").read_text())
    frames = {k: np.array(v, dtype=float) for k, v in pose["frames"].items()}

    def frame(name):
        return frames[name] if name in frames else frames[name.rsplit("/", 1)[-1]]

    meshes = {}
    for name in BONES + IMPLANTS:
        mesh = trimesh.load(str(dm_dir / "geometry" / f"{name}.stl"), force="mesh")
        meshes[name] = mesh.apply_transform(frame(pose["mesh_frames"][f"{name}.stl"]))
    return meshes, {k: frame(k) for k in ("femur_r", "tibia_r", "/bodyset/femur_r/femur_implant",
                                          "/bodyset/tibia_r/tibia_implant")}


@pytest.mark.realdata
def test_dm_frames_agree_with_opensim_body_frames(dm):
    meshes, frames = dm
    lm = run(meshes)
    femur_r, tibia_r, implant = frames["femur_r"], frames["tibia_r"], frames["/bodyset/femur_r/femur_implant"]
    # measured: femur X 2.9, Y 3.1, Z 1.0 deg from femur_r; Z 0.05 deg from the implant frame's ML axis
    assert angle_deg(lm.femur_frame[:3, 2], femur_r[:3, 2]) < 5.0
    assert angle_deg(lm.femur_frame[:3, 1], femur_r[:3, 1]) < 5.0
    assert angle_deg(lm.femur_frame[:3, 0], femur_r[:3, 0]) < 5.0
    assert min(angle_deg(lm.condyle_axis_direction, s * implant[:3, 2]) for s in (1, -1)) < 1.0
    # measured: tibia X 2.1, Y 2.1, Z 0.6 deg from tibia_r
    for axis in range(3):
        assert angle_deg(lm.tibia_frame[:3, axis], tibia_r[:3, axis]) < 5.0
    # the tray top: normal 0.3 deg from the tray frame's Y (which has a 5.0 deg posterior slope
    # relative to tibia_r), centre ~1.5 mm from the tray frame origin
    tray = frames["/bodyset/tibia_r/tibia_implant"]
    assert angle_deg(lm.tibial_plateau_normal, tray[:3, 1]) < 1.0
    assert np.linalg.norm(lm.tibial_plateau_centre - tray[:3, 3]) < 3 * MM
    # frames are proper rotations with the documented origins
    for f in (lm.femur_frame, lm.tibia_frame):
        assert np.allclose(f[:3, :3].T @ f[:3, :3], np.eye(3), atol=1e-12)
        assert np.linalg.det(f[:3, :3]) == pytest.approx(1.0)
    assert np.allclose(lm.femur_frame[:3, 3], lm.knee_centre)
    assert np.allclose(lm.tibia_frame[:3, 3], lm.tibial_plateau_centre)
    # plausible anatomy: epicondylar width, condyle radius and fit, lateral epicondyle on the right
    width = np.linalg.norm(lm.lateral_epicondyle - lm.medial_epicondyle)
    assert 0.070 < width < 0.110
    assert 0.015 < lm.condyle_radius_m < 0.035 and lm.condyle_fit_rms_m < 0.5 * MM
    assert (lm.lateral_epicondyle - lm.medial_epicondyle) @ lm.condyle_axis_direction > 0.06
    assert 0.0 < (lm.knee_centre - lm.tibial_plateau_centre) @ lm.tibia_frame[:3, 1] < 0.06
    json.dumps(lm.to_dict())


@pytest.mark.realdata
def test_dm_bones_only_gives_consistent_axes(dm):
    """Without implants (the DM bones are resected, so this is a rough check): same directions."""
    meshes, frames = dm
    lm = run(meshes, implants=False)
    # measured: femur Z 1.3, Y 3.2 deg; tibia Y 2.1 deg
    assert angle_deg(lm.femur_frame[:3, 2], frames["femur_r"][:3, 2]) < 5.0
    assert angle_deg(lm.femur_frame[:3, 1], frames["femur_r"][:3, 1]) < 5.0
    assert angle_deg(lm.tibia_frame[:3, 1], frames["tibia_r"][:3, 1]) < 5.0


@pytest.mark.realdata
def test_dm_invariant_under_oblique_scan_orientation(dm):
    meshes, _ = dm
    reference = run(meshes)
    oblique = run(moved(meshes, OBLIQUE)).transformed(np.linalg.inv(OBLIQUE))
    assert np.abs(numbers(oblique) - numbers(reference)).max() < 1e-6


@pytest.mark.realdata
def test_dm_mirrored_is_a_left_knee(dm):
    meshes, _ = dm
    right = run(meshes)
    left = run(moved(meshes, MIRROR_Z), side="left")
    m = MIRROR_Z[:3, :3]
    assert left.side == "left"
    assert np.allclose(left.knee_centre, m @ right.knee_centre, atol=1e-6)
    assert np.allclose(left.lateral_epicondyle, m @ right.lateral_epicondyle, atol=1e-6)
    assert np.allclose(left.medial_epicondyle, m @ right.medial_epicondyle, atol=1e-6)
    # +Z still points to the subject's right: mirrored and negated
    assert np.allclose(left.condyle_axis_direction, -(m @ right.condyle_axis_direction), atol=1e-6)
    assert np.allclose(left.femur_frame[:3, 1], m @ right.femur_frame[:3, 1], atol=1e-6)
    assert np.allclose(left.femur_frame[:3, 0], m @ right.femur_frame[:3, 0], atol=1e-6)
    with pytest.raises(InputError, match="side"):
        run(meshes, side="left")


# ----------------------------------------------------------------------------- synthetic knee

def _cylinder(radius, p0, p1, sections=96, ring_spacing=None) -> trimesh.Trimesh:
    """Closed cylinder from p0 to p1 with rings every ``ring_spacing`` m along its length."""
    p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    length = float(np.linalg.norm(p1 - p0))
    n = max(int(np.ceil(length / ring_spacing)), 1) if ring_spacing else 1
    z = np.linspace(0.0, length, n + 1)
    profile = np.vstack([[0.0, 0.0], np.column_stack([np.full(n + 1, radius), z]), [0.0, length]])
    mesh = trimesh.creation.revolve(profile, sections=sections)  # about +Z from the origin
    align = trimesh.geometry.align_vectors([0, 0, 1], (p1 - p0) / length)
    align[:3, 3] = p0
    return mesh.apply_transform(align)


def build_synthetic_knee() -> dict:
    """A right knee from primitives in anatomical axes (X anterior, Y superior, Z right).

    Condyles: a cylinder of radius 20 mm about the Z axis through (0, 20 mm, 0), 80 mm long, with
    6 mm epicondylar bumps on its ends; femoral shaft along Y; tibia with an elliptical plateau
    (AP 50 mm, ML 76 mm) whose top is at y = -25 mm; patella anterior; fibula lateral (+Z).
    """
    condyles = _cylinder(0.020, [0, 0.020, -0.040], [0, 0.020, 0.040], sections=192, ring_spacing=0.002)
    bumps = [trimesh.creation.icosphere(subdivisions=3, radius=0.006).apply_translation([0, 0.020, s * 0.040])
             for s in (-1, 1)]
    shaft = _cylinder(0.012, [0, 0.020, 0], [0, 0.420, 0])
    femur = trimesh.boolean.union([condyles, shaft, *bumps], engine="manifold")
    plateau = _cylinder(1.0, [0, -0.035, 0], [0, -0.025, 0], sections=128)
    plateau.vertices *= [0.025, 1.0, 0.038]
    tibia = trimesh.boolean.union([plateau, _cylinder(0.010, [0, -0.400, 0], [0, -0.030, 0])],
                                  engine="manifold")
    patella = trimesh.creation.icosphere(subdivisions=3, radius=0.012).apply_translation([0.035, 0.030, 0.0])
    fibula = _cylinder(0.006, [-0.010, -0.380, 0.045], [-0.010, -0.045, 0.045])
    meshes = {"Femur": femur, "Tibia": tibia, "Patella": patella, "Fibula": fibula}
    for name, mesh in meshes.items():
        assert mesh.is_watertight and mesh.volume > 0, name
    return meshes


@pytest.fixture(scope="module")
def synthetic_knee() -> dict:
    return build_synthetic_knee()


def _check_synthetic(lm: KneeLandmarks, to_world=np.eye(4)):
    back = lm.transformed(np.linalg.inv(to_world))
    assert back.condyle_radius_m == pytest.approx(0.020, abs=0.05 * MM)
    assert back.condyle_fit_rms_m < 0.05 * MM
    assert np.allclose(back.condyle_axis_direction, [0, 0, 1], atol=1e-3)
    assert np.allclose(back.knee_centre, [0, 0.020, 0], atol=0.1 * MM)
    assert np.allclose(back.lateral_epicondyle, [0, 0.020, 0.046], atol=0.2 * MM)
    assert np.allclose(back.medial_epicondyle, [0, 0.020, -0.046], atol=0.2 * MM)
    assert np.allclose(back.femur_frame[:3, :3], np.eye(3), atol=1e-3)
    assert np.allclose(back.tibia_frame[:3, :3], np.eye(3), atol=1e-3)
    assert np.allclose(back.tibial_plateau_centre, [0, -0.025, 0], atol=0.1 * MM)
    assert np.allclose(back.tibial_plateau_normal, [0, 1, 0], atol=1e-6)


def test_synthetic_knee_landmarks(synthetic_knee):
    lm = knee_landmarks(*[synthetic_knee[k] for k in BONES], "right")
    _check_synthetic(lm)
    d = lm.to_dict()
    assert "metres" in d["units"] and d["side"] == "right"
    json.dumps(d)


def test_synthetic_knee_oblique_scan(synthetic_knee):
    lm = knee_landmarks(*[moved(synthetic_knee, OBLIQUE)[k] for k in BONES], "right")
    _check_synthetic(lm, OBLIQUE)
    reference = knee_landmarks(*[synthetic_knee[k] for k in BONES], "right")
    assert np.abs(numbers(lm.transformed(np.linalg.inv(OBLIQUE))) - numbers(reference)).max() < 1e-6


def test_bad_inputs_raise_clear_errors(synthetic_knee):
    bones = [synthetic_knee[k] for k in BONES]
    with pytest.raises(InputError, match="side: expected 'right' or 'left'"):
        knee_landmarks(*bones, "both")
    with pytest.raises(InputError, match="side"):
        knee_landmarks(*bones, "left")  # the fibula is on the right: a right knee
    with pytest.raises(InputError, match="patella"):
        knee_landmarks(bones[0], bones[1], "patella.stl", bones[3], "right")
    with pytest.raises(InputError, match="femoral_component"):
        knee_landmarks(*bones, "right", femoral_component=trimesh.Trimesh())
