"""NIfTI volumes in SI units.

A :class:`Volume` holds voxel values and the 4x4 affine mapping voxel indices
(i, j, k) to physical coordinates in **metres** (NIfTI stores millimetres by
convention; the conversion happens here, at I/O, and nowhere else).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

#: NIfTI ``xyzt_units`` spatial codes -> metres per unit.
_NIFTI_UNIT_TO_M = {"meter": 1.0, "mm": 1e-3, "micron": 1e-6}


@dataclass
class Volume:
    """A 3-D image: ``data[i, j, k]`` with ``affine_m`` voxel index -> metres."""

    data: np.ndarray
    affine_m: np.ndarray

    @property
    def spacing_m(self) -> np.ndarray:
        """Voxel edge lengths (m) along i, j, k."""
        return np.linalg.norm(self.affine_m[:3, :3], axis=0)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.data.shape[:3])

    def index_to_world(self, ijk: np.ndarray) -> np.ndarray:
        """Map (N, 3) continuous voxel indices to (N, 3) physical points (m)."""
        ijk = np.asarray(ijk, dtype=float)
        return ijk @ self.affine_m[:3, :3].T + self.affine_m[:3, 3]

    def world_to_index(self, xyz_m: np.ndarray) -> np.ndarray:
        """Map (N, 3) physical points (m) to continuous voxel indices."""
        inv = np.linalg.inv(self.affine_m)
        xyz_m = np.asarray(xyz_m, dtype=float)
        return xyz_m @ inv[:3, :3].T + inv[:3, 3]


def downsample_mean(volume: Volume, factor: int) -> Volume:
    """Block-mean downsampling by an integer ``factor`` (edges padded by replication), affine kept exact."""
    if factor <= 1:
        return Volume(np.asarray(volume.data, dtype=np.float32), volume.affine_m.copy())
    data = np.asarray(volume.data, dtype=np.float32)
    pad = [(0, (-n) % factor) for n in data.shape]
    data = np.pad(data, pad, mode="edge")
    n = [s // factor for s in data.shape]
    low = data.reshape(n[0], factor, n[1], factor, n[2], factor).mean(axis=(1, 3, 5), dtype=np.float32)
    affine = volume.affine_m.copy()
    affine[:3, :3] = volume.affine_m[:3, :3] * factor
    affine[:3, 3] = volume.affine_m[:3, :3] @ np.full(3, (factor - 1) / 2.0) + volume.affine_m[:3, 3]
    return Volume(low, affine)


def upsample_nearest(labels_low: np.ndarray, factor: int, shape) -> np.ndarray:
    """Nearest-neighbour upsampling of a low-resolution array back to ``shape``."""
    if factor <= 1:
        return labels_low
    up = labels_low
    for axis in range(3):
        up = np.repeat(up, factor, axis=axis)
    return up[: shape[0], : shape[1], : shape[2]]


def load_volume(path: str | os.PathLike, expected_units: str | None = None,
                field: str = "image") -> Volume:
    """Read a 3-D NIfTI volume, checking it exists, parses, is 3-D, finite and has a valid affine.

    ``expected_units`` ("mm" or "m") is checked against the header's spatial
    unit code when the header sets one; a disagreement is an :class:`InputError`.
    """
    import nibabel as nib

    path = Path(path)
    if not path.is_file():
        raise InputError(path, field, "an existing NIfTI file (.nii or .nii.gz)", "no such file")
    try:
        image = nib.load(str(path))
        data = np.asanyarray(image.dataobj)
    except Exception as exc:  # nibabel raises many types for corrupt files
        raise InputError(path, field, "a readable NIfTI-1/2 volume",
                         f"unreadable file: {type(exc).__name__}: {exc}") from None
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise InputError(path, field, "a 3-D volume", f"{data.ndim}-D array of shape {data.shape}")
    if min(data.shape) < 2:
        raise InputError(path, field, "at least 2 voxels along each axis", f"shape {data.shape}")
    affine = np.asarray(image.affine, dtype=float)
    if not np.all(np.isfinite(affine)) or abs(np.linalg.det(affine[:3, :3])) < 1e-12:
        raise InputError(path, f"{field} affine", "a finite, invertible voxel-to-world affine",
                         np.array2string(affine, precision=3))
    spatial_unit = image.header.get_xyzt_units()[0]
    scale = _NIFTI_UNIT_TO_M.get(spatial_unit, 1e-3)  # 'unknown' -> NIfTI default of mm
    if expected_units is not None and spatial_unit in _NIFTI_UNIT_TO_M:
        expected_scale = {"mm": 1e-3, "m": 1.0}[expected_units]
        if not np.isclose(scale, expected_scale):
            raise InputError(path, "header xyzt_units",
                             f"spatial units '{expected_units}' as set in config (image_units)",
                             f"'{spatial_unit}'")
    if np.issubdtype(data.dtype, np.floating) and not np.all(np.isfinite(data)):
        raise InputError(path, field, "finite voxel values", "NaN or infinite voxels")
    affine_m = affine.copy()
    affine_m[:3, :] *= scale
    return Volume(data=data, affine_m=affine_m)


def save_volume(volume: Volume, path: str | os.PathLike, dtype=None) -> Path:
    """Write a NIfTI volume (millimetres in the file, as is the convention), atomically."""
    import nibabel as nib

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    affine_mm = np.array(volume.affine_m, dtype=float)
    affine_mm[:3, :] *= 1e3
    data = volume.data if dtype is None else volume.data.astype(dtype)
    image = nib.Nifti1Image(data, affine_mm)
    image.header.set_xyzt_units("mm", "sec")
    image.header.set_qform(affine_mm, code=1)
    image.header.set_sform(affine_mm, code=1)
    suffix = "".join(path.suffixes[-2:]) if path.name.endswith(".nii.gz") else path.suffix
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name[: -len(suffix)]}{suffix}")
    nib.save(image, str(tmp))
    os.replace(tmp, path)
    return path
