"""Signed distance grids: exact values near the surface, signed far field, trilinear gradient,
continuous normal field; the cubic B-spline field through a grid's nodes."""

import numpy as np
import trimesh

from scipy import ndimage

from kneeflow.geometry import CubicDistanceField, SignedDistanceGrid, SurfaceQuery, build_threads


def _sphere_grid(band_m=2e-3):
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.02)
    return SignedDistanceGrid(mesh, spacing_m=1e-3, margin_m=3e-3, band_m=band_m)


def test_values_near_the_surface_are_signed_distances():
    grid = _sphere_grid(band_m=4e-3)             # every cell corner of the points within the band
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = 0.02 + rng.uniform(-1.5e-3, 1.5e-3, 200)
    values = grid(directions * radii[:, None])
    # trilinear error ~ h^2 / (8 R) plus the faceting of the icosphere (~4 um)
    np.testing.assert_allclose(values, radii - 0.02, atol=3e-5)


def test_threaded_builds_give_the_same_numbers():
    """Signed distances in blocks on 3 threads equal the serial ones bit for bit, and a grid built
    inside ``build_threads(2)`` equals the one built on one thread."""
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.02)
    points = np.random.default_rng(1).uniform(-0.025, 0.025, size=(5003, 3))
    query = SurfaceQuery(mesh)
    serial = query.signed_distance(points)
    np.testing.assert_array_equal(query.signed_distance(points, workers=3, chunk=700), serial)
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.02)
    one = SignedDistanceGrid(mesh, spacing_m=0.7e-3, band_m=2e-3)   # about 145 000 exact nodes: 3 blocks
    with build_threads(2):
        two = SignedDistanceGrid(mesh, spacing_m=0.7e-3, band_m=2e-3)
    np.testing.assert_array_equal(two.values_m, one.values_m)


def _prism(outline_xy, triangles, height_m):
    return trimesh.creation.extrude_triangulation(np.asarray(outline_xy, float), np.asarray(triangles), height_m)


def _l_prism_inside(points, a=0.01, h=0.005):
    x, y, z = points.T
    return (x > 0) & (x < 2 * a) & (y > 0) & (y < 2 * a) & ~((x > a) & (y > a)) & (z > 0) & (z < h)


def _wedge_inside(points, tip_deg=15.0, r=0.02, h=0.005):
    """Triangle (0, 0), (r, 0), r (cos t, sin t) extruded to h: an acute edge of t degrees at the origin."""
    t = np.radians(tip_deg)
    x, y, z = points.T
    s = np.sin(t) * x - np.cos(t) * y           # >= 0 below the edge at angle t
    return (y > 0) & (s > 0) & (x + y * (1 - np.cos(t)) / np.sin(t) < r) & (z > 0) & (z < h)


def test_signed_distance_sign_is_exact_at_edges_and_vertices():
    """Random points around a concave (L-shaped) and a sharp (15 deg wedge) prism: the sign is the
    analytic inside test's for every point (angle-weighted pseudo-normals). The closest face's
    normal alone misclassifies points whose closest point is on the sharp edge."""
    a, h, r, t = 0.01, 0.005, 0.02, np.radians(15.0)
    l_prism = _prism([(0, 0), (2 * a, 0), (2 * a, a), (a, a), (a, 2 * a), (0, 2 * a)],
                     [(0, 1, 2), (0, 2, 3), (0, 3, 4), (0, 4, 5)], h)
    wedge = _prism([(0, 0), (r, 0), (r * np.cos(t), r * np.sin(t))], [(0, 1, 2)], h)
    rng = np.random.default_rng(3)
    naive_wrong = []
    for mesh, inside in ((l_prism, _l_prism_inside), (wedge, _wedge_inside)):
        if mesh.volume < 0:
            mesh.invert()
        lo, hi = mesh.bounds
        points = rng.uniform(lo - 0.004, hi + 0.004, size=(20000, 3))
        query = SurfaceQuery(mesh)
        signed = query.signed_distance(points)
        keep = np.abs(signed) > 1e-9
        assert np.array_equal(signed[keep] < 0, inside(points[keep])), mesh
        closest, face, distance = query.closest(points)
        naive = np.einsum("ij,ij->i", points - closest, query.mesh.face_normals[face]) < 0
        naive_wrong.append(np.count_nonzero(naive[keep] != inside(points[keep])))
    assert naive_wrong[1] > 20, naive_wrong      # the sharp wedge's edge: the test can fail


