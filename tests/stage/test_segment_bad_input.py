"""Bad input to the segmentation stage: one clear message, nothing partial left behind."""
import subprocess
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import trimesh

from kneeflow.errors import InputError
from kneeflow.meshio import load_mesh, repair_closed_mesh
from kneeflow.segment.stage import run_segment


def _write_nifti(path, data, affine=None, units="mm"):
    image = nib.Nifti1Image(data, np.diag([0.5, 0.5, 0.5, 1.0]) if affine is None else affine)
    image.header.set_xyzt_units(units, "sec")
    nib.save(image, str(path))
    return path


@pytest.fixture()
def small_ct(tmp_path):
    data = np.full((12, 12, 12), 40, np.int16)
    data[3:9, 3:9, 3:9] = 1000
    return _write_nifti(tmp_path / "ct.nii.gz", data)


def _assert_nothing_written(out_dir: Path):
    leftovers = [p for p in out_dir.rglob("*") if p.is_file()] if out_dir.exists() else []
    assert leftovers == [], f"partial outputs left: {leftovers}"


def test_missing_image(tmp_path):
    with pytest.raises(InputError, match=r"nope\.nii\.gz: image: expected an existing NIfTI file"):
        run_segment(tmp_path / "nope.nii.gz", tmp_path / "out")
    _assert_nothing_written(tmp_path / "out")


def test_corrupt_image(tmp_path):
    bad = tmp_path / "corrupt.nii.gz"
    bad.write_bytes(b"\x1f\x8b this is not a NIfTI volume at all")
    with pytest.raises(InputError, match=r"corrupt\.nii\.gz: image: expected a readable NIfTI"):
        run_segment(bad, tmp_path / "out")
    _assert_nothing_written(tmp_path / "out")


def test_image_units_disagree_with_config(tmp_path):
    data = np.zeros((8, 8, 8), np.int16)
    path = _write_nifti(tmp_path / "metres.nii.gz", data, affine=np.diag([5e-4, 5e-4, 5e-4, 1]), units="meter")
    with pytest.raises(InputError, match=r"header xyzt_units: expected spatial units 'mm' as set in config"):
        run_segment(path, tmp_path / "out", config_section={"image_units": "mm"})
    _assert_nothing_written(tmp_path / "out")


def _table(tmp_path, rows):
    path = tmp_path / "labels.tsv"
    path.write_text("value\tname\n" + "".join(f"{v}\t{n}\n" for v, n in rows))
    return path


def test_label_map_shape_mismatch(tmp_path, small_ct):
    labels = _write_nifti(tmp_path / "labels.nii.gz", np.ones((11, 12, 12), np.uint8))
    with pytest.raises(InputError, match=r"label map shape: expected the image's shape \(12, 12, 12\)"):
        run_segment(small_ct, tmp_path / "out", labels_path=labels,
                    label_table_path=_table(tmp_path, [(1, "femur")]))
    _assert_nothing_written(tmp_path / "out")


def test_label_map_affine_mismatch(tmp_path, small_ct):
    labels = _write_nifti(tmp_path / "labels.nii.gz", np.ones((12, 12, 12), np.uint8),
                          affine=np.diag([0.6, 0.5, 0.5, 1.0]))
    with pytest.raises(InputError, match=r"label map affine: expected the image's voxel-to-world affine"):
        run_segment(small_ct, tmp_path / "out", labels_path=labels,
                    label_table_path=_table(tmp_path, [(1, "femur")]))
    _assert_nothing_written(tmp_path / "out")


def test_empty_label(tmp_path, small_ct):
    data = np.zeros((12, 12, 12), np.uint8)
    data[3:9, 3:9, 3:9] = 1
    labels = _write_nifti(tmp_path / "labels.nii.gz", data)
    with pytest.raises(InputError, match=r"label 3 \('patella'\): expected at least one voxel .*found an empty label"):
        run_segment(small_ct, tmp_path / "out", labels_path=labels,
                    label_table_path=_table(tmp_path, [(1, "femur"), (3, "patella")]))
    _assert_nothing_written(tmp_path / "out")


