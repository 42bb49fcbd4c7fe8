"""Data-driven: the segmentation stage on a CT-like volume of the real DM knee (coarser, smaller).

The full-resolution figures (0.5 mm, +-155 mm) come from ``benchmarks/segmentation_dm.py``;
this test runs the same code on a 0.8 mm volume of +-70 mm around the joint line so it
fits in the suite, with limits scaled to the voxel size.
"""
import json
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def dm_segmentation(dm_dir, repo, tmp_path_factory):
    sys.path.insert(0, str(repo / "benchmarks"))
    import segmentation_dm

    from kneeflow.segment.stage import run_segment

    work = tmp_path_factory.mktemp("dm")
    volume = segmentation_dm.build_dm_phantom(work, 0.8e-3, (8.0, -12.0, 17.0), 0.07, seed=1)
    cad = {name: str(work / "cad" / f"{name}.stl") for name in segmentation_dm.METAL_FILES}
    qc = run_segment(work / "ct.nii.gz", work / "out", cad_paths=cad, reference_dir=work / "reference",
                     side="right")
    return work, qc, volume


def test_all_structures_found_closed(dm_segmentation):
    work, qc, _ = dm_segmentation
    for name in ("femur", "tibia", "patella", "fibula", "femoral_component", "tibial_tray"):
        assert qc["structures"][name]["watertight"], name
        assert (work / "out" / "meshes" / f"{name}.stl").is_file()


def test_surface_distances_subvoxel(dm_segmentation):
    _, qc, _ = dm_segmentation
    for name in ("femur", "tibia", "patella", "fibula"):
        distance = qc["structures"][name]["surface_distance_to_reference"]
        assert distance["mean_mm"] < 0.3, (name, distance)
        assert distance["p95_mm"] < 0.8, (name, distance)


def test_implants_placed_automatically(dm_segmentation):
    _, qc, _ = dm_segmentation
    for name in ("femoral_component", "tibial_tray"):
        error = qc["pose_error_to_reference"][name]
        # 0.5 mm / 0.5 deg at 0.5 mm voxels (benchmark); scaled to 0.8 mm voxels here
        assert error["translation_mm"] < 0.8 and error["rotation_deg"] < 0.8, (name, error)


def test_landmarks_match_opensim_frames(dm_segmentation, dm_dir):
    work, _, _ = dm_segmentation
    landmarks = json.loads((work / "out" / "segmentation" / "landmarks.json").read_text())
    pose = json.loads((dm_dir / "default_pose.json").read_text())
    femur_frame = np.asarray(landmarks["femur_frame"]["matrix"])
    opensim_femur = np.asarray(pose["frames"]["femur_r"])
    # only the condyle (flexion) axis Z here: the long axes need the >= 150 mm of shaft of the
    # benchmark volume, which reports all three axes
    for axis in (2,):
        cosine = float(femur_frame[:3, axis] @ opensim_femur[:3, axis])
        assert np.degrees(np.arccos(np.clip(cosine, -1, 1))) < 5.0, axis


def test_provenance_recorded(dm_segmentation):
    work, _, _ = dm_segmentation
    qc = json.loads((work / "out" / "segmentation" / "qc.json").read_text())
    assert qc["provenance"]["kneeflow_version"]
    assert len(qc["provenance"]["inputs"]["image"]["sha256"]) == 64
