"""Surface meshes from a labelled CT with sub-voxel edge placement.

A structure's surface is placed where the blurred CT crosses half-way between the
structure's edge intensity and the local intensity of whatever lies outside it
(the half-maximum criterion of edge detection for a blurred step,
e.g. Prevrhal et al. 1999, Med Phys 26:1717). A fixed low threshold instead puts the
surface a fraction of the blur width too far out. The local outside intensity is a
normalised Gaussian convolution over the voxels just outside the structure, so
bone next to soft tissue, next to metal or next to another bone each get their own
level. Other structures are masked by a nearest-label (Voronoi) partition so two
bones a millimetre apart give two surfaces.

Then: marching cubes (Lorensen & Cline 1987, scikit-image) in voxel-index space,
padding offset removed, mapped through the full NIfTI affine (oblique grids work),
outward normals, Taubin smoothing (Taubin 1995, lambda 0.5, mu -0.53), quadric
decimation to a face budget (Garland & Heckbert 1997, fast-simplification), and a
check that the result is closed and manifold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage

from ..imaging.volume import Volume, upsample_nearest


@dataclass(frozen=True)
class MeshingSettings:
    """Meshing controls (metres, counts)."""

    face_count: int = 20000
    taubin_iterations: int = 10
    outside_band_m: tuple[float, float] = (1.0e-3, 3.0e-3)
    inside_band_m: float = 2.0e-3
    inside_percentile: float = 90.0
    outside_sigma_m: float = 2.0e-3
    partition_sigma_m: float = 0.5e-3         # smoothing of the structure's region boundary
    min_component_fraction: float = 1.0      # keep pieces at least this fraction of the largest (1 = largest only)
    fill_depth_m: float = 1.0e-3             # mask voxels deeper than this are inside (marrow, cancellous)
    iso_mode: str = "half_maximum"          # or "mask" (label mask only, no intensities)


def nearest_label_partition(labels: np.ndarray, spacing_m: np.ndarray, max_distance_m: float,
                            working_spacing_m: float = 1.0e-3) -> np.ndarray:
    """Assign every voxel within ``max_distance_m`` of a label to its nearest label (0 beyond).

    Computed on a grid of about ``working_spacing_m`` (strided samples of the labels) and
    brought back by nearest neighbour: the partition only decides the gaps between
    structures; each structure's own voxels are always its own (see :func:`structure_surface`).
    """
    factor = max(1, int(round(working_spacing_m / float(np.min(spacing_m)))))
    coarse = labels[::factor, ::factor, ::factor]
    distance, (ii, jj, kk) = ndimage.distance_transform_edt(coarse == 0, sampling=np.asarray(spacing_m) * factor,
                                                            return_indices=True)
    partition = coarse[ii, jj, kk]
    partition[distance > max_distance_m] = 0
    return upsample_nearest(partition, factor, labels.shape)


def structure_surface(volume: Volume, labels: np.ndarray, partition: np.ndarray, value: int,
                      settings: MeshingSettings = MeshingSettings()) -> tuple[trimesh.Trimesh, dict]:
    """Closed surface (m, world frame) of label ``value``, with the iso levels used."""
    from skimage.measure import marching_cubes

    spacing = volume.spacing_m
    mask = labels == value
    pad_vox = int(np.ceil(settings.outside_band_m[1] / spacing.min())) + 3
    lo = np.maximum(np.argwhere(mask).min(axis=0) - pad_vox, 0)
    hi = np.minimum(np.argwhere(mask).max(axis=0) + pad_vox + 1, np.array(mask.shape))
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    mask_box = mask[box]
    labels_box = labels[box]
    region = ((partition[box] == value) | mask_box) & ((labels_box == 0) | mask_box)
    info: dict = {}
    if settings.iso_mode == "mask":
        field = ndimage.gaussian_filter(mask_box.astype(np.float32), 0.5)
        iso = np.full(field.shape, 0.5, dtype=np.float32)
        info["iso_mode"] = "mask"
    else:
        ct = np.asarray(volume.data[box], dtype=np.float32)
        outside_dist = _band_distance(~mask_box, spacing)
        inside_dist = ndimage.distance_transform_edt(mask_box, sampling=spacing)  # exact: sets the fill
        inner_band = mask_box & (inside_dist <= settings.inside_band_m)
        edge_hu = float(np.percentile(ct[inner_band], settings.inside_percentile))
        outer_band = (outside_dist >= settings.outside_band_m[0]) & (outside_dist <= settings.outside_band_m[1])
        weight = outer_band.astype(np.float32)
        sigma_vox = settings.outside_sigma_m / spacing
        numerator = ndimage.gaussian_filter(ct * weight, sigma_vox)
        denominator = ndimage.gaussian_filter(weight, sigma_vox)
        fallback = float(np.median(ct[outer_band])) if outer_band.any() else float(ct.min())
        outside_hu = np.where(denominator > 1e-3, numerator / np.maximum(denominator, 1e-6), fallback)
        iso = 0.5 * (edge_hu + outside_hu)
        # voxels of other structures never count as inside this one
        low = float(min(ct.min(), fallback)) - 1.0
        # (a smooth weight, not a cliff, so the partition's blocky boundary leaves no slivers)
        weight_in = ndimage.gaussian_filter(region.astype(np.float32), settings.partition_sigma_m / spacing)
        weight_in = np.where(mask_box, 1.0, weight_in)
        field = low + (ct - low) * weight_in
        # keep the inside of the structure inside even where noise dips below the level
        deep = mask_box & (inside_dist > settings.fill_depth_m)
        field = np.where(deep, np.maximum(field, iso + 1.0), field)
        info.update(iso_mode="half_maximum", edge_hu=edge_hu,
                    outside_hu_median=float(np.median(outside_hu[outer_band])) if outer_band.any() else None,
                    iso_hu_median=float(np.median(iso[outer_band | inner_band])))
    level_field = (field - iso).astype(np.float32)
    padded = np.pad(level_field, 1, mode="constant", constant_values=-1.0)
    verts, faces, _normals, _values = marching_cubes(padded, level=0.0, allow_degenerate=False)
    ijk = verts - 1.0 + lo  # remove the padding offset, back to full-volume indices
    mesh = trimesh.Trimesh(volume.index_to_world(ijk), faces, process=True)
    mesh = _significant_closed_components(mesh, settings.min_component_fraction)
    if mesh.volume < 0:
        mesh.invert()
    raw_faces = len(mesh.faces)
    if settings.taubin_iterations > 0:
        trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.53, iterations=settings.taubin_iterations)
    if settings.face_count and len(mesh.faces) > settings.face_count:
        mesh = _decimate_closed(mesh, settings.face_count)
    info.update(marching_cubes_faces=int(raw_faces), faces=int(len(mesh.faces)))
    return mesh, info


def _band_distance(mask: np.ndarray, spacing_m: np.ndarray, working_spacing_m: float = 1.0e-3) -> np.ndarray:
    """Distance (m) from each voxel of ``mask`` to the nearest voxel outside it, on a ~1 mm grid.

    Only used to define bands a millimetre or more wide, so the coarse grid (and its
    half-voxel offset) is ample and keeps the cost a fraction of a full-resolution EDT.
    """
    factor = max(1, int(round(working_spacing_m / float(np.min(spacing_m)))))
    if factor == 1:
        return ndimage.distance_transform_edt(mask, sampling=spacing_m)
    coarse = ndimage.distance_transform_edt(mask[::factor, ::factor, ::factor], sampling=spacing_m * factor)
    return upsample_nearest(coarse, factor, mask.shape)


def _significant_closed_components(mesh: trimesh.Trimesh, fraction: float) -> trimesh.Trimesh:
    """The largest closed piece, plus every other closed piece of at least ``fraction`` of its volume.

    Implants can be several solids (a tray and a separate stem); a bone is one.
    """
    if fraction >= 1.0:
        return _largest_closed_component(mesh)
    parts = [p for p in mesh.split(only_watertight=False) if p.is_watertight]
    if not parts:
        return mesh
    volumes = [abs(p.volume) for p in parts]
    largest = max(volumes)
    keep = [p for p, v in zip(parts, volumes) if v >= fraction * largest]
    return keep[0] if len(keep) == 1 else trimesh.util.concatenate(keep)


def _largest_closed_component(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    parts = mesh.split(only_watertight=False)
    if len(parts) <= 1:
        return mesh
    closed = [p for p in parts if p.is_watertight]
    pool = closed or parts
    return max(pool, key=lambda p: abs(p.volume) if p.is_watertight else p.area)


def _decimate_closed(mesh: trimesh.Trimesh, face_count: int) -> trimesh.Trimesh:
    """Quadric decimation that keeps the mesh closed and its volume (retries more gently).

    A result is accepted when it is one closed, consistently wound component whose volume is
    within 1 % of the input's; otherwise the target is raised, and after four tries the
    undecimated mesh is returned.
    """
    target = face_count
    volume = abs(mesh.volume)
    for _attempt in range(4):
        candidate = mesh.simplify_quadric_decimation(face_count=target)
        candidate.merge_vertices()
        candidate.update_faces(candidate.nondegenerate_faces())
        candidate.remove_unreferenced_vertices()
        parts = candidate.split(only_watertight=False)
        if len(parts) > 1:
            candidate = max(parts, key=lambda p: len(p.faces))
        if not candidate.is_watertight:
            trimesh.repair.fill_holes(candidate)
        if candidate.is_watertight and candidate.is_winding_consistent:
            if candidate.volume < 0:
                candidate.invert()
            if abs(candidate.volume - volume) <= 0.01 * volume:
                return candidate
        target = int(target * 1.3)
    return _manifold_simplify(mesh, face_count)


def _manifold_simplify(mesh: trimesh.Trimesh, face_count: int,
                       tolerances_m=(2e-5, 5e-5, 1e-4)) -> trimesh.Trimesh:
    """Fallback decimation that cannot break manifoldness (manifold3d ``simplify``).

    Used where quadric decimation would pinch the surface into non-manifold edges (thin
    walls, screw holes). Stops at the first tolerance reaching the face budget, never
    beyond 0.1 mm.
    """
    import manifold3d

    solid = manifold3d.Manifold(manifold3d.Mesh(vert_properties=np.asarray(mesh.vertices, np.float32),
                                                tri_verts=np.asarray(mesh.faces, np.uint32)))
    if solid.status() != manifold3d.Error.NoError:
        return mesh
    best = mesh
    for tolerance in tolerances_m:
        simplified = solid.simplify(tolerance).to_mesh()
        candidate = trimesh.Trimesh(np.asarray(simplified.vert_properties[:, :3], float),
                                    np.asarray(simplified.tri_verts), process=False)
        if not (candidate.is_watertight and candidate.is_winding_consistent):
            break
        best = candidate
        if len(best.faces) <= face_count:
            break
    if best.volume < 0:
        best.invert()
    return best
