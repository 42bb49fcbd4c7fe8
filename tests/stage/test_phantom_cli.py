"""`kneeflow phantom-ct`: a CT-like volume from closed meshes with a material each."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import trimesh

from kneeflow.imaging.volume import load_volume


def test_phantom_ct_from_meshes(tmp_path):
    bone = trimesh.creation.icosphere(subdivisions=4, radius=0.012)
    metal = trimesh.creation.box(extents=(0.01, 0.01, 0.01))
    metal.apply_translation((0.02, 0.0, 0.0))
    bone.export(tmp_path / "bone.stl")
    metal.export(tmp_path / "metal.stl")
    kneeflow = Path(sys.executable).parent / "kneeflow"
    run = subprocess.run([str(kneeflow), "-q", "phantom-ct", "--mesh", f"{tmp_path / 'bone.stl'}:bone",
                          "--mesh", f"{tmp_path / 'metal.stl'}:metal", "--out", str(tmp_path / "ct.nii.gz"),
                          "--spacing-mm", "0.5", "--margin-mm", "5", "--rotation-deg", "10", "0", "20",
                          "--noise-hu", "0"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    volume = load_volume(tmp_path / "ct.nii.gz", expected_units="mm")
    assert not np.allclose(volume.affine_m[:3, :3], np.diag(np.diag(volume.affine_m[:3, :3])))  # oblique
    centre = np.round(volume.world_to_index(np.zeros((1, 3)))[0]).astype(int)
    metal_centre = np.round(volume.world_to_index(np.array([[0.02, 0, 0]]))[0]).astype(int)
    assert abs(float(volume.data[tuple(centre)]) - 300) < 30          # cancellous bone
    assert abs(float(volume.data[tuple(metal_centre)]) - 3000) < 50   # metal


def test_phantom_ct_unknown_material(tmp_path):
    trimesh.creation.box(extents=(0.01, 0.01, 0.01)).export(tmp_path / "box.stl")
    kneeflow = Path(sys.executable).parent / "kneeflow"
    run = subprocess.run([str(kneeflow), "phantom-ct", "--mesh", f"{tmp_path / 'box.stl'}:granite",
                          "--out", str(tmp_path / "ct.nii.gz")], capture_output=True, text=True)
    assert run.returncode == 2
    assert "granite" in run.stderr and "bone" in run.stderr
    assert not (tmp_path / "ct.nii.gz").exists()
