"""Shared surface geometry: exact point-to-surface distances (unsigned and signed) to triangle meshes.

Used by the segmentation QC (surface distances), the musculoskeletal stage (patella on the
trochlea) and the knee model (signed distance fields for contact). Plain trimesh/numpy.
"""

from __future__ import annotations

import contextlib
import contextvars
import os

import numpy as np
import trimesh

from .kernels import tricubic_bspline_lookup, trilinear_lookup


_BUILD_THREADS = contextvars.ContextVar("kneeflow_geometry_build_threads", default=1)


@contextlib.contextmanager
def build_threads(threads: int):
    """Within the block, :class:`SignedDistanceGrid` builds use ``threads`` threads (default 1;
    a rule passes its ``threads``). The numbers do not depend on it."""
    token = _BUILD_THREADS.set(max(1, int(threads)))
    try:
        yield
    finally:
        _BUILD_THREADS.reset(token)


def closest_point_on_triangles(triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Closest point (n, 3) of each triangle (n, 3, 3) to each point (n, 3), exact.

    Ericson, Real-Time Collision Detection (2005), section 5.1.5 (Voronoi regions of the
    vertices, edges and face), vectorised.
    """
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    ab, ac, ap = b - a, c - a, points - a
    dot = lambda u, v: np.einsum("ij,ij->i", u, v)  # noqa: E731
    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp = points - b
    d3, d4 = dot(ab, bp), dot(ac, bp)
    cp = points - c
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(invalid="ignore", divide="ignore"):
        denom = 1.0 / (va + vb + vc)
        v = vb * denom
        w = vc * denom
        out = a + ab * v[:, None] + ac * w[:, None]                       # inside the face
        # edges (assigned from the least to the most specific region)
        t_ab = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[m] = a[m] + t_ab[m, None] * ab[m]
        t_ac = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[m] = a[m] + t_ac[m, None] * ac[m]
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        out[m] = b[m] + t_bc[m, None] * (c[m] - b[m])
    # vertices
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    bad = ~np.isfinite(out).all(axis=1)          # degenerate triangles: nearest vertex
    if bad.any():
        cand = triangles[bad]
        k = np.linalg.norm(cand - points[bad, None], axis=2).argmin(axis=1)
        out[bad] = cand[np.arange(bad.sum()), k]
    return out


def with_short_edges(mesh: trimesh.Trimesh, max_edge_m: float):
    """The same surface with no edge longer than ``max_edge_m`` (CAD-like slivers subdivided), and
    for each of its faces the index of the face of ``mesh`` it lies in."""
    if mesh.edges_unique_length.max() <= max_edge_m:
        return mesh, np.arange(len(mesh.faces))
    vertices, faces, source_face = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=max_edge_m,
                                                                    return_index=True)
    return trimesh.Trimesh(vertices, faces, process=False), np.asarray(source_face, dtype=int)


def angle_weighted_pseudo_normals(mesh: trimesh.Trimesh):
    """Pseudo-normals of a triangle mesh for exact inside/outside tests (Baerentzen & Aanaes 2005,
    IEEE TVCG 11(3) 243-253): ``(face, edge, vertex)``, unnormalised.

    ``face`` (nf, 3): unit face normals; ``edge`` (nf, 3, 3): for each face the sum of the unit
    normals of the faces sharing its edge opposite vertex 0, 1 and 2; ``vertex`` (nv, 3): the sum
    of the unit normals of the faces around each vertex weighted by their angle there. Coincident
    vertices are merged first, so a triangle soup shares its edges. For a closed, consistently
    oriented mesh, the sign of (p - c) . n with n the pseudo-normal of the feature (face interior,
    edge or vertex) that holds the point c closest to p is the side of p, exactly.
    """
    triangles = np.asarray(mesh.triangles, dtype=float)
    cross = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    length = np.linalg.norm(cross, axis=1, keepdims=True)
    face = np.divide(cross, length, out=np.zeros_like(cross), where=length > 0)
    _, merged = trimesh.grouping.unique_rows(np.asarray(mesh.vertices, dtype=float))
    faces = merged[np.asarray(mesh.faces)]
    # the edge opposite vertex k joins the other two
    opposite = np.stack([faces[:, [1, 2]], faces[:, [2, 0]], faces[:, [0, 1]]], axis=1).reshape(-1, 2)
    _, edge_id = np.unique(np.sort(opposite, axis=1), axis=0, return_inverse=True)
    edge_id = edge_id.reshape(-1)
    edge_sum = np.zeros((edge_id.max() + 1, 3))
    np.add.at(edge_sum, edge_id, np.repeat(face, 3, axis=0))
    edge = edge_sum[edge_id].reshape(len(faces), 3, 3)
    angles = trimesh.triangles.angles(triangles)
    angles = np.nan_to_num(angles)
    vertex_sum = np.zeros((merged.max() + 1, 3))
    np.add.at(vertex_sum, faces.reshape(-1), (angles[:, :, None] * face[:, None, :]).reshape(-1, 3))
    vertex = vertex_sum[merged]
    return face, edge, vertex


class SurfaceQuery:
    """Exact unsigned point-to-surface distances (m) to one mesh, prepared once for many queries.

    Exact point-to-triangle distances (trimesh) over the ``candidates`` triangles whose
    centroids are nearest the point (a KD-tree), after subdividing long edges to at most
    ``max_edge_m`` so that the closest triangle is always among them (slivers of CAD or
    convex-hull meshes would defeat a centroid search); memory stays bounded.
    """

    def __init__(self, mesh: trimesh.Trimesh, candidates: int = 12, max_edge_m: float = 1.5e-3):
        from scipy.spatial import cKDTree

        self.source = mesh
        self.mesh, self.source_face = with_short_edges(mesh, max_edge_m)
        self.triangles = self.mesh.triangles
        self.tree = cKDTree(self.mesh.triangles_center)
        self.k = min(candidates, len(self.mesh.faces))
        self.max_edge_m = float(self.mesh.edges_unique_length.max())

    def within(self, points: np.ndarray, radius_m: float) -> np.ndarray:
        """Boolean mask of the points closer than ``radius_m`` to the surface.

        A point whose nearest triangle centroid is beyond ``radius_m`` plus the longest edge
        is certainly farther (a centroid lies within one edge length of every point of its
        triangle), so only the others need exact distances.
        """
        points = np.asarray(points, dtype=float)
        centroid_distance, _ = self.tree.query(points, k=1, distance_upper_bound=radius_m + self.max_edge_m)
        near = np.isfinite(centroid_distance)
        result = np.zeros(len(points), bool)
        if near.any():
            result[near] = self.distance(points[near]) < radius_m
        return result

    def distance(self, points: np.ndarray, chunk: int = 50000) -> np.ndarray:
        """Unsigned distance (m) of each point to the surface."""
        return self.closest(points, chunk)[2]

    def closest(self, points: np.ndarray, chunk: int = 50000):
        """Closest surface point, its face (index into ``self.mesh``) and the distance (m) of each point."""
        points = np.asarray(points, dtype=float)
        n = len(points)
        distance = np.empty(n)
        closest = np.empty((n, 3))
        face = np.empty(n, dtype=int)
        for start in range(0, n, chunk):
            block = points[start:start + chunk]
            _, index = self.tree.query(block, k=self.k)
            index = index.reshape(len(block), self.k)
            repeated = np.repeat(block, self.k, axis=0)
            nearest = closest_point_on_triangles(self.triangles[index.ravel()], repeated)
            dist = np.linalg.norm(nearest - repeated, axis=1).reshape(len(block), self.k)
            pick = dist.argmin(axis=1)
            rows = np.arange(len(block))
            distance[start:start + chunk] = dist[rows, pick]
            closest[start:start + chunk] = nearest.reshape(len(block), self.k, 3)[rows, pick]
            face[start:start + chunk] = index[rows, pick]
        return closest, face, distance

    def signed_distance(self, points: np.ndarray, workers: int = 1, chunk: int = 50000) -> np.ndarray:
        """Distance (m) to the surface, negative inside (behind the surface); blocks of ``chunk``
        points on ``workers`` threads (the same numbers for any ``workers``: each point is
        computed alone).

        The side is that of the angle-weighted pseudo-normal of the face, edge or vertex of the
        original mesh holding the closest point (:func:`angle_weighted_pseudo_normals`): exact for
        a closed, outward-oriented mesh, also where the closest point is on an edge or vertex (the
        closest face's normal alone gives the wrong side there beside sharp or concave edges).
        For an open articular surface: negative behind it; far from it the side of the nearest
        feature's pseudo-normal.
        """
        points = np.asarray(points, dtype=float)
        if not hasattr(self, "_pseudo_normals"):
            self._pseudo_normals = angle_weighted_pseudo_normals(self.source)
            self._source_triangles = np.asarray(self.source.triangles, dtype=float)
            self._source_faces = np.asarray(self.source.faces)
        if workers > 1 and len(points) > chunk:
            from concurrent.futures import ThreadPoolExecutor

            blocks = [points[start:start + chunk] for start in range(0, len(points), chunk)]
            with ThreadPoolExecutor(max_workers=workers) as pool:
                return np.concatenate(list(pool.map(lambda block: self._signed_distance(block, chunk), blocks)))
        return self._signed_distance(points, chunk)

    def _signed_distance(self, points: np.ndarray, chunk: int) -> np.ndarray:
        closest, face, distance = self.closest(points, chunk)
        face_normal, edge_normal, vertex_normal = self._pseudo_normals
        source = self.source_face[face]
        bary = trimesh.triangles.points_to_barycentric(self._source_triangles[source], closest)
        on_feature = bary < 1e-7          # zero barycentric coordinates: on an edge (one) or a vertex (two)
        count = on_feature.sum(axis=1)
        normal = face_normal[source].copy()
        edge_rows = np.flatnonzero(count == 1)
        if edge_rows.size:
            normal[edge_rows] = edge_normal[source[edge_rows], bary[edge_rows].argmin(axis=1)]
        vertex_rows = np.flatnonzero(count >= 2)
        if vertex_rows.size:
            corner = self._source_faces[source[vertex_rows], bary[vertex_rows].argmax(axis=1)]
            normal[vertex_rows] = vertex_normal[corner]
        side = np.einsum("ij,ij->i", points - closest, normal)
        return np.where(side < 0, -distance, distance)


def cache_path(prefix: str, parts, cache_dir=None):
    """A file path in the on-disk cache (``cache_dir``, default ``$KNEEFLOW_CACHE`` or
    ``~/.cache/kneeflow``) named by ``prefix`` and a SHA-256 of ``parts`` (arrays, str, bytes).
    Cached results are pure functions of their inputs: the key must name everything they depend on."""
    import hashlib
    import os
    from pathlib import Path

    folder = Path(cache_dir or os.environ.get("KNEEFLOW_CACHE") or Path.home() / ".cache" / "kneeflow")
    digest = hashlib.sha256()
    for part in parts:
        if isinstance(part, np.ndarray) or isinstance(part, (list, tuple)):
            array = np.ascontiguousarray(part)
            digest.update(str(array.dtype).encode() + str(array.shape).encode())
            digest.update(array.tobytes())
        elif isinstance(part, bytes):
            digest.update(part)
        else:
            digest.update(str(part).encode())
        digest.update(b"|")
    return folder / f"{prefix}-{digest.hexdigest()[:24]}.npz"


def _near_points_mask(origin_m, spacing_m: float, shape, centres_m: np.ndarray, reach_m: float) -> np.ndarray:
    """Flat mask of the nodes ``origin_m + spacing_m * index`` of a grid of ``shape`` that may lie
    within ``reach_m`` of one of the points ``centres_m``: a superset (never misses one).

    The points are binned into cubic cells of edge c (at least 0.5 mm) over the grid padded by
    ``reach_m``; the Euclidean distance transform of the occupied cells bounds each node's distance
    to the nearest point from below by (cell-centre distance - sqrt(3) c). About 50 times faster
    than a bounded nearest-neighbour query of every node (57 s for 2.4 million nodes).
    """
    from scipy import ndimage

    cell = max(float(spacing_m), 0.5e-3)
    pad = int(np.ceil(reach_m / cell)) + 1
    extent = np.asarray(shape) * spacing_m
    lower = np.asarray(origin_m, dtype=float) - pad * cell
    cells = np.ceil(extent / cell).astype(int) + 2 * pad + 1
    index = np.floor((np.asarray(centres_m, dtype=float) - lower) / cell).astype(int)
    inside = np.all((index >= 0) & (index < cells), axis=1)
    empty = np.ones(tuple(cells), bool)
    empty[tuple(index[inside].T)] = False
    if empty.all():
        return np.zeros(int(np.prod(shape)), bool)
    reach_cells = ndimage.distance_transform_edt(empty) * cell - np.sqrt(3.0) * cell * (1 + 1e-9) <= reach_m
    axes = [np.floor((origin_m[i] + spacing_m * np.arange(shape[i]) - lower[i]) / cell).astype(int)
            for i in range(3)]
    return reach_cells[np.ix_(*axes)].reshape(-1)


class SignedDistanceGrid:
    """A signed distance field (m) of a surface sampled once on a regular grid, trilinear lookups.

    The grid covers the mesh's bounding box (or ``bounds_m``, (2, 3) lower and upper corners: the
    region that can come into contact) plus ``margin_m`` with spacing ``spacing_m``, in the
    mesh's own frame. Node values are exact signed distances (:meth:`SurfaceQuery.signed_distance`)
    clipped to +-``band_m``: nodes farther than the band from the surface hold +-band only
    (contact never needs more), with the sign of their side (one exact signed distance per
    connected region of such nodes), so the field stays 1-Lipschitz at the nodes. Lookups (:meth:`__call__`) are vectorised and O(1) per point;
    points outside the grid read the nearest grid value plus their distance to the grid. Trilinear interpolation of a distance
    field errs by about spacing^2 / (8 R) for a surface of radius R (0.5 mm, R = 20 mm: 1.6 um).
    The exact distances are computed on ``workers`` threads (default: those of :func:`build_threads`, else 1); the
    values do not depend on it.
    """

    def __init__(self, mesh: trimesh.Trimesh, spacing_m: float = 0.5e-3, margin_m: float = 3e-3,
                 band_m: float = 6e-3, bounds_m: np.ndarray | None = None, workers: int | None = None):
        if spacing_m <= 0 or margin_m < 0 or band_m <= 0:
            raise ValueError("spacing_m and band_m must be positive, margin_m non-negative")
        self.spacing_m = float(spacing_m)
        self.band_m = float(band_m)
        box = np.asarray(mesh.bounds if bounds_m is None else bounds_m, dtype=float)
        lower = box[0] - margin_m
        upper = box[1] + margin_m
        self.shape = tuple(int(s) for s in np.ceil((upper - lower) / spacing_m).astype(int) + 1)
        self.origin_m = lower
        axes = [self.origin_m[i] + spacing_m * np.arange(self.shape[i]) for i in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        query = SurfaceQuery(mesh, candidates=8)
        values = np.full(len(nodes), self.band_m)
        # only nodes within band + the longest edge of a triangle centroid can lie within the
        # band; they get exact distances
        near = _near_points_mask(self.origin_m, self.spacing_m, self.shape, query.mesh.triangles_center,
                                 self.band_m + query.max_edge_m)
        workers = _BUILD_THREADS.get() if workers is None else int(workers)
        values[near] = np.clip(query.signed_distance(nodes[near], workers=workers), -self.band_m, self.band_m)
        # the far nodes form regions separated by the band, each wholly inside or outside the
        # surface: one exact signed distance per region gives its sign
        from scipy import ndimage
        regions, count = ndimage.label(~near.reshape(self.shape))
        if count:
            flat = regions.reshape(-1)
            first = ndimage.minimum_position(np.arange(flat.size).reshape(self.shape), regions,
                                             index=np.arange(1, count + 1))
            firsts = np.array([np.ravel_multi_index(f, self.shape) for f in first])
            signs = np.sign(query.signed_distance(nodes[firsts]))
            signs[signs == 0] = 1.0
            far = flat > 0
            values[far] = self.band_m * signs[flat[far] - 1]
        self.values_m = values.reshape(self.shape)

    @classmethod
    def cached(cls, mesh: trimesh.Trimesh, cache_dir=None, **kwargs) -> "SignedDistanceGrid":
        """The grid of ``mesh`` from an on-disk cache keyed by the mesh and settings (built and
        stored on a miss). ``cache_dir``: default ``$KNEEFLOW_CACHE`` or ``~/.cache/kneeflow``."""
        path = cache_path("sdf", [mesh.vertices, mesh.faces, repr(sorted(kwargs.items())), "pseudo-normal sign v3"],
                          cache_dir)
        if path.is_file():
            try:
                data = np.load(path)
                grid = cls.__new__(cls)
                grid.values_m = data["values_m"]
                grid.origin_m = data["origin_m"]
                grid.spacing_m = float(data["spacing_m"])
                grid.band_m = float(data["band_m"])
                grid.shape = tuple(int(v) for v in grid.values_m.shape)
                return grid
            except (OSError, KeyError, ValueError):
                pass  # unreadable cache entry: rebuild
        grid = cls(mesh, **kwargs)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.stem}-{os.getpid()}.npz")
            np.savez(tmp, values_m=grid.values_m, origin_m=grid.origin_m, spacing_m=grid.spacing_m,
                     band_m=grid.band_m)
            os.replace(tmp, path)
        except OSError:
            pass  # a read-only cache is not an error
        return grid

    def __call__(self, points: np.ndarray, gradient: bool = False):
        """Signed distance (m) at each point (n, 3), in the mesh frame; with ``gradient`` also d/dx (n, 3)."""
        points = np.ascontiguousarray(points, dtype=float)
        shape = points.shape
        if not hasattr(self, "_flat_values"):
            self._flat_values = np.ascontiguousarray(self.values_m, dtype=float).reshape(-1)
            self._shape_array = np.asarray(self.shape, dtype=np.int64)
        value, grad = trilinear_lookup(self._flat_values, self._shape_array, np.asarray(self.origin_m, dtype=float),
                                       float(self.spacing_m), points.reshape(-1, 3), bool(gradient))
        value = value.reshape(shape[:-1])
        return (value, grad.reshape(shape)) if gradient else value

    def normal_field(self, points: np.ndarray, derivative: bool = False):
        """A continuous gradient field (n, 3) at points (n, 3): the nodes' central-difference
        gradients of the distance (one-sided at the grid's faces) interpolated trilinearly, and with
        ``derivative`` its Jacobian (n, 3, 3), [a, b] = d g_a / d x_b (about the surface's
        curvature). The trilinear field's own gradient (:meth:`__call__`) jumps across cell faces
        (by about spacing / R); forces along this one do not."""
        points = np.ascontiguousarray(points, dtype=float).reshape(-1, 3)
        if not hasattr(self, "_flat_gradients"):
            nodal = np.gradient(np.asarray(self.values_m, float), self.spacing_m)
            self._flat_gradients = [np.ascontiguousarray(g).reshape(-1) for g in nodal]
            self._shape_array = np.asarray(self.shape, dtype=np.int64)
        origin = np.asarray(self.origin_m, dtype=float)
        looked = [trilinear_lookup(g, self._shape_array, origin, float(self.spacing_m), points, bool(derivative))
                  for g in self._flat_gradients]
        field = np.stack([v for v, _ in looked], axis=1)
        return (field, np.stack([d for _, d in looked], axis=1)) if derivative else field


class CubicDistanceField:
    """The tricubic B-spline (C2) through a :class:`SignedDistanceGrid`'s node values, with exact
    gradient and Hessian: a distance whose value, gradient (the contact normal) and Hessian (its
    turn) belong to one function, so that forces along the gradient are exactly minus the
    gradient of an energy of the distance, and a Newton tangent from the Hessian is exact.

    The spline's coefficients are the node values prefiltered (Unser 1999, IEEE Signal Process
    Mag 16(6):22; ``scipy.ndimage.spline_filter``, mirror boundaries); it interpolates the node
    values, errs by O(spacing^4) on a smooth surface (trilinear: spacing^2 / (8 R)) and costs 64
    coefficient reads per point (:func:`~kneeflow.kernels.tricubic_bspline_lookup`). One cell in
    from the grid's faces it continues by distance (value only). Same call contract as the grid:
    ``field(points)``, ``field(points, gradient=True)``, :meth:`normal_field`.
    """

    def __init__(self, grid: SignedDistanceGrid):
        from scipy import ndimage

        if min(grid.shape) < 4:
            raise ValueError(f"a cubic distance field needs at least 4 nodes per axis, the grid has {grid.shape}")
        self.grid = grid
        self.spacing_m = float(grid.spacing_m)
        self.origin_m = np.asarray(grid.origin_m, dtype=float)
        self.shape = tuple(grid.shape)
        coefficients = ndimage.spline_filter(np.asarray(grid.values_m, dtype=float), order=3, mode="mirror")
        self._coefficients = np.ascontiguousarray(coefficients).reshape(-1)
        self._shape_array = np.asarray(self.shape, dtype=np.int64)

    def _lookup(self, points: np.ndarray, derivatives: int):
        points = np.ascontiguousarray(points, dtype=float).reshape(-1, 3)
        return tricubic_bspline_lookup(self._coefficients, self._shape_array, self.origin_m, self.spacing_m,
                                       points, derivatives)

    def __call__(self, points: np.ndarray, gradient: bool = False):
        """Signed distance (m) at points (..., 3); with ``gradient`` also d/dx (..., 3)."""
        shape = np.shape(points)
        value, grad, _ = self._lookup(points, 1 if gradient else 0)
        value = value.reshape(shape[:-1])
        return (value, grad.reshape(shape)) if gradient else value

    def normal_field(self, points: np.ndarray, derivative: bool = False):
        """The gradient (n, 3) at points (n, 3) and with ``derivative`` the Hessian (n, 3, 3)."""
        _, grad, hess = self._lookup(points, 2 if derivative else 1)
        return (grad, hess) if derivative else grad
