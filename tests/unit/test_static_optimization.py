"""Static optimisation (OSQP, one QP per frame): analytic optimum, exact-QP agreement over
warm-started frames with changing moment arms and active bounds, reserves, volume weighting;
and the tibiofemoral contact force computed from its muscle forces (kneeflow.ms.joint_reactions)."""

import numpy as np
import pytest
from scipy.optimize import minimize

from kneeflow.errors import InputError
from kneeflow.ms.joint_reactions import tibiofemoral_reaction
from kneeflow.ms.muscle_model import muscle_volumes
from kneeflow.ms.static_optimization import solve_static_optimization


def exact_qp(w, M, b, lb, ub, x_start=None):
    """min sum w x^2 s.t. M x = b, lb <= x <= ub (w > 0), solved exactly by a primal-dual
    active-set iteration on the KKT conditions (bounds may be infinite). Returns x, lambda."""
    nv = len(w)
    if x_start is None:
        x_start = np.clip(np.zeros(nv), lb, ub)
    at_lo = np.isclose(x_start, lb, atol=1e-7)
    at_hi = np.isclose(x_start, ub, atol=1e-7) & ~at_lo
    for _ in range(200):
        free = ~(at_lo | at_hi)
        x = np.where(at_lo, lb, np.where(at_hi, ub, 0.0))
        Mf = M[:, free]
        rhs = b - M[:, ~free] @ x[~free]
        # 2 w_f x_f = Mf^T lam, Mf x_f = rhs  ->  (Mf W^-1 Mf^T / 2) lam = rhs
        S = (Mf / w[free]) @ Mf.T / 2.0
        lam = np.linalg.lstsq(S, rhs, rcond=None)[0]
        x[free] = (Mf.T @ lam) / (2.0 * w[free])
        g = 2.0 * w * x - M.T @ lam            # bound multipliers: >= 0 at lb, <= 0 at ub
        viol_lo = free & (x < lb - 1e-12)
        viol_hi = free & (x > ub + 1e-12)
        wrong_lo = at_lo & (g < -1e-10)
        wrong_hi = at_hi & (g > 1e-10)
        if not (viol_lo.any() or viol_hi.any() or wrong_lo.any() or wrong_hi.any()):
            assert np.allclose(M @ x, b, atol=1e-8)
            return x, lam
        # move the worst violator only (robust, finite)
        score = np.zeros(nv)
        score[viol_lo] = lb[viol_lo] - x[viol_lo]
        score[viol_hi] = x[viol_hi] - ub[viol_hi]
        score[wrong_lo] = -g[wrong_lo]
        score[wrong_hi] = g[wrong_hi]
        j = int(np.argmax(score))
        if viol_lo[j]:
            at_lo[j] = True
        elif viol_hi[j]:
            at_hi[j] = True
        else:
            at_lo[j] = at_hi[j] = False
    raise AssertionError("active-set iteration did not converge")


def slsqp(w, M, b, lb, ub):
    nv = len(w)
    res = minimize(lambda x: np.sum(w * x * x), np.clip(np.full(nv, 0.3), lb, ub),
                   jac=lambda x: 2 * w * x, method="SLSQP",
                   bounds=list(zip(np.where(np.isfinite(lb), lb, None), np.where(np.isfinite(ub), ub, None))),
                   constraints=[{"type": "eq", "fun": lambda x: M @ x - b, "jac": lambda x: M}],
                   options={"ftol": 1e-12, "maxiter": 1000})
    return res.x, bool(res.success)


