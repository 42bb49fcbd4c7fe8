"""Label maps: automatic segmentation of a knee CT, or a user label map used as given.

Automatic method (CT in HU, any voxel orientation):

1. metal = HU above ``metal_threshold_hu``, connected components above a minimum volume;
2. bone = HU above ``bone_threshold_hu`` outside a margin around metal (metal blooms
   through the point-spread), holes filled, small islands removed;
3. touching bones are separated by a distance-transform watershed: markers are the
   connected cores at least ``separation_depth_m`` from the background, grown back
   over the bone mask along the inverted Euclidean distance (Beucher & Meyer 1993,
   the morphological watershed);
4. structures are named by anatomy, not by image axes: the two largest elongated
   components are the femur and tibia, the fibula is the elongated one lying beside
   one of them (which is then the tibia), the patella is the compact one next to the
   femur; metal components are named by the bone they touch.

Label values written: see :data:`LABEL_VALUES`.
"""

from __future__ import annotations

import csv
import os
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from ..errors import InputError
from ..imaging.volume import Volume, downsample_mean, load_volume, upsample_nearest
from .surface import nearest_label_partition

#: Label values of the segmentation written by this stage (``labels.nii.gz``).
LABEL_VALUES: dict[str, int] = {
    "femur": 1, "tibia": 2, "patella": 3, "fibula": 4,
    "femoral_component": 5, "tibial_tray": 6, "patellar_component": 7,
}
BONES = ("femur", "tibia", "patella", "fibula")
METAL_COMPONENTS = ("femoral_component", "tibial_tray", "patellar_component")

#: Accepted spellings of structure names in user label tables (lower case, no separators).
_SYNONYMS = {
    "femur": "femur", "femurbone": "femur", "distalfemur": "femur",
    "tibia": "tibia", "tibiabone": "tibia", "proximaltibia": "tibia",
    "patella": "patella", "patellabone": "patella",
    "fibula": "fibula", "fibulabone": "fibula", "fibulahead": "fibula",
    "femoralcomponent": "femoral_component", "femoralimplant": "femoral_component",
    "tibialtray": "tibial_tray", "tibialcomponent": "tibial_tray", "tibiatray": "tibial_tray",
    "tibialbaseplate": "tibial_tray",
    "patellarcomponent": "patellar_component", "patellarbutton": "patellar_component",
}


@dataclass(frozen=True)
class AutoSegmentationSettings:
    """Thresholds and sizes of the automatic segmentation (HU, metres)."""

    bone_threshold_hu: float = 200.0
    metal_threshold_hu: float = 2000.0
    metal_exclusion_m: float = 1.0e-3
    separation_depth_m: float = 2.5e-3
    min_bone_volume_m3: float = 1.0e-6
    min_metal_volume_m3: float = 0.3e-6
    working_spacing_m: float = 1.0e-3


@dataclass
class LabelMap:
    """Integer label volume plus the name of every label value present."""

    labels: np.ndarray
    names: dict[int, str]
    notes: list[str] = field(default_factory=list)

    def mask(self, name: str) -> np.ndarray:
        values = [v for v, n in self.names.items() if n == name]
        return np.isin(self.labels, values)


def canonical_structure_name(label_name: str) -> str | None:
    """Map a user's label name ('Femur', 'tibial-tray', 'Patellar button') to a structure name."""
    key = re.sub(r"[^a-z]", "", label_name.lower())
    key = key.removeprefix("right").removeprefix("left")
    return _SYNONYMS.get(key)


# --------------------------------------------------------------------------- user label maps

