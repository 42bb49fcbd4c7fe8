"""The knee's fast path evaluators on DM.osim against the shared OpenSim path evaluator.

* the vectorised single-wrap paths (DM's MCL, capsule, patellar tendon, quadriceps, gastrocnemius
  over ellipsoids and cylinders) give PathSet's lengths;
* a frozen path (tangent points held on their surface's body) has the exact length at its freeze
  pose and, there, OpenSim's virtual-work derivative (``moment_arms(method="opensim")``).
"""

import numpy as np
import pytest

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def dm_knee(dm_dir):
    from kneeflow.knee.model import knee_from_osim

    return knee_from_osim(dm_dir / "DM.osim", contact="none")


def _batch(knee, flexion, rows):
    from kneeflow.knee.fastpaths import secondary_values

    posture = knee.coordinate_matrix(0.0, knee.default_secondary()[None])[0]
    poses = knee.fast_poses(secondary_values(knee.osim, posture, knee.secondary, knee.flexion, flexion, rows),
                            len(rows))
    return poses, knee.coordinate_matrix(flexion, rows)


@pytest.mark.parametrize("flexion_deg", [0.0, 35.0, 90.0])
def test_frozen_paths_match_lengths_and_virtual_work_moment_arms(dm_knee, flexion_deg):
    from kneeflow.ms.paths import moment_arms

    knee = dm_knee
    assert knee.fast_ligaments.wrap and not knee.fast_ligaments.other    # every wrapping DM strand is single-wrap
    rng = np.random.default_rng(int(flexion_deg))
    scale = np.r_[0.02, 0.02, 1e-3, 1e-3, 1e-3, 0.05, 0.02, 0.02, 2e-3, 2e-3, 2e-3]
    q = knee.default_secondary() + rng.normal(0, 1, 11) * scale
    h = 1e-6
    rows = np.vstack([q, q + np.repeat(np.eye(11), 2, 0) * np.tile([h, -h], 11)[:, None]])
    flexion = np.deg2rad(flexion_deg)
    poses, Q = _batch(knee, flexion, rows)
    for fast, pathset in ((knee.fast_ligaments, knee.ligament_paths), (knee.fast_muscles, knee.muscle_paths)):
        exact = pathset.lengths(Q[:1])[0]
        lengths, frozen = fast.freeze(poses, Q)
        np.testing.assert_allclose(lengths, exact, atol=1e-12)
        frozen_lengths = frozen.lengths(poses)
        np.testing.assert_allclose(frozen_lengths[0], exact, atol=1e-12)
        derivative = (frozen_lengths[1::2] - frozen_lengths[2::2]) / (2 * h)
        arms, _ = moment_arms(knee.osim, Q[:1], paths=pathset.paths, muscle_names=pathset.names,
                              coordinate_names=knee.secondary)
        np.testing.assert_allclose(derivative, -arms[0].T, atol=1e-8)


def test_families_frozen_together_equal_frozen_apart(dm_knee):
    """One wrap call for ligaments and muscles (the solver's) gives the paths of separate calls."""
    from kneeflow.knee.fastpaths import freeze_together

    knee = dm_knee
    rng = np.random.default_rng(7)
    q = knee.default_secondary() + rng.normal(0, 1, 11) * np.r_[0.02, 0.02, 1e-3, 1e-3, 1e-3, 0.05, 0.02, 0.02,
                                                                   2e-3, 2e-3, 2e-3]
    poses, Q = _batch(knee, np.deg2rad(50.0), q[None])
    together = freeze_together([knee.fast_ligaments, knee.fast_muscles], poses, Q, [None, None], [None, None],
                               knee.fast_wrapping)
    for (lengths, frozen), fast in zip(together, (knee.fast_ligaments, knee.fast_muscles)):
        apart_lengths, apart = fast.freeze(poses, Q)
        np.testing.assert_array_equal(lengths, apart_lengths)
        np.testing.assert_array_equal(frozen.lengths(poses), apart.lengths(poses))
