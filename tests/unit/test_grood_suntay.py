"""Grood & Suntay coordinates: round trips, clinical signs, independence from the common frame."""

import numpy as np
import pytest

from kneeflow.knee.kinematics import GS_COLUMNS, grood_suntay_coordinates, grood_suntay_pose


def _random_pose(rng):
    from scipy.spatial.transform import Rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.normal(scale=0.3, size=3)
    return T


@pytest.mark.parametrize("side", ["right", "left"])
def test_round_trip_pose_coordinates_pose(side):
    rng = np.random.default_rng(1)
    for _ in range(50):
        gs = np.array([rng.uniform(-0.2, 2.4), rng.uniform(-0.3, 0.3), rng.uniform(-0.6, 0.6),
                       rng.normal(scale=0.005), rng.normal(scale=0.01), rng.uniform(-0.05, 0.0)])
        femur = _random_pose(rng)
        tibia = grood_suntay_pose(gs, femur, side=side)
        back = grood_suntay_coordinates(femur, tibia, side=side).as_array()
        np.testing.assert_allclose(back, gs, atol=1e-12)
        np.testing.assert_allclose(grood_suntay_pose(back, femur, side=side), tibia, atol=1e-12)


def test_vectorised_over_frames_matches_single():
    rng = np.random.default_rng(2)
    femur = np.stack([_random_pose(rng) for _ in range(5)])
    tibia = np.stack([_random_pose(rng) for _ in range(5)])
    many = grood_suntay_coordinates(femur, tibia).as_array()
    for i in range(5):
        np.testing.assert_allclose(many[i], grood_suntay_coordinates(femur[i], tibia[i]).as_array(), atol=1e-12)


def test_clinical_signs_right_knee():
    # flexion: the distal tibia moves posteriorly (-X) when the knee flexes
    tibia = grood_suntay_pose([0.5, 0, 0, 0, 0, 0])
    assert (tibia[:3, :3] @ [0, -1, 0])[0] < 0
    # adduction (varus): the distal tibia moves medially (-Z on the right)
    tibia = grood_suntay_pose([0, 0.1, 0, 0, 0, 0])
    assert (tibia[:3, :3] @ [0, -1, 0])[2] < 0
    # internal rotation: the tibia's anterior (X) turns medially (-Z on the right)
    tibia = grood_suntay_pose([0, 0, 0.2, 0, 0, 0])
    assert (tibia[:3, :3] @ [1, 0, 0])[2] < 0
    # anterior translation at zero rotation is +X
    tibia = grood_suntay_pose([0, 0, 0, 0, 0.004, 0])
    np.testing.assert_allclose(tibia[:3, 3], [0.004, 0, 0])


def test_left_knee_mirrors_right():
    # a right-knee pose mirrored through the sagittal (XY) plane has the same clinical coordinates
    rng = np.random.default_rng(3)
    gs = np.array([0.7, 0.05, 0.2, 0.003, 0.006, -0.02])
    right = grood_suntay_pose(gs, side="right")
    M = np.diag([1.0, 1.0, -1.0, 1.0])
    left = M @ right @ M
    np.testing.assert_allclose(grood_suntay_coordinates(np.eye(4), left, side="left").as_array(), gs, atol=1e-12)


def test_translations_are_independent_of_rotation_order_of_frames():
    gs = grood_suntay_coordinates(np.eye(4), grood_suntay_pose([1.2, 0.1, -0.3, 0.002, -0.005, -0.03]))
    assert tuple(GS_COLUMNS) == tuple(gs.__dataclass_fields__)
    assert gs.superior_translation_m == pytest.approx(-0.03)
