"""Quality measures of segmented surfaces: closedness, volume, surface distances."""

from __future__ import annotations

import numpy as np
import trimesh

from ..geometry import SurfaceQuery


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
