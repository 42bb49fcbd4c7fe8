"""CT-like phantom volumes from closed surface meshes (metres, Hounsfield units).

Each structure is rasterised with exact partial volume along the voxel k axis and
``supersample**2`` parity rays per voxel column in (i, j) (:func:`mesh_occupancy`);
structures are composited in list order (painter's rule), bone-like materials get a
cortical shell of given thickness, then a Gaussian point-spread function and seeded
Gaussian noise are applied (:func:`phantom_ct`). :func:`run_phantom_ct` is the file-level
entry point (meshes and poses in, NIfTI out, summary dict back).
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage

from ..errors import InputError
from .volume import Volume, save_volume

__all__ = ["Material", "MATERIALS", "grid_around", "mesh_occupancy", "phantom_ct", "run_phantom_ct",
           "HU_STORE_MIN", "HU_STORE_MAX"]

#: Stored (int16) HU range of :func:`run_phantom_ct`: air floor of clinical scanners, int16 max.
HU_STORE_MIN = -1024
HU_STORE_MAX = 32767

#: Fraction of mesh-hitting rays allowed an odd crossing count (dropped) before an open mesh is an error.
ODD_RAY_TOLERANCE = 1e-3

# Tiny irrational sub-ray offsets (voxel units) so no ray passes exactly through a vertex or edge.
_JITTER_U = 1e-7 * math.sqrt(2.0)
_JITTER_V = 1e-7 * math.sqrt(3.0)
_CANDIDATES_PER_CHUNK = 1 << 19   # (ray, triangle) candidate pairs per vectorised chunk
_DEPOSIT_ELEMS_PER_SLAB = 1 << 22  # float64 cells of the difference array per slab (32 MB)


@dataclass(frozen=True)
class Material:
    """CT appearance of a structure: interior HU, optional cortical shell (HU, thickness in m)."""

    name: str
    hu: float
    cortical_hu: float | None = None
    cortical_thickness_m: float = 0.0

    def __post_init__(self):
        field = f"material '{self.name}'"
        if not np.isfinite(self.hu):
            raise InputError(None, f"{field} hu", "a finite HU value", repr(self.hu))
        if self.cortical_hu is not None and not np.isfinite(self.cortical_hu):
            raise InputError(None, f"{field} cortical_hu", "a finite HU value or None", repr(self.cortical_hu))
        if not (np.isfinite(self.cortical_thickness_m) and self.cortical_thickness_m >= 0):
            raise InputError(None, f"{field} cortical_thickness_m", "a thickness >= 0 (m)",
                             repr(self.cortical_thickness_m))
        if self.cortical_thickness_m > 0.05:
            raise InputError(None, f"{field} cortical_thickness_m",
                             "a thickness in metres (at most 0.05 m)",
                             f"{self.cortical_thickness_m!r}, which looks like millimetres")

    @property
    def has_shell(self) -> bool:
        return self.cortical_hu is not None and self.cortical_thickness_m > 0


#: Predefined materials, typical clinical CT numbers (120 kVp; e.g. the HU tables in
#: Buzug 2008, *Computed Tomography*, Springer, and Schneider et al. 1996, Phys Med Biol 41:111):
#: cortical bone ~1000-1900 HU, cancellous bone ~200-400 HU, muscle/soft tissue 35-55 HU,
#: fat -120..-90 HU, air -1000 HU. CoCr and Ti implants exceed the 12-bit clinical range
#: (3071 HU) and saturate, so "metal" is 3000 HU. UHMWPE (density ~0.93 g/cm3) images like
#: fat, about -80 HU, i.e. not visible as bone.
MATERIALS: dict[str, Material] = {
    "bone": Material("bone", hu=300.0, cortical_hu=1200.0, cortical_thickness_m=1.5e-3),
    "metal": Material("metal", hu=3000.0),
    "polyethylene": Material("polyethylene", hu=-80.0),
    "soft_tissue": Material("soft_tissue", hu=40.0),
    "fat": Material("fat", hu=-100.0),
    "air": Material("air", hu=-1000.0),
}


# ----------------------------------------------------------------------------------------------
# grid

def _check_rotation(rotation, field="rotation") -> np.ndarray:
    rot = np.asarray(rotation, dtype=float)
    if rot.shape != (3, 3) or not np.all(np.isfinite(rot)):
        raise InputError(None, field, "a finite 3x3 rotation matrix", f"array of shape {rot.shape}")
    if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
        raise InputError(None, field, "a proper rotation (orthonormal, det +1)",
                         np.array2string(rot, precision=4))
    return rot


def grid_around(meshes: list[trimesh.Trimesh], spacing_m: float, margin_m: float,
                rotation: np.ndarray | None = None) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Voxel grid (4x4 ``affine_m`` voxel index -> m, shape) covering all meshes plus ``margin_m``.

    Isotropic spacing ``spacing_m`` (m). If ``rotation`` (3x3) is given, the voxel axes are
    its columns (an oblique grid). The grid is centred on the meshes' bounding box.
    """
    if not np.isfinite(spacing_m) or spacing_m <= 0:
        raise InputError(None, "spacing_m", "a voxel spacing > 0 (m)", repr(spacing_m))
    if not np.isfinite(margin_m) or margin_m < 0:
        raise InputError(None, "margin_m", "a margin >= 0 (m)", repr(margin_m))
    if len(meshes) == 0:
        raise InputError(None, "meshes", "at least one mesh", "an empty list")
    rot = np.eye(3) if rotation is None else _check_rotation(rotation)
    pts = np.vstack([np.asarray(m.vertices, dtype=float) for m in meshes])
    if len(pts) == 0 or not np.all(np.isfinite(pts)):
        raise InputError(None, "meshes", "meshes with finite vertices", "empty or non-finite vertices")
    local = pts @ rot  # coordinates along the grid axes (columns of rot)
    lo = local.min(axis=0) - margin_m
    hi = local.max(axis=0) + margin_m
    n = np.ceil((hi - lo) / spacing_m - 1e-9).astype(np.int64) + 1
    if np.prod(n.astype(float)) > 1e9:
        raise InputError(None, "spacing_m", "a grid of at most 1e9 voxels (are the meshes in metres?)",
                         f"shape {tuple(int(x) for x in n)} at {spacing_m:g} m spacing")
    lo -= ((n - 1) * spacing_m - (hi - lo)) / 2.0  # centre the grid on the bounding box
    affine = np.eye(4)
    affine[:3, :3] = rot * spacing_m
    affine[:3, 3] = rot @ lo
    return affine, (int(n[0]), int(n[1]), int(n[2]))


