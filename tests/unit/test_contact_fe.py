"""Finite-element contact (kneeflow.knee.contact_fe) against Hertz, with a mesh-convergence test.

A rigid sphere (R = 20 mm) pressed delta = 50 um into an elastic block (E = 10 MPa, nu = 0.3):
Hertz (Johnson 1985, sec. 4.2) gives a = sqrt(R delta) = 1 mm, p0 = 2 E* a / (pi R),
F = 4/3 E* sqrt(R) delta^1.5. The block is 80 x 80 x 40 mm (40 a deep, clamped at the bottom), so
that its finite depth (the Boussinesq far field, u_z ~ F / (E z), about 2 % of delta at z = 40 a)
stays well inside the 5 % tolerance; the contact zone is meshed at h, the bulk grades to 16 mm.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest
import trimesh

pytest.importorskip("skfem")
pytest.importorskip("netgen")
pytest.importorskip("osqp")

from kneeflow.knee.contact import ContactResult  # noqa: E402
from kneeflow.knee.contact_fe import FiniteElementContact, hertz_sphere  # noqa: E402

E, NU, R, A0 = 10e6, 0.3, 20e-3, 1e-3
DELTA = A0 ** 2 / R
WIDTH, DEPTH, BULK_H = 80e-3, 40e-3, 16e-3


def _block() -> trimesh.Trimesh:
    block = trimesh.creation.box(extents=[WIDTH, WIDTH, DEPTH])
    block.apply_translation([0.0, 0.0, -DEPTH / 2])        # top face at z = 0
    return block


def _sphere(delta: float):
    """Exact signed distance of the rigid sphere touching z = 0 and lowered by delta."""
    centre = np.array([0.0, 0.0, R - delta])
    return lambda x: np.linalg.norm(np.asarray(x) - centre, axis=1) - R


def _candidates(x: np.ndarray) -> np.ndarray:
    return (np.hypot(x[:, 0], x[:, 1]) < 1.25 * A0) & (x[:, 2] > -1e-6)


def _model(order: str, h: float, nu: float = NU) -> FiniteElementContact:
    """One model per (order, h, nu); the tetrahedral mesh of each h is made once and shared."""
    return _cached_model(order, float(h), float(nu))


@lru_cache(maxsize=None)
def _cached_model(order: str, h: float, nu: float) -> FiniteElementContact:
    mesh = None
    if (order, nu) != ("P2", NU):
        base = _model("P2", h)
        mesh = (base.points_m, base.elements)
    return FiniteElementContact(_block(), _sphere(DELTA), E, nu, articular_direction=[0, 0, 1],
                                candidates=_candidates, order=order, mesh_size_m=BULK_H,
                                contact_mesh_size_m=h, mesh=mesh, resurface_mode=False)


def _solved(order: str, h: float, nu: float = NU) -> ContactResult:
    return _cached_solution(order, float(h), float(nu))


@lru_cache(maxsize=None)
def _cached_solution(order: str, h: float, nu: float) -> ContactResult:
    return _model(order, h, nu).evaluate(np.eye(4))


def _hertz_errors(result: ContactResult, nu: float = NU) -> dict:
    """Relative errors against Hertz at the prescribed indentation: total force, peak pressure
    (largest triangle pressure) and contact radius sqrt(area / pi) (tributary area of the loaded nodes)."""
    hertz = hertz_sphere(R, E, nu, indentation_m=DELTA)
    force = -result.force_n[2]
    radius = np.sqrt(result.extra["contact_area_m2"] / np.pi)
    return {"force": force / hertz["force_n"] - 1,
            "peak": result.pressure_pa.max() / hertz["peak_pressure_pa"] - 1,
            "radius": radius / hertz["contact_radius_m"] - 1}


def test_hertz_formulas():
    h = hertz_sphere(R, E, NU, indentation_m=DELTA)
    e_star = E / (1 - NU ** 2)
    assert h["contact_radius_m"] == pytest.approx(A0)
    assert h["peak_pressure_pa"] == pytest.approx(2 * e_star * A0 / (np.pi * R))
    assert h["peak_pressure_pa"] == pytest.approx(3 * h["force_n"] / (2 * np.pi * A0 ** 2))
    again = hertz_sphere(R, E, NU, force_n=h["force_n"])
    assert again["indentation_m"] == pytest.approx(DELTA)


def test_sphere_on_block_matches_hertz_p2():
    """At the converged mesh (h = a/4, P2): force, peak pressure and contact radius within 5 %."""
    errors = _hertz_errors(_solved("P2", 0.25e-3))
    assert abs(errors["force"]) < 0.05, errors
    assert abs(errors["peak"]) < 0.05, errors
    assert abs(errors["radius"]) < 0.05, errors


def test_mesh_convergence_p2():
    """Peak-pressure and contact-radius errors fall as the contact mesh is refined (a/2 -> a/4)."""
    sizes = (0.5e-3, 0.35e-3, 0.25e-3)
    errors = [_hertz_errors(_solved("P2", h)) for h in sizes]
    for key in ("peak", "radius"):
        values = [abs(e[key]) for e in errors]
        assert values[0] > values[1] > values[2], (key, values)
    assert abs(errors[0]["peak"]) > 0.08                    # the coarsest mesh is visibly off
    assert max(abs(v) for v in errors[-1].values()) < 0.05


def test_force_balance_and_fields():
    model = _model("P2", 0.35e-3)
    result = _solved("P2", 0.35e-3)
    n_tri = len(model.triangles)
    for name in ("pressure_pa", "depth_m", "triangle_area_m2"):
        assert getattr(result, name).shape == (n_tri,)
    assert result.triangle_force_n.shape == (n_tri, 3)
    assert np.all(result.pressure_pa >= 0)
    # the triangle forces add up to the nodal loads, and to minus the reaction of the clamped base
    total = result.force_n
    np.testing.assert_allclose(total, result.extra["nodal_force_sum_n"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(model.reaction_force(), -total, rtol=1e-8, atol=1e-9 * abs(total[2]))
    assert total[2] < 0 and abs(total[0]) < 1e-6 * abs(total[2]) and abs(total[1]) < 1e-6 * abs(total[2])
    # each triangle's force ~ p A along -n (the nodal normals of a flat top are the facet normal)
    np.testing.assert_allclose(result.triangle_force_n[:, 2], -result.pressure_pa * result.triangle_area_m2,
                               rtol=1e-9, atol=1e-12)
    # loaded triangles overlap the sphere initially; the summary agrees with the arrays
    loaded = result.pressure_pa > 0.05 * result.pressure_pa.max()
    assert np.all(result.depth_m[loaded] > -2e-6)
    assert result.summary()["force_n"] == pytest.approx(np.linalg.norm(total))
    # von Mises: one value per tetrahedron; Hertz's subsurface maximum is ~0.62 p0 (nu = 0.3)
    vm = model.von_mises(result)
    assert vm.shape == (len(model.elements),) and np.all(vm >= 0)
    p0 = hertz_sphere(R, E, NU, indentation_m=DELTA)["peak_pressure_pa"]
    assert 0.5 < vm.max() / p0 < 0.75
    u = model.vertex_displacement(result)
    assert u.shape == model.points_m.shape
    assert u[:, 2].min() == pytest.approx(-DELTA, rel=0.05)   # the surface under the sphere follows it


def test_compartments_split_the_reporting_triangles():
    """A pair's medial and lateral compartments (a plane through the sphere's axis) take each of
    the finite-element model's reporting triangles once; their forces add up to the total and,
    the load being symmetric about the plane, are equal halves (to the mesh's asymmetry)."""
    from kneeflow.knee.model import ContactPair

    model, result = _model("P2", 0.35e-3), _solved("P2", 0.35e-3)
    pair = ContactPair("knee_contact", "tibia", "femur", np.eye(4), np.eye(4), model,
                       lateral_axis=np.array([1.0, 0.0, 0.0]), split_point=np.zeros(3))
    parts = pair.compartments()
    assert set(parts) == {"total", "medial", "lateral"}
    assert parts["medial"].shape == (len(model.triangles),) and np.all(parts["medial"] ^ parts["lateral"])
    medial, lateral = (result.summary(parts[k])["force_n"] for k in ("medial", "lateral"))
    assert medial + lateral == pytest.approx(result.summary()["force_n"], rel=1e-9)
    assert medial == pytest.approx(lateral, rel=0.05)
    np.testing.assert_array_equal(model.normals, model.triangle_normal)


def test_p2_avoids_locking_at_nu_046():
    """At nu = 0.46 (UHMWPE) P1 tetrahedra lock (far too stiff), P2 stay within 5 % of Hertz's force."""
    p1 = _hertz_errors(_model("P1", 0.35e-3, 0.46).evaluate(np.eye(4)), 0.46)
    p2 = _hertz_errors(_model("P2", 0.35e-3, 0.46).evaluate(np.eye(4)), 0.46)
    assert abs(p2["force"]) < 0.05, p2
    assert p1["force"] > 0.15, p1
    assert p1["force"] > 4 * abs(p2["force"])


def test_poses_warm_start_and_no_contact(tmp_path):
    model = _model("P2", 0.5e-3)
    far = np.eye(4)
    far[2, 3] = -1e-3                                        # block lowered 1 mm: no contact
    free = model.evaluate(far)
    assert np.all(free.pressure_pa == 0) and np.all(free.triangle_force_n == 0)
    deeper = np.eye(4)
    deeper[2, 3] = 10e-6                                     # block raised 10 um: delta = 60 um
    first = model.evaluate(np.eye(4))
    second = model.evaluate(deeper)
    assert -second.force_n[2] > -first.force_n[2]
    repeat = model.evaluate(deeper)                          # warm-started from the same pose
    assert repeat.extra["osqp_iterations"] <= second.extra["osqp_iterations"]
    np.testing.assert_allclose(repeat.force_n, second.force_n, rtol=1e-6)
    path = tmp_path / "fe.npz"
    model.save_npz(path, repeat)
    data = np.load(path)
    assert data["tets"].shape == model.elements.shape and data["von_mises_pa"].shape == (len(model.elements),)


def _structured_block():
    """A small structured tetrahedral block (no mesher) for the argument checks."""
    import skfem

    mesh = skfem.MeshTet.init_tensor(*[np.linspace(-1e-3, 1e-3, 3)] * 2, np.linspace(-1e-3, 0.0, 2))
    return mesh.p.T.copy(), mesh.t.T.copy()


def test_clear_errors():
    block = trimesh.creation.box(extents=[2e-3, 2e-3, 1e-3])
    block.apply_translation([0, 0, -0.5e-3])
    opened = block.copy()
    opened.update_faces(np.arange(len(opened.faces)) > 0)
    with pytest.raises(ValueError, match="watertight"):
        FiniteElementContact(opened, _sphere(DELTA), E, NU, articular_direction=[0, 0, 1])
    with pytest.raises(ValueError, match="articular_direction"):
        FiniteElementContact(block, _sphere(DELTA), E, NU)
    with pytest.raises(ValueError, match="order"):
        FiniteElementContact(block, _sphere(DELTA), E, NU, articular_direction=[0, 0, 1], order="P3")
    with pytest.raises(ValueError, match="Poisson|nu"):
        FiniteElementContact(block, _sphere(DELTA), E, 0.5, articular_direction=[0, 0, 1])
    with pytest.raises(ValueError, match="candidate"):
        FiniteElementContact(block, _sphere(DELTA), E, NU, articular_direction=[0, 0, 1],
                             candidates=lambda x: np.zeros(len(x), bool), mesh=_structured_block())
    with pytest.raises(ValueError, match="fixed"):
        FiniteElementContact(block, _sphere(DELTA), E, NU, articular_direction=[0, 0, 1],
                             fixed=lambda x: np.zeros(len(x), bool), mesh=_structured_block())
    model = FiniteElementContact(block, _sphere(DELTA), E, NU, articular_direction=[0, 0, 1],
                                 mesh=_structured_block())
    with pytest.raises(ValueError, match="evaluate"):
        model.von_mises()


def test_face_masks_transfer_to_the_tetrahedral_surface():
    block = trimesh.creation.box(extents=[2e-3, 2e-3, 1e-3])
    block.apply_translation([0, 0, -0.5e-3])
    top = block.face_normals[:, 2] > 0.9
    bottom = block.face_normals[:, 2] < -0.9
    model = FiniteElementContact(block, _sphere(DELTA), E, NU, candidates=top, fixed=bottom,
                                 mesh=_structured_block())
    assert np.allclose(model.surface_points_m[model.triangles][..., 2], 0.0)
    assert model.triangle_area_m2.sum() == pytest.approx(4e-6)
    assert np.allclose(model.points_m[np.unique(model.fixed_dofs // 3), 2], -1e-3)
    result = model.evaluate(np.eye(4))
    assert result.force_n[2] < 0


def test_resurface_then_mesh():
    from kneeflow.knee.contact_fe import resurface, tetrahedralize

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=5e-3)
    surface = resurface(sphere, 0.5e-3)
    assert surface.is_watertight
    assert surface.volume == pytest.approx(sphere.volume, rel=0.03)
    points, tets = tetrahedralize(sphere, 1e-3, resurface_mode=True)
    p = points[tets]
    volume = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6
    assert np.all(volume > 0)                               # oriented for scikit-fem
    assert volume.sum() == pytest.approx(sphere.volume, rel=0.05)
