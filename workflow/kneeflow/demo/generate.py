"""Build the demo knee (pure geometry) and write the demo subject folder.

:func:`build_demo_knee` is pure: parameters and a seed in, a :class:`DemoKnee` out (meshes
in metres, poses, materials), nothing written. :func:`generate_demo_subject` writes the
subject folder from it (see :mod:`kneeflow.demo` for the layout), staging everything in a
temporary sibling directory that is moved into place only when complete.
"""

from __future__ import annotations

import logging

import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from ..errors import InputError
from .anatomy import (DemoKneeParameters, condyle_hulls, elliptic_cylinder, epicondyle_centres, femoral_condyles,
                      femur_native, fibula_shape, finalize_mesh, leg_envelope, min_gap, patella_native,
                      perturb_parameters, rotation_xyz_deg, tibia_native)
from .implants import resect_femur, resect_tibia, resurface_patella, tibial_insert

__all__ = ["DemoKnee", "build_demo_knee", "generate_demo_subject", "BONES", "COMPONENTS",
           "COMPONENT_MATERIALS", "COMPONENT_PARENTS"]

BONES = ("femur", "tibia", "patella", "fibula")
COMPONENTS = ("femoral_component", "tibial_tray", "tibial_insert", "patellar_button")
#: Phantom material of each component (kneeflow.imaging.phantom.MATERIALS) and its alloy/polymer.
COMPONENT_MATERIALS = {"femoral_component": "metal", "tibial_tray": "metal",
                       "tibial_insert": "polyethylene", "patellar_button": "polyethylene"}
COMPONENT_SUBSTANCES = {"femoral_component": "CoCr", "tibial_tray": "Ti6Al4V",
                        "tibial_insert": "UHMWPE", "patellar_button": "UHMWPE"}
#: Components defined in another component's CAD frame (same pose).
COMPONENT_PARENTS = {"tibial_insert": "tibial_tray"}

SUBJECT = {"id": "demo", "side": "right", "mass_kg": 75.0, "height_m": 1.75}
_MM = 1e-3


log = logging.getLogger("kneeflow.demo")

@dataclass
class DemoKnee:
    """The demo knee: bones (world), component CAD meshes and poses, CT envelope.

    ``bones``: 'femur', 'tibia', 'patella', 'fibula' (world frame, m, resected where implanted).
    ``cad``: 'femoral_component', 'tibial_tray', 'tibial_insert', 'patellar_button' in their CAD
    frames (the insert in the tray's frame). ``poses``: 4x4 CAD -> world per component.
    ``envelope``: (mesh, material name) of the leg's fat layer and soft tissue, for the CT only.
    ``params``: the realised (seeded) parameters the geometry was built from;
    ``nominal_params`` the parameters before the seeded variation.
    """

    bones: dict[str, trimesh.Trimesh]
    cad: dict[str, trimesh.Trimesh]
    poses: dict[str, np.ndarray]
    envelope: list[tuple[trimesh.Trimesh, str]]
    params: DemoKneeParameters
    side: str = "right"
    seed: int = 0
    nominal_params: DemoKneeParameters | None = None
    pose_angles_deg: dict[str, list[float]] = field(default_factory=dict)
    materials: dict[str, str] = field(default_factory=lambda: dict(COMPONENT_MATERIALS))
    landmarks: dict[str, list[float]] = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    def placed(self, name: str) -> trimesh.Trimesh:
        """A component's CAD mesh placed in the world by its pose."""
        mesh = self.cad[name].copy()
        mesh.apply_transform(self.poses[name])
        return mesh

    def placed_components(self) -> dict[str, trimesh.Trimesh]:
        return {name: self.placed(name) for name in COMPONENTS}

    def ct_structures(self) -> list[tuple[trimesh.Trimesh, str]]:
        """(mesh, material name) in painting order: envelope, bones, polyethylene, metal."""
        out = list(self.envelope)
        out += [(self.bones[name], "bone") for name in BONES]
        placed = self.placed_components()
        out += [(placed[n], m) for n, m in self.materials.items() if m == "polyethylene"]
        out += [(placed[n], m) for n, m in self.materials.items() if m == "metal"]
        return out

    def ct_region(self) -> trimesh.Trimesh:
        """The CT field of view: the leg envelope within ``ct_half_length_m`` of the joint line."""
        p = self.params
        return elliptic_cylinder((p.leg_centre_x_m, p.leg_centre_y_m, 0.0), p.leg_half_width_m,
                                 p.leg_half_depth_m, p.ct_half_length_m, sections=256)