# ----------------------------------------------------------------------------------------------
# occupancy

def _check_grid(affine_m, shape) -> tuple[np.ndarray, tuple[int, int, int]]:
    affine = np.asarray(affine_m, dtype=float)
    if affine.shape != (4, 4) or not np.all(np.isfinite(affine)) or abs(np.linalg.det(affine[:3, :3])) < 1e-30:
        raise InputError(None, "affine_m", "a finite, invertible 4x4 voxel-to-world affine (m)",
                         np.array2string(np.asarray(affine_m), precision=4))
    try:
        shp = tuple(int(s) for s in shape)
    except (TypeError, ValueError):
        raise InputError(None, "shape", "three positive integers", repr(shape)) from None
    if len(shp) != 3 or min(shp) < 1 or any(s != float(t) for s, t in zip(shp, shape)):
        raise InputError(None, "shape", "three positive integers", repr(shape))
    return affine, shp


def _check_supersample(supersample) -> int:
    try:
        ok = not isinstance(supersample, bool) and int(supersample) == supersample and 1 <= supersample <= 16
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(None, "supersample", "an integer from 1 to 16 (rays per voxel edge)",
                         repr(supersample))
    return int(supersample)


def _occupancy_block(mesh: trimesh.Trimesh, affine: np.ndarray, shape: tuple[int, int, int],
                     S: int, path=None, field: str = "mesh", out: np.ndarray | None = None):
    """Occupancy of the mesh's bounding sub-block: (slices, float32 block, stats) or (None, None, stats).

    With ``out`` (full float32 grid of zeros) the block is written into ``out[slices]`` (a view).
    """
    ni, nj, nk = shape
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if faces.ndim != 2 or len(faces) == 0:
        raise InputError(path, field, "a triangle mesh with at least one face", "no faces")
    inv = np.linalg.inv(affine)
    verts = np.asarray(mesh.vertices, dtype=float) @ inv[:3, :3].T + inv[:3, 3]
    if not np.all(np.isfinite(verts)):
        raise InputError(path, field, "finite vertex coordinates", "NaN or infinite vertices")
    stats = {"rays_hit": 0, "odd_rays_dropped": 0, "crossings": 0}
    vmin, vmax = verts.min(axis=0), verts.max(axis=0)
    lo = np.maximum(np.ceil(vmin - 0.5), 0).astype(np.int64)
    hi = np.minimum(np.floor(vmax + 0.5) + 1, shape).astype(np.int64)  # exclusive
    if np.any(hi <= lo):
        return None, None, stats
    (i0, j0, k0), (i1, j1, k1) = lo, hi
    nib, njb, nkb = int(i1 - i0), int(j1 - j0), int(k1 - k0)

    # sub-ray fine grid: ray (I, J) at u = (I + 0.5)/S - 0.5 + jitter, I in [i0*S, i1*S)
    tri = verts[faces]  # (F, 3 vertices, 3 coords)
    tu, tv, tk = tri[..., 0], tri[..., 1], tri[..., 2]
    Ilo = np.maximum(np.ceil(S * (tu.min(1) - _JITTER_U + 0.5) - 0.5), i0 * S).astype(np.int64)
    Ihi = np.minimum(np.floor(S * (tu.max(1) - _JITTER_U + 0.5) - 0.5), i1 * S - 1).astype(np.int64)
    Jlo = np.maximum(np.ceil(S * (tv.min(1) - _JITTER_V + 0.5) - 0.5), j0 * S).astype(np.int64)
    Jhi = np.minimum(np.floor(S * (tv.max(1) - _JITTER_V + 0.5) - 0.5), j1 * S - 1).astype(np.int64)
    nI = np.maximum(Ihi - Ilo + 1, 0)
    nJ = np.maximum(Jhi - Jlo + 1, 0)
    ncand = nI * nJ
    keep = np.flatnonzero(ncand)
    # Edge functions on canonically ordered edges (lower vertex id first), so the two triangles
    # sharing an edge evaluate bit-identical values; exact zeros are broken by a fixed symbolic
    # perturbation of the ray, which makes the parity count watertight.
    edge_data = []
    for p, q in ((0, 1), (1, 2), (2, 0)):  # edge a->b (weight of c), b->c (of a), c->a (of b)
        fp, fq = faces[keep, p], faces[keep, q]
        canon = fp < fq
        lo_u = np.where(canon, tu[keep, p], tu[keep, q])
        lo_v = np.where(canon, tv[keep, p], tv[keep, q])
        du = np.where(canon, tu[keep, q] - tu[keep, p], tu[keep, p] - tu[keep, q])
        dv = np.where(canon, tv[keep, q] - tv[keep, p], tv[keep, p] - tv[keep, q])
        tie = np.where(dv != 0, -np.sign(dv), np.sign(du))
        flip = np.where(canon, 1.0, -1.0)
        edge_data.append((lo_u, lo_v, du, dv, tie, flip))
    ka, kb, kc = tk[keep, 0], tk[keep, 1], tk[keep, 2]
    Ilo, Jlo, nJ, ncand = Ilo[keep], Jlo[keep], nJ[keep], ncand[keep]
    ends = np.cumsum(ncand)
    starts = ends - ncand

    rays, kvals = [], []
    S2 = S * S
    t0 = 0
    while t0 < len(keep):
        t1 = int(np.searchsorted(ends, starts[t0] + _CANDIDATES_PER_CHUNK, side="right"))
        t1 = max(t1, t0 + 1)
        counts = ncand[t0:t1]
        fid = np.repeat(np.arange(t0, t1), counts)
        local = np.arange(int(ends[t1 - 1] - starts[t0]), dtype=np.int64) - (starts[fid] - starts[t0])
        nj_f = nJ[fid]
        dI = local // nj_f
        I = Ilo[fid] + dI
        J = Jlo[fid] + (local - dI * nj_f)
        del local, dI, nj_f
        u = (I + 0.5) / S - 0.5 + _JITTER_U
        v = (J + 0.5) / S - 0.5 + _JITTER_V
        E, sgn = [], []
        for lo_u, lo_v, du, dv, tie, flip in edge_data:
            e = du[fid] * (v - lo_v[fid]) - dv[fid] * (u - lo_u[fid])
            s = np.sign(e)
            s = np.where(s == 0, tie[fid], s) * flip[fid]
            E.append(e * flip[fid])
            sgn.append(s)
        inside = (sgn[0] == sgn[1]) & (sgn[1] == sgn[2]) & (sgn[0] != 0)
        if inside.any():
            f_in = fid[inside]
            e0, e1, e2 = E[0][inside], E[1][inside], E[2][inside]
            denom = e0 + e1 + e2
            kk = (e1 * ka[f_in] + e2 * kb[f_in] + e0 * kc[f_in]) / np.where(denom == 0, 1.0, denom)
            kk = np.where(denom == 0, (ka[f_in] + kb[f_in] + kc[f_in]) / 3.0, kk)
            Ii, Ji = I[inside], J[inside]
            col = (Ii // S - i0) * njb + (Ji // S - j0)
            rays.append(col * S2 + (Ii % S) * S + (Ji % S))
            kvals.append(kk)
        t0 = t1
    if not rays:
        return None, None, stats
    ray = np.concatenate(rays)
    kv = np.concatenate(kvals)
    del rays, kvals
    order = np.lexsort((kv, ray))
    ray, kv = ray[order], kv[order]
    del order
    first = np.empty(len(ray), dtype=bool)
    first[0] = True
    np.not_equal(ray[1:], ray[:-1], out=first[1:])
    run_start = np.flatnonzero(first)
    run_len = np.diff(np.append(run_start, len(ray)))
    odd = (run_len % 2) == 1
    n_odd, n_hit = int(odd.sum()), int(len(run_start))
    stats.update(rays_hit=n_hit, odd_rays_dropped=n_odd, crossings=int(len(ray)))
    if n_odd:
        if n_odd > ODD_RAY_TOLERANCE * n_hit:
            raise InputError(path, field,
                             "a closed surface (every ray crosses it an even number of times)",
                             f"{n_odd} of {n_hit} rays ({100.0 * n_odd / n_hit:.2f} %) cross it an odd "
                             "number of times: the mesh is open; repair it (repair_closed_mesh) first")
        good = np.repeat(~odd, run_len)
        ray, kv = ray[good], kv[good]
    if len(ray) == 0:
        return None, None, stats

    # Exact partial volume along k: voxel k spans [k-0.5, k+0.5]; with t = k_cont - k0 + 0.5,
    # m = floor(t), f = t - m, the indicator of [a, b] integrates to H(a) - H(b) where
    # H = cumsum of the first difference (+(1-f) at m, +f at m+1).
    col = ray[0::2] // S2
    width = nkb + 2
    deps = []
    for kk, sign in ((kv[0::2], 1.0), (kv[1::2], -1.0)):
        t = np.clip(kk - k0 + 0.5, 0.0, nkb)
        m = np.floor(t)
        f = t - m
        deps.append((m.astype(np.int64), f, sign))
    del ray, kv
    slices = (slice(int(i0), int(i1)), slice(int(j0), int(j1)), slice(int(k0), int(k1)))
    block = np.zeros((nib, njb, nkb), dtype=np.float32) if out is None else out[slices]
    rows_per_slab = max(1, _DEPOSIT_ELEMS_PER_SLAB // (njb * width))
    scale = 1.0 / S2
    for r0 in range(0, nib, rows_per_slab):
        r1 = min(nib, r0 + rows_per_slab)
        p0, p1 = np.searchsorted(col, [r0 * njb, r1 * njb])
        if p1 == p0:
            continue
        base = (col[p0:p1] - r0 * njb) * width
        idx, wts = [], []
        for m, f, sign in deps:
            mm, ff = m[p0:p1], f[p0:p1]
            idx += [base + mm, base + mm + 1]
            wts += [sign * (1.0 - ff), sign * ff]
        diff = np.bincount(np.concatenate(idx), weights=np.concatenate(wts),
                           minlength=(r1 - r0) * njb * width).reshape(r1 - r0, njb, width)
        np.cumsum(diff, axis=2, out=diff)
        diff *= scale
        np.clip(diff[:, :, :nkb], 0.0, 1.0, out=block[r0:r1])
    return slices, block, stats


def _warn_dropped(stats, path, field):
    if stats["odd_rays_dropped"]:
        where = f"{path}: " if path else ""
        warnings.warn(f"{where}{field}: dropped {stats['odd_rays_dropped']} of {stats['rays_hit']} rays "
                      "with an odd number of surface crossings (small holes or cracks in the mesh)",
                      RuntimeWarning, stacklevel=3)


def mesh_occupancy(mesh: trimesh.Trimesh, affine_m: np.ndarray, shape: tuple[int, int, int],
                   supersample: int = 3) -> np.ndarray:
    """Fraction (float32, 0..1) of each voxel inside the closed mesh (partial volume).

    Mesh vertices in metres; ``affine_m`` maps voxel index -> m (oblique grids are fine).
    Exact along k, ``supersample**2`` parity rays per voxel column in (i, j).
    """
    affine, shp = _check_grid(affine_m, shape)
    S = _check_supersample(supersample)
    out = np.zeros(shp, dtype=np.float32)
    _, _, stats = _occupancy_block(mesh, affine, shp, S, out=out)
    _warn_dropped(stats, None, "mesh")
    return out


# ----------------------------------------------------------------------------------------------
# CT synthesis

def _bbox(mask: np.ndarray) -> tuple[slice, ...] | None:
    """Bounding slices of the True voxels of ``mask`` (None if none)."""
    out = []
    for ax in range(mask.ndim):
        hit = np.flatnonzero(mask.any(axis=tuple(a for a in range(mask.ndim) if a != ax)))
        if len(hit) == 0:
            return None
        out.append(slice(int(hit[0]), int(hit[-1]) + 1))
    return tuple(out)


def _depth_below_surface(occ: np.ndarray, spacing: np.ndarray, cap_m: float,
                         pad: tuple[tuple[int, int], ...]) -> np.ndarray:
    """Depth (m, float32, capped at ``cap_m``) of voxel centres below the surface of ``occ >= 0.5``.

    Euclidean distance transform (anisotropic ``sampling=spacing``) to the nearest outside voxel
    centre, minus the sub-voxel offset (0.5 - f) h of the surface inside that voxel (f its
    occupancy, h the smallest spacing); 0 for outside voxels. Computed in slabs along the longest
    axis, each cropped to its inside voxels plus one voxel, with a halo wide enough that depths
    below ``cap_m`` are exact. ``pad`` gives the sides padded with outside voxels (sides not at
    the edge of the grid; at the grid edge a cut structure gets no shell).
    """
    occ_p = np.pad(occ, pad, mode="constant", constant_values=0.0)
    inside_p = occ_p >= 0.5
    h = float(np.min(spacing))
    ax = int(np.argmax(inside_p.shape))
    # work with the slab axis first (views, no copies)
    occ_t, inside_t = np.moveaxis(occ_p, ax, 0), np.moveaxis(inside_p, ax, 0)
    sp = np.array([spacing[ax]] + [spacing[a] for a in range(3) if a != ax])
    depth_t = np.zeros(inside_t.shape, dtype=np.float32)
    n0 = inside_t.shape[0]
    halo = int(math.ceil((cap_m + h) / sp[0])) + 1
    step = max(4 * halo, (1 << 22) // max(int(np.prod(inside_t.shape[1:])), 1))
    for s0 in range(0, n0, step):
        s1 = min(n0, s0 + step)
        a0, a1 = max(0, s0 - halo), min(n0, s1 + halo)
        box = _bbox(inside_t[a0:a1])
        if box is None:
            continue
        # one outside voxel around the inside voxels (the array edge counts as inside-continuing)
        box = tuple(slice(max(b.start - 1, 0), min(b.stop + 1, n)) for b, n in
                    zip(box, inside_t[a0:a1].shape))
        box = (slice(0, a1 - a0),) + box[1:]
        sub = np.ascontiguousarray(inside_t[a0:a1][box])
        if sub.all():
            depth_t[s0:s1][(slice(None),) + box[1:]] = cap_m
            continue
        dist, idx = ndimage.distance_transform_edt(sub, sampling=sp, return_indices=True)
        keep = slice(s0 - a0, s1 - a0)
        occ_sub = occ_t[a0:a1][box]
        f_near = occ_sub[idx[0][keep], idx[1][keep], idx[2][keep]]
        d = dist[keep]
        d -= (0.5 - f_near) * h
        d[~sub[keep]] = 0.0
        np.clip(d, 0.0, cap_m, out=d)
        depth_t[s0:s1][(slice(None),) + box[1:]] = d
    depth = np.moveaxis(depth_t, 0, ax)
    crop = tuple(slice(b, n - a) for (b, a), n in zip(pad, inside_p.shape))
    return depth[crop]


def _material_values(occ: np.ndarray, material: Material, spacing: np.ndarray,
                     pad: tuple[tuple[int, int], ...]) -> np.ndarray | float:
    """HU of the material in each voxel of a block: interior, or blended into the cortical shell."""
    if not material.has_shell:
        return float(material.hu)
    h = float(spacing.min())
    thick = material.cortical_thickness_m
    depth = _depth_below_surface(occ, spacing, thick + 2 * h, pad)
    w = np.clip((thick - depth) / h + 0.5, 0.0, 1.0, out=depth)  # cortical fraction of the voxel
    return material.hu + w * np.float32(material.cortical_hu - material.hu)


def _compose(structures, affine_m, shape, background_hu, psf_sigma_m, noise_hu, seed, supersample,
             paths=None):
    affine, shp = _check_grid(affine_m, shape)
    S = _check_supersample(supersample)
    for name, val, ok in (("background_hu", background_hu, np.isfinite(background_hu)),
                          ("psf_sigma_m", psf_sigma_m, np.isfinite(psf_sigma_m) and psf_sigma_m >= 0),
                          ("noise_hu", noise_hu, np.isfinite(noise_hu) and noise_hu >= 0)):
        if not ok:
            raise InputError(None, name, "a finite value" + ("" if name == "background_hu" else " >= 0"),
                             repr(val))
    if psf_sigma_m > 0.02:
        raise InputError(None, "psf_sigma_m", "a PSF sigma in metres (at most 0.02 m)",
                         f"{psf_sigma_m!r}, which looks like millimetres")
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    timings = {"occupancy_s": 0.0, "cortical_s": 0.0, "psf_s": 0.0, "noise_s": 0.0}
    info = []
    image = np.full(shp, np.float32(background_hu), dtype=np.float32)
    for n, item in enumerate(structures):
        path = paths[n] if paths else None
        field = f"structures[{n}]"
        if not (isinstance(item, (tuple, list)) and len(item) == 2 and isinstance(item[0], trimesh.Trimesh)
                and isinstance(item[1], Material)):
            raise InputError(path, field, "a (trimesh.Trimesh, Material) pair", type(item).__name__)
        mesh, material = item
        t = time.perf_counter()
        slices, occ, stats = _occupancy_block(mesh, affine, shp, S, path, field)
        _warn_dropped(stats, path, field)
        timings["occupancy_s"] += time.perf_counter() - t
        stats["occupied_volume_m3"] = 0.0 if occ is None else float(occ.sum(dtype=np.float64)
                                                                    * abs(np.linalg.det(affine[:3, :3])))
        info.append(stats)
        if slices is None:
            continue
        t = time.perf_counter()
        pad = tuple((int(sl.start > 0), int(sl.stop < n_)) for sl, n_ in zip(slices, shp))
        value = _material_values(occ, material, spacing, pad)
        timings["cortical_s"] += time.perf_counter() - t
        view = image[slices]
        if np.isscalar(value):
            value = np.float32(value) - view
        else:
            value -= view
        value *= occ
        view += value  # painter's rule: I = I (1 - f) + f HU
        del occ, value
    if psf_sigma_m > 0:
        t = time.perf_counter()
        ndimage.gaussian_filter(image, sigma=tuple(psf_sigma_m / spacing), mode="nearest", output=image)
        timings["psf_s"] = time.perf_counter() - t
    if noise_hu > 0:
        t = time.perf_counter()
        rng = np.random.default_rng(seed)
        plane = shp[1] * shp[2]
        step = max(1, (1 << 22) // plane)
        for s0 in range(0, shp[0], step):
            s1 = min(shp[0], s0 + step)
            noise = rng.standard_normal((s1 - s0, shp[1], shp[2]), dtype=np.float32)
            noise *= np.float32(noise_hu)
            image[s0:s1] += noise
        timings["noise_s"] = time.perf_counter() - t
    return Volume(data=image, affine_m=affine), info, timings


def phantom_ct(structures: list[tuple[trimesh.Trimesh, Material]], affine_m: np.ndarray,
               shape: tuple[int, int, int], background_hu: float = -1000.0,
               psf_sigma_m: float = 0.4e-3, noise_hu: float = 20.0, seed: int = 0,
               supersample: int = 3) -> Volume:
    """CT-like volume (float32 HU) of closed meshes (m) on the grid ``affine_m`` (index -> m), ``shape``.

    Structures are composited in list order (later replace earlier: I = I(1-f) + f HU) with
    partial volume f; materials with a cortical shell get ``cortical_hu`` within
    ``cortical_thickness_m`` of the surface (Euclidean distance transform, anisotropic spacing).
    Then a Gaussian PSF (sigma in m) and seeded Gaussian noise (std ``noise_hu``).
    """
    volume, _, _ = _compose(structures, affine_m, shape, background_hu, psf_sigma_m, noise_hu, seed,
                            supersample)
    return volume


# ----------------------------------------------------------------------------------------------
# file-level entry point

def _load_pose(path: str | os.PathLike, field: str) -> np.ndarray:
    """Read a rigid 4x4 pose (translation in m) from JSON: a nested list or {"matrix": [...]}."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, field, "an existing JSON file holding a 4x4 pose matrix", "no such file")
    try:
        payload = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(path, field, "valid JSON", f"{type(exc).__name__}: {exc}") from None
    if isinstance(payload, dict):
        key = next((k for k in ("matrix", "pose", "transform", "matrix_m") if k in payload), None)
        if key is None:
            raise InputError(path, field, "a 4x4 list or an object with key 'matrix'",
                             f"keys {sorted(payload)}")
        payload = payload[key]
    try:
        pose = np.asarray(payload, dtype=float)
    except (TypeError, ValueError):
        raise InputError(path, field, "a 4x4 matrix of numbers", "non-numeric entries") from None
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise InputError(path, field, "a finite 4x4 matrix", f"shape {pose.shape}")
    if not np.allclose(pose[3], [0, 0, 0, 1]):
        raise InputError(path, f"{field} last row", "[0, 0, 0, 1]", str(pose[3].tolist()))
    _check_rotation(pose[:3, :3], f"{field} rotation part")
    if np.linalg.norm(pose[:3, 3]) > 1.0:
        raise InputError(path, f"{field} translation", "a translation in metres (at most 1 m)",
                         f"{pose[:3, 3].tolist()}, which looks like millimetres")
    return pose


def run_phantom_ct(specs: list[tuple[str, str, str]], out_path, spacing_m: float = 0.5e-3,
                   margin_m: float = 20e-3, rotation_deg=(0, 0, 0), psf_sigma_m: float = 0.4e-3,
                   noise_hu: float = 20.0, seed: int = 0, units: str = "m") -> dict:
    """Meshes -> phantom CT NIfTI (int16 HU) at ``out_path``; returns a JSON-ready summary.

    ``specs``: (mesh path, material name in :data:`MATERIALS`, pose JSON path or "") per
    structure, in compositing order. Meshes are read in ``units`` and converted to m; poses
    (rigid 4x4, translation in m) are applied after conversion. ``rotation_deg``: intrinsic
    Euler XYZ angles (degrees) of the grid axes. Spacing, margin and PSF sigma in m.
    """
    from scipy.spatial.transform import Rotation

    from ..meshio import load_mesh, repair_closed_mesh
    from ..provenance import provenance, to_jsonable

    t_start = time.perf_counter()
    timings = {}
    if isinstance(specs, (str, bytes)) or len(specs) == 0:
        raise InputError(None, "specs", "a non-empty list of (mesh path, material, pose path) entries",
                         repr(specs))
    rot_deg = np.asarray(rotation_deg, dtype=float)
    if rot_deg.shape != (3,) or not np.all(np.isfinite(rot_deg)):
        raise InputError(None, "rotation_deg", "three finite Euler angles (degrees)", repr(rotation_deg))
    meshes, structures, paths, poses = [], [], [], []
    t = time.perf_counter()
    for n, spec in enumerate(specs):
        field = f"mesh {n + 1}"                   # the n-th --mesh of kneeflow phantom-ct
        if isinstance(spec, (str, bytes)) or len(spec) not in (2, 3):
            raise InputError(None, field, "(mesh path, material name[, pose JSON path or ''])", repr(spec))
        mesh_path, material_name = spec[0], spec[1]
        pose_path = spec[2] if len(spec) == 3 else ""
        if material_name not in MATERIALS:
            raise InputError(mesh_path, f"{field} material", f"one of {sorted(MATERIALS)}",
                             repr(material_name))
        mesh = load_mesh(mesh_path, units=units, field=field, units_from="as given: phantom-ct --units")
        mesh, report = repair_closed_mesh(mesh, mesh_path, field=field)
        pose = None
        if pose_path:
            pose = _load_pose(pose_path, f"{field} pose")
            mesh.apply_transform(pose)
        meshes.append(mesh)
        structures.append((mesh, MATERIALS[material_name]))
        paths.append(str(mesh_path))
        poses.append({"mesh": str(mesh_path), "material": material_name,
                      "pose": str(pose_path) if pose_path else None,
                      "pose_matrix": None if pose is None else pose, "repair": report,
                      "mesh_volume_m3": float(mesh.volume)})
    timings["load_s"] = time.perf_counter() - t
    rotation = Rotation.from_euler("XYZ", rot_deg, degrees=True).as_matrix()
    affine, shape = grid_around(meshes, spacing_m, margin_m, rotation)
    volume, info, comp_t = _compose(structures, affine, shape, -1000.0, psf_sigma_m, noise_hu, seed, 3,
                                    paths=paths)
    timings.update(comp_t)
    t = time.perf_counter()
    hu = volume.data  # ours: round and clip in place, then one int16 copy
    np.rint(hu, out=hu)
    np.clip(hu, HU_STORE_MIN, HU_STORE_MAX, out=hu)
    data = hu.astype(np.int16)
    del hu
    volume.data = data
    hu_range = [int(data.min()), int(data.max())]
    save_volume(volume, out_path)
    timings["save_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_start
    for entry, stats in zip(poses, info):
        entry.update(stats)
    config = {"spacing_m": spacing_m, "margin_m": margin_m, "rotation_deg": rot_deg.tolist(),
              "psf_sigma_m": psf_sigma_m, "noise_hu": noise_hu, "seed": seed, "units": units,
              "supersample": 3, "background_hu": -1000.0}
    inputs = {f"mesh_{n}": p for n, p in enumerate(paths)}
    inputs.update({f"pose_{n}": s[2] for n, s in enumerate(specs) if len(s) == 3 and s[2]})
    return to_jsonable({
        "output": str(out_path), "shape": list(shape), "spacing_m": volume.spacing_m,
        "affine_m": affine, "dtype": "int16", "hu_store_range": [HU_STORE_MIN, HU_STORE_MAX],
        "hu_range": hu_range, "structures": poses, "timings_s": timings,
        "provenance": provenance(config, inputs),
    })
