"""The optional Tikhonov term of solve_ik (pull towards the previous frame's pose)."""
import numpy as np

from kneeflow.ms.inverse_kinematics import solve_ik

from test_inverse_kinematics import _full, _trajectory, _trial, leg, leg_path  # noqa: F401  (fixtures)


def _cost_is_the_marker_objective(result) -> bool:
    """The reported cost is sum w |x - m|^2 over the markers (no Tikhonov term)."""
    w = np.array([result.weights[n] for n in result.marker_names])
    return np.allclose(result.cost, np.nansum(w * result.marker_error ** 2, axis=1), rtol=1e-9, atol=1e-15)


def test_tikhonov_zero_is_the_default_and_exact(leg):
    trial = _trial(leg, _full(leg, _trajectory(6)))
    a = solve_ik(leg, trial)
    b = solve_ik(leg, trial, tikhonov=0.0)
    assert np.array_equal(a.q, b.q)
    # the reported cost is the marker objective: sum w |x - m|^2
    assert _cost_is_the_marker_objective(a)


def test_tikhonov_small_keeps_fit_and_reports_marker_cost_only(leg):
    traj = _trajectory(8)
    trial = _trial(leg, _full(leg, traj))
    ref = solve_ik(leg, trial)
    res = solve_ik(leg, trial, tikhonov=1e-8)
    # exact synthetic markers: a tiny pull changes neither the pose nor the fit noticeably
    assert res.marker_rms.max() < 1e-5
    assert np.abs(res.q - ref.q).max() < 1e-3
    assert _cost_is_the_marker_objective(res)


def test_tikhonov_large_lags_behind_the_motion(leg):
    traj = _trajectory(8)
    trial = _trial(leg, _full(leg, traj))
    ref = solve_ik(leg, trial)
    res = solve_ik(leg, trial, tikhonov=10.0)
    # a strong pull towards the previous frame trades marker fit for smaller frame-to-frame steps
    step = lambda r: np.abs(np.diff(r.q[:, [r.coordinate_names.index(c) for c in r.free_coordinates]], axis=0)).sum()
    assert step(res) < step(ref)
    assert np.nanmean(res.marker_rms) > np.nanmean(ref.marker_rms)
