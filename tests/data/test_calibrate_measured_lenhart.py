"""The Lenhart 2015 dynamic-MRI knee extension trials read as Grood & Suntay kinematics in the
model's joint frames (lenhart2015.osim): a seated flexion-extension between ~6 and ~50 deg with
millimetre tibial translations; the elastic trial's patellar record is flagged as implausible."""

import numpy as np
import pytest

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def lenhart_knee(lenhart_dir):
    from kneeflow.knee.model import knee_from_osim
    return lenhart_dir, knee_from_osim(lenhart_dir / "lenhart2015.osim", contact="none")


@pytest.mark.parametrize("trial", ["passive", "elastic"])
def test_dynamic_mri_trials(lenhart_knee, trial):
    from kneeflow.calibrate.measured import read_measured_kinematics

    folder, knee = lenhart_knee
    with pytest.warns(UserWarning, match="nRows"):          # the files' headers undercount their rows
        m = read_measured_kinematics(folder / "dynamic_mri" / f"{trial}_body_transformations.sto", knee)
    assert m.n_frames == 60
    flexion = np.rad2deg(m.flexion_rad)
    assert 3 < flexion.min() < 15 and 40 < flexion.max() < 55
    for name in ("lateral_translation_m", "anterior_translation_m", "superior_translation_m"):
        assert np.abs(m.tibiofemoral[name]).max() < 0.006
    assert np.rad2deg(np.abs(m.tibiofemoral["internal_rotation_rad"])).max() < 8
    if trial == "passive":
        assert not m.warnings
        assert np.ptp(np.rad2deg(m.patellofemoral["flexion_rad"])) > 20     # the patella follows flexion
    else:
        assert any("pf_internal_rotation_rad" in w for w in m.warnings)


def test_model_pose_from_measured_coordinates_reproduces_the_measured_tibia(lenhart_knee):
    """The knee_r coordinates equal the GS angles (same frames and rotation order), so posing the
    model at the measured rotations and the translations of the measured relative pose puts its
    tibia exactly where the measurement has it."""
    from kneeflow.calibrate.measured import read_measured_kinematics
    from kneeflow.ms.motion_io import read_storage

    folder, knee = lenhart_knee
    path = folder / "dynamic_mri" / "passive_body_transformations.sto"
    with pytest.warns(UserWarning):
        m = read_measured_kinematics(path, knee)
        table = read_storage(path)
    k = 20
    T = {b: np.array([table.column(f"{b}_T{i}{j}")[k] for i in range(1, 5) for j in range(1, 5)]).reshape(4, 4)
         for b in (knee.femur, knee.tibia)}
    measured_rel = np.linalg.inv(T[knee.femur]) @ T[knee.tibia]
    # the joint's translations are along the parent (femoral) frame axes
    rel_frames = np.linalg.inv(knee.femur_frame) @ measured_rel @ knee.tibia_frame
    coords = dict(zip(knee.tibiofemoral, [m.tibiofemoral["adduction_rad"][k], m.tibiofemoral["internal_rotation_rad"][k],
                                          *rel_frames[:3, 3]]))
    q = knee.coordinate_matrix(m.flexion_rad[k], np.array([[coords.get(c, knee.osim.coordinates[c].default_value)
                                                             for c in knee.secondary]]))
    poses = knee.poses(q)
    model_rel = np.linalg.inv(poses[knee.femur][0]) @ poses[knee.tibia][0]
    # the file's rotations are orthonormal to ~1e-6 only, so the angles read from them reproduce
    # the pose to that level (a frame or order mix-up would err by ~0.1)
    np.testing.assert_allclose(model_rel, measured_rel, atol=1e-5)