def _angles(p: DemoKneeParameters, rng: np.random.Generator) -> dict[str, list[float]]:
    """Seeded implant orientations (degrees about x, y, z of the world; R = Rz Ry Rx).

    Femoral component: flexion ``femoral_flexion_deg`` (the component's proximal axis leans
    anterior, a rotation of -flexion about +x), external rotation ``femoral_external_rotation_deg``
    (anterior towards lateral, -angle about +z for a right knee), small varus-valgus. Tray:
    the posterior slope ``tibial_slope_deg`` about +x plus small deviations. Button: small.
    """
    sd = p.pose_rotation_sd_deg

    def draw(scale=1.0):
        return scale * sd * float(np.clip(rng.standard_normal(), -2.0, 2.0))

    flex, vv, ext = p.femoral_flexion_deg + draw(), draw(0.6), p.femoral_external_rotation_deg + draw()
    femoral = [-flex, vv, -ext]
    tray = [p.tibial_slope_deg + draw(0.5), draw(0.6), draw()]
    button = [draw(), draw(), draw()]
    return {"femoral_component": femoral, "tibial_tray": tray, "tibial_insert": list(tray),
            "patellar_button": button}


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(None, "seed", "a non-negative integer", repr(seed))
    return int(seed)


def build_demo_knee(params: DemoKneeParameters | None = None, seed: int = 0) -> DemoKnee:
    """Build the seeded demo right knee after total knee replacement (pure; writes nothing).

    The same ``params`` and ``seed`` give identical meshes; the seed draws the subject's size
    and shape variation (:func:`~kneeflow.demo.anatomy.perturb_parameters`) and the implant
    orientations. See :class:`DemoKnee` for what is returned.
    """
    seed = _check_seed(seed)
    nominal = params if params is not None else DemoKneeParameters()
    if not isinstance(nominal, DemoKneeParameters):
        raise InputError(None, "params", "a DemoKneeParameters or None", type(params).__name__)
    rng = np.random.default_rng(seed)
    p = perturb_parameters(nominal, rng)
    angles = _angles(p, rng)
    info: dict = {}
    poses: dict[str, np.ndarray] = {}
    cad: dict[str, trimesh.Trimesh] = {}

    condyles = femoral_condyles(p)
    femoral = resect_femur(femur_native(p), p, rotation_xyz_deg(angles["femoral_component"]),
                           np.array([c for c, _, _ in condyles.values()]))
    cad["femoral_component"], poses["femoral_component"] = femoral.component_cad, femoral.pose
    info["femoral_component_slivers_dropped"] = femoral.bodies_dropped
    info["femoral_cut_planes_cad"] = {k: {"normal": n, "offset_m": o} for k, (n, o) in femoral.cut_planes.items()}
    component_world = femoral.component_cad.copy().apply_transform(femoral.pose)

    tibial = resect_tibia(tibia_native(p), p, rotation_xyz_deg(angles["tibial_tray"]))
    cad["tibial_tray"], poses["tibial_tray"] = tibial.tray_cad, tibial.pose
    insert, insert_info = tibial_insert(p, tibial, component_world, list(condyles.values()),
                                        list(condyle_hulls(p).values()))
    cad["tibial_insert"], poses["tibial_insert"] = insert, tibial.pose.copy()
    info.update(insert_info)

    fibula, direction = fibula_shape(p)
    offset = _slide_to_gap(fibula, direction, tibial.tibia, p.fibula_tibia_gap_m, start_m=20.0 * _MM)
    fibula.apply_translation(offset * direction)
    info["fibula_offset_m"] = offset

    guess = np.array([p.patella_centre_x_m, component_world.bounds[1][1] + p.patella_half_thickness_m
                      + 12.0 * _MM, p.patella_centre_z_m])
    patellar = resurface_patella(patella_native(p), p, rotation_xyz_deg(angles["patellar_button"]), guess,
                                 component_world)
    cad["patellar_button"], poses["patellar_button"] = patellar.button_cad, patellar.pose
    info["button_component_gap_m"] = patellar.gap_m

    bones = {"femur": femoral.femur, "tibia": tibial.tibia, "patella": patellar.patella, "fibula": fibula}
    bones = {name: finalize_mesh(mesh, name) for name, mesh in bones.items()}
    cad = {name: finalize_mesh(mesh, name) for name, mesh in cad.items()}
    knee = DemoKnee(bones=bones, cad={k: cad[k] for k in COMPONENTS}, poses={k: poses[k] for k in COMPONENTS},
                    envelope=leg_envelope(p), params=p, side="right", seed=seed, nominal_params=nominal,
                    pose_angles_deg=angles, landmarks=_landmarks(p, condyles, femoral, tibial), info=info)
    return knee