def test_far_nodes_carry_the_sign_of_their_side():
    """Deep inside reads -band, far outside +band, and no node value jumps by more than the
    spacing to a neighbour (the field is 1-Lipschitz at the nodes)."""
    grid = _sphere_grid(band_m=2e-3)
    assert grid(np.zeros((1, 3)))[0] == -grid.band_m
    assert grid(np.array([[0.0225, 0.0, 0.0]]))[0] > 0
    corner = grid.origin_m + 0.5 * grid.spacing_m
    assert grid(corner[None])[0] == grid.band_m
    v = grid.values_m
    for axis in range(3):
        assert np.abs(np.diff(v, axis=axis)).max() <= grid.spacing_m * (1 + 1e-9)


def test_gradient_is_the_derivative_of_the_trilinear_field():
    grid = _sphere_grid()
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.021, 0.021, size=(300, 3))
    _, gradient = grid(points, gradient=True)
    h = 1e-7
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = h
        numeric = (grid(points + e) - grid(points - e)) / (2 * h)
        # cell faces make the derivative one-sided at a few points: compare the bulk
        close = np.abs(numeric - gradient[:, axis]) < 1e-6
        assert close.mean() > 0.97


def test_normal_field_is_continuous_and_radial():
    """The continuous gradient field: the sphere's radial unit normal near its surface (to the
    grid's resolution), no jump across a cell face (where the trilinear gradient jumps), and its
    Jacobian the derivative of the field (about (I - n n') / R on the sphere)."""
    grid = _sphere_grid(band_m=4e-3)
    rng = np.random.default_rng(2)
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = directions * (0.02 + rng.uniform(-1e-3, 1e-3, 200))[:, None]
    field, jacobian = grid.normal_field(points, derivative=True)
    assert np.abs(field - directions).max() < 0.02
    # across a cell face (x = a node plane): the field is continuous, the trilinear gradient is not
    face = grid.origin_m[0] + grid.spacing_m * np.round((0.02 - grid.origin_m[0]) / grid.spacing_m)
    across = np.array([[face - 1e-9, 0.0013, 0.0007], [face + 1e-9, 0.0013, 0.0007]])
    smooth = grid.normal_field(across)
    _, trilinear = grid(across, gradient=True)
    assert np.abs(smooth[1] - smooth[0]).max() < 1e-6
    assert np.abs(trilinear[1] - trilinear[0]).max() > 3e-4          # ~ spacing / (2 R)
    # the Jacobian: central differences of the field (inside the cells), and the sphere's curvature
    h = 1e-8
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = h
        numeric = (grid.normal_field(points + e) - grid.normal_field(points - e)) / (2 * h)
        close = np.abs(numeric - jacobian[:, :, axis]).max(axis=1) < 1e-3 * 50
        assert close.mean() > 0.97
    projector = np.eye(3) - directions[:, :, None] * directions[:, None, :]
    assert np.median(np.abs(jacobian - projector / 0.02).max(axis=(1, 2))) < 0.3 / 0.02


