"""The plausibility guard of equilibrium sequences (kneeflow.knee.simulate): a converged frame far
from the last one is re-approached in sub-steps, and the quasi-static path kept where it differs.

A stand-in solver with two wells: from a guess within 2 deg-equivalent of the branch
q = 0.1 x flexion it returns the branch, from farther it lands in a neighbouring well 0.3 rad
away (as Newton did on the demo FE knee's internal rotation at 5 deg of flexion)."""
from types import SimpleNamespace

import numpy as np
import pytest

from kneeflow.knee import simulate

WELL_RAD = 0.3


def _knee():
    return SimpleNamespace(secondary=["rot"], osim=SimpleNamespace(coordinates={"rot": SimpleNamespace(motion_type="rotational")}))


def _state(flexion, q):
    return SimpleNamespace(flexion_rad=flexion, q=np.array([q]), frozen_paths=None, path_defect=None, iterations=1,
                           path_updates=0, residual=np.zeros(1), converged=True)


@pytest.fixture
def two_wells(monkeypatch):
    snap = {"from_rad": np.inf}                      # past this flexion only the far well exists (a real snap)

    def solve(knee, flexion, guess, loads, settings, frozen_paths=None, path_defect=None, raise_on_failure=True):
        branch = 0.1 * flexion
        near = guess is not None and abs(float(guess[0]) - branch) < 0.1 * np.deg2rad(2.0)
        return _state(flexion, branch + (WELL_RAD if (not near or flexion > snap["from_rad"]) else 0.0))

    monkeypatch.setattr(simulate, "solve_equilibrium", solve)
    return snap


def test_a_jump_to_a_neighbouring_well_is_re_approached_and_the_path_kept(two_wells, caplog):
    flexion = np.deg2rad([0.0, 5.0, 10.0])
    with caplog.at_level("WARNING", logger="kneeflow.knee"):
        result = simulate._solve_sequence(_knee(), "trial", flexion, [None] * 3, [{}] * 3, None,
                                          q_start=np.array([0.0]))
    q = np.array([s.q[0] for s in result.states])
    np.testing.assert_allclose(q, 0.1 * flexion)                  # the branch at every frame, not the far well
    # frame 2's direct solve starts from frame 1's solution and jumps; frame 3's guess, extrapolated
    # through the kept path, lies on the branch
    assert caplog.text.count("the direct solve jumped") == 1 and "trial frame 2" in caplog.text


def test_without_the_guard_the_stand_in_lands_in_the_far_well(two_wells, monkeypatch):
    """The stand-in does what the guard is for: the direct solves jump (so the test above can fail)."""
    monkeypatch.setattr(simulate, "_implausible_step", lambda *args: False)
    flexion = np.deg2rad([0.0, 5.0])
    result = simulate._solve_sequence(_knee(), "trial", flexion, [None] * 2, [{}] * 2, None, q_start=np.array([0.0]))
    assert result.states[1].q[0] == pytest.approx(0.1 * flexion[1] + WELL_RAD)


def test_a_real_snap_is_kept(two_wells):
    """Where the sub-steps land in the far well too (the near well is gone), the jump is real."""
    two_wells["from_rad"] = np.deg2rad(3.0)
    flexion = np.deg2rad([0.0, 5.0])
    result = simulate._solve_sequence(_knee(), "trial", flexion, [None] * 2, [{}] * 2, None, q_start=np.array([0.0]))
    assert result.states[1].q[0] == pytest.approx(0.1 * flexion[1] + WELL_RAD)


def test_the_threshold_is_a_slope_per_flexion_step_plus_a_floor():
    slope, floor = np.array([simulate.PLAUSIBLE_SLOPE_ROTATION]), np.array([simulate.PLAUSIBLE_FLOOR_RAD])
    step = np.deg2rad(5.0)
    assert not simulate._implausible_step(np.array([np.deg2rad(5.9)]), np.zeros(1), step, slope, floor)
    assert simulate._implausible_step(np.array([np.deg2rad(6.1)]), np.zeros(1), step, slope, floor)
    assert simulate._implausible_step(np.array([np.deg2rad(-6.1)]), np.zeros(1), -step, slope, floor)