def test_labels_left_out_are_warned_in_the_log(tmp_path, small_ct, caplog):
    """A label the table names outside the knee's structures, and a missing tibia: warnings in the
    log (they were notes inside qc.json only)."""
    import logging

    data = np.zeros((12, 12, 12), np.uint8)
    data[3:9, 3:9, 3:6] = 1
    data[3:9, 3:9, 6:9] = 2
    labels = _write_nifti(tmp_path / "labels.nii.gz", data)
    with caplog.at_level(logging.WARNING, logger="kneeflow.segment"):
        run_segment(small_ct, tmp_path / "out", labels_path=labels,
                    label_table_path=_table(tmp_path, [(1, "femur"), (2, "kneecap_bone")]))
    messages = " ".join(r.getMessage() for r in caplog.records)
    assert "label 2 'kneecap_bone' is not a knee structure and was ignored" in messages
    assert "no tibia in the label map" in messages


def test_label_map_without_table(tmp_path, small_ct):
    labels = _write_nifti(tmp_path / "labels.nii.gz", np.ones((12, 12, 12), np.uint8))
    with pytest.raises(InputError, match=r"label table: expected a label-name table"):
        run_segment(small_ct, tmp_path / "out", labels_path=labels)


def _holed_box(tmp_path, n_faces_removed):
    mesh = trimesh.creation.box(extents=(0.04, 0.03, 0.02))
    mesh = mesh.subdivide().subdivide()
    keep = np.ones(len(mesh.faces), bool)
    keep[:n_faces_removed] = False
    holed = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
    path = tmp_path / f"holed_{n_faces_removed}.stl"
    holed.export(path)
    return path


def test_small_hole_in_cad_is_repaired_and_reported(tmp_path):
    mesh = load_mesh(_holed_box(tmp_path, 1))
    assert not mesh.is_watertight
    repaired, report = repair_closed_mesh(mesh)
    assert repaired.is_watertight
    assert report["filled_holes"] and "filled small holes" in report["actions"][0]
    assert repaired.volume == pytest.approx(0.04 * 0.03 * 0.02, rel=1e-6)


def test_large_hole_in_cad_is_an_error(tmp_path, small_ct):
    path = _holed_box(tmp_path, 60)
    with pytest.raises(InputError, match=r"CAD mesh 'femoral_component': expected a closed surface"):
        run_segment(small_ct, tmp_path / "out", cad_paths={"femoral_component": path})
    _assert_nothing_written(tmp_path / "out")


def test_cad_in_millimetres_when_config_says_metres(tmp_path, small_ct):
    mesh = trimesh.creation.box(extents=(60.0, 50.0, 70.0))  # millimetres
    path = tmp_path / "femoral_mm.stl"
    mesh.export(path)
    with pytest.raises(InputError, match=r"femoral_component' units: expected coordinates in 'm' \(as set in config: "
                                         r"segment\.cad_units\)"):
        run_segment(small_ct, tmp_path / "out", cad_paths={"femoral_component": path},
                    config_section={"cad_units": "m"})
    _assert_nothing_written(tmp_path / "out")


def test_corrupt_cad_is_not_taken_for_a_unit_error(tmp_path, small_ct):
    """A binary STL of garbage (coordinates up to ~1e38) is a corrupt file, not millimetres."""
    mesh = trimesh.creation.box(extents=(0.06, 0.05, 0.07))
    mesh.vertices[0] = [3.4e38, 0.0, 0.0]
    path = tmp_path / "garbage.stl"
    mesh.export(path)
    with pytest.raises(InputError, match=r"garbage\.stl: CAD mesh 'femoral_component': expected a valid triangle mesh "
                                         r".*a corrupt file or not a mesh"):
        run_segment(small_ct, tmp_path / "out", cad_paths={"femoral_component": path})
    _assert_nothing_written(tmp_path / "out")


def test_cli_prints_one_line_and_exits_2(tmp_path):
    kneeflow = Path(sys.executable).parent / "kneeflow"
    result = subprocess.run([str(kneeflow), "segment", str(tmp_path / "missing.nii.gz"), "--out",
                             str(tmp_path / "out")], capture_output=True, text=True)
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert lines == [f"kneeflow: error: {tmp_path / 'missing.nii.gz'}: image: expected an existing NIfTI "
                     "file (.nii or .nii.gz) (found no such file)"]
