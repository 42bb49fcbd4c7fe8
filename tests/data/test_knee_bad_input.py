"""Bad knee input, one clear message each (DM.osim with altered copies of its meshes in tmp)."""

import os

import numpy as np
import pytest
import trimesh

from kneeflow.errors import InputError

pytestmark = pytest.mark.realdata


def _geometry_with(tmp_path, dm_dir, name, change):
    """A geometry folder linking DM's files, with ``name`` replaced by ``change(mesh)``."""
    folder = tmp_path / "geometry"
    folder.mkdir()
    for f in (dm_dir / "geometry").iterdir():
        if f.name != name:
            os.symlink(f, folder / f.name)
    mesh = trimesh.load(dm_dir / "geometry" / name, process=False)
    change(mesh).export(folder / name)
    return folder


def _moved(mesh):
    mesh.apply_translation([0.0, -0.06, 0.0])
    return mesh


def _flipped(mesh):
    mesh.invert()
    return mesh


def test_contact_meshes_outside_the_joint_region(dm_dir, tmp_path):
    from kneeflow.knee.model import knee_from_osim

    folder = _geometry_with(tmp_path, dm_dir, "Tibial_Insert_contact.stl", _moved)
    with pytest.raises(InputError, match="contact knee_contact.*joint region"):
        knee_from_osim(dm_dir / "DM.osim", geometry_dir=folder)


def test_inward_facing_normals(dm_dir, tmp_path):
    from kneeflow.knee.model import knee_from_osim

    folder = _geometry_with(tmp_path, dm_dir, "Tibial_Insert_contact.stl", _flipped)
    with pytest.raises(InputError, match="knee_contact normals.*inside out"):
        knee_from_osim(dm_dir / "DM.osim", geometry_dir=folder)


@pytest.fixture(scope="module")
def dm_knee(dm_dir):
    from kneeflow.knee.model import knee_from_osim

    return knee_from_osim(dm_dir / "DM.osim", contact="none")


def test_ligament_attached_outside_its_bone(dm_knee, dm_dir):
    from kneeflow.knee.validate import check_ligament_attachments

    point = dm_knee.osim.ligaments["MCLs1"].path.points[0]
    original = point.location.copy()
    try:
        point.location = original + np.array([0.0, 0.0, -0.04])     # 40 mm medial, off the femur
        with pytest.raises(InputError, match=r"ligament attachments.*MCLs1 on femur_r"):
            check_ligament_attachments(dm_knee, [dm_dir / "geometry"])
    finally:
        point.location = original
    assert "femur_r" in check_ligament_attachments(dm_knee, [dm_dir / "geometry"])["checked_bodies"]


def test_unreachable_prescribed_flexion(dm_knee):
    from kneeflow.knee.simulate import laxity_test

    with pytest.raises(InputError, match=r"prescribed knee_flex_r.*unreachable"):
        laxity_test(dm_knee, "anterior_drawer", 170.0, [0.0, 50.0])


def test_non_convergence_reports_the_residual(dm_knee):
    from kneeflow.knee.equilibrium import EquilibriumError, EquilibriumSettings, solve_equilibrium

    with pytest.raises(EquilibriumError, match=r"did not converge at flexion 30.00 deg: largest residual .* on "):
        solve_equilibrium(dm_knee, np.deg2rad(30.0), settings=EquilibriumSettings(max_iterations=1))


def test_a_mesh_missing_from_the_geometry_folder_is_noted(dm_dir, tmp_path):
    """--geometry lacking one contact mesh: the mesh next to the model is used, and said so
    (an assumption in qc.json and a log warning; it was silent)."""
    from kneeflow.knee.model import knee_from_osim

    folder = tmp_path / "geometry"
    folder.mkdir()
    for f in (dm_dir / "geometry").iterdir():
        if f.name != "Tibial_Insert_contact.stl":
            os.symlink(f, folder / f.name)
    knee = knee_from_osim(dm_dir / "DM.osim", contact="ef", geometry_dir=folder)
    notes = [a for a in knee.validation["assumptions"] if "not in the geometry folder" in a]
    assert notes == [f"Tibial_Insert_contact.stl: not in the geometry folder {folder}, taken from {dm_dir / 'geometry'}"]
    complete = knee_from_osim(dm_dir / "DM.osim", contact="ef", geometry_dir=dm_dir / "geometry")
    assert not [a for a in complete.validation["assumptions"] if "not in the geometry folder" in a]


def _holed(mesh):
    """The mesh with its lowest fifth of faces (by height) removed: an open shell, beyond repair."""
    height = mesh.triangles_center[:, 1]
    mesh.update_faces(height > np.quantile(height, 0.2))
    return mesh


def test_open_insert_solid_is_named(dm_dir, tmp_path):
    """Finite-element contact on an insert whose solid is open: the message names the open solid
    (it blamed the contact mesh, saying no closed mesh carried it)."""
    from kneeflow.knee.model import knee_from_osim

    folder = _geometry_with(tmp_path, dm_dir, "Tibial_Insert_decimated.stl", _holed)
    with pytest.raises(InputError, match=r"^Tibial_Insert_decimated.stl: contact: knee_contact: fe: .* carries the "
                                         r"contact surface Tibial_Insert_contact.stl .*Tibial_Insert_decimated.stl, "
                                         r"which carries it, is not a closed solid: open boundaries of \["):
        knee_from_osim(dm_dir / "DM.osim", contact={"knee_contact": "fe", "default": "ef"}, geometry_dir=folder)
