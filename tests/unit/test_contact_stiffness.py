"""Analytic contact tangents (``contact_stiffness``) of both contact models against central
differences of the generalized contact force.

Q_i(q) = sum_k f_k(q) . (A_i [c_k; 1]), f_k = R(q) F_k (the result's applied forces in the target
frame at the pose X(q): the triangle forces of elastic foundation, the nodal forces of finite-element
contact), with A = dX/dq at q0 held fixed (the tangent neglects dA/dq); K_fd = -dQ/dq by
central differences. X(q) is a rigid motion of the casting about a pivot near the contact:
translation q[:3] (m) and rotation vector q[3:] / L (rad), so that every entry of K is in N/m and
the norm weighs the rotational block (L about the contact radius).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from kneeflow.geometry import SignedDistanceGrid
from kneeflow.knee.contact import ElasticFoundationContact, Layer

E_UHMWPE, NU_UHMWPE, H_LAYER = 46.3e6, 0.46, 0.005


def _pose(q: np.ndarray, X0: np.ndarray, pivot: np.ndarray, length: float) -> np.ndarray:
    """X(q) = [rotation q[3:] / length about pivot, then translation q[:3]] (target frame) o X0."""
    T = np.eye(4)
    R = Rotation.from_rotvec(q[3:] / length).as_matrix()
    T[:3, :3] = R
    T[:3, 3] = q[:3] + pivot - R @ pivot
    return T @ X0


def _generalized_force(model, X: np.ndarray, A: np.ndarray):
    result = model.evaluate(X)
    points, forces = result.applied_forces()
    f = forces @ X[:3, :3].T
    c = np.c_[points, np.ones(len(f))]
    return np.einsum("iab,kb,ka->i", A[:, :3, :], c, f), result


def _check(model, X0, pivot, length, step):
    """(K, K_fd, result) at X0: A by central differences of X(q), K_fd = -dQ/dq by central differences."""
    q0 = np.zeros(6)
    A = np.stack([(_pose(q0 + step * e, X0, pivot, length) - _pose(q0 - step * e, X0, pivot, length)) / (2 * step)
                  for e in np.eye(6)])
    _, result = _generalized_force(model, X0, A)
    columns = []
    for e in np.eye(6):
        plus, _ = _generalized_force(model, _pose(q0 + step * e, X0, pivot, length), A)
        minus, _ = _generalized_force(model, _pose(q0 - step * e, X0, pivot, length), A)
        columns.append(-(plus - minus) / (2 * step))
    K_fd = np.stack(columns, axis=1)
    result = model.evaluate(X0)                  # the base pose again, last (FE warm start state)
    return A, K_fd, result


def _relative(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _asymmetry(K):
    return float(np.linalg.norm(K - K.T) / np.linalg.norm(K))


# --------------------------------------------------------------------------------------------
# elastic foundation: a flat layer under a rigid sphere


class _ExactSphere:
    """Signed distance (m) to a sphere of radius r at the origin (not a SignedDistanceGrid: the
    tangent takes its gradient by central differences)."""

    def __init__(self, r):
        self.r = r

    def __call__(self, points):
        return np.linalg.norm(points, axis=1) - self.r


def _plane(size_m: float, n: int) -> trimesh.Trimesh:
    """Flat square z = 0, normals +Z (towards the target)."""
    x = np.linspace(-size_m / 2, size_m / 2, n + 1)
    X, Y = np.meshgrid(x, x, indexing="ij")
    v = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    idx = np.arange(len(v)).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return trimesh.Trimesh(v, np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])]), process=False)


R_EF = 0.03


@lru_cache(maxsize=None)
def _sphere_grid():
    return SignedDistanceGrid(trimesh.creation.icosphere(subdivisions=6, radius=R_EF), spacing_m=0.25e-3,
                              margin_m=1e-3, band_m=2e-3,
                              bounds_m=[[-0.008, -0.008, -R_EF], [0.008, 0.008, -R_EF + 0.001]])


def _ef_model(target: str, law: str, layers: int = 1) -> ElasticFoundationContact:
    sdf = _ExactSphere(R_EF) if target == "exact" else _sphere_grid()
    second = Layer(20e6, 0.45, 0.002) if layers == 2 else None
    return ElasticFoundationContact(_plane(0.012, 96), sdf, Layer(E_UHMWPE, NU_UHMWPE, H_LAYER), second, law=law)


def _ef_pose(delta: float) -> np.ndarray:
    """The layer (normal +Z) below the sphere, pressed in by ``delta``, tilted and shifted a little."""
    X0 = np.eye(4)
    X0[:3, :3] = Rotation.from_rotvec([0.02, -0.03, 0.1]).as_matrix()
    X0[:3, 3] = [0.5e-3, -0.3e-3, -R_EF + delta]
    return X0


@pytest.mark.parametrize("target, law, layers", [("exact", "linear", 1), ("grid", "linear", 1),
                                                 ("exact", "nonlinear", 1), ("grid", "nonlinear", 2)])
def test_elastic_foundation_tangent_matches_finite_differences(target, law, layers):
    model = _ef_model(target, law, layers)
    X0 = _ef_pose(0.15e-3)
    A, K_fd, result = _check(model, X0, pivot=np.array([0.0, 0.0, -R_EF - 0.01]), length=5e-3, step=1e-7)
    assert (result.pressure_pa > 0).sum() > 500
    K = model.contact_stiffness(result, X0, A)
    assert K.shape == (6, 6)
    error = _relative(K, K_fd)
    assert error < 5e-3, error
    # as symmetric as the finite-difference tangent itself (the model is not exactly conservative)
    assert _asymmetry(K) < 2e-3 and abs(_asymmetry(K) - _asymmetry(K_fd)) < 5e-4
    # the normal stiffness is positive: pressing in raises the force pushing back
    assert K[2, 2] > 0
    # without the rolling and force-rotation terms: exactly symmetric, PSD, visibly off here
    K_material = model.contact_stiffness(result, X0, A, geometric=False)
    assert _asymmetry(K_material) < 1e-12
    assert np.linalg.eigvalsh(0.5 * (K_material + K_material.T)).min() > -1e-9 * np.abs(K_material).max()
    assert _relative(K_material, K_fd) > 10 * error


@pytest.mark.parametrize("target", ["exact", "grid"])
def test_conservative_elastic_foundation(target):
    """``force_direction="target"``: the forces along the target's normal are minus the stored
    energy's gradient (on an analytic target and on a distance grid, read by its cubic
    B-spline), the tangent matches central differences and is symmetric."""
    sdf = _ExactSphere(R_EF) if target == "exact" else _sphere_grid()
    model = ElasticFoundationContact(_plane(0.012, 96), sdf, Layer(E_UHMWPE, NU_UHMWPE, H_LAYER),
                                     force_direction="target")
    assert model.conservative
    X0 = _ef_pose(0.2e-3)
    # a small step: on the grid a triangle lies 4e-9 m from the contact's edge at this pose
    pivot, length, step = np.array([0.0, 0.0, -R_EF - 5e-3]), 5e-3, 1e-9
    A, K_fd, result = _check(model, X0, pivot=pivot, length=length, step=step)
    K = model.contact_stiffness(result, X0, A)
    assert _relative(K, K_fd) < 1e-6
    assert _asymmetry(K) < 1e-9
    energy = [[model.evaluate(_pose(sign * step * e, X0, pivot, length)).extra["energy_j"] for sign in (1, -1)]
              for e in np.eye(6)]
    gradient = np.array([(plus - minus) / (2 * step) for plus, minus in energy])
    Q, _ = _generalized_force(model, X0, A)
    assert np.linalg.norm(Q + gradient) < 1e-6 * np.linalg.norm(Q)
    with pytest.raises(ValueError, match="force_direction"):
        ElasticFoundationContact(_plane(0.012, 8), sdf, Layer(E_UHMWPE, NU_UHMWPE, H_LAYER), force_direction="up")


def test_elastic_foundation_tangent_is_zero_without_contact():
    model = _ef_model("exact", "linear")
    X0 = _ef_pose(-0.5e-3)                    # 0.5 mm clear of the sphere
    result = model.evaluate(X0)
    assert not np.any(result.pressure_pa > 0)
    A = np.random.default_rng(1).normal(size=(11, 4, 4))
    np.testing.assert_array_equal(model.contact_stiffness(result, X0, A), np.zeros((11, 11)))


# --------------------------------------------------------------------------------------------
# finite element: a rigid sphere on a small elastic block (coarse mesh)

E_FE, NU_FE, R_FE = 10e6, 0.3, 20e-3
BLOCK_W, BLOCK_D = 16e-3, 8e-3


def _fe_sphere(points):
    return np.linalg.norm(np.asarray(points), axis=1) - R_FE


@lru_cache(maxsize=None)
def _fe_model(order: str, target: str = "exact"):
    """P2 meshed at 0.5 mm on the contact, P1 at 0.25 mm (about 35 loaded nodes each); the grid
    target reuses the P2 mesh."""
    pytest.importorskip("skfem")
    pytest.importorskip("netgen")
    pytest.importorskip("osqp")
    from kneeflow.knee.contact_fe import FiniteElementContact

    block = trimesh.creation.box(extents=[BLOCK_W, BLOCK_W, BLOCK_D])
    block.apply_translation([0.0, 0.0, -BLOCK_D / 2])            # top face z = 0, normal +Z
    mesh = None
    if (order, target) == ("P2", "grid"):
        base = _fe_model("P2")
        mesh = (base.points_m, base.elements)
    sdf = _fe_sphere if target == "exact" else SignedDistanceGrid(
        trimesh.creation.icosphere(subdivisions=6, radius=R_FE), spacing_m=0.25e-3, margin_m=0.5e-3,
        band_m=1e-3, bounds_m=[[-0.003, -0.003, -R_FE], [0.003, 0.003, -R_FE + 0.5e-3]])
    return FiniteElementContact(block, sdf, E_FE, NU_FE, articular_direction=[0, 0, 1],
                                candidates=lambda x: (np.hypot(x[:, 0], x[:, 1]) < 2.5e-3) & (x[:, 2] > -1e-6),
                                order=order, mesh_size_m=4e-3, contact_mesh_size_m=0.5e-3 if order == "P2" else 0.25e-3,
                                mesh=mesh,
                                resurface_mode=False)


def _fe_pose(delta: float) -> np.ndarray:
    X0 = np.eye(4)
    X0[:3, :3] = Rotation.from_rotvec([0.004, -0.003, 0.1]).as_matrix()
    X0[:3, 3] = [0.2e-3, -0.1e-3, -R_FE + delta]
    return X0


@pytest.mark.parametrize("order, target", [("P2", "exact"), ("P1", "exact"), ("P2", "grid")])
def test_finite_element_tangent_matches_finite_differences(order, target):
    model = _fe_model(order, target)
    X0 = _fe_pose(60e-6)
    # a small step: the active set must not change between the perturbed poses
    A, K_fd, result = _check(model, X0, pivot=np.array([0.0, 0.0, -R_FE - 5e-3]), length=2e-3, step=1e-8)
    active = result.extra["active_nodes"]
    assert len(active) > 20
    np.testing.assert_array_equal(active, np.flatnonzero(result.extra["node_pressure_pa"] > 0))
    K = model.contact_stiffness(result, X0, A)
    error = _relative(K, K_fd)
    assert error < 1e-6, error
    # the applied forces are minus the strain energy's gradient: the tangent is its Hessian,
    # symmetric (the finite differences' asymmetry is their own round-off), also on a distance
    # grid (read by its cubic B-spline: value, gradient and Hessian of one function)
    assert abs(_asymmetry(K) - _asymmetry(K_fd)) < 1e-6
    assert _asymmetry(K) < 1e-6
    assert K[2, 2] > 0
    # the material part (normals held) is positive semi-definite; the turn of the sphere's normal
    # (geometric) is not: sliding over a convex target
    K_material = model.contact_stiffness(result, X0, A, geometric=False)
    if target == "exact":
        assert np.linalg.eigvalsh(K_material).min() > -1e-9 * np.abs(K_material).max()
    assert _relative(K_material, K_fd) > 10 * error
    # the tangent is that of the result passed in, not of the model's last pose
    model.evaluate(_fe_pose(80e-6))
    np.testing.assert_allclose(model.contact_stiffness(result, X0, A), K, rtol=1e-12, atol=0)


@pytest.mark.parametrize("order, target", [("P1", "exact"), ("P2", "exact"), ("P2", "grid")])
def test_finite_element_forces_are_minus_the_energy_gradient(order, target):
    """Q = -dE/dq: the generalized force of the applied forces against central differences of
    the strain energy 1/2 p'Cp over the pose (a rigid motion of the block about a pivot), on an
    analytic target and on a distance grid (its cubic field)."""
    model = _fe_model(order, target)
    X0 = _fe_pose(60e-6)
    pivot, length, step = np.array([0.0, 0.0, -R_FE - 5e-3]), 2e-3, 1e-8
    A = np.stack([(_pose(step * e, X0, pivot, length) - _pose(-step * e, X0, pivot, length)) / (2 * step)
                  for e in np.eye(6)])
    energy = [[model.evaluate(_pose(sign * step * e, X0, pivot, length)).extra["energy_j"] for sign in (1, -1)]
              for e in np.eye(6)]
    gradient = np.array([(plus - minus) / (2 * step) for plus, minus in energy])
    Q, result = _generalized_force(model, X0, A)
    assert result.extra["energy_j"] > 0
    np.testing.assert_allclose(Q, -gradient, rtol=1e-5, atol=1e-6 * np.abs(Q).max())
    # the applied force's resultant is the reported (casting-normal) one to within the normals' angle
    applied = result.applied_forces()[1].sum(axis=0)
    assert np.linalg.norm(applied - result.force_n) < 0.05 * np.linalg.norm(result.force_n)


def test_finite_element_tangent_is_zero_without_contact():
    model = _fe_model("P2")
    X0 = _fe_pose(-0.5e-3)
    result = model.evaluate(X0)
    assert len(result.extra["active_nodes"]) == 0
    A = np.random.default_rng(2).normal(size=(11, 4, 4))
    np.testing.assert_array_equal(model.contact_stiffness(result, X0, A), np.zeros((11, 11)))