def test_cubic_field_interpolates_the_nodes_and_matches_scipy():
    """The tricubic B-spline: through the node values, equal to scipy's order-3 spline
    (map_coordinates, mirror boundaries) between them, and continued by distance outside."""
    grid = _sphere_grid(band_m=4e-3)
    field = CubicDistanceField(grid)
    index = np.array([[5, 7, 9], [20, 21, 22], [12, 30, 25]])
    nodes = grid.origin_m + grid.spacing_m * index
    np.testing.assert_allclose(field(nodes), grid.values_m[tuple(index.T)], atol=1e-12)
    rng = np.random.default_rng(3)
    points = rng.uniform(-0.022, 0.022, size=(300, 3))
    reference = ndimage.map_coordinates(grid.values_m, ((points - grid.origin_m) / grid.spacing_m).T,
                                        order=3, mode="mirror")
    np.testing.assert_allclose(field(points), reference, atol=1e-12)
    # near the sphere (R = 20 mm, 1 mm spacing): within the icosphere's faceting of the distance
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = 0.02 + rng.uniform(-1.5e-3, 1.5e-3, 200)
    np.testing.assert_allclose(field(directions * radii[:, None]), radii - 0.02, atol=3e-5)
    # outside the grid: the value one cell in from the face plus the distance to it
    inside = grid.origin_m + grid.spacing_m * np.array([1.0, 10.0, 10.0])
    outside = inside - np.array([0.05, 0.0, 0.0])
    assert abs(field(outside[None])[0] - field(inside[None])[0] - 0.05) < 1e-12


def test_cubic_field_gradient_and_hessian_are_its_derivatives():
    """Gradient and Hessian against central differences (continuous everywhere: C2), and the
    Hessian symmetric and about the sphere's curvature (I - n n') / R."""
    field = CubicDistanceField(_sphere_grid(band_m=4e-3))
    rng = np.random.default_rng(4)
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = directions * (0.02 + rng.uniform(-1e-3, 1e-3, 200))[:, None]
    value, gradient = field(points, gradient=True)
    normal, hessian = field.normal_field(points, derivative=True)
    np.testing.assert_array_equal(normal, gradient)
    assert np.abs(gradient - directions).max() < 0.05
    h = 1e-7
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = h
        numeric = (field(points + e) - field(points - e)) / (2 * h)
        np.testing.assert_allclose(gradient[:, axis], numeric, atol=1e-7)
        numeric = (field.normal_field(points + e) - field.normal_field(points - e)) / (2 * h)
        np.testing.assert_allclose(hessian[:, :, axis], numeric, atol=1e-4 * 50)
    np.testing.assert_allclose(hessian, hessian.transpose(0, 2, 1), atol=1e-12)
    projector = np.eye(3) - directions[:, :, None] * directions[:, None, :]
    assert np.median(np.abs(hessian - projector / 0.02).max(axis=(1, 2))) < 0.3 / 0.02
    # across a cell face the gradient has no jump (the trilinear one does: previous test)
    grid = field.grid
    face = grid.origin_m[0] + grid.spacing_m * np.round((0.02 - grid.origin_m[0]) / grid.spacing_m)
    across = np.array([[face - 1e-9, 0.0013, 0.0007], [face + 1e-9, 0.0013, 0.0007]])
    assert np.abs(np.diff(field.normal_field(across), axis=0)).max() < 1e-6


def test_vtu_tetrahedra_round_trip(tmp_path):
    """The .vtu writer: a parseable VTK XML file with the points, cells and arrays given."""
    import xml.etree.ElementTree as ET

    from kneeflow.meshio import save_vtu_tetrahedra

    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float)
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    path = save_vtu_tetrahedra(tmp_path / "t.vtu", points, tets, cell_data={"von_mises_pa": [1.5, 2.5]},
                               point_data={"displacement_m": np.eye(5, 3)})
    piece = ET.parse(path).getroot().find("UnstructuredGrid/Piece")
    assert piece.get("NumberOfPoints") == "5" and piece.get("NumberOfCells") == "2"
    arrays = {a.get("Name"): np.array(a.text.split(), float) for a in piece.iter("DataArray")}
    np.testing.assert_array_equal(arrays["Points"].reshape(-1, 3), points)
    np.testing.assert_array_equal(arrays["connectivity"].reshape(-1, 4), tets)
    np.testing.assert_array_equal(arrays["types"], [10, 10])
    np.testing.assert_array_equal(arrays["von_mises_pa"], [1.5, 2.5])
    assert arrays["displacement_m"].shape == (15,)