def _slide_to_gap(mesh: trimesh.Trimesh, direction: np.ndarray, other: trimesh.Trimesh, gap_m: float,
                  start_m: float, tolerance_m: float = 0.01 * _MM, max_iterations: int = 40) -> float:
    """Offset s along ``direction`` at which ``mesh`` is ``gap_m`` from ``other`` (from s = start_m)."""
    s = start_m
    for _ in range(max_iterations):
        moved = mesh.copy()
        moved.apply_translation(s * direction)
        g = min_gap(moved, other, search_m=0.05)
        if g <= 0.0:
            s += 10.0 * _MM
            continue
        if abs(g - gap_m) <= tolerance_m:
            return s
        s -= g - gap_m
    raise RuntimeError("demo geometry: could not place the fibula at its gap from the tibia")


def _landmarks(p, condyles, femoral, tibial) -> dict:
    """Reference landmarks (world, m): condyle centres, epicondyles, knee centre, cut frames."""
    med, lat = condyles["medial"][0], condyles["lateral"][0]
    epi = epicondyle_centres(p)
    r = p.epicondyle_radius_m
    return {
        "medial_condyle_centre": med.tolist(), "lateral_condyle_centre": lat.tolist(),
        "condyle_centre_axis": ((lat - med) / np.linalg.norm(lat - med)).tolist(),
        "medial_epicondyle": (epi["medial"] - [r, 0.0, 0.0]).tolist(),     # most prominent points
        "lateral_epicondyle": (epi["lateral"] + [r, 0.0, 0.0]).tolist(),
        "knee_centre": (0.5 * (med + lat) * [1, 1, 0]).tolist(),
        "femoral_component_origin": femoral.pose[:3, 3].tolist(),
        "tibial_cut_centre": tibial.pose[:3, 3].tolist(),
        "tibial_cut_normal": tibial.pose[:3, 2].tolist(),
    }


# ---------------------------------------------------------------------------------------------
# writing the subject folder

