"""Segmentation-and-meshing stage: CT (+ optional label map) -> meshes, placed implants, landmarks, QC.

Plain-function core :func:`segment_knee` (arrays and meshes in and out, metres) and
the file-level :func:`run_segment` used by the CLI and the Snakemake rule.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from ..errors import InputError
from ..imaging.volume import Volume, load_volume, save_volume
from ..meshio import load_mesh, repair_closed_mesh, save_mesh
from ..provenance import provenance, staged_directory, write_json
from .labels import (BONES, AutoSegmentationSettings, LabelMap, auto_segment,
                     load_label_map)
from .figures import segmentation_overview
from .qc import SurfaceQuery, inside_volume_filter, mesh_summary, symmetric_surface_distance
from .surface import MeshingSettings, nearest_label_partition, structure_surface

log = logging.getLogger("kneeflow.segment")

#: Implant components by how they are placed: metal ones are registered to the CT,
#: the polyethylene insert follows the tray (its CAD is given in the tray's CAD frame).
REGISTERED_COMPONENTS = ("femoral_component", "tibial_tray", "patellar_component")
#: the implant CAD a segmentation takes (the insert is placed from the tray, not registered)
CAD_NAMES = ("femoral_component", "tibial_tray", "tibial_insert", "patellar_component")
ASSEMBLED_COMPONENTS = {"tibial_insert": "tibial_tray"}

#: Decimation targets; 0 = keep every marching-cubes face (the segmented metal is only the
#: registration target, so it keeps full detail; the placed CAD is what later stages use).
DEFAULT_FACE_COUNTS = {"femur": 20000, "tibia": 20000, "patella": 8000, "fibula": 8000,
                       "femoral_component": 0, "tibial_tray": 0, "patellar_component": 0}


@dataclass
class SegmentSettings:
    """Everything the stage takes from config (SI units)."""

    side: str = "right"
    image_units: str = "mm"
    cad_units: str = "m"
    auto: AutoSegmentationSettings = field(default_factory=AutoSegmentationSettings)
    taubin_iterations: int = 10
    face_counts: dict = field(default_factory=lambda: dict(DEFAULT_FACE_COUNTS))
    icp_max_iterations: int = 100
    icp_trim_fraction: float = 0.9
    icp_samples: int = 5000
    qc_samples: int = 20000
    qc_metal_exclusion_m: float = 3e-3
    seed: int = 0

    @classmethod
    def from_config(cls, section: dict | None, side: str = "right") -> "SegmentSettings":
        """Build from the ``segment:`` config section (millimetre values converted to metres)."""
        section = dict(section or {})
        auto = AutoSegmentationSettings(
            bone_threshold_hu=float(section.get("bone_threshold_hu", 200.0)),
            metal_threshold_hu=float(section.get("metal_threshold_hu", 2000.0)),
            metal_exclusion_m=float(section.get("metal_exclusion_mm", 1.0)) * 1e-3,
            separation_depth_m=float(section.get("separation_depth_mm", 2.5)) * 1e-3,
        )
        faces = dict(DEFAULT_FACE_COUNTS)
        faces.update({k: int(v) for k, v in (section.get("face_count") or {}).items()})
        icp = section.get("icp") or {}
        return cls(side=side, image_units=section.get("image_units", "mm"),
                   cad_units=section.get("cad_units", "m"), auto=auto,
                   taubin_iterations=int(section.get("taubin_iterations", 10)), face_counts=faces,
                   icp_max_iterations=int(icp.get("max_iterations", 100)),
                   icp_trim_fraction=float(icp.get("trim_fraction", 0.9)),
                   icp_samples=int(icp.get("samples", 5000)),
                   qc_samples=int(section.get("qc_samples", 20000)),
                   qc_metal_exclusion_m=float(section.get("qc_metal_exclusion_mm", 3.0)) * 1e-3,
                   seed=int(section.get("seed", 0)))


@dataclass
class SegmentationResult:
    label_map: LabelMap
    meshes: dict                      # structure -> trimesh (bones; segmented metal under 'segmented_<name>')
    placed: dict                      # component -> placed CAD trimesh
    poses: dict                       # component -> 4x4 CAD -> world
    registration: dict                # component -> residuals
    landmarks: dict
    meshing_info: dict
    timings_s: dict


def segment_knee(volume: Volume, cad: dict[str, trimesh.Trimesh], settings: SegmentSettings,
                 label_map: LabelMap | None = None, image_path=None) -> SegmentationResult:
    """Segment, mesh, place the implants and find the landmarks of one knee CT."""
    from .landmarks import knee_landmarks
    from .register import register_component

    timings: dict = {}
    t0 = time.perf_counter()
    if label_map is None:
        log.info("automatic segmentation (thresholds %.0f / %.0f HU)",
                 settings.auto.bone_threshold_hu, settings.auto.metal_threshold_hu)
        label_map = auto_segment(volume, settings.auto, path=image_path)
    timings["labels"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    partition = nearest_label_partition(label_map.labels, volume.spacing_m, max_distance_m=6e-3)
    meshes: dict = {}
    meshing_info: dict = {}
    for value, name in sorted(label_map.names.items()):
        if name in meshes:
            continue
        mesh_settings = MeshingSettings(face_count=settings.face_counts.get(name, 0),
                                        taubin_iterations=settings.taubin_iterations,
                                        min_component_fraction=1.0 if name in BONES else 0.02)
        log.info("meshing %s", name)
        values = [v for v, n in label_map.names.items() if n == name]
        labels = label_map.labels if len(values) == 1 else np.where(
            np.isin(label_map.labels, values), value, label_map.labels)
        part = partition if len(values) == 1 else np.where(np.isin(partition, values), value, partition)
        mesh, info = structure_surface(volume, labels, part, value, mesh_settings)
        key = name if name in BONES else f"segmented_{name}"
        meshes[key] = mesh
        meshing_info[key] = info
    timings["meshing"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    placed, poses, registration = {}, {}, {}
    for component in REGISTERED_COMPONENTS:
        if component not in cad:
            continue
        target = meshes.get(f"segmented_{component}")
        if target is None:
            registration[component] = {"placed": False,
                                       "reason": "no metal segmented for this component"}
            continue
        log.info("registering %s CAD to the segmented metal", component)
        result = register_component(cad[component], target, max_iterations=settings.icp_max_iterations,
                                    trim_fraction=settings.icp_trim_fraction,
                                    n_samples=settings.icp_samples, seed=settings.seed)
        poses[component] = result.pose
        placed[component] = cad[component].copy().apply_transform(result.pose)
        registration[component] = {"placed": True, "method": "ICP (point-to-plane, trimmed) from "
                                   "principal-axes initial guesses", "rms_mm": result.rms_m * 1e3,
                                   "p95_mm": result.p95_m * 1e3, "iterations": result.iterations,
                                   "converged": bool(result.converged)}
    for component, parent in ASSEMBLED_COMPONENTS.items():
        if component not in cad:
            continue
        if parent in poses:
            poses[component] = poses[parent].copy()
            placed[component] = cad[component].copy().apply_transform(poses[component])
            registration[component] = {"placed": True,
                                       "method": f"assembled: CAD in the {parent} CAD frame, pose of the {parent}"}
        else:
            registration[component] = {"placed": False, "reason": f"{parent} not placed"}
    for component in cad:
        if component not in registration:
            registration[component] = {"placed": False,
                                       "reason": "not radio-opaque (polyethylene) and no assembly parent"}
    timings["registration"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    log.info("landmarks and joint frames")
    landmarks = None
    missing = [b for b in BONES if b not in meshes]
    if missing:
        landmarks = {"computed": False, "reason": "missing " + ", ".join(missing)}
    else:
        landmarks = knee_landmarks(meshes["femur"], meshes["tibia"], meshes["patella"], meshes["fibula"],
                                   settings.side, femoral_component=placed.get("femoral_component"),
                                   tibial_tray=placed.get("tibial_tray")).to_dict()
        landmarks["computed"] = True
    timings["landmarks"] = time.perf_counter() - t0
    return SegmentationResult(label_map, meshes, placed, poses, registration, landmarks,
                              meshing_info, timings)


def load_cad_meshes(cad_paths: dict[str, str | None], units: str) -> tuple[dict, dict]:
    """Load and repair implant CAD solids; returns meshes and repair reports."""
    meshes, reports = {}, {}
    for name, path in cad_paths.items():
        if not path:
            continue
        mesh = load_mesh(path, units=units, field=f"CAD mesh '{name}'",
                         units_from="as set in config: segment.cad_units")
        mesh, report = repair_closed_mesh(mesh, path=path, field=f"CAD mesh '{name}'")
        meshes[name] = mesh
        reports[name] = report
    return meshes, reports


def surface_distance_qc(meshes: dict, reference_dir, settings: SegmentSettings,
                        volume: Volume | None = None) -> dict:
    """Distances to reference meshes ``<reference_dir>/<structure>.stl`` (bones).

    Bone surface within ``qc_metal_exclusion_m`` of the reference metal components is left
    out (metal replaces bone there), and so is surface within 3 mm of the faces of the image
    volume (where a bone leaves the field of view and its mesh is capped).
    """
    reference_dir = Path(reference_dir)
    metal_refs = []
    for component in ("femoral_component", "tibial_tray"):
        path = reference_dir / f"{component}.stl"
        if path.is_file():
            metal_refs.append(SurfaceQuery(load_mesh(path, units="m", field=f"reference {component}")))
    results = {}
    for name in BONES:
        path = reference_dir / f"{name}.stl"
        if name not in meshes or not path.is_file():
            continue
        reference = load_mesh(path, units="m", field=f"reference {name}")
        results[name] = symmetric_surface_distance(
            meshes[name], reference, n_samples=settings.qc_samples, seed=settings.seed,
            exclude_near=metal_refs, exclude_radius_m=settings.qc_metal_exclusion_m,
            point_filter=None if volume is None else inside_volume_filter(volume.affine_m, volume.shape, 3e-3))
    return results


def run_segment(image_path, out_dir, labels_path=None, label_table_path=None,
                cad_paths: dict | None = None, reference_dir=None, config_section: dict | None = None,
                side: str = "right") -> dict:
    """Run the stage on files and write ``out_dir/{meshes,segmentation}/...`` (all or nothing)."""
    started = time.perf_counter()
    settings = SegmentSettings.from_config(config_section, side=side)
    if side not in ("right", "left"):
        raise InputError(None, "side", "'right' or 'left'", repr(side))
    cad_paths = {k: v for k, v in (cad_paths or {}).items() if v}
    unknown = sorted(set(cad_paths) - set(CAD_NAMES))
    if unknown:
        raise InputError(None, f"CAD name {', '.join(unknown)}", f"one of {', '.join(CAD_NAMES)}", "unknown")
    if reference_dir is not None and not Path(reference_dir).is_dir():
        raise InputError(reference_dir, "reference meshes", "a folder of <structure>.stl reference meshes",
                         "no such folder")
    volume = load_volume(image_path, expected_units=settings.image_units, field="image")
    label_map = None
    if labels_path:
        if not label_table_path:
            raise InputError(labels_path, "label table",
                             "a label-name table alongside the label map (--label-table)", "none given")
        label_map = load_label_map(labels_path, label_table_path, volume)
    cad, cad_reports = load_cad_meshes(cad_paths, settings.cad_units)
    result = segment_knee(volume, cad, settings, label_map=label_map, image_path=image_path)

    for note in result.label_map.notes:     # labels left out: said in the log, not only in qc.json
        log.warning("%s", note)
    missing = [b for b in ("femur", "tibia") if b not in result.label_map.names.values()]
    if missing:
        log.warning("no %s in the label map: its mesh, landmarks and the knee model that needs it are not made",
                    " or ".join(missing))
    qc: dict = {"structures": {}, "registration": result.registration, "cad_repair": cad_reports,
                "notes": list(result.label_map.notes), "timings_s": result.timings_s}
    for name, mesh in result.meshes.items():
        qc["structures"][name] = {**mesh_summary(mesh), **result.meshing_info.get(name, {})}
    for name, mesh in result.placed.items():
        qc["structures"][name] = {**mesh_summary(mesh), "placed_from_cad": True}
    if reference_dir:
        log.info("surface distances to the reference meshes in %s", reference_dir)
        t0 = time.perf_counter()
        distances = surface_distance_qc(result.meshes, reference_dir, settings, volume)
        for name, values in distances.items():
            qc["structures"][name]["surface_distance_to_reference"] = values
        poses_path = Path(reference_dir) / "poses.json"
        if poses_path.is_file():
            qc["pose_error_to_reference"] = _pose_errors(result.poses, poses_path, cad)
        result.timings_s["qc"] = time.perf_counter() - t0
    result.timings_s["total"] = time.perf_counter() - started

    inputs = {"image": image_path, "labels": labels_path, "label_table": label_table_path,
              **{f"cad_{k}": v for k, v in cad_paths.items()}}
    used_config = {"side": side, **_settings_dict(settings)}
    prov = provenance(used_config, inputs)
    log.info("writing %s", out_dir)
    with staged_directory(out_dir) as tmp:
        for name, mesh in result.meshes.items():
            folder = "meshes" if name in BONES else "segmentation"
            save_mesh(mesh, tmp / folder / f"{name}.stl")
        for name, mesh in result.placed.items():
            save_mesh(mesh, tmp / "meshes" / f"{name}.stl")
        save_volume(Volume(result.label_map.labels.astype(np.uint8), volume.affine_m),
                    tmp / "segmentation" / "labels.nii.gz")
        (tmp / "segmentation" / "labels.tsv").write_text(
            "value\tname\n" + "".join(f"{v}\t{n}\n" for v, n in sorted(result.label_map.names.items())))
        (tmp / "segmentation" / "labels.ctbl").write_text(slicer_colour_table(result.label_map.names))
        write_json(tmp / "segmentation" / "implant_poses.json",
                   {"about": "4x4 poses mapping each implant CAD mesh (m) to the image's world frame (m)",
                    "poses": {k: v for k, v in result.poses.items()},
                    "placement": result.registration, "provenance": prov})
        write_json(tmp / "segmentation" / "landmarks.json", {**result.landmarks, "provenance": prov})
        write_json(tmp / "segmentation" / "qc.json", {**qc, "provenance": prov})
        centre = (np.asarray(result.landmarks["knee_centre_m"]["point"]) if result.landmarks.get("computed")
                  else volume.index_to_world((np.array(volume.shape) - 1)[None] / 2.0)[0])
        segmentation_overview(volume, result.label_map.labels, result.label_map.names, centre,
                              tmp / "segmentation" / "overview.png")
    return qc


def _settings_dict(settings: SegmentSettings) -> dict:
    return asdict(settings)


def slicer_colour_table(names: dict[int, str]) -> str:
    """The label names as a 3D Slicer colour table (``value name R G B A``), colours as in the figure."""
    from matplotlib.colors import to_rgb

    from .figures import LABEL_COLOURS

    lines = ["# kneeflow segmentation labels (load with labels.nii.gz in 3D Slicer)", "0 background 0 0 0 0"]
    for value, name in sorted(names.items()):
        red, green, blue = (int(round(255 * c)) for c in to_rgb(LABEL_COLOURS.get(name, "yellow")))
        lines.append(f"{value} {name} {red} {green} {blue} 255")
    return "\n".join(lines) + "\n"


def _pose_errors(poses: dict, reference_poses_path: Path, cad: dict) -> dict:
    import json

    from .register import pose_error

    reference = json.loads(Path(reference_poses_path).read_text())
    reference = reference.get("poses", reference)
    errors = {}
    for name, pose in poses.items():
        if name in reference and name in cad:
            err = pose_error(pose, np.asarray(reference[name], dtype=float), cad[name])
            errors[name] = {"translation_mm": err["translation_m"] * 1e3,
                            "rotation_deg": err["rotation_deg"]}
    return errors
