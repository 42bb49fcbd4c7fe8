"""Rigid registration of implant CAD to a segmented-metal surface (kneeflow.segment.register)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy import ndimage
from scipy.spatial.transform import Rotation

from kneeflow.errors import InputError
from kneeflow.segment.register import (RegistrationResult, icp, initial_pose_from_principal_axes,
                                       pose_error, register_component)

MM = 1e-3
DEG = np.pi / 180


def rigid(rotvec, translation) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    pose[:3, 3] = translation
    return pose


#: A known CAD-to-image pose (large rotation, off-origin).
TRUE_POSE = rigid([0.3, -0.5, 0.8], [0.10, -0.20, 0.05])


def perturbation(mm=5.0, deg=5.0, axis=(1.0, -1.0, 1.0), direction=(1.0, 1.0, -1.0)) -> np.ndarray:
    """A rigid perturbation of ``deg`` about ``axis`` (through the origin) and ``mm`` along ``direction``."""
    axis = np.asarray(axis) / np.linalg.norm(axis)
    direction = np.asarray(direction) / np.linalg.norm(direction)
    return rigid(deg * DEG * axis, mm * MM * direction)


def perturbed_about(centre, mm=5.0, deg=5.0) -> np.ndarray:
    """Perturbation rotating about ``centre`` (so the rotation does not add translation there)."""
    p = perturbation(mm, deg)
    shift = np.eye(4)
    shift[:3, 3] = centre
    back = np.eye(4)
    back[:3, 3] = -np.asarray(centre)
    rot = np.eye(4)
    rot[:3, :3] = p[:3, :3]
    move = np.eye(4)
    move[:3, 3] = p[:3, 3]
    return move @ shift @ rot @ back


def smoothed_noisy_copy(mesh: trimesh.Trimesh, pose: np.ndarray, noise_m=0.05 * MM, seed=3):
    """Target: Laplacian-family (Taubin, non-shrinking) smoothed copy with vertex noise, moved by pose."""
    target = mesh.copy()
    trimesh.smoothing.filter_taubin(target, iterations=5)
    target.vertices = target.vertices + np.random.default_rng(seed).normal(0.0, noise_m, target.vertices.shape)
    target.apply_transform(pose)
    return target


def asymmetric_part() -> trimesh.Trimesh:
    """An L-shaped plate with an off-centre peg: distinct principal moments and no symmetry."""
    plate = trimesh.creation.box(extents=[0.070, 0.040, 0.008])
    arm = trimesh.creation.box(extents=[0.014, 0.040, 0.020],
                               transform=trimesh.transformations.translation_matrix([0.028, 0.0, 0.013]))
    peg = trimesh.creation.cylinder(radius=0.005, height=0.024, sections=48,
                                    transform=trimesh.transformations.translation_matrix([-0.015, 0.008, 0.012]))
    part = trimesh.boolean.union([plate, arm, peg], engine="manifold")
    assert part.is_watertight
    return part


def ct_like_surface(mesh: trimesh.Trimesh, pitch=0.5 * MM, sigma=0.5 * MM) -> trimesh.Trimesh:
    """What segmentation gives: voxel-centre occupancy, Gaussian blur, marching cubes at 0.5."""
    from skimage import measure

    lo = mesh.bounds[0] - 6 * pitch
    n = np.ceil((mesh.bounds[1] - lo + 6 * pitch) / pitch).astype(int)
    tri = (mesh.triangles - lo) / pitch - 0.5  # continuous indices of voxel centres
    imin, imax = np.ceil(tri[:, :, 0].min(1)).astype(int), np.floor(tri[:, :, 0].max(1)).astype(int)
    jmin, jmax = np.ceil(tri[:, :, 1].min(1)).astype(int), np.floor(tri[:, :, 1].max(1)).astype(int)
    ni, nj = np.maximum(imax - imin + 1, 0), np.maximum(jmax - jmin + 1, 0)
    cnt = ni * nj
    t = np.repeat(np.arange(len(tri)), cnt)
    off = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    ci, cj = imin[t] + off // nj[t], jmin[t] + off % nj[t]
    a, b, c = tri[t, 0], tri[t, 1], tri[t, 2]
    d = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        l1 = ((b[:, 1] - c[:, 1]) * (ci - c[:, 0]) + (c[:, 0] - b[:, 0]) * (cj - c[:, 1])) / d
        l2 = ((c[:, 1] - a[:, 1]) * (ci - c[:, 0]) + (a[:, 0] - c[:, 0]) * (cj - c[:, 1])) / d
    l3 = 1 - l1 - l2
    hit = (d != 0) & (l1 >= 0) & (l2 >= 0) & (l3 >= 0)
    z = (l1 * a[:, 2] + l2 * b[:, 2] + l3 * c[:, 2])[hit]
    ci, cj = ci[hit], cj[hit]
    order = np.lexsort((z, cj, ci))
    ci, cj, z = ci[order], cj[order], z[order]
    key = ci * n[1] + cj
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    occ = np.zeros(n, dtype=bool)
    ks = np.arange(n[2])
    for s, e in zip(starts, np.r_[starts[1:], len(key)]):
        if (e - s) % 2 == 0:  # parity fill along k
            occ[ci[s], cj[s]] = np.searchsorted(z[s:e], ks) % 2 == 1
    blurred = ndimage.gaussian_filter(occ.astype(float), sigma / pitch)
    verts, faces, _, _ = measure.marching_cubes(blurred, 0.5)
    return trimesh.Trimesh((verts + 0.5) * pitch + lo, faces)  # winding left as marching cubes gives it


@pytest.fixture(scope="module")
def femoral_component(dm_dir):
    return trimesh.load(str(dm_dir / "geometry" / "Femoral_Component_decimated.stl"), force="mesh")


# ----------------------------------------------------------------------------- real implant CAD

@pytest.mark.realdata
def test_icp_femoral_component_smoothed_noisy_target(femoral_component):
    cad = femoral_component
    target = smoothed_noisy_copy(cad, TRUE_POSE)
    start = perturbed_about(TRUE_POSE[:3, :3] @ cad.center_mass + TRUE_POSE[:3, 3]) @ TRUE_POSE
    e0 = pose_error(start, TRUE_POSE, cad)
    assert e0["rotation_deg"] == pytest.approx(5.0, abs=1e-6)
    assert e0["translation_m"] == pytest.approx(5 * MM, abs=1e-9)
    result = icp(cad, target, start)
    err = pose_error(result.pose, TRUE_POSE, cad)
    assert isinstance(result, RegistrationResult) and result.converged
    assert err["translation_m"] <= 0.1 * MM, err
    assert err["rotation_deg"] <= 0.1, err
    assert result.rms_m < 0.1 * MM and result.p95_m < 0.3 * MM


@pytest.mark.realdata
def test_icp_femoral_component_ct_like_target(femoral_component):
    """Marching cubes of a blurred 0.5 mm voxel mask (rounded edges, inward winding as given)."""
    cad = femoral_component
    moved = cad.copy()
    moved.apply_transform(TRUE_POSE)
    target = ct_like_surface(moved)
    start = perturbation() @ TRUE_POSE
    result = icp(cad, target, start)
    err = pose_error(result.pose, TRUE_POSE, cad)
    assert result.converged
    assert err["translation_m"] <= 0.1 * MM, err  # brief: <= 0.5 mm; measured ~0.01 mm
    assert err["rotation_deg"] <= 0.1, err  # brief: <= 0.5 deg; measured ~0.02 deg


@pytest.mark.realdata
def test_register_component_femoral_component_without_initial_pose(femoral_component):
    cad = femoral_component
    target = smoothed_noisy_copy(cad, TRUE_POSE)
    result = register_component(cad, target)
    err = pose_error(result.pose, TRUE_POSE, cad)
    assert err["translation_m"] <= 0.1 * MM, err
    assert err["rotation_deg"] <= 0.1, err


# ----------------------------------------------------------------------------- synthetic, no data

def test_icp_synthetic_part_recovers_pose():
    cad = asymmetric_part()
    target = cad.copy()
    target.vertices = target.vertices + np.random.default_rng(5).normal(0.0, 0.05 * MM, target.vertices.shape)
    target.apply_transform(TRUE_POSE)
    result = icp(cad, target, perturbation() @ TRUE_POSE, n_samples=3000)
    err = pose_error(result.pose, TRUE_POSE, cad)
    assert result.converged
    assert err["translation_m"] <= 0.1 * MM, err
    assert err["rotation_deg"] <= 0.1, err


def test_register_component_synthetic_part_finds_pose_from_scratch():
    cad = asymmetric_part()
    moments = np.sort(cad.principal_inertia_components)
    assert np.diff(moments).min() > 0.1 * moments.max()  # distinct principal moments
    true = rigid([2.0, -1.2, 0.4], [0.05, 0.30, -0.10])
    target = cad.copy()
    target.apply_transform(true)
    target.invert()  # inside-out winding (as marching cubes may give) must not matter
    candidates = initial_pose_from_principal_axes(cad, target)
    assert len(candidates) == 4
    for pose in candidates:
        assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
        assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3))
    best_start = min(pose_error(p, true, cad)["rotation_deg"] for p in candidates)
    assert best_start < 1.0
    result = register_component(cad, target, n_samples=2000)
    err = pose_error(result.pose, true, cad)
    assert err["translation_m"] <= 0.01 * MM, err
    assert err["rotation_deg"] <= 0.01, err
    assert result.rms_m < 1e-6


def test_icp_is_deterministic():
    cad = asymmetric_part()
    target = cad.copy()
    target.apply_transform(TRUE_POSE)
    a = icp(cad, target, perturbation() @ TRUE_POSE, n_samples=1000, seed=11)
    b = icp(cad, target, perturbation() @ TRUE_POSE, n_samples=1000, seed=11)
    assert np.array_equal(a.pose, b.pose) and a.rms_m == b.rms_m and a.iterations == b.iterations


def test_pose_error_known_values():
    cad = asymmetric_part()
    c = cad.center_mass
    shift = rigid([0.0, 0.0, 0.0], [0.003, -0.004, 0.0])
    e = pose_error(shift @ TRUE_POSE, TRUE_POSE, cad)
    assert e["translation_m"] == pytest.approx(0.005)
    assert e["rotation_rad"] == pytest.approx(0.0, abs=1e-12)
    spin = perturbed_about(TRUE_POSE[:3, :3] @ c + TRUE_POSE[:3, 3], mm=0.0, deg=2.0)
    e = pose_error(spin @ TRUE_POSE, TRUE_POSE, cad)
    assert e["rotation_deg"] == pytest.approx(2.0)
    assert e["translation_m"] == pytest.approx(0.0, abs=1e-12)


def test_bad_inputs_raise_clear_errors():
    cad = asymmetric_part()
    with pytest.raises(InputError, match="initial_pose"):
        icp(cad, cad, np.eye(3))
    with pytest.raises(InputError, match="initial_pose.*rigid"):
        icp(cad, cad, np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(InputError, match="trim_fraction"):
        icp(cad, cad, np.eye(4), trim_fraction=0.0)
    with pytest.raises(InputError, match="target"):
        icp(cad, "not a mesh", np.eye(4))
