"""Elastic-foundation contact against analytic answers: flat punch and rigid sphere."""

import numpy as np
import pytest
import trimesh

from kneeflow.geometry import SignedDistanceGrid
from kneeflow.knee.contact import ElasticFoundationContact, Layer, confined_compression_modulus

E, NU, H = 46.3e6, 0.46, 0.005   # UHMWPE insert as in DM.osim
K = confined_compression_modulus(E, NU)


def _plane(size_m=0.04, n=80):
    """A flat square casting surface z = 0 in its frame, normals +Z (towards the target)."""
    x = np.linspace(-size_m / 2, size_m / 2, n + 1)
    X, Y = np.meshgrid(x, x, indexing="ij")
    v = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    idx = np.arange(v.shape[0]).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return trimesh.Trimesh(v, faces, process=False)


def test_modulus():
    assert K == pytest.approx((1 - NU) * E / ((1 + NU) * (1 - 2 * NU)))
    with pytest.raises(ValueError):
        confined_compression_modulus(E, 0.5)


@pytest.mark.parametrize("law", ["linear", "nonlinear"])
def test_flat_punch_uniform_pressure(law):
    casting = _plane(size_m=0.02, n=40)
    punch = trimesh.creation.box(extents=[0.03, 0.03, 0.02])  # rigid block wider than the casting, bottom at z = -0.01
    model = ElasticFoundationContact(casting, punch, Layer(E, NU, H), law=law, grid_spacing_m=0.5e-3)
    depth = 0.2e-3
    T = np.eye(4)
    T[2, 3] = -0.01 + depth      # the plane moved into the block's bottom face by `depth`
    result = model.evaluate(T)
    expected_p = K * depth / H if law == "linear" else -K * np.log(1 - depth / H)
    np.testing.assert_allclose(result.pressure_pa, expected_p, rtol=1e-9)
    summary = result.summary()
    assert summary["area_m2"] == pytest.approx(0.02 * 0.02, rel=1e-9)
    assert summary["force_n"] == pytest.approx(expected_p * 0.02 * 0.02, rel=1e-9)
    # force on the casting surface pushes it back, out of the punch (-Z), centred
    assert result.force_n[2] < 0
    np.testing.assert_allclose(summary["centre_of_pressure_m"][:2], 0.0, atol=1e-4)


class _ExactSphere:
    """Signed distance to a sphere of radius r at the origin (analytic)."""

    def __init__(self, r):
        self.r = r

    def __call__(self, points, gradient=False):
        r = np.linalg.norm(points, axis=1)
        return (r - self.r, points / r[:, None]) if gradient else r - self.r


@pytest.mark.parametrize("target", ["exact", "grid"])
def test_rigid_sphere_on_linear_foundation(target):
    """A sphere of radius R pressed by delta: d(r) = delta - (R - sqrt(R^2 - r^2)); with p = K d / h
    the force is F = pi K/h (R delta^2 - delta^3 / 3) (exact integral over the contact disc)."""
    casting = _plane(size_m=0.03, n=240)
    R = 0.03
    if target == "exact":
        sdf, tol = _ExactSphere(R), 5e-3  # forces along the sphere normal: the vertical sum is 0.3 % below sum(p A)
    else:  # sampled from a faceted sphere: facets sit up to ~1 um inside the sphere
        sdf, tol = SignedDistanceGrid(trimesh.creation.icosphere(subdivisions=6, radius=R), spacing_m=0.25e-3,
                                      margin_m=1e-3, band_m=2e-3,
                                      bounds_m=[[-0.006, -0.006, -R], [0.006, 0.006, -R + 0.001]]), 0.03
    model = ElasticFoundationContact(casting, sdf, Layer(E, NU, H))
    delta = 0.15e-3
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])   # the plane faces the sphere's bottom (normal -Z)
    T[2, 3] = -R + delta
    result = model.evaluate(T)
    expected = np.pi * K / H * (R * delta ** 2 - delta ** 3 / 3)
    assert result.summary()["force_n"] == pytest.approx(expected, rel=tol)
    radius = np.sqrt(2 * R * delta - delta ** 2)
    assert result.summary()["area_m2"] == pytest.approx(np.pi * radius ** 2, rel=max(tol, 0.01))
    assert result.summary()["peak_pressure_pa"] == pytest.approx(K * delta / H, rel=tol)


