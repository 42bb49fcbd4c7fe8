"""The compiled kernels against analytic answers (the OpenSim wrap cross-checks are in test_wrapping)."""

import numpy as np
import pytest

from kneeflow.kernels import _eberly_factors, _solve4, trilinear_lookup
from kneeflow.ms.wrapping import ellipsoid_closest_point


def test_trilinear_lookup_reproduces_a_linear_field_and_its_gradient():
    shape = (7, 5, 6)
    origin, spacing = np.array([0.01, -0.02, 0.005]), 0.002
    slope, offset = np.array([0.3, -1.2, 0.7]), 0.004
    nodes = origin + spacing * np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), axis=-1)
    values = (nodes @ slope + offset).reshape(-1)
    rng = np.random.default_rng(3)
    inside = origin + rng.uniform(0, 1, size=(200, 3)) * spacing * (np.array(shape) - 1)
    value, grad = trilinear_lookup(values, np.array(shape), origin, spacing, inside, True)
    np.testing.assert_allclose(value, inside @ slope + offset, rtol=0, atol=1e-15)
    np.testing.assert_allclose(grad, np.broadcast_to(slope, grad.shape), rtol=1e-12)
    # beyond the grid: the value at the nearest grid point plus the distance to the grid
    corner = origin + spacing * (np.array(shape) - 1)
    beyond = corner + np.array([[0.003, 0.0, 0.004]])
    value, grad = trilinear_lookup(values, np.array(shape), origin, spacing, beyond, False)
    assert grad.shape == (0, 3)
    assert value[0] == pytest.approx(corner @ slope + offset + 0.005, abs=1e-15)


def test_solve4_matches_numpy_and_the_pseudo_inverse_for_a_null_row():
    rng = np.random.default_rng(0)
    for _ in range(20):
        M = rng.normal(size=(4, 4)) + 4 * np.eye(4)
        b = rng.normal(size=4)
        x = np.empty(4)
        _solve4(M.copy(), b.copy(), x)
        np.testing.assert_allclose(x, np.linalg.solve(M, b), rtol=1e-12)
    # a symmetric damped normal matrix with a zero row and column (a coordinate the residuals
    # do not depend on): the pseudo-inverse's solution, that coordinate unchanged
    D = rng.normal(size=(4, 4))
    D[1] = 0.0
    M = D @ D.T
    M[np.diag_indices(4)] *= 1.01
    b = D @ rng.normal(size=4)
    x = np.empty(4)
    _solve4(M.copy(), b.copy(), x)
    np.testing.assert_allclose(x, np.linalg.pinv(M) @ b, rtol=1e-10, atol=1e-14)
    assert x[1] == 0.0


def test_newton_eberly_closest_point_on_a_sphere_is_radial():
    # (OpenSim runs it in coordinates normalised to radii near 1: the stop |f| < 1e-9 is absolute)
    r = 1.1
    points = np.array([[2.5, 0.5, -1.0], [0.05, 0.15, 0.1], [-1.5, 2.0, 0.5]])
    closest = ellipsoid_closest_point(np.full(3, r), points)
    # (to ~1e-6 inside: the stop on the absolute f is that loose there)
    np.testing.assert_allclose(closest, r * points / np.linalg.norm(points, axis=1, keepdims=True), atol=1e-5)
    # the kernel itself: t + r^2 = r |p| at the root (for a sphere), converged
    w = r * r * points ** 2
    rows = [_eberly_factors(r * r, r * r, r * r, *w[k], True, r * np.linalg.norm(points[k])) for k in range(3)]
    factors, conv = np.array([row[:3] for row in rows]), np.array([row[3] for row in rows])
    assert conv.all()
    np.testing.assert_allclose(factors[:, 0], r * np.linalg.norm(points, axis=1), rtol=1e-6)


def test_polyline_lengths_match_the_segment_sums():
    from scipy.spatial.transform import Rotation

    from kneeflow.kernels import polyline_lengths

    rng = np.random.default_rng(5)
    bodies, poses, paths, points = 3, 4, 5, 4
    rotations = Rotation.random(bodies * poses, random_state=1).as_matrix().reshape(bodies, poses, 3, 3)
    translations = rng.normal(0, 0.05, size=(bodies, poses, 3))
    local = rng.normal(0, 0.03, size=(paths, points, 3))
    body_index = rng.integers(0, bodies, size=(paths, points))
    valid = rng.uniform(size=(paths, points - 1)) > 0.3
    constant = rng.uniform(0, 0.01, size=paths)
    out = polyline_lengths(rotations, translations, local, body_index, valid, constant)
    expected = np.zeros((poses, paths))
    for s in range(poses):
        for i in range(paths):
            g = [rotations[body_index[i, j], s] @ local[i, j] + translations[body_index[i, j], s] for j in range(points)]
            expected[s, i] = constant[i] + sum(np.linalg.norm(g[j + 1] - g[j]) for j in range(points - 1) if valid[i, j])
    np.testing.assert_allclose(out, expected, rtol=1e-14, atol=1e-16)