def generate_demo_subject(out_dir, seed: int = 0, spacing_m: float = 0.5e-3, margin_m: float = 10e-3,
                          noise_hu: float = 20.0, psf_sigma_m: float = 0.4e-3, supersample: int = 3,
                          grid_rotation_deg=(4.0, -3.0, 6.0)) -> dict:
    """Write the demo subject (CT, implant CAD, ground truth, subject.json) to ``out_dir``.

    Everything is staged in a temporary sibling directory; on success each output replaces
    its previous version (``subject.json`` last, so an interrupted run never looks complete);
    on failure nothing in ``out_dir`` is touched. Other content of ``out_dir`` (e.g. a
    ``trials/`` folder added by later stages) is kept. Returns a JSON-ready summary.
    """
    from scipy.spatial.transform import Rotation

    from .. import __version__
    from ..imaging.phantom import MATERIALS, grid_around, phantom_ct
    from ..imaging.volume import Volume, save_volume
    from ..meshio import save_mesh
    from ..provenance import provenance, to_jsonable, write_json

    seed = _check_seed(seed)
    for name, value, low in (("spacing_m", spacing_m, 0.0), ("margin_m", margin_m, -1e-300),
                             ("noise_hu", noise_hu, -1e-300), ("psf_sigma_m", psf_sigma_m, -1e-300)):
        if not np.isfinite(value) or value <= low:
            raise InputError(None, name, "a finite value " + ("> 0" if low == 0.0 else ">= 0"), repr(value))
    if spacing_m > 5e-3:
        raise InputError(None, "spacing_m", "a voxel spacing in metres (at most 0.005 m)",
                         f"{spacing_m!r}, which looks like millimetres")
    rot_deg = np.asarray(grid_rotation_deg, dtype=float)
    if rot_deg.shape != (3,) or not np.all(np.isfinite(rot_deg)):
        raise InputError(None, "grid_rotation_deg", "three finite Euler angles (degrees)",
                         repr(grid_rotation_deg))
    out_dir = Path(out_dir)
    timings = {}
    t_start = time.perf_counter()

    log.info("demo subject: building the knee geometry (seed %d)", seed)
    knee = build_demo_knee(seed=seed)
    timings["geometry_s"] = time.perf_counter() - t_start

    t = time.perf_counter()
    rotation = Rotation.from_euler("XYZ", rot_deg, degrees=True).as_matrix()
    affine, shape = grid_around([knee.ct_region()], spacing_m, margin_m, rotation)
    structures = [(mesh, MATERIALS[material]) for mesh, material in knee.ct_structures()]
    log.info("demo subject: synthesising the CT, %d x %d x %d voxels of %.2f mm", *shape, spacing_m * 1e3)
    volume = phantom_ct(structures, affine, shape, background_hu=-1000.0, psf_sigma_m=psf_sigma_m,
                        noise_hu=noise_hu, seed=seed, supersample=supersample)
    data = np.clip(np.rint(volume.data), -1024, 32767).astype(np.int16)
    del volume
    timings["ct_s"] = time.perf_counter() - t

    config = {"seed": seed, "spacing_m": spacing_m, "margin_m": margin_m, "noise_hu": noise_hu,
              "psf_sigma_m": psf_sigma_m, "supersample": supersample, "grid_rotation_deg": rot_deg.tolist(),
              "grid_rotation_convention": "intrinsic Euler XYZ (scipy 'XYZ'), voxel axes = matrix columns"}
    prov = provenance(config)
    gaps = _gaps(knee)
    placed = knee.placed_components()
    cad_paths = {name: f"cad/{name}.stl" for name in COMPONENTS}

    t = time.perf_counter()
    log.info("demo subject: writing %s", out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.staging-", dir=out_dir.parent))
    try:
        save_volume(Volume(data=data, affine_m=affine), tmp / "ct.nii.gz")
        for name in COMPONENTS:
            save_mesh(knee.cad[name], tmp / cad_paths[name])
            save_mesh(placed[name], tmp / "truth" / f"{name}.stl")
        for name in BONES:
            save_mesh(knee.bones[name], tmp / "truth" / f"{name}.stl")
        write_json(tmp / "truth" / "poses.json", {
            "about": "4x4 poses mapping each component's CAD mesh (cad/<name>.stl, m) to the world "
                     "frame of ct.nii.gz and truth/ (m); the insert is defined in the tray's CAD frame",
            "poses": {name: knee.poses[name] for name in COMPONENTS},
            "parents": COMPONENT_PARENTS,
            "rotation_angles_deg": knee.pose_angles_deg,
            "provenance": prov})
        write_json(tmp / "truth" / "parameters.json", {
            "about": "parameters of the demo knee (m, deg): nominal, and realised after the seeded variation",
            "seed": seed, "side": knee.side, "nominal": knee.nominal_params.to_dict(),
            "realised": knee.params.to_dict(), "pose_angles_deg": knee.pose_angles_deg,
            "gaps_m": gaps, "info": knee.info, "provenance": prov})
        write_json(tmp / "truth" / "landmarks.json", {
            "about": "reference landmarks of the native anatomy, world frame (m)", **knee.landmarks,
            "provenance": prov})
        timings["write_s"] = time.perf_counter() - t
        subject = {
            "id": SUBJECT["id"], "subject_id": SUBJECT["id"], "side": knee.side,
            "mass_kg": SUBJECT["mass_kg"], "height_m": SUBJECT["height_m"],
            "image": "ct.nii.gz", "image_units": "mm",
            "cad": cad_paths,
            "cad_femoral_component": cad_paths["femoral_component"],
            "cad_tibial_tray": cad_paths["tibial_tray"],
            "cad_tibial_insert": cad_paths["tibial_insert"],
            "cad_patellar_button": cad_paths["patellar_button"],
            "cad_units": "m",
            "components": {name: {"cad": cad_paths[name], "material": COMPONENT_MATERIALS[name],
                                  "substance": COMPONENT_SUBSTANCES[name],
                                  "frame": COMPONENT_PARENTS.get(name, name)} for name in COMPONENTS},
            "reference_meshes": "truth",
            "paths_relative_to": "this file's folder",
            "synthetic": True, "seed": seed,
            "provenance": prov,
        }
        write_json(tmp / "subject.json", subject)
        _move_into_place(tmp, out_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    timings["total_s"] = time.perf_counter() - t_start
    return to_jsonable({
        "out_dir": str(out_dir), "seed": seed, "kneeflow_version": __version__,
        "ct": {"path": str(out_dir / "ct.nii.gz"), "shape": list(shape), "spacing_m": spacing_m,
               "affine_m": affine, "dtype": "int16", "hu_range": [int(data.min()), int(data.max())]},
        "files": sorted(str(p.relative_to(out_dir)) for p in out_dir.rglob("*") if p.is_file()
                        and not p.name.startswith(".")),
        "gaps_m": gaps, "timings_s": timings,
    })


def _gaps(knee: DemoKnee) -> dict:
    """Closest distances (m) between neighbouring structures."""
    b, c = knee.bones, knee.placed_components()
    return {
        "femur_tibia": min_gap(b["femur"], b["tibia"]),
        "femur_patella": min_gap(b["femur"], b["patella"]),
        "tibia_fibula": min_gap(b["tibia"], b["fibula"]),
        "femoral_component_insert": min_gap(c["femoral_component"], c["tibial_insert"]),
        "femoral_component_button": min_gap(c["femoral_component"], c["patellar_button"]),
        "femoral_component_tray": min_gap(c["femoral_component"], c["tibial_tray"]),
    }


def _move_into_place(tmp: Path, out_dir: Path) -> None:
    """Move the staged outputs into ``out_dir``: whole if new, else entry by entry, subject.json last.

    ``cad/`` and ``truth/`` replace their previous versions whole; other entries of an existing
    ``out_dir`` (e.g. ``trials/``) are left alone.
    """
    os.chmod(tmp, 0o755)   # mkdtemp creates 0700
    if not out_dir.exists():
        os.replace(tmp, out_dir)
        return
    marker = out_dir / "subject.json"
    if marker.exists():
        marker.unlink()      # from here until the end the folder does not look complete
    trash = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent))
    try:
        for entry in sorted(tmp.iterdir(), key=lambda e: (e.name == "subject.json", e.name)):
            target = out_dir / entry.name
            if target.is_dir() or (target.exists() and entry.is_dir()):
                os.replace(target, trash / entry.name)
            os.replace(entry, target)
    finally:
        shutil.rmtree(trash, ignore_errors=True)