def test_two_muscles_one_coordinate_analytic():
    n = 6
    r = np.zeros((n, 2, 1))
    r[:, 0, 0], r[:, 1, 0] = 0.045, 0.025
    G = np.tile([1200.0, 2500.0], (n, 1))
    tau = np.linspace(5.0, 60.0, n)[:, None]
    res = solve_static_optimization(r, G, np.zeros((n, 2)), tau)
    k = np.array([0.045 * 1200.0, 0.025 * 2500.0])
    expected = tau * k / np.sum(k ** 2)                 # a_i = tau r_i G_i / sum (r_j G_j)^2
    assert res.ok.all() and all(s == "solved" for s in res.status)
    assert np.allclose(res.activations, expected, rtol=0, atol=1e-6)
    assert np.allclose(res.muscle_forces, expected * G, atol=1e-3)
    assert np.allclose(res.objective, np.sum(expected ** 2, axis=1), atol=1e-9)
    assert not res.flagged.any()
    assert res.solve_time.shape == (n,) and np.all(res.solve_time > 0)


def _random_problem(seed=5, n=50, m=12, c=3):
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, n)
    base = rng.normal(0.0, 0.03, (m, c)) * (rng.random((m, c)) < 0.6)
    wobble = rng.normal(0.0, 0.01, (m, c))
    r = base[None] + wobble[None] * np.sin(2 * np.pi * t)[:, None, None]
    r[:, base == 0] = 0.0
    # moment arms that vanish in part of the motion (explicit zeros in the fixed pattern)
    r[: n // 3, 0, 0] = 0.0
    r[n // 2:, 5, 1] = 0.0
    G = rng.uniform(500.0, 2500.0, (m,))[None] * (0.8 + 0.2 * np.cos(2 * np.pi * t))[:, None]
    P = rng.uniform(0.0, 40.0, (n, m))
    # demand from a feasible activation pattern that saturates several muscles mid-motion
    a_true = rng.uniform(0.05, 0.5, (n, m))
    hi = slice(int(0.4 * n), int(0.64 * n))
    a_true[hi] = rng.uniform(0.9, 1.0, a_true[hi].shape)
    tau = np.einsum("nmc,nm->nc", r, a_true * G + P)
    return r, G, P, tau


def test_random_problems_match_exact_qp_with_warm_starts_and_active_bounds():
    r, G, P, tau = _random_problem()
    n, m, c = r.shape
    res = solve_static_optimization(r, G, P, tau)
    assert res.ok.all(), res.status
    n_upper = 0
    for i in range(n):
        M = r[i].T * G[i][None, :]
        b = tau[i] - r[i].T @ P[i]
        x_sq, sq_ok = slsqp(np.ones(m), M, b, np.zeros(m), np.ones(m))
        x_ref, _ = exact_qp(np.ones(m), M, b, np.zeros(m), np.ones(m), x_start=x_sq)
        assert np.allclose(res.activations[i], x_ref, rtol=0, atol=1e-5), i
        if sq_ok:                                     # SLSQP's own answer, where it converged
            assert np.allclose(res.activations[i], x_sq, rtol=0, atol=1e-4), i
        n_upper += bool(np.any(x_ref > 1 - 1e-6))
        assert res.at_upper_bound[i].any() == bool(np.any(x_ref > 1 - 1e-4))
    # upper bounds are active in some frames but not all; lower bounds (antagonists) everywhere
    assert 0 < n_upper < n
    assert np.any(res.activations < 1e-6)
    assert np.array_equal(res.flagged_frames, np.flatnonzero(res.at_upper_bound.any(axis=1)))
    assert np.abs(res.residual).max() < 1e-6
    # the same with reserves and volume weights, against the exact KKT solve
    rng = np.random.default_rng(11)
    R = np.array([2.0, 0.0, 5.0])                    # no reserve on the second coordinate
    vol = rng.uniform(1e-4, 1e-3, m)
    tau2 = tau * 1.1
    res2 = solve_static_optimization(r, G, P, tau2, R, volume_weighted=True, muscle_volumes=vol,
                                     reserve_weight=4.0)
    assert res2.ok.all()
    wv = vol / vol.mean()
    for i in range(n):
        M = np.hstack([r[i].T * G[i][None, :], np.diag(R)[:, [0, 2]]])
        b = tau2[i] - r[i].T @ P[i]
        w = np.concatenate([wv, [4.0, 4.0]])
        lb = np.concatenate([np.zeros(m), [-np.inf, -np.inf]])
        ub = np.concatenate([np.ones(m), [np.inf, np.inf]])
        x_ref, _ = exact_qp(w, M, b, lb, ub, x_start=np.concatenate([np.clip(res2.activations[i], 0, 1), [0, 0]]))
        assert np.allclose(res2.activations[i], x_ref[:m], atol=1e-5), i
        assert np.allclose(res2.reserve_controls[i, [0, 2]], x_ref[m:], atol=1e-5)
    assert np.all(res2.reserve_forces[:, 1] == 0.0)
    # warm starts do not change the answer (cold-started solve of the same frames)
    cold = solve_static_optimization(r, G, P, tau, warm_start=False)
    assert np.allclose(cold.activations, res.activations, atol=1e-6)


def test_reserves_absorb_an_infeasible_demand_and_the_frame_is_flagged():
    n = 3
    r = np.zeros((n, 2, 1))
    r[:, :, 0] = [0.05, 0.03]
    G = np.tile([1000.0, 1000.0], (n, 1))             # capacity 50 + 30 = 80 N m
    tau = np.array([[40.0], [130.0], [60.0]])          # frame 1 exceeds it by 50 N m
    res = solve_static_optimization(r, G, np.zeros((n, 2)), tau, reserves=[1.0], reserve_threshold=1.0)
    assert res.ok.all()
    assert np.allclose(res.activations[1], [1.0, 1.0], atol=1e-6)
    assert res.reserve_forces[1, 0] == pytest.approx(50.0, abs=1e-4)
    assert res.at_upper_bound[1].all() and res.reserve_exceeded[1, 0]
    assert list(res.flagged_frames) == [1]
    # feasible frames: min a1^2 + a2^2 + e^2 s.t. 50 a1 + 30 a2 + e = tau -> e = tau / (50^2 + 30^2 + 1)
    assert np.allclose(res.reserve_forces[[0, 2], 0], tau[[0, 2], 0] / (2500 + 900 + 1), atol=1e-7)
    # without reserves the demand cannot be met: reported, not silently wrong
    bad = solve_static_optimization(r, G, np.zeros((n, 2)), tau)
    assert list(bad.failed_frames) == [1]
    assert "infeasible" in bad.status[1]
    assert np.all(np.isnan(bad.activations[1])) and bad.flagged[1]
    # the frames after the failure are solved correctly again (warm start from the last good one)
    k = np.array([50.0, 30.0])
    assert np.allclose(bad.activations[2], 60.0 * k / np.sum(k ** 2), atol=1e-6)


def test_volume_weighting_shifts_load_to_the_smaller_muscle():
    n = 2
    r = np.zeros((n, 2, 1))
    r[:, :, 0] = 0.04
    G = np.full((n, 2), 1500.0)
    tau = np.array([[30.0], [45.0]])
    plain = solve_static_optimization(r, G, np.zeros((n, 2)), tau)
    assert np.allclose(plain.activations[:, 0], plain.activations[:, 1], atol=1e-7)
    # same gain, volumes 1 : 4 (same F_max, l_opt 4x) -> min V1 a1^2 + V2 a2^2 gives a1/a2 = V2/V1
    vol = muscle_volumes([2000.0, 2000.0], [0.03, 0.12])
    vw = solve_static_optimization(r, G, np.zeros((n, 2)), tau, volume_weighted=True, muscle_volumes=vol)
    assert np.allclose(vw.activations[:, 0] / vw.activations[:, 1], 4.0, rtol=1e-6)
    k = 0.04 * 1500.0
    assert np.allclose(vw.activations.sum(axis=1) * k, tau[:, 0], atol=1e-6)
    assert np.allclose(vw.activations[:, 0], tau[:, 0] / k * 0.8, atol=1e-7)
    assert np.allclose(vw.weights, [0.4, 1.6])


def test_coordinate_selection_bounds_and_bad_input():
    r, G, P, tau = _random_problem(n=5)
    n, m, c = r.shape
    tau_bad = tau.copy()
    tau_bad[:, 2] = 1e6                              # an unreachable coordinate, excluded below
    res = solve_static_optimization(r, G, P, tau_bad, coordinates=[0, 1])
    full = solve_static_optimization(r[:, :, :2], G, P, tau[:, :2])
    assert res.ok.all() and np.allclose(res.activations, full.activations, atol=1e-7)
    assert res.residual.shape == (n, 2)
    lo = np.tile([0.02, 0.9], (m, 1))
    bnd = solve_static_optimization(r, G, P, tau, activation_bounds=lo)
    ok = bnd.ok
    assert np.all(bnd.activations[ok] >= 0.02 - 1e-7) and np.all(bnd.activations[ok] <= 0.9 + 1e-7)
    with pytest.raises(InputError, match="active_gain"):
        solve_static_optimization(r, G[:, :-1], P, tau)
    with pytest.raises(InputError, match="moment_arms"):
        solve_static_optimization(np.full_like(r, np.nan), G, P, tau)
    with pytest.raises(InputError, match="muscle_volumes"):
        solve_static_optimization(r, G, P, tau, volume_weighted=True)
    with pytest.raises(InputError, match="reserves"):
        solve_static_optimization(r, G, P, tau, reserves=[1.0, 2.0])
    with pytest.raises(InputError, match="coordinates") as exc:
        solve_static_optimization(r, G, P, tau, coordinates=[0, 7], source="ms/walk/id.csv")
    assert exc.value.path == "ms/walk/id.csv"


# --------------------------------------------------------------------------------------------
# tibiofemoral contact force (kneeflow.ms.joint_reactions)
# --------------------------------------------------------------------------------------------

def _rotation(seed):
    q = np.random.default_rng(seed).normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_tibiofemoral_two_collinear_muscles_and_external_moment():
    # x anterior, y proximal (tibial long axis), z lateral (right knee); contact points +-20 mm.
    # Two muscles pulling the tibia proximally along +y through the knee centre, 500 N and 300 N;
    # 700 N of body weight pushing it distally; a frontal-plane moment of -10 N m about +x.
    F = np.array([[500.0, 300.0]])
    U = np.array([[[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]])
    F_id = np.array([[0.0, -700.0, 0.0]])
    M_id = np.array([[-10.0, 0.0, 0.0]])
    res = tibiofemoral_reaction(F, U, F_id, M_id, muscle_points=np.array([[0.0, 0.05, 0.0]] * 2))
    # J = F_ID - sum F u = (0, -1500, 0); moment balance about x: 0.02 (F_L - F_M) = -10
    assert np.allclose(res.contact_force, [[0.0, -1500.0, 0.0]])
    assert res.compressive[0] == pytest.approx(1500.0) and res.total[0] == pytest.approx(1500.0)
    assert res.medial[0] == pytest.approx(1000.0) and res.lateral[0] == pytest.approx(500.0)
    assert res.frontal_moment[0] == pytest.approx(-10.0)
    assert np.allclose(res.unbalanced_moment, 0.0, atol=1e-9) and not res.liftoff[0]
    # no moment: an even split
    even = tibiofemoral_reaction(F, U, F_id)
    assert even.medial[0] == pytest.approx(750.0) and even.lateral[0] == pytest.approx(750.0)
    # the same two muscles 10 mm medial of the centre: their moment (p x F u)_x = 0.01 * 800 = 8 N m
    # is subtracted, so M_ID_x = -2 N m leaves the same -10 N m for the condyles
    off = tibiofemoral_reaction(F, U, F_id, [[-2.0, 0.0, 0.0]],
                                muscle_points=np.array([[0.0, 0.05, -0.01]] * 2))
    assert off.medial[0] == pytest.approx(1000.0) and off.lateral[0] == pytest.approx(500.0)
    # a large moment unloads the lateral condyle completely and beyond (lift-off reported)
    lift = tibiofemoral_reaction(F, U, F_id, [[-40.0, 0.0, 0.0]])
    assert lift.lateral[0] == pytest.approx(750.0 - 1000.0) and lift.liftoff[0]


def test_tibiofemoral_general_pose_is_frame_invariant_and_in_equilibrium():
    rng = np.random.default_rng(2)
    n, m = 4, 5
    F = rng.uniform(0.0, 800.0, (n, m))
    U = rng.normal(size=(n, m, 3)) + np.array([0.0, 3.0, 0.0])
    U /= np.linalg.norm(U, axis=2, keepdims=True)
    Pm = rng.normal(0.0, 0.02, (n, m, 3))
    F_id = rng.normal(0.0, 200.0, (n, 3)) + np.array([0.0, -800.0, 0.0])
    M_id = rng.normal(0.0, 15.0, (n, 3))
    CM, CL = np.array([0.003, -0.012, -0.021]), np.array([-0.002, -0.010, 0.019])
    mask = np.array([True, True, False, True, True])
    res = tibiofemoral_reaction(F, U, F_id, M_id, medial_point=CM, lateral_point=CL, muscle_points=Pm,
                                crosses_knee=mask)
    assert np.allclose(res.medial + res.lateral, res.compressive)
    # frontal-plane moment equilibrium is exact; the contact force sums with the muscles to F_ID
    assert np.allclose(np.einsum("ij,ij->i", res.unbalanced_moment, res.ap_axis), 0.0, atol=1e-9)
    assert np.allclose(res.contact_force + np.einsum("nm,nmk->nk", F * mask, U), F_id)
    # the excluded muscle makes no difference whatever its force
    F2 = F.copy()
    F2[:, 2] = 1e4
    assert np.allclose(tibiofemoral_reaction(F2, U, F_id, M_id, medial_point=CM, lateral_point=CL,
                                             muscle_points=Pm, crosses_knee=mask).medial, res.medial)
    # rotating every input rotates the forces and leaves the compartment loads unchanged
    R = _rotation(7)
    rot = tibiofemoral_reaction(F, U @ R.T, F_id @ R.T, M_id @ R.T, medial_point=R @ CM,
                                lateral_point=R @ CL, muscle_points=Pm @ R.T, crosses_knee=mask,
                                long_axis=R @ np.array([0.0, 1.0, 0.0]))
    assert np.allclose(rot.medial, res.medial) and np.allclose(rot.lateral, res.lateral)
    assert np.allclose(rot.contact_force, res.contact_force @ R.T)


def test_tibiofemoral_bad_input_and_nan_frames():
    F = np.array([[100.0, 200.0], [np.nan, np.nan]])
    U = np.tile([0.0, 1.0, 0.0], (2, 2, 1))
    res = tibiofemoral_reaction(F, U, np.zeros((2, 3)))
    assert np.isfinite(res.medial[0]) and np.isnan(res.medial[1])       # failed SO frame stays NaN
    with pytest.raises(InputError, match="unit vectors"):
        tibiofemoral_reaction(F, 2 * U, np.zeros((2, 3)))
    with pytest.raises(InputError, match="intersegmental_force"):
        tibiofemoral_reaction(F, U, np.zeros((3, 3)))
    with pytest.raises(InputError, match="medial_point"):
        tibiofemoral_reaction(F, U, np.zeros((2, 3)), medial_point=(0, 0, 0.01), lateral_point=(0, 0.05, 0.01))
    with pytest.raises(InputError, match="muscle_forces"):
        tibiofemoral_reaction(-np.abs(np.nan_to_num(F)) - 1, U, np.zeros((2, 3)))
