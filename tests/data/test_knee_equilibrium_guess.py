"""The equilibrium of activation-driven muscles does not depend on where the solve starts.

The muscles' tensions (activation x force-length-velocity curves, rigid tendon) are held fixed
while Newton works and re-evaluated at each converged pose until that pose's own tensions leave it
in equilibrium. Before, they were those of the starting pose: on the demo knee, re-solving from a
converged pose moved it by up to 5 deg of patellar flexion, and frame-by-frame kinematics zig-zagged
with the warm start's extrapolation error (AP 0.8 mm, IE 0.8 deg between starting rules).
"""

import numpy as np
import pytest

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def dm_knee(dm_dir):
    from kneeflow.knee.model import knee_from_osim

    return knee_from_osim(dm_dir / "DM.osim", contact="ef")


def _activation_loads(knee, activation=0.1):
    from kneeflow.knee.equilibrium import KneeLoads

    return KneeLoads(muscle_activation={m: activation for m in knee.muscles}, gravity=True)


def _rotational(knee):
    return np.array([knee.osim.coordinates[c].motion_type == "rotational" for c in knee.secondary])


def test_a_converged_pose_is_a_fixed_point_and_other_starts_reach_it(dm_knee):
    from kneeflow.knee.equilibrium import solve_equilibrium

    knee = dm_knee
    assert knee.muscles, "DM.osim's knee should carry muscles"
    loads = _activation_loads(knee)
    flexion = np.deg2rad(40.0)
    first = solve_equilibrium(knee, flexion, None, loads)
    rotational = _rotational(knee)
    # a start off by 2 deg / 1.5 mm in every secondary coordinate (patella included)
    offset = np.where(rotational, np.deg2rad(2.0), 1.5e-3) * np.where(np.arange(len(first.q)) % 2, 1.0, -1.0)
    again = solve_equilibrium(knee, flexion, first.q, loads)
    elsewhere = solve_equilibrium(knee, flexion, first.q + offset, loads)
    for other in (again, elsewhere):
        assert other.converged
        difference = np.abs(other.q - first.q)
        assert np.all(difference[rotational] < np.deg2rad(0.05)), np.rad2deg(difference[rotational])
        assert np.all(difference[~rotational] < 0.02e-3), difference[~rotational] * 1e3


def test_held_tensions_are_those_of_the_solved_pose(dm_knee):
    from kneeflow.knee.equilibrium import solve_equilibrium

    knee = dm_knee
    loads = _activation_loads(knee)
    state = solve_equilibrium(knee, np.deg2rad(40.0), None, loads)
    activation = 0.1
    gain, passive = knee.muscle_model.force_coefficients(state.muscle_length_m[None, :])
    at_pose = activation * gain[0] + passive[0]
    assert np.allclose(state.muscle_force_n, at_pose, rtol=0, atol=1e-9 + 1e-12 * np.abs(at_pose).max())