def test_two_layers_in_series():
    casting = _plane(n=20)
    punch = trimesh.creation.box(extents=[0.06, 0.06, 0.002])
    a, b = Layer(5e6, 0.45, 0.002), Layer(10e6, 0.45, 0.003)
    T = np.eye(4)
    T[2, 3] = -0.001 + 0.5e-3
    lin = ElasticFoundationContact(casting, punch, a, b, law="linear").evaluate(T)
    expected = 0.5e-3 / (a.thickness_m / a.modulus_pa + b.thickness_m / b.modulus_pa)
    np.testing.assert_allclose(lin.pressure_pa, expected, rtol=1e-6)
    non = ElasticFoundationContact(casting, punch, a, b, law="nonlinear").evaluate(T)
    p = non.pressure_pa[0]
    d1 = a.thickness_m * (1 - np.exp(-p / a.modulus_pa))
    d2 = b.thickness_m * (1 - np.exp(-p / b.modulus_pa))
    assert d1 + d2 == pytest.approx(0.5e-3, rel=1e-9)


def test_energy_is_the_integral_of_the_force():
    casting = _plane(size_m=0.02, n=10)
    punch = trimesh.creation.box(extents=[0.03, 0.03, 0.02])
    for law in ("linear", "nonlinear"):
        model = ElasticFoundationContact(casting, punch, Layer(E, NU, H), law=law)
        d = np.full(len(casting.faces), 0.4e-3)
        h = 1e-9
        de = (model.energy(d + h) - model.energy(d - h)) / (2 * h)
        np.testing.assert_allclose(de, model.pressure(d) * model.areas_m2, rtol=1e-5)


def test_skipping_triangles_far_from_contact_changes_nothing():
    """Along a path of poses, the model (which looks up only triangles whose depth bound from the
    last pose says they may touch) gives exactly the pressures and forces of a fresh model that
    looks every triangle up, including after a jump beyond the reference distance."""
    casting = _plane(size_m=0.03, n=120)
    R = 0.03
    sdf = SignedDistanceGrid(trimesh.creation.icosphere(subdivisions=5, radius=R), spacing_m=0.5e-3,
                             margin_m=1e-3, band_m=3e-3)
    model = ElasticFoundationContact(casting, sdf, Layer(E, NU, H))
    rng = np.random.default_rng(3)
    skipped = 0
    for k in range(12):
        T = np.eye(4)
        angle = 0.02 * rng.normal()
        T[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)],
                                                            [0, np.sin(angle), np.cos(angle)]])
        T[:3, 3] = [1e-3 * rng.normal(), 1e-3 * rng.normal(), -R + 0.1e-3 + (0.1e-3 * k if k < 10 else 8e-3)]
        bound = model._depth_bound(T)
        skipped += int((bound <= -model.cull_margin_m).sum())
        culled = model.evaluate(T)
        fresh = ElasticFoundationContact(casting, sdf, Layer(E, NU, H)).evaluate(T)
        np.testing.assert_array_equal(culled.pressure_pa, fresh.pressure_pa)
        np.testing.assert_array_equal(culled.triangle_force_n, fresh.triangle_force_n)
        assert np.all(culled.depth_m >= fresh.depth_m - 1e-15)     # exact, or an upper bound
    assert skipped > 0


def test_variable_thickness_per_triangle():
    """A layer thickness per triangle: p = K d / h_i on each triangle of a flat punch."""
    casting = _plane(size_m=0.02, n=20)
    thickness = np.linspace(0.002, 0.006, len(casting.faces))
    model = ElasticFoundationContact(casting, lambda x: x[:, 2] - 1e-4, Layer(E, NU, thickness))
    result = model.evaluate(np.eye(4))
    np.testing.assert_allclose(result.pressure_pa, K * 1e-4 / thickness, rtol=1e-12)
    with pytest.raises(ValueError, match="one value per casting triangle"):
        ElasticFoundationContact(casting, lambda x: x[:, 2], Layer(E, NU, thickness[:-1]))
