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
from ..imaging.volume import Volume, load_volume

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
    """Label femur, tibia, patella, fibula and the metal components of a knee CT (HU)."""
    ct = np.asarray(volume.data, dtype=np.float32)
    voxel_m3 = _voxel_volume_m3(volume)
    spacing = volume.spacing_m
    notes: list[str] = []
    if not np.any(ct > settings.bone_threshold_hu):
        raise InputError(path, "image intensities",
                         f"a CT in Hounsfield units with bone above {settings.bone_threshold_hu:g} HU",
                         f"maximum {float(ct.max()):g}")
    labels = np.zeros(ct.shape, dtype=np.uint8)

    # 1. metal
    metal = ct > settings.metal_threshold_hu
    metal_lab, metal_keep = _components(metal, int(settings.min_metal_volume_m3 / voxel_m3))
    metal = np.isin(metal_lab, metal_keep)

    # 2. bone: above threshold, away from metal blooming, holes filled
    near_metal = ndimage.distance_transform_edt(~metal, sampling=spacing) <= settings.metal_exclusion_m \
        if metal.any() else np.zeros_like(metal)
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
    region_ids = [r for r in range(1, next_label) if np.any(regions == r)]
    ijk = {r: np.argwhere(regions == r) for r in region_ids}
    points = {r: volume.index_to_world(ijk[r][:: max(1, len(ijk[r]) // 20000)]) for r in region_ids}
    sizes = {r: len(ijk[r]) for r in region_ids}
    extents = {r: _principal_extents(points[r]) for r in region_ids}
    elongation = {r: extents[r][0] / max(extents[r][1], 1e-9) for r in region_ids}
    by_size = sorted(region_ids, key=lambda r: -sizes[r])
    long_bones = [r for r in by_size if elongation[r] > 1.8][:2]
    if len(long_bones) < 2:
        raise InputError(path, "bone segmentation",
                         "two long bones (femur and tibia) in the field of view",
                         f"{len(long_bones)} elongated bone region(s)")
    others = [r for r in by_size if r not in long_bones]
    contact = {(a, b): _touching(regions == a, regions == b, 3) for a in long_bones for b in others}
    fibula = None
    for r in others:
        if elongation[r] > 2.5 and max(contact[(a, r)] for a in long_bones) > 0:
            fibula = r
            break
    if fibula is not None:
        tibia = max(long_bones, key=lambda a: contact[(a, fibula)])
        femur = [a for a in long_bones if a != tibia][0]
    else:
        # no fibula in view: the femur is the long bone next to the patella-like compact piece
        compact = [r for r in others if elongation[r] <= 2.5]
        if compact:
            femur = max(long_bones, key=lambda a: contact[(a, compact[0])])
            notes.append("fibula not found; femur identified from the patella")
        else:
            femur = long_bones[0]
            notes.append("fibula and patella not found; femur taken as the larger long bone")
        tibia = [a for a in long_bones if a != femur][0]
    patella = None
    for r in others:
        if r != fibula and elongation[r] <= 2.5 and sizes[r] * voxel_m3 > 3e-6:
            patella = r
            break
    named = {"femur": femur, "tibia": tibia}
    if patella is not None:
        named["patella"] = patella
    if fibula is not None:
        named["fibula"] = fibula
    # small leftovers join the bone they touch most, else are dropped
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
    present = set(np.unique(labels).tolist()) - {0}
    names = {v: n for n, v in LABEL_VALUES.items() if v in present}
    return LabelMap(labels=labels, names=names, notes=notes)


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
