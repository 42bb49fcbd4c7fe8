"""Phantom CT from closed meshes: occupancy against analytic volumes, HU layout, noise, errors."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from kneeflow.errors import InputError
from kneeflow.imaging.phantom import (MATERIALS, Material, grid_around, mesh_occupancy, phantom_ct,
                                      run_phantom_ct)
from kneeflow.imaging.volume import Volume, load_volume

R_M = 10e-3
H_M = 0.5e-3


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(subdivisions=5, radius=R_M)


def _skew_rotation(deg=20.0):
    axis = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    return Rotation.from_rotvec(np.deg2rad(deg) * axis).as_matrix()


def _voxel_volume(affine):
    return abs(np.linalg.det(affine[:3, :3]))


def _unit_grid(n=21, origin_mm=-10.0):
    """1 mm grid whose voxel centres sit at integer millimetres."""
    affine = np.diag([1e-3, 1e-3, 1e-3, 1.0])
    affine[:3, 3] = origin_mm * 1e-3
    return affine, (n, n, n)


def test_sphere_volume_axis_aligned(sphere):
    affine, shape = grid_around([sphere], H_M, 2e-3)
    occ = mesh_occupancy(sphere, affine, shape, supersample=3)
    assert occ.dtype == np.float32 and occ.shape == shape
    assert occ.sum(dtype=np.float64) * _voxel_volume(affine) == pytest.approx(sphere.volume, rel=5e-3)


def test_sphere_volume_oblique_grid(sphere):
    rot = _skew_rotation(20.0)
    affine, shape = grid_around([sphere], H_M, 2e-3, rotation=rot)
    assert np.allclose(affine[:3, :3], rot * H_M)
    assert np.abs(affine[:3, :3] - np.diag(np.diag(affine[:3, :3]))).max() > 0.1 * H_M
    occ = mesh_occupancy(sphere, affine, shape, supersample=3)
    assert occ.sum(dtype=np.float64) * _voxel_volume(affine) == pytest.approx(sphere.volume, rel=5e-3)


def test_occupancy_range_inside_outside(sphere):
    affine, shape = grid_around([sphere], H_M, 2e-3)
    occ = mesh_occupancy(sphere, affine, shape)
    assert occ.min() >= 0.0 and occ.max() <= 1.0
    centres = Volume(occ, affine).index_to_world(np.indices(shape).reshape(3, -1).T)
    r = np.linalg.norm(centres, axis=1).reshape(shape)
    assert np.all(occ[r < R_M - 1.0e-3] == 1.0)
    assert np.all(occ[r > R_M + 1.0e-3] == 0.0)
    partial = occ[(occ > 0) & (occ < 1)]
    assert partial.size > 0
    assert np.all(np.abs(r[(occ > 0) & (occ < 1)] - R_M) < 1.0e-3)


@pytest.mark.parametrize("supersample", [2, 4])
def test_box_on_voxel_centres_gives_exact_fractions(supersample):
    affine, shape = _unit_grid()
    box = trimesh.creation.box(extents=[8e-3, 6e-3, 4e-3])  # faces on voxel centres
    occ = mesh_occupancy(box, affine, shape, supersample=supersample)
    # x in [-4, 4] mm -> i 6..14, y in [-3, 3] -> j 7..13, z in [-2, 2] -> k 8..12
    assert occ[10, 10, 10] == 1.0
    assert occ[6, 10, 10] == pytest.approx(0.5, abs=1e-6)   # face
    assert occ[10, 10, 12] == pytest.approx(0.5, abs=1e-6)   # face normal to the ray axis
    assert occ[6, 7, 10] == pytest.approx(0.25, abs=1e-6)   # edge
    assert occ[6, 7, 8] == pytest.approx(0.125, abs=1e-6)   # corner
    assert occ[5, 10, 10] == 0.0 and occ[10, 10, 13] == 0.0
    assert occ.sum(dtype=np.float64) == pytest.approx(8 * 6 * 4, abs=1e-4)


def test_partial_volume_exact_along_ray_axis():
    affine, shape = _unit_grid()
    box = trimesh.creation.box(extents=[8e-3, 6e-3, 4e-3])
    box.apply_translation([0.0, 0.0, -0.3e-3])  # z faces at -2.3 and 1.7 mm
    occ = mesh_occupancy(box, affine, shape, supersample=2)
    assert occ[10, 10, 8] == pytest.approx(0.8, abs=1e-6)
    assert occ[10, 10, 7] == pytest.approx(0.0, abs=1e-6)   # voxel [-3.5, -2.5] mm: outside
    assert occ[10, 10, 12] == pytest.approx(0.2, abs=1e-6)
    assert occ[10, 10, 9:12].tolist() == [1.0, 1.0, 1.0]


def test_bone_sphere_has_cortical_shell_and_cancellous_core(sphere):
    affine, shape = grid_around([sphere], H_M, 4e-3)
    vol = phantom_ct([(sphere, MATERIALS["bone"])], affine, shape, psf_sigma_m=0.0, noise_hu=0.0)
    assert isinstance(vol, Volume) and vol.data.dtype == np.float32 and vol.shape == shape
    centre = np.round(vol.world_to_index([[0.0, 0.0, 0.0]])[0]).astype(int)
    just_inside = np.round(vol.world_to_index([[0.0, 0.0, R_M - 0.6e-3]])[0]).astype(int)
    deep_shell = np.round(vol.world_to_index([[R_M - 1.0e-3, 0.0, 0.0]])[0]).astype(int)
    assert vol.data[tuple(centre)] == pytest.approx(300.0, abs=1.0)
    assert vol.data[tuple(just_inside)] == pytest.approx(1200.0, abs=1.0)
    assert vol.data[tuple(deep_shell)] == pytest.approx(1200.0, abs=1.0)
    assert vol.data[0, 0, 0] == -1000.0
    cancellous = np.round(vol.world_to_index([[0.0, R_M - 2.5e-3, 0.0]])[0]).astype(int)
    assert vol.data[tuple(cancellous)] == pytest.approx(300.0, abs=1.0)


def test_later_structures_replace_earlier_ones(sphere):
    affine, shape = grid_around([sphere], H_M, 2e-3)
    core = trimesh.creation.icosphere(subdivisions=3, radius=4e-3)
    vol = phantom_ct([(sphere, MATERIALS["soft_tissue"]), (core, MATERIALS["metal"])], affine, shape,
                     psf_sigma_m=0.0, noise_hu=0.0)
    centre = tuple(np.round(vol.world_to_index([[0.0, 0.0, 0.0]])[0]).astype(int))
    mid = tuple(np.round(vol.world_to_index([[7e-3, 0.0, 0.0]])[0]).astype(int))
    assert vol.data[centre] == pytest.approx(3000.0)
    assert vol.data[mid] == pytest.approx(40.0)


def test_noise_level_and_determinism(sphere):
    affine, shape = grid_around([sphere], H_M, 4e-3)
    structures = [(sphere, MATERIALS["bone"])]
    a = phantom_ct(structures, affine, shape, seed=3)
    b = phantom_ct(structures, affine, shape, seed=3)
    c = phantom_ct(structures, affine, shape, seed=4)
    assert np.array_equal(a.data, b.data)
    assert not np.array_equal(a.data, c.data)
    flat = a.data[:6, :6, :]  # background corner, far from the sphere
    assert flat.std() == pytest.approx(20.0, rel=0.1)
    assert flat.mean() == pytest.approx(-1000.0, abs=3.0)


def test_psf_blurs_edges(sphere):
    affine, shape = grid_around([sphere], H_M, 4e-3)
    sharp = phantom_ct([(sphere, MATERIALS["metal"])], affine, shape, psf_sigma_m=0.0, noise_hu=0.0)
    blurred = phantom_ct([(sphere, MATERIALS["metal"])], affine, shape, psf_sigma_m=1e-3, noise_hu=0.0)
    # blurring keeps the integral (mode 'nearest' with a flat background) and lowers the peak gradient
    assert blurred.data.sum(dtype=np.float64) == pytest.approx(sharp.data.sum(dtype=np.float64), rel=1e-4)
    grad = lambda d: np.abs(np.diff(d, axis=2)).max()
    assert grad(blurred.data) < 0.6 * grad(sharp.data)


def test_open_mesh_is_an_input_error(sphere):
    open_mesh = sphere.copy()
    open_mesh.update_faces(open_mesh.triangles_center[:, 2] < 0.7 * R_M)  # cut off the +z cap
    affine, shape = grid_around([sphere], H_M, 2e-3)
    with pytest.raises(InputError, match="odd number of times"):
        mesh_occupancy(open_mesh, affine, shape)


def test_single_missing_face_drops_few_rays_with_a_warning(sphere):
    mesh = sphere.copy()
    top = int(np.argmax(mesh.triangles_center[:, 2]))
    mesh.update_faces(np.arange(len(mesh.faces)) != top)
    affine, shape = grid_around([sphere], H_M, 2e-3)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        occ = mesh_occupancy(mesh, affine, shape, supersample=4)
    assert any("odd number of surface crossings" in str(w.message) for w in caught)
    assert occ.sum(dtype=np.float64) * _voxel_volume(affine) == pytest.approx(sphere.volume, rel=5e-3)


def test_bad_inputs_are_input_errors(sphere):
    with pytest.raises(InputError, match="spacing_m"):
        grid_around([sphere], 0.0, 1e-3)
    with pytest.raises(InputError, match="rotation"):
        grid_around([sphere], H_M, 1e-3, rotation=2 * np.eye(3))
    affine, shape = grid_around([sphere], H_M, 1e-3)
    with pytest.raises(InputError, match="supersample"):
        mesh_occupancy(sphere, affine, shape, supersample=0)
    with pytest.raises(InputError, match="cortical_thickness_m"):
        Material("bad", hu=0.0, cortical_hu=1000.0, cortical_thickness_m=-1.0)


def test_run_phantom_ct_writes_int16_nifti(tmp_path, sphere):
    mesh_path = tmp_path / "ball.stl"
    sphere.export(mesh_path)
    pose = np.eye(4)
    pose[:3, 3] = [5e-3, 0.0, 0.0]
    pose_path = tmp_path / "pose.json"
    pose_path.write_text(json.dumps({"matrix": pose.tolist()}))
    out = tmp_path / "ct.nii.gz"
    summary = run_phantom_ct([(str(mesh_path), "bone", str(pose_path))], out, spacing_m=1e-3,
                             margin_m=5e-3, rotation_deg=(0, 0, 30), psf_sigma_m=0.0, noise_hu=0.0)
    vol = load_volume(out, expected_units="mm")
    assert vol.data.dtype == np.int16
    assert list(vol.shape) == summary["shape"]
    assert np.allclose(vol.affine_m, np.array(summary["affine_m"]), atol=1e-9)
    centre = tuple(np.round(vol.world_to_index([[5e-3, 0.0, 0.0]])[0]).astype(int))
    assert vol.data[centre] == 300
    assert vol.data.min() == -1000
    entry = summary["structures"][0]
    assert entry["material"] == "bone" and entry["repair"]["output_faces"] == len(sphere.faces)
    assert entry["occupied_volume_m3"] == pytest.approx(sphere.volume, rel=2e-2)
    assert {"occupancy_s", "cortical_s", "save_s", "total_s"} <= set(summary["timings_s"])
    json.dumps(summary)  # JSON-ready


def test_run_phantom_ct_unknown_material(tmp_path, sphere):
    mesh_path = tmp_path / "ball.stl"
    sphere.export(mesh_path)
    with pytest.raises(InputError) as info:
        run_phantom_ct([(str(mesh_path), "titanium", "")], tmp_path / "ct.nii.gz")
    message = str(info.value)
    assert "mesh 1 material" in message and "'bone'" in message and "'titanium'" in message
    assert not (tmp_path / "ct.nii.gz").exists()


def test_run_phantom_ct_mesh_in_millimetres_names_the_units_option(tmp_path, sphere):
    mesh_path = tmp_path / "ball_mm.stl"
    sphere.copy().apply_scale(1000.0).export(mesh_path)         # 20 mm radius written in mm
    with pytest.raises(InputError, match=r"mesh 1 units: expected coordinates in 'm' \(as given: phantom-ct "
                                         r"--units\).*suggests millimetres"):
        run_phantom_ct([(str(mesh_path), "bone", "")], tmp_path / "ct.nii.gz")
    assert not (tmp_path / "ct.nii.gz").exists()


def test_point_to_surface_distance_on_sliver_mesh_is_exact():
    """A box of 12 long triangles: distances equal the analytic ones (no centroid bias)."""
    import trimesh

    from kneeflow.segment.qc import point_to_surface_distance

    box = trimesh.creation.box(extents=(0.2, 0.02, 0.02))
    points = np.array([[0.05, 0.0, 0.013], [-0.09, 0.015, 0.0], [0.0, 0.0, 0.0], [0.12, 0.0, 0.0]])
    expected = np.array([0.003, 0.005, 0.01, 0.02])
    np.testing.assert_allclose(point_to_surface_distance(points, box), expected, atol=1e-9)
