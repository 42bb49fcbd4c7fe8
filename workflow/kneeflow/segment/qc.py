"""Quality measures of segmented surfaces: closedness, volume, surface distances."""

from __future__ import annotations

import numpy as np
import trimesh


def mesh_summary(mesh: trimesh.Trimesh) -> dict:
    """Face count, closed/manifold flags, volume (m^3) and area (m^2) of a mesh."""
    return {
        "faces": int(len(mesh.faces)),
        "vertices": int(len(mesh.vertices)),
        "watertight": bool(mesh.is_watertight),
        "winding_consistent": bool(mesh.is_winding_consistent),
        "volume_m3": float(mesh.volume) if mesh.is_watertight else None,
        "area_m2": float(mesh.area),
    }


def _points_on(mesh: trimesh.Trimesh, n_samples: int, seed: int) -> np.ndarray:
    points, _ = trimesh.sample.sample_surface_even(mesh, n_samples, seed=seed)
    if len(points) < n_samples // 2:  # sample_surface_even may return fewer; top up
        extra, _ = trimesh.sample.sample_surface(mesh, n_samples - len(points), seed=seed)
        points = np.vstack([points, extra])
    return points


def _with_short_edges(mesh: trimesh.Trimesh, max_edge_m: float) -> trimesh.Trimesh:
    """The same surface with no edge longer than ``max_edge_m`` (CAD-like slivers subdivided)."""
    if mesh.edges_unique_length.max() <= max_edge_m:
        return mesh
    vertices, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=max_edge_m)
    return trimesh.Trimesh(vertices, faces, process=False)


class SurfaceQuery:
    """Exact unsigned point-to-surface distances (m) to one mesh, prepared once for many queries.

    Exact point-to-triangle distances (trimesh) over the ``candidates`` triangles whose
    centroids are nearest the point (a KD-tree), after subdividing long edges to at most
    ``max_edge_m`` so that the closest triangle is always among them (slivers of CAD or
    convex-hull meshes would defeat a centroid search); memory stays bounded.
    """

    def __init__(self, mesh: trimesh.Trimesh, candidates: int = 12, max_edge_m: float = 1.5e-3):
        from scipy.spatial import cKDTree

        self.mesh = _with_short_edges(mesh, max_edge_m)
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
        points = np.asarray(points, dtype=float)
        out = np.empty(len(points))
        for start in range(0, len(points), chunk):
            block = points[start:start + chunk]
            _, index = self.tree.query(block, k=self.k)
            index = index.reshape(len(block), self.k)
            repeated = np.repeat(block, self.k, axis=0)
            nearest = trimesh.triangles.closest_point(self.triangles[index.ravel()], repeated)
            distance = np.linalg.norm(nearest - repeated, axis=1).reshape(len(block), self.k)
            out[start:start + chunk] = distance.min(axis=1)
        return out


def point_to_surface_distance(points: np.ndarray, mesh) -> np.ndarray:
    """Unsigned distance (m) from each point to a mesh surface (a trimesh or a :class:`SurfaceQuery`)."""
    query = mesh if isinstance(mesh, SurfaceQuery) else SurfaceQuery(mesh)
    return query.distance(points)


def symmetric_surface_distance(mesh_a: trimesh.Trimesh, mesh_b: trimesh.Trimesh,
                               n_samples: int = 20000, seed: int = 0,
                               exclude_near: list | None = None,
                               exclude_radius_m: float = 0.0, point_filter=None) -> dict:
    """Mean and 95th-percentile symmetric surface distance (mm) between two surfaces.

    ``exclude_near`` may hold prepared :class:`SurfaceQuery` objects (reused across calls).
    Points are sampled evenly on both surfaces, each measured to the other surface
    (exact point-to-triangle), and pooled. Points within ``exclude_radius_m`` of any
    mesh in ``exclude_near`` (e.g. metal, which replaces bone) are left out, and so are
    points for which ``point_filter(points) -> bool mask`` is False (e.g. points near the
    faces of the image volume, where a bone leaves the field of view).
    """
    a = _points_on(mesh_a, n_samples, seed)
    b = _points_on(mesh_b, n_samples, seed + 1)
    keep_a = np.ones(len(a), bool)
    keep_b = np.ones(len(b), bool)
    if point_filter is not None:
        keep_a &= point_filter(a)
        keep_b &= point_filter(b)
    for other in exclude_near or []:
        other = other if isinstance(other, SurfaceQuery) else SurfaceQuery(other)
        keep_a &= ~other.within(a, exclude_radius_m)
        keep_b &= ~other.within(b, exclude_radius_m)
    d_ab = point_to_surface_distance(a[keep_a], mesh_b)
    d_ba = point_to_surface_distance(b[keep_b], mesh_a)
    pooled = np.concatenate([d_ab, d_ba]) * 1e3
    if pooled.size == 0:
        return {"mean_mm": None, "p95_mm": None, "max_mm": None, "points": 0,
                "excluded_fraction": 1.0}
    return {
        "mean_mm": float(pooled.mean()),
        "p95_mm": float(np.percentile(pooled, 95)),
        "max_mm": float(pooled.max()),
        "points": int(pooled.size),
        "excluded_fraction": float(1 - (keep_a.sum() + keep_b.sum()) / (len(a) + len(b))),
    }


def inside_volume_filter(affine_m: np.ndarray, shape, margin_m: float):
    """A point filter keeping points at least ``margin_m`` inside the image volume's faces."""
    inverse = np.linalg.inv(affine_m)
    spacing = np.linalg.norm(np.asarray(affine_m)[:3, :3], axis=0)
    margin_vox = margin_m / spacing
    upper = np.asarray(shape, float) - 1.0

    def keep(points: np.ndarray) -> np.ndarray:
        ijk = points @ inverse[:3, :3].T + inverse[:3, 3]
        return np.all((ijk >= margin_vox) & (ijk <= upper - margin_vox), axis=1)

    return keep