def read_label_table(path: str | os.PathLike) -> dict[int, str]:
    """Read a label-name table: TSV/CSV ``value,name``, an ITK-SNAP label file or a 3D Slicer colour table."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "label table", "an existing label-name table (TSV/CSV, ITK-SNAP or Slicer)",
                         "no such file")
    table: dict[int, str] = {}
    text = path.read_text(errors="replace").splitlines()
    for line_number, line in enumerate(text, start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if "\t" in stripped or "," in stripped:
            parts = next(csv.reader([stripped], delimiter="\t" if "\t" in stripped else ","))
        else:
            parts = shlex.split(stripped)  # ITK-SNAP quotes the label; Slicer does not
        parts = [p.strip() for p in parts if p.strip()]
        if not parts or not re.fullmatch(r"-?\d+", parts[0]):
            if line_number == 1 or not table:
                continue  # header row
            raise InputError(path, f"line {line_number}", "an integer label value then a name", line)
        value = int(parts[0])
        name = parts[-1] if len(parts) >= 8 and not re.fullmatch(r"[-\d.]+", parts[-1]) else parts[1]
        if value != 0:
            table[value] = name
    if not table:
        raise InputError(path, "label table", "at least one 'value name' row", "no rows")
    return table


def load_label_map(labels_path, table_path, image: Volume, affine_tolerance_m: float = 1e-5) -> LabelMap:
    """Read a user label map, check it matches the image grid, and name its labels by structure."""
    label_volume = load_volume(labels_path, field="label map")
    if label_volume.shape != image.shape:
        raise InputError(labels_path, "label map shape", f"the image's shape {image.shape}",
                         str(label_volume.shape))
    if not np.allclose(label_volume.affine_m, image.affine_m, atol=affine_tolerance_m):
        raise InputError(labels_path, "label map affine",
                         "the image's voxel-to-world affine (same grid)",
                         f"max difference {np.max(np.abs(label_volume.affine_m - image.affine_m)) * 1e3:.3g} mm")
    data = np.asarray(label_volume.data)
    if np.issubdtype(data.dtype, np.floating):
        if not np.allclose(data, np.round(data)):
            raise InputError(labels_path, "label map values", "integer label values", "fractional values")
    data = np.round(data).astype(np.int32)
    table = read_label_table(table_path)
    names: dict[int, str] = {}
    notes: list[str] = []
    present = set(np.unique(data).tolist()) - {0}
    for value, raw_name in sorted(table.items()):
        structure = canonical_structure_name(raw_name)
        if structure is None:
            notes.append(f"label {value} '{raw_name}' is not a knee structure and was ignored")
            continue
        if value not in present:
            raise InputError(labels_path, f"label {value} ('{raw_name}')",
                             "at least one voxel for every labelled structure", "an empty label")
        names[value] = structure
    for value in sorted(present - set(table)):
        notes.append(f"label value {value} is not in the label table {table_path} and was ignored")
    if not any(n in BONES for n in names.values()):
        raise InputError(table_path, "label names", "at least one of " + ", ".join(BONES),
                         ", ".join(sorted(table.values())))
    keep = np.isin(data, list(names))
    return LabelMap(labels=np.where(keep, data, 0), names=names, notes=notes)


# --------------------------------------------------------------------------- automatic segmentation

def _voxel_volume_m3(volume: Volume) -> float:
    return float(abs(np.linalg.det(volume.affine_m[:3, :3])))


def _components(mask: np.ndarray, min_voxels: int) -> tuple[np.ndarray, list[int]]:
    labelled, count = ndimage.label(mask)
    sizes = np.bincount(labelled.ravel(), minlength=count + 1)
    keep = [i for i in range(1, count + 1) if sizes[i] >= min_voxels]
    return labelled, keep


def _principal_extents(points_m: np.ndarray) -> np.ndarray:
    """Standard deviations along the principal axes (descending), m."""
    centred = points_m - points_m.mean(axis=0)
    return np.sqrt(np.maximum(np.linalg.eigvalsh(np.cov(centred.T))[::-1], 0.0))


def _touching(a: np.ndarray, b: np.ndarray, iterations: int) -> int:
    """Voxels of ``b`` within ``iterations`` dilations of ``a`` (a contact measure)."""
    return int(np.count_nonzero(ndimage.binary_dilation(a, iterations=iterations) & b))


def auto_segment(volume: Volume, settings: AutoSegmentationSettings = AutoSegmentationSettings(),
                 path=None) -> LabelMap:
    """Label femur, tibia, patella, fibula and the metal components of a knee CT (HU).

    Labelling runs on a ~1 mm working grid (block mean of the CT), which is ample for
    deciding which voxel belongs to which structure; the labels are then brought back
    to the image grid and refined there by the thresholds. Surfaces are not taken from
    these labels but from the full-resolution intensities (:mod:`.surface`).
    """
    ct_full = np.asarray(volume.data)
    if not np.any(ct_full > settings.bone_threshold_hu):
        raise InputError(path, "image intensities",
                         f"a CT in Hounsfield units with bone above {settings.bone_threshold_hu:g} HU",
                         f"maximum {float(ct_full.max()):g}")
    factor = max(1, int(round(settings.working_spacing_m / volume.spacing_m.min())))
    low = downsample_mean(volume, factor)
    labels_low, notes = _label_working_grid(low, settings, path)
    labels = refine_labels(volume, labels_low, factor, settings)
    present = set(np.unique(labels).tolist()) - {0}
    names = {v: n for n, v in LABEL_VALUES.items() if v in present}
    if factor > 1:
        notes.append(f"labelling on a {factor}x coarser working grid, refined at full resolution")
    return LabelMap(labels=labels, names=names, notes=notes)


def refine_labels(volume: Volume, labels_low: np.ndarray, factor: int,
                  settings: AutoSegmentationSettings) -> np.ndarray:
    """Full-resolution labels: the working-grid interior, plus boundary voxels above the class threshold."""
    ct = np.asarray(volume.data)
    if factor <= 1:
        return labels_low.astype(np.uint8)
    low_spacing = volume.spacing_m * factor
    partition_low = nearest_label_partition(labels_low, low_spacing, 2.0 * low_spacing.max(),
                                            working_spacing_m=float(low_spacing.min()))
    interior_low = np.zeros_like(labels_low)
    for value in np.unique(labels_low):
        if value == 0:
            continue
        core = ndimage.binary_erosion(labels_low == value)
        interior_low[core] = value
    partition = upsample_nearest(partition_low, factor, ct.shape)
    labels = upsample_nearest(interior_low, factor, ct.shape).astype(np.uint8)
    metal_values = [LABEL_VALUES[n] for n in METAL_COMPONENTS]
    is_metal = np.isin(partition, metal_values)
    above = np.where(is_metal, ct > settings.metal_threshold_hu, ct > settings.bone_threshold_hu)
    boundary = (labels == 0) & (partition > 0) & above
    labels[boundary] = partition[boundary]
    return labels


def _label_working_grid(volume: Volume, settings: AutoSegmentationSettings, path) -> tuple[np.ndarray, list]:
    ct = volume.data
    voxel_m3 = _voxel_volume_m3(volume)
    spacing = volume.spacing_m
    notes: list[str] = []
    labels = np.zeros(ct.shape, dtype=np.uint8)

    # 1. metal
    metal = ct > settings.metal_threshold_hu
    metal_lab, metal_keep = _components(metal, int(settings.min_metal_volume_m3 / voxel_m3))
    metal = np.isin(metal_lab, metal_keep)

    # 2. bone: above threshold, away from metal blooming, holes filled
    reach = max(1, int(np.ceil(settings.metal_exclusion_m / spacing.min())))
    near_metal = ndimage.binary_dilation(metal, iterations=reach) if metal.any() else metal
    bone = (ct > settings.bone_threshold_hu) & ~near_metal
    bone = ndimage.binary_opening(bone, iterations=1)
    bone = _fill_holes_per_slice_and_3d(bone)
    bone_lab, bone_keep = _components(bone, int(settings.min_bone_volume_m3 / voxel_m3))
    bone = np.isin(bone_lab, bone_keep)

    # 3. separate touching bones (distance-transform watershed)
    from skimage.segmentation import watershed

    depth = ndimage.distance_transform_edt(bone, sampling=spacing)
    cores, core_count = ndimage.label(depth >= settings.separation_depth_m)
    core_sizes = np.bincount(cores.ravel(), minlength=core_count + 1)
    min_core = int(settings.min_bone_volume_m3 / voxel_m3)
    markers = np.zeros_like(cores)
    next_label = 1
    for index in np.argsort(core_sizes[1:])[::-1] + 1:
        if core_sizes[index] < min_core:
            break
        markers[cores == index] = next_label
        next_label += 1
    if next_label == 1:
        raise InputError(path, "bone segmentation",
                         f"bone regions thicker than {2 * settings.separation_depth_m * 1e3:.1f} mm",
                         "none after thresholding")
    regions = watershed(-depth, markers, mask=bone)

    # 4. name the regions by anatomy
    def stats(region_ids):
        ijk = {r: np.argwhere(regions == r) for r in region_ids}
        points = {r: volume.index_to_world(ijk[r][:: max(1, len(ijk[r]) // 20000)]) for r in region_ids}
        sizes = {r: len(ijk[r]) for r in region_ids}
        extents = {r: _principal_extents(points[r]) for r in region_ids}
        elongation = {r: extents[r][0] / max(extents[r][1], 1e-9) for r in region_ids}
        return sizes, elongation

    region_ids = [r for r in range(1, next_label) if np.any(regions == r)]
    sizes, elongation = stats(region_ids)
    by_size = sorted(region_ids, key=lambda r: -sizes[r])
    if len(by_size) < 2:
        raise InputError(path, "bone segmentation",
                         "two separate long bones (femur and tibia) in the field of view",
                         f"{len(by_size)} bone region(s) after separation")
    long_bones = by_size[:2]   # femur and tibia are the two largest bones in any knee scan
    others = by_size[2:]

    def find_fibula(candidates):
        """The fibula lies against the tibia (proximal tibiofibular joint) and is elongated."""
        touching = [(r, max(_touching(regions == a, regions == r, 3) for a in long_bones))
                    for r in candidates if elongation[r] > 1.5]
        touching = [(r, c) for r, c in touching if c > 0]
        return max(touching, key=lambda rc: sizes[rc[0]])[0] if touching else None

    fibula = find_fibula(others)
    if fibula is None:
        # the fibula head may be fused with the tibia at the proximal tibiofibular joint: split
        # a long bone whose cross-sections show two separate bones over a long stretch
        for candidate in long_bones:
            split = split_fused_bones(regions == candidate, depth, volume, settings)
            if split is not None:
                new_id = int(regions.max()) + 1
                regions[split] = new_id
                notes.append("a bone fused with a long bone at a joint was split by cross-sections "
                             "and a distance-transform watershed")
                region_ids.append(new_id)
                sizes, elongation = stats(region_ids)
                others = sorted([r for r in region_ids if r not in long_bones], key=lambda r: -sizes[r])
                fibula = find_fibula(others)
                if fibula is not None:
                    break
    centroids = {r: volume.index_to_world(np.argwhere(regions == r)[::97].mean(axis=0)[None])[0]
                 for r in region_ids}
    compact = [r for r in others if r != fibula and sizes[r] * voxel_m3 > 3e-6]
    patella = compact[0] if compact else None
    if fibula is not None:
        tibia = max(long_bones, key=lambda a: _touching(regions == a, regions == fibula, 3))
        femur = [a for a in long_bones if a != tibia][0]
    elif patella is not None:
        femur = min(long_bones, key=lambda a: np.linalg.norm(centroids[a] - centroids[patella]))
        tibia = [a for a in long_bones if a != femur][0]
        notes.append("fibula not found; femur identified as the long bone nearer the patella")
    else:
        femur, tibia = long_bones
        notes.append("fibula and patella not found; femur taken as the larger long bone")
    named = {"femur": femur, "tibia": tibia}
    if patella is not None:
        named["patella"] = patella
    if fibula is not None:
        named["fibula"] = fibula
    for r in others:
        if r in (patella, fibula):
            continue
        touching = {name: _touching(regions == r, regions == rid, 2) for name, rid in named.items()}
        best = max(touching, key=touching.get)
        if touching[best] > 0:
            regions[regions == r] = named[best]
        else:
            notes.append(f"dropped an isolated bone fragment of {sizes[r] * voxel_m3 * 1e6:.2f} cm^3")
    for name, rid in named.items():
        labels[regions == rid] = LABEL_VALUES[name]

    # metal components by the bone they touch
    bone_masks = {name: labels == LABEL_VALUES[name] for name in named}
    for component in metal_keep:
        piece = metal_lab == component
        reach = int(np.ceil(3e-3 / spacing.min()))
        touching = {name: _touching(piece, mask, reach) for name, mask in bone_masks.items()}
        best = max(touching, key=touching.get)
        name = {"femur": "femoral_component", "tibia": "tibial_tray",
                "patella": "patellar_component"}.get(best)
        if name is None or touching[best] == 0:
            notes.append(f"metal piece of {piece.sum() * voxel_m3 * 1e6:.2f} cm^3 touches no femur, "
                         "tibia or patella and was ignored")
            continue
        labels[piece] = LABEL_VALUES[name]
    return labels, notes


def split_fused_bones(region: np.ndarray, depth: np.ndarray, volume: Volume,
                      settings: AutoSegmentationSettings, slab_m: float = 2e-3,
                      min_stretch_m: float = 25e-3) -> np.ndarray | None:
    """Split off a second bone fused to ``region`` at one end (e.g. the fibula head at the tibia).

    The region is cut into slabs across its principal axis; where a slab holds two separate
    pieces of bone, over a stretch of at least ``min_stretch_m``, the pieces in that stretch
    are markers of two bones, grown back over the whole region by a watershed on the
    inverted distance transform. Returns the mask of the smaller, elongated bone, or None.
    """
    from skimage.segmentation import watershed

    ijk = np.argwhere(region)
    if len(ijk) < 100:
        return None
    points = volume.index_to_world(ijk)
    centre = points.mean(axis=0)
    _, vectors = np.linalg.eigh(np.cov((points - centre)[:: max(1, len(points) // 50000)].T))
    axis = vectors[:, -1]
    t = (points - centre) @ axis
    slab = np.floor((t - t.min()) / slab_m).astype(np.int64)
    slab_volume = np.zeros(region.shape, dtype=np.int32)
    slab_volume[tuple(ijk.T)] = slab + 1
    voxel_m3 = _voxel_volume_m3(volume)
    min_piece = int(20e-6 * slab_m / voxel_m3)  # 20 mm^2 cross-section
    split_slabs = []
    lo = np.maximum(ijk.min(axis=0), 0)
    hi = ijk.max(axis=0) + 1
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    sub = slab_volume[box]
    for s in range(int(slab.max()) + 1):
        pieces, count = ndimage.label(sub == s + 1)
        if count < 2:
            continue
        sizes = np.bincount(pieces.ravel())[1:]
        if np.count_nonzero(sizes >= min_piece) >= 2:
            split_slabs.append(s)
    if not split_slabs:
        return None
    # the longest run of consecutive split slabs
    runs, current = [], [split_slabs[0]]
    for s in split_slabs[1:]:
        if s == current[-1] + 1:
            current.append(s)
        else:
            runs.append(current)
            current = [s]
    runs.append(current)
    run = max(runs, key=len)
    if len(run) * slab_m < min_stretch_m:
        return None
    zone = np.zeros(region.shape, bool)
    zone[box] = (sub >= run[0] + 1) & (sub <= run[-1] + 1)
    markers, count = ndimage.label(zone)
    sizes = np.bincount(markers.ravel())[1:]
    order = np.argsort(sizes)[::-1]
    if count < 2 or sizes[order[1]] < min_piece * len(run) // 2:
        return None
    two = np.zeros_like(markers)
    two[markers == order[0] + 1] = 1
    two[markers == order[1] + 1] = 2
    grown = np.zeros_like(markers)
    grown[box] = watershed(-depth[box], two[box], mask=region[box])
    smaller = grown == 2
    pts = volume.index_to_world(np.argwhere(smaller)[::50])
    ext = _principal_extents(pts)
    if ext[0] / max(ext[1], 1e-9) <= 2.5:
        return None
    return smaller


def _fill_holes_per_slice_and_3d(mask: np.ndarray) -> np.ndarray:
    """Fill enclosed cavities (3-D) and the medullary canal where it is open at the volume's ends."""
    filled = ndimage.binary_fill_holes(mask)
    for axis in range(3):
        filled |= np.stack([ndimage.binary_fill_holes(s) for s in np.moveaxis(filled, axis, 0)],
                           axis=0).transpose(_inverse_move(axis))
    return filled


def _inverse_move(axis: int) -> tuple[int, int, int]:
    order = [axis] + [a for a in range(3) if a != axis]
    return tuple(int(i) for i in np.argsort(order))
