"""Assemble a knee model (path (a) of DESIGN.md, "The knee model") from the segmentation stage's
meshes, landmarks and placed implant components plus a ligament description, written as an
OpenSim-JAM style ``.osim`` that :func:`kneeflow.knee.model.knee_from_osim` loads unchanged.

Model
-----
* Bodies: ``femur_r`` (``WeldJoint`` to ground; body frame = the femoral landmark frame: origin the
  knee centre, Z the condyle (flexion) axis pointing right, Y the femoral long axis, X anterior),
  ``tibia_r`` (body frame = the tibial landmark frame: origin the plateau centre, Y the tibial long
  axis, Z mediolateral) and ``patella_r`` (origin the patella's centroid, axes those of the femoral
  frame in the CT pose). Meshes are written transformed into their body frames, so the default
  pose of the model is the segmented (CT) pose.
* Joints: ``knee_r`` (femur -> tibia) and ``pf_r`` (femur -> patella), ``CustomJoint``\\ s laid out as
  ``knee_r``/``pf_r`` of ``DM.osim`` (rotations about Z with slope -1, X, Y; translations along the
  femoral X, Y, Z), parent frame the femoral landmark frame, child frames the tibial / patellar
  body frames, so that the rotations are the Grood & Suntay angles (Grood & Suntay 1983) and the
  default coordinates reproduce the CT pose.
* Mass and inertia: from the closed bone meshes at ``density_kg_m3`` (1100 kg/m^3, a whole-segment
  density, Dempster 1955 / de Leva 1996 order), optionally overridden per body.
* Ligaments: ``Blankevoort1991Ligament`` strands with straight 2-point paths. Attachments from the
  atlas ``data/ligament_atlas.yaml`` (derived from the OpenSim-JAM lenhart2015 model, Lenhart et
  al. 2015, by :func:`derive_atlas_from_jam`, in landmark-normalised coordinates) mapped into the
  subject's landmark frames, then moved to the nearest point of the subject's bone surface; or
  from a CSV table of world (CT) coordinates. Bundle stiffness and reference strain from the atlas
  (lenhart2015 / Smith et al. 2016); slack length l0 = l_ref / (1 + e_ref) at the default pose.
  A strand whose straight path cuts through a bone at the default (CT) pose (its segment crosses
  the bone surface away from its own attachments: the superficial MCL over the medial tibial
  flare) wraps over a ``WrapCylinder`` fitted per bundle and bone (``wrap_strands``): axis
  perpendicular to the plane of the strand and the bone's outward normal there, surface
  ``wrap_clearance_m`` above the bone's highest point under the bundle, radius ``wrap_radius_m``,
  quadrant on the outward side only (OpenSim's single-wrap rule, so a strand lifting off the
  bone goes straight again); l_ref is then the wrapped length.
* Contact: ``knee_contact`` (``Smith2018ArticularContactForce``) between the tibial insert's
  articular (upward-facing) surface (casting, UHMWPE E = 46.3 MPa, nu = 0.46, thickness from the
  insert) and the femoral component (target). ``pf_contact``: the patellar button of the demo
  is radiolucent (not segmented), so a *virtual button* is used: the posterior (femur-facing)
  surface of the patella bone translated posteriorly until it touches the femoral component in the
  CT pose, UHMWPE, 5 mm (``patellar_contact: false`` leaves PF contact out). A knee without
  implant needs segmented cartilage, which the segmentation stage does not produce: an
  :class:`~kneeflow.errors.InputError`.
* Muscles: straight ``Millard2012EquilibriumMuscle`` paths, parameters (F_max, optimal fibre
  length, pennation) of the generic model (Rajagopal et al. 2016 values,
  ``ms/data/generic_lower_limb.yaml``): vasti and rectus femoris from proximal femoral points to
  the patella's superior pole; hamstrings and gastrocnemii from femoral points to the tibia. The
  origins are the generic model's femoral points relative to its knee centre, placed relative to
  the subject's knee centre in the femoral frame (the CT does not show the proximal femur); tendon
  slack length such that fibres are at optimal length in the CT pose, the quadriceps' at 75 deg of
  flexion (``muscle_optimal_flexion_deg``; knee flexion as a rotation about the condyle axis), an
  assumption.
"""

from __future__ import annotations

import csv
import os
import shutil
import time
from pathlib import Path

import numpy as np
import trimesh
import yaml

from ..errors import InputError
from ..geometry import SurfaceQuery
from ..meshio import load_mesh, repair_closed_mesh, save_mesh
from ..provenance import provenance, write_json
from .ligaments import TRANSITION_STRAIN, slack_length_from_reference_strain
from .osim_writer import write_knee_osim

ATLAS_PATH = Path(__file__).parent / "data" / "ligament_atlas.yaml"
DENSITY_KG_M3 = 1100.0
UHMWPE = {"elastic_modulus": 46.3e6, "poissons_ratio": 0.46}   # Smith et al. 2016 / DM.osim
#: tibial bundles kept when the anterior cruciate is absent (TKR, cruciate retaining or not)
ACL_BUNDLES = ("ACLam", "ACLpl")
PLATEAU_DEPTH_M = 0.015
SNAP_MAX_M = 0.015

DEFAULTS = {
    "density_kg_m3": DENSITY_KG_M3,
    "mass_kg": {},                       # body -> mass override (kg), inertia scaled
    "insert_faces_max_tilt_deg": 50.0,
    "insert_thickness_m": None,          # None: measured from the insert
    "patellar_contact": True,
    "patellar_button_thickness_m": 0.005,
    "keep_acl": None,                    # None: keep only without implant
    "wrap_strands": True,                # wrap strands that cut through a bone over a fitted cylinder
    "wrap_radius_m": 0.008,              # radius of those cylinders
    "wrap_clearance_m": 0.0005,          # their surface above the highest bone point under the strand
    "muscles": ["vasmed", "vaslat", "vasint", "recfem", "semimem", "semiten", "bflh", "bfsh",
                "gasmed", "gaslat"],
    # knee flexion (deg) at which each muscle's fibres are at optimal length (the others: the CT pose)
    "muscle_optimal_flexion_deg": {"vasmed": 45.0, "vaslat": 45.0, "vasint": 45.0, "recfem": 45.0},
}

MESHES = ("femur", "tibia", "patella", "fibula", "femoral_component", "tibial_insert", "tibial_tray")


# ------------------------------------------------------------------------------------------------
# small helpers
# ------------------------------------------------------------------------------------------------

def _inv(T):
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _apply(T, p):
    p = np.asarray(p, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def _unit(v):
    return v / np.linalg.norm(v)


def _ml_extent(points, axis):
    s = points @ axis
    return float(s.max() - s.min())


def _top_region(mesh: trimesh.Trimesh, up: np.ndarray, depth: float):
    h = mesh.vertices @ up
    return mesh.vertices[h >= h.max() - depth]


def _plateau_centre(mesh: trimesh.Trimesh, up: np.ndarray, depth: float = PLATEAU_DEPTH_M):
    fc = mesh.triangles_center
    h = fc @ up
    sel = (h >= (mesh.vertices @ up).max() - depth) & (mesh.face_normals @ up > np.cos(np.radians(35)))
    a = mesh.area_faces[sel]
    return (a[:, None] * fc[sel]).sum(0) / a.sum()


# ------------------------------------------------------------------------------------------------
# the atlas
# ------------------------------------------------------------------------------------------------

def derive_atlas_from_jam(osim_path, bundles=("MCLs", "MCLd", "LCL", "PCLal", "PCLpm", "ACLam", "ACLpl",
                                              "PT", "mPFL", "lPFL")) -> dict:
    """Ligament atlas from an OpenSim-JAM knee (lenhart2015.osim): every strand's attachments in
    landmark-normalised coordinates, and each bundle's total stiffness and mean reference strain.

    Frames of the source knee at its default pose: femoral = the ``knee_r`` parent frame (origin the
    knee centre, Z the flexion axis); tibial = the ``knee_r`` child frame moved to the plateau
    centre (area centroid of the upward-facing tibial bone within 15 mm of its top); patellar = the
    femoral axes at the patella bone's centroid. Normalising lengths: femoral and patellar sites
    by the epicondylar width, taken as the ML distance between the mean femoral attachments of the
    superficial MCL and the LCL (which LaPrade et al. 2007 place within ~5 mm of the epicondyles);
    tibial sites by the plateau width (ML extent of the tibial bone within 15 mm of its top).
    Reference strain of a strand = its length at the default pose / slack length - 1.
    """
    from ..ms.kinematics import body_transforms
    from ..ms.osim import parse_osim
    from ..ms.paths import PathSet
    from .ligaments import bundle_name

    osim_path = Path(osim_path)
    m = parse_osim(osim_path, skip_unsupported=True)
    q = np.array([[m.coordinates[c].default_value for c in m.coordinate_names]])
    poses = {b: T[0] for b, T in body_transforms(m, q).items()}
    knee = m.joints["knee_r"]
    F = poses[knee.parent_body] @ knee.parent_offset
    Tt = poses[knee.child_body] @ knee.child_offset
    geo = osim_path.parent / "geometry"
    tibia_mesh = trimesh.load(geo / "lenhart2015-R-tibia-bone.stl")
    tibia_mesh.apply_transform(poses[knee.child_body])
    patella_mesh = trimesh.load(geo / "lenhart2015-R-patella-bone.stl")
    patella_mesh.apply_transform(poses[m.joints["pf_r"].child_body])
    up = Tt[:3, 1]
    Tt = Tt.copy()
    Tt[:3, 3] = _plateau_centre(tibia_mesh, up)
    plateau_w = _ml_extent(_top_region(tibia_mesh, up, PLATEAU_DEPTH_M), Tt[:3, 2])
    P = F.copy()
    P[:3, 3] = patella_mesh.center_mass
    names = [n for n in m.ligaments if bundle_name(n) in bundles]
    lengths = PathSet(m, [m.ligaments[n].path for n in names], names).lengths(q)[0]

    def world(point):
        local = point.frame_in_body[:3, :3] @ point.location + point.frame_in_body[:3, 3]
        return _apply(poses[point.body], local)

    def femoral_z(bundle):
        pts = [world(m.ligaments[n].path.points[0]) for n in names if bundle_name(n) == bundle]
        return float(np.mean([_apply(_inv(F), p)[2] for p in pts]))

    epi_w = femoral_z("LCL") - femoral_z("MCLs")
    frames = {"femur": (F, epi_w), "tibia": (Tt, plateau_w), "patella": (P, epi_w)}

    def site(point):
        body = point.body
        kind = "femur" if body.startswith("femur") else "tibia" if body.startswith("tibia") else "patella"
        T, w = frames[kind]
        return kind, [round(float(v), 5) for v in _apply(_inv(T), world(point)) / w]

    out_bundles = {}
    strands = []
    for i, n in enumerate(names):
        lig = m.ligaments[n]
        b = bundle_name(n)
        ob, o = site(lig.path.points[0])
        ib, ins = site(lig.path.points[-1])
        e_ref = float(lengths[i] / lig.slack_length - 1.0)
        entry = out_bundles.setdefault(b, {"stiffness_n": 0.0, "strains": []})
        entry["stiffness_n"] += float(lig.linear_stiffness)
        entry["strains"].append(e_ref)
        strands.append({"name": n, "bundle": b, "origin": [ob, *o], "insertion": [ib, *ins]})
    for b, e in out_bundles.items():
        e["reference_strain"] = round(float(np.mean(e.pop("strains"))), 4)
        e["stiffness_n"] = round(e["stiffness_n"], 1)
    return {"source_widths_m": {"epicondylar": round(epi_w, 5), "plateau": round(plateau_w, 5)},
            "bundles": out_bundles, "strands": strands}


def load_atlas(path=None) -> dict:
    path = Path(path) if path else ATLAS_PATH
    if not path.is_file():
        raise InputError(path, "ligament atlas", "an existing YAML atlas file", "no such file")
    with open(path) as handle:
        atlas = yaml.safe_load(handle)
    for key in ("bundles", "strands"):
        if key not in atlas:
            raise InputError(path, key, "the atlas sections 'bundles' and 'strands'", "missing")
    return atlas


def read_ligament_table(path) -> list[dict]:
    """Strands from a CSV table: ``name, bundle, origin_body, origin_x, origin_y, origin_z,
    insertion_body, insertion_x, insertion_y, insertion_z, stiffness_n, reference_strain`` with
    coordinates in the world (CT) frame of the meshes, metres; bodies femur, tibia or patella."""
    path = Path(path)
    need = ["name", "bundle", "origin_body", "origin_x", "origin_y", "origin_z", "insertion_body",
            "insertion_x", "insertion_y", "insertion_z", "stiffness_n", "reference_strain"]
    if not path.is_file():
        raise InputError(path, "ligament table", "an existing CSV file", "no such file")
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows or any(c not in rows[0] for c in need):
        raise InputError(path, "ligament table columns", ", ".join(need),
                         ", ".join(rows[0]) if rows else "no rows")
    out = []
    for k, r in enumerate(rows):
        try:
            o = np.array([float(r[f"origin_{a}"]) for a in "xyz"])
            i = np.array([float(r[f"insertion_{a}"]) for a in "xyz"])
            entry = {"name": r["name"], "bundle": r["bundle"], "origin_body": r["origin_body"], "origin": o,
                     "insertion_body": r["insertion_body"], "insertion": i,
                     "stiffness_n": float(r["stiffness_n"]), "reference_strain": float(r["reference_strain"])}
        except ValueError as exc:
            raise InputError(path, f"ligament table row {k + 2}", "numbers in the coordinate, stiffness and "
                             "strain columns", str(exc)) from None
        for key in ("origin_body", "insertion_body"):
            if entry[key] not in ("femur", "tibia", "patella"):
                raise InputError(path, f"ligament table row {k + 2} {key}", "femur, tibia or patella", entry[key])
        out.append(entry)
    return out


# ------------------------------------------------------------------------------------------------
# inputs
# ------------------------------------------------------------------------------------------------

def _read_landmarks(path) -> dict:
    import json
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "landmarks", "the segmentation stage's landmarks.json", "no such file")
    with open(path) as handle:
        data = json.load(handle)
    if not data.get("computed", False):
        raise InputError(path, "computed", "landmarks computed by the segmentation stage",
                         data.get("reason", "not computed"))
    out = {}
    try:
        out["femur_frame"] = np.asarray(data["femur_frame"]["matrix"], dtype=float)
        out["tibia_frame"] = np.asarray(data["tibia_frame"]["matrix"], dtype=float)
        out["medial_epicondyle"] = np.asarray(data["medial_epicondyle_m"]["point"], dtype=float)
        out["lateral_epicondyle"] = np.asarray(data["lateral_epicondyle_m"]["point"], dtype=float)
        out["side"] = data.get("side", "right")
    except (KeyError, TypeError) as exc:
        raise InputError(path, f"landmark {exc}", "femur_frame, tibia_frame, medial_epicondyle_m and "
                         "lateral_epicondyle_m as written by the segmentation stage", "missing") from None
    for key in ("femur_frame", "tibia_frame"):
        R = out[key][:3, :3]
        if out[key].shape != (4, 4) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise InputError(path, key, "a 4x4 rigid frame (orthonormal, right-handed)", "another matrix")
    return out


def _load_inputs(meshes_dir: Path, implant: bool) -> dict:
    meshes = {}
    required = ["femur", "tibia", "patella"] + (["femoral_component", "tibial_insert"] if implant else [])
    for name in MESHES:
        path = meshes_dir / f"{name}.stl"
        if not path.is_file():
            if name in required:
                what = "the placed femoral component" if name == "femoral_component" else f"the {name} mesh"
                raise InputError(path, name, f"{what} from the segmentation stage (meshes/{name}.stl)",
                                 "no such file")
            continue
        meshes[name] = load_mesh(path, units="m", field=name)
    if not implant:
        raise InputError(meshes_dir, "cartilage", "articular cartilage meshes for a knee without implant "
                         "(the segmentation stage does not segment cartilage)", "none")
    report = {}
    for name in ("tibia", "patella", "femur"):
        mesh = meshes[name]
        if mesh.is_watertight:
            continue
        try:
            meshes[name], report[name] = repair_closed_mesh(mesh, meshes_dir / f"{name}.stl", field=name)
        except InputError:
            if name == "femur":   # fixed body: its mass is not used, the mesh only for display/snapping
                report[name] = {"watertight": False, "note": "not repaired; femur mass not used"}
                continue
            raise InputError(meshes_dir / f"{name}.stl", name, "a closed (watertight) bone surface for the "
                             "mass and inertia of the body", "an open mesh that could not be repaired") from None
    return {"meshes": meshes, "repairs": report}


def _mass_properties(mesh: trimesh.Trimesh, body_T: np.ndarray, density: float, mass=None):
    local = mesh.copy()
    local.apply_transform(_inv(body_T))
    if float(local.volume) < 0:
        local.invert()
    local.density = density
    props = local.mass_properties
    m, com, inertia = float(props["mass"]), np.asarray(props["center_mass"]), np.asarray(props["inertia"])
    if mass is not None:
        inertia = inertia * float(mass) / m
        m = float(mass)
    return m, com, inertia


# ------------------------------------------------------------------------------------------------
# the assembly
# ------------------------------------------------------------------------------------------------

def assemble_knee(meshes_dir, landmarks_json, out_osim, ligaments=None, side: str = "right",
                  implant: bool = True, settings: dict | None = None) -> Path:
    """Write the knee ``.osim`` (and ``geometry/`` next to it) from segmented meshes and landmarks.

    ``ligaments``: None (the packaged atlas), a YAML atlas path, or a CSV table (see
    :func:`read_ligament_table`). Returns the path of the ``.osim``. The assembly summary (what
    was built, measured widths, strands, warnings) is in ``assemble_knee.last_summary``.
    """
    t0 = time.perf_counter()
    cfg = dict(DEFAULTS)
    cfg.update(settings or {})
    unknown = sorted(set(settings or {}) - set(DEFAULTS))
    if unknown:
        raise InputError(None, f"assemble settings {', '.join(unknown)}", f"only {', '.join(DEFAULTS)}")
    if side not in ("right", "r"):
        raise InputError(None, "side", "'right' (left knees are not supported by the assembly yet)", repr(side))
    s = "r"
    meshes_dir, out_osim = Path(meshes_dir), Path(out_osim)
    lm = _read_landmarks(landmarks_json)
    if lm["side"] != "right":
        raise InputError(landmarks_json, "side", "landmarks of a right knee", lm["side"])
    loaded = _load_inputs(meshes_dir, implant)
    meshes, warnings = loaded["meshes"], []
    F, T = lm["femur_frame"], lm["tibia_frame"]
    P = F.copy()
    P[:3, 3] = meshes["patella"].center_mass
    frames = {"femur": F, "tibia": T, "patella": P}
    bodies = {"femur": f"femur_{s}", "tibia": f"tibia_{s}", "patella": f"patella_{s}"}
    rel_tib, rel_pat = _inv(F) @ T, _inv(F) @ P

    # --- geometry in body frames
    geo_dir = out_osim.parent / "geometry"
    geo_dir.mkdir(parents=True, exist_ok=True)
    owner = {"femur": "femur", "femoral_component": "femur", "tibia": "tibia", "fibula": "tibia",
             "tibial_insert": "tibia", "tibial_tray": "tibia", "patella": "patella"}
    body_meshes = {b: [] for b in frames}
    local = {}
    for name, mesh in meshes.items():
        b = owner[name]
        m = mesh.copy()
        m.apply_transform(_inv(frames[b]))
        local[name] = m
        save_mesh(m, geo_dir / f"{name}.stl")
        body_meshes[b].append(f"{name}.stl")

    # --- contact: insert articular surface vs femoral component
    contact_meshes, contact_forces = [], []
    insert = local["tibial_insert"]
    up = np.array([0.0, 1.0, 0.0])
    h = insert.vertices @ up
    articular = (insert.face_normals @ up > np.cos(np.radians(cfg["insert_faces_max_tilt_deg"]))) \
        & (insert.triangles_center @ up > h.min() + 0.25 * (h.max() - h.min()))
    if articular.sum() < 50:
        raise InputError(meshes_dir / "tibial_insert.stl", "tibial_insert", "an insert with an upward-facing "
                         "articular surface", f"{int(articular.sum())} upward faces")
    cast = insert.submesh([np.flatnonzero(articular)], append=True)
    thickness = cfg["insert_thickness_m"]
    if thickness is None:
        thickness = float(np.clip(np.median(cast.triangles_center @ up - h.min()), 0.004, 0.02))
    save_mesh(cast, geo_dir / "tibial_insert_contact.stl")
    contact_meshes += [
        {"name": "tibia_implant", "body": bodies["tibia"], "mesh_file": "tibial_insert_contact.stl",
         "thickness": thickness, **UHMWPE},
        {"name": "femur_implant", "body": bodies["femur"], "mesh_file": "femoral_component.stl",
         "thickness": thickness, **UHMWPE}]
    contact_forces.append({"name": "knee_contact", "casting": "tibia_implant", "target": "femur_implant"})
    fc_query = SurfaceQuery(meshes["femoral_component"])
    pf_info = None
    if cfg["patellar_contact"]:
        pf_info = _virtual_button(local["patella"], rel_pat, local["femoral_component"], SurfaceQuery(
            local["femoral_component"]))
        if pf_info is None:
            warnings.append("patellofemoral contact left out: no patellar surface within 15 mm of the femoral "
                            "component in the CT pose")
        else:
            save_mesh(pf_info.pop("mesh"), geo_dir / "patella_contact.stl")
            contact_meshes.append({"name": "patella_implant", "body": bodies["patella"],
                                   "mesh_file": "patella_contact.stl",
                                   "thickness": float(cfg["patellar_button_thickness_m"]), **UHMWPE})
            contact_forces.append({"name": "pf_contact", "casting": "patella_implant", "target": "femur_implant"})
    del fc_query

    # --- ligaments
    keep_acl = (not implant) if cfg["keep_acl"] is None else bool(cfg["keep_acl"])
    bone_query = {b: SurfaceQuery(meshes[b]) for b in frames}
    if "fibula" in meshes:     # the LCL inserts on the fibular head (a part of the tibia body here)
        bone_query["tibia"] = SurfaceQuery(trimesh.util.concatenate([meshes["tibia"], meshes["fibula"]]))
    widths = {"epicondylar": float(abs((lm["lateral_epicondyle"] - lm["medial_epicondyle"]) @ F[:3, 2])),
              "plateau": _ml_extent(_top_region(meshes["tibia"], T[:3, 1], PLATEAU_DEPTH_M), T[:3, 2])}
    strands, source = _strands(ligaments, frames, widths, keep_acl)
    lig_spec, snapped = [], []
    for st in strands:
        pts = []
        for key in ("origin", "insertion"):
            b = st[f"{key}_body"]
            p = np.asarray(st[key], dtype=float)
            closest, _, dist = bone_query[b].closest(p[None])
            if dist[0] <= SNAP_MAX_M:
                p = closest[0]
            else:
                warnings.append(f"{st['name']} {key} {dist[0] * 1e3:.1f} mm from the {b}: not moved to the bone")
            snapped.append(float(dist[0]))
            pts.append((b, p))
        l_ref = float(np.linalg.norm(pts[0][1] - pts[1][1]))
        if l_ref < 1e-3:
            raise InputError(source, f"ligament {st['name']}", "distinct origin and insertion", f"{l_ref:.2g} m apart")
        lig_spec.append({"name": st["name"], "stiffness": st["stiffness_n"],
                         "slack_length": float(slack_length_from_reference_strain(l_ref, st["reference_strain"])),
                         "transition_strain": TRANSITION_STRAIN, "damping": 0.003,
                         "reference_strain": st["reference_strain"], "reference_length": l_ref,
                         "points": [(bodies[b], _apply(_inv(frames[b]), p)) for b, p in pts]})

    # --- wrap surfaces for strands that cut through a bone
    wrap_objects = {b: [] for b in frames}
    wrapped = {}
    if cfg["wrap_strands"]:
        wrap_objects, wrapped = _wrap_cylinders(lig_spec, strands, frames, bodies, meshes,
                                                cfg["wrap_radius_m"], cfg["wrap_clearance_m"])
        warnings.extend(_wrap_cylinders.skipped)
        for lig in lig_spec:
            if lig["name"] in wrapped:
                lig["wraps"] = [wrapped[lig["name"]]["wrap"]]
                lig["reference_length"] = wrapped[lig["name"]]["length_m"]
                lig["slack_length"] = float(slack_length_from_reference_strain(lig["reference_length"],
                                                                               lig["reference_strain"]))

    # --- muscles
    muscle_spec = _muscles(cfg["muscles"], meshes, frames, bodies, rel_tib, bone_query,
                           cfg["muscle_optimal_flexion_deg"])

    # --- bodies and joints
    body_spec = []
    for key in ("femur", "tibia", "patella"):
        mass_override = cfg["mass_kg"].get(bodies[key])
        if key == "femur" and not meshes["femur"].is_watertight:
            mass, com, inertia = 1.0, np.zeros(3), np.eye(3) * 1e-3
            warnings.append("femur mesh not watertight: nominal femur mass (fixed body, not used)")
        else:
            mass, com, inertia = _mass_properties(meshes[key], frames[key], cfg["density_kg_m3"], mass_override)
        body_spec.append({"name": bodies[key], "mass": mass, "mass_center": com, "inertia": inertia,
                          "meshes": body_meshes[key], "wrap_objects": wrap_objects.get(key, [])})
    from .kinematics import grood_suntay_coordinates
    gs = grood_suntay_coordinates(np.eye(4), rel_tib).as_array()
    gs_p = grood_suntay_coordinates(np.eye(4), rel_pat).as_array()
    rot_range = np.deg2rad([-50.0, 50.0])
    tf_coords = [
        {"name": f"knee_flex_{s}", "default": gs[0], "range": np.deg2rad([-20.0, 160.0])},
        {"name": f"knee_add_{s}", "default": gs[1], "range": rot_range},
        {"name": f"knee_rot_{s}", "default": gs[2], "range": rot_range}] + [
        {"name": f"knee_t{a}_{s}", "default": rel_tib[k, 3], "range": [-0.2, 0.2]} for k, a in enumerate("xyz")]
    pf_coords = [
        {"name": f"pf_flex_{s}", "default": gs_p[0], "range": np.deg2rad([-90.0, 90.0])},
        {"name": f"pf_rot_{s}", "default": gs_p[1], "range": rot_range},
        {"name": f"pf_tilt_{s}", "default": gs_p[2], "range": rot_range}] + [
        {"name": f"pf_t{a}_{s}", "default": rel_pat[k, 3], "range": [-0.2, 0.2]} for k, a in enumerate("xyz")]
    axes = [[0, 0, 1], [1, 0, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    slopes = [-1, 1, 1, 1, 1, 1]
    joints = [
        {"name": f"ground_femur_{s}", "type": "WeldJoint", "parent": "ground", "child": bodies["femur"]},
        {"name": f"knee_{s}", "type": "CustomJoint", "parent": bodies["femur"], "child": bodies["tibia"],
         "coordinates": tf_coords, "axes": axes, "slopes": slopes},
        {"name": f"pf_{s}", "type": "CustomJoint", "parent": bodies["femur"], "child": bodies["patella"],
         "coordinates": pf_coords, "axes": axes, "slopes": slopes}]
    atlas_refs = _atlas_references(ligaments)
    spec = {"name": "kneeflow_assembled_knee",
            "credits": "kneeflow knee assembly (kneeflow.knee.assemble) from segmented meshes and landmarks",
            "publications": "; ".join(atlas_refs),
            "bodies": body_spec, "joints": joints, "ligaments": lig_spec, "muscles": muscle_spec,
            "contact_meshes": contact_meshes, "contact_forces": contact_forces}
    write_knee_osim(spec, out_osim)
    bundles = {}
    for lig in lig_spec:
        from .ligaments import bundle_name
        b = bundles.setdefault(bundle_name(lig["name"]), {"strands": 0, "stiffness_n": 0.0,
                                                          "reference_strain": lig["reference_strain"]})
        b["strands"] += 1
        b["stiffness_n"] += lig["stiffness"]
    assemble_knee.last_summary = {
        "osim": str(out_osim), "ligament_source": str(source), "bundles": bundles,
        "acl_kept": keep_acl, "widths_m": widths, "insert_thickness_m": thickness,
        "patellofemoral_contact": pf_info, "contact_forces": [c["name"] for c in contact_forces],
        "muscles": [m["name"] for m in muscle_spec],
        "masses_kg": {b["name"]: b["mass"] for b in body_spec},
        "default_coordinates": {c["name"]: float(c["default"]) for c in tf_coords + pf_coords},
        "max_attachment_move_m": float(max(snapped)) if snapped else 0.0,
        "mesh_repairs": loaded["repairs"], "warnings": warnings, "seconds": time.perf_counter() - t0,
        "wrapped_strands": {n: {"bone": w["bone"], "wrap": w["wrap"], "straight_length_m": w["straight_m"],
                                "wrapped_length_m": w["length_m"], "bone_above_line_m": w["bone_above_line_m"]}
                            for n, w in wrapped.items()},
        "limitations": [("strands crossing a bone wrap over fitted cylinders (see wrapped_strands)"
                         if cfg["wrap_strands"] else "straight ligament paths (the superficial MCL may cross "
                         "the tibia)"),
                        "muscle origins proximal to the CT field are generic-model points relative to the knee centre",
                        "virtual patellar button (radiolucent button not segmented)" if pf_info else
                        "no patellofemoral contact"],
    }
    return out_osim


assemble_knee.last_summary = {}


def _atlas_references(ligaments) -> list[str]:
    if ligaments is not None and Path(ligaments).suffix.lower() == ".csv":
        return [f"ligament table {ligaments}"]
    return list(load_atlas(ligaments).get("references", {}).values())


def _strands(ligaments, frames, widths, keep_acl):
    """Strands in world coordinates: from the atlas (mapped by landmark frames and widths) or a table."""
    if ligaments is not None and Path(ligaments).suffix.lower() == ".csv":
        rows = read_ligament_table(ligaments)
        if not keep_acl:
            rows = [r for r in rows if r["bundle"] not in ACL_BUNDLES]
        return rows, Path(ligaments)
    path = Path(ligaments) if ligaments is not None else ATLAS_PATH
    atlas = load_atlas(path)
    scale = {"femur": widths["epicondylar"], "patella": widths["epicondylar"], "tibia": widths["plateau"]}
    out = []
    for st in atlas["strands"]:
        b = st["bundle"]
        if b not in atlas["bundles"] or (b in ACL_BUNDLES and not keep_acl):
            continue
        bundle = atlas["bundles"][b]
        n = sum(1 for x in atlas["strands"] if x["bundle"] == b)
        entry = {"name": st["name"], "bundle": b, "stiffness_n": float(bundle["stiffness_n"]) / n,
                 "reference_strain": float(bundle["reference_strain"])}
        for key in ("origin", "insertion"):
            body, *xyz = st[key]
            entry[f"{key}_body"] = body
            entry[key] = _apply(frames[body], np.asarray(xyz, dtype=float) * scale[body])
        out.append(entry)
    return out, path


def _crossings(mesh: trimesh.Trimesh, a: np.ndarray, b: np.ndarray, end_margin_m: float = 0.002) -> np.ndarray:
    """Distances from a along a->b at which the segment crosses ``mesh`` (world), away from the
    ends by ``end_margin_m`` (an attachment lies on the surface)."""
    u = b - a
    length = float(np.linalg.norm(u))
    u = u / length
    locations, _, _ = mesh.ray.intersects_location(a[None], u[None], multiple_hits=True)
    t = (locations - a) @ u if len(locations) else np.zeros(0)
    return np.sort(t[(t > end_margin_m) & (t < length - end_margin_m)])


def _wrap_cylinders(lig_spec, strands, frames, bodies, meshes, radius_m, clearance_m):
    """Per bundle and bone: a ``WrapCylinder`` for the strands whose straight path crosses that
    bone (see the module docstring). Returns ({body key: [wrap object spec]}, {strand: info})."""
    from ..ms.wrapping import MANDATORY_WRAP, WRAPPED, wrap_cylinder
    from .ligaments import bundle_name
    crossing = {}                                    # (bundle, bone) -> [(strand index, a, b, t_in, t_out)]
    for i, lig in enumerate(lig_spec):
        a = _apply(frames[strands[i]["origin_body"]], lig["points"][0][1])
        b = _apply(frames[strands[i]["insertion_body"]], lig["points"][1][1])
        for bone in ("femur", "tibia"):
            t = _crossings(meshes[bone], a, b)
            if len(t):
                t_out = t[-1] if len(t) >= 2 else float(np.linalg.norm(b - a))
                crossing.setdefault((bundle_name(lig["name"]), bone), []).append((i, a, b, float(t[0]), float(t_out)))
    objects = {k: [] for k in frames}
    info = {}
    skipped = []
    for (bundle, bone), members in sorted(crossing.items()):
        mesh = meshes[bone]
        u = _unit(np.mean([_unit(b - a) for _, a, b, _, _ in members], axis=0))
        # the bone the bundle passes through: vertices over the inside parts of its strands
        near = np.zeros(len(mesh.vertices), dtype=bool)
        for _, a, b, t_in, t_out in members:
            rel = mesh.vertices - a
            along = rel @ _unit(b - a)
            perp = rel - np.outer(along, _unit(b - a))
            near |= (along > t_in - 0.002) & (along < t_out + 0.002) & (np.linalg.norm(perp, axis=1) < 0.01)
        if not near.any():
            continue
        mid = np.mean([a + 0.5 * (t_in + t_out) * _unit(b - a) for _, a, b, t_in, t_out in members], axis=0)
        normal = mesh.vertex_normals[near].mean(axis=0)             # outward normal there
        normal = _unit(normal - (normal @ u) * u)
        rel = mesh.vertices[near] - mid
        axis = _unit(np.cross(u, normal))
        heights = np.where(np.abs(rel @ axis) < 0.002, rel @ normal, -np.inf)  # in the bending plane
        height = float(heights.max())                                # bone above the bundle's line
        if height < 0.001:
            continue                                                 # grazing: less than 1 mm
        peak = mesh.vertices[near][int(np.argmax(heights))]
        centre = mid + ((peak - mid) @ u) * u + (height + clearance_m - radius_m) * normal
        R_world = np.column_stack([normal, np.cross(axis, normal), axis])   # local x outward, z axis
        T_world = np.eye(4)
        T_world[:3, :3], T_world[:3, 3] = R_world, centre
        span = max(float(np.linalg.norm(b - a)) for _, a, b, _, _ in members)
        name = f"{bundle}_over_{bone}"
        lengths = {}
        for i, a, b, _, _ in members:
            la = (a - centre) @ R_world
            lb = (b - centre) @ R_world
            sol = wrap_cylinder(la[None], lb[None], radius_m, span, (np.array([0]), np.array([1])))
            straight = float(np.linalg.norm(b - a))
            length = straight
            if sol.code[0] in (WRAPPED, MANDATORY_WRAP):
                length = float(np.linalg.norm(la - sol.r1[0]) + sol.length[0] + np.linalg.norm(sol.r2[0] - lb))
            lengths[i] = (straight, length)
        if max(w / s for s, w in lengths.values()) > 1.15:
            # a detour of more than 15 %: the crossing is at an attachment, not over the bone's
            # flank (a cylinder would misplace the strand); left straight, reported
            skipped.append(f"{bundle} crosses the {bone} near an attachment ({height * 1e3:.1f} mm): left straight")
            continue
        objects[bone].append({"name": name, "type": "WrapCylinder", "transform": _inv(frames[bone]) @ T_world,
                              "radius": radius_m, "length": span, "quadrant": "+x"})
        for i, (straight, length) in lengths.items():
            info[lig_spec[i]["name"]] = {"bone": bone, "wrap": name, "straight_m": straight, "length_m": length,
                                         "bone_above_line_m": height}
    _wrap_cylinders.skipped = skipped
    return objects, info


def _virtual_button(patella_local, rel_pat, fc_local, fc_query, reach_m=0.015):
    """Posterior patellar surface (patella frame) translated posteriorly (femoral -X) until it touches
    the femoral component in the CT pose. None when no patellar surface faces the component."""
    in_femur = patella_local.copy()
    in_femur.apply_transform(rel_pat)
    posterior = np.array([-1.0, 0.0, 0.0])
    d = fc_query.distance(in_femur.triangles_center)
    faces = np.flatnonzero((in_femur.face_normals @ posterior > 0.5) & (d < reach_m))
    if faces.size < 20:
        return None
    surf = in_femur.submesh([faces], append=True)
    lo, hi = 0.0, reach_m
    for _ in range(30):          # smallest shift whose surface reaches the component (signed distance <= 0)
        mid = 0.5 * (lo + hi)
        if fc_query.signed_distance(surf.vertices + mid * posterior).min() <= 0.0:
            hi = mid
        else:
            lo = mid
    surf.apply_translation(hi * posterior)
    surf.apply_transform(_inv(rel_pat))
    return {"mesh": surf, "shift_m": float(hi), "faces": int(faces.size)}


def _flexed_length(points, F, flexion_rad):
    """Length of a straight femur -> distal path with the distal point turned by ``flexion_rad``
    about the femoral flexion axis (Z of the femoral frame F through its origin): the knee's
    flexion taken as a rotation about the condyle axis, the patella riding on it with the tibia."""
    axis, centre = F[:3, 2], F[:3, 3]
    c, s_ = np.cos(-flexion_rad), np.sin(-flexion_rad)           # R = Rz(-flexion), as knee_r
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + s_ * K + (1 - c) * K @ K
    distal = centre + R @ (points[1][1] - centre)
    return float(np.linalg.norm(distal - points[0][1]))


def _muscles(names, meshes, frames, bodies, rel_tib, bone_query, optimal_flexion_deg=None):
    """Straight Millard muscles with generic-model parameters (see the module docstring); the
    tendon slack length puts the fibres at optimal length in the CT pose, or at the knee flexion
    of ``optimal_flexion_deg[muscle]`` (the quadriceps: their fibres are shorter than optimal in
    extension, Rajagopal et al. 2016, so an extended CT pose would stretch them far beyond
    optimal, with large passive forces, in flexion)."""
    from .kinematics import grood_suntay_coordinates
    optimal_flexion_deg = optimal_flexion_deg or {}
    ct_flexion = float(grood_suntay_coordinates(np.eye(4), rel_tib).as_array()[0])
    from ..ms.generic_model import load_generic_spec
    spec = load_generic_spec()
    knee_src = np.asarray(spec["joints"]["knee_r"]["parent_frame"]["location"], dtype=float)
    F, T = frames["femur"], frames["tibia"]
    patella = meshes["patella"]
    y = F[:3, 1]
    pole = patella.vertices[np.argmax(patella.vertices @ y)]
    # knee centre above the plateau centre, tibial frame
    knee_in_tibia = _apply(_inv(T), F[:3, 3])
    out = []
    quad_ml = {"vasmed": -0.008, "vaslat": 0.008, "vasint": 0.0, "recfem": 0.0}
    for short in names:
        key = f"{short}_r"
        if key not in spec["muscles"]:
            raise InputError(None, f"assemble muscles: {short}", "muscles of the generic model",
                             ", ".join(sorted(m[:-2] for m in spec["muscles"])))
        mu = spec["muscles"][key]
        path = mu["path"]
        femur_pts = [np.asarray(p[1:], float) - knee_src for p in path if p[0] == "femur_r"]
        if short in quad_ml:
            origin = femur_pts[0] if femur_pts else np.array([0.02, 0.40, 0.0])   # rectus: AIIS direction
            o_world = _apply(F, origin)
            ins = pole + quad_ml[short] * F[:3, 2]
            ins = bone_query["patella"].closest(ins[None])[0][0]
            points = [("femur", o_world), ("patella", ins)]
        else:
            if femur_pts:
                o_world = _apply(F, femur_pts[0])
            else:   # biarticular hamstrings: posterior proximal femur (origin on the pelvis in the generic model)
                o_world = _apply(F, np.array([-0.03, 0.35, 0.0]))
            tib_pts = [np.asarray(p[1:], float) for p in path if p[0] == "tibia_r"]
            if tib_pts:
                ins = _apply(T, tib_pts[-1] + np.array([0.0, knee_in_tibia[1], 0.0]))
                closest, _, dist = bone_query["tibia"].closest(ins[None])
                if dist[0] < SNAP_MAX_M:
                    ins = closest[0]
            else:   # gastrocnemii insert on the calcaneus: a posterior point of the tibial shaft instead
                ins = _apply(T, np.array([-0.03, -0.12, 0.0]))
            points = [("femur", o_world), ("tibia", ins)]
        local_pts = [(bodies[b], _apply(_inv(frames[b]), p)) for b, p in points]
        length = float(np.linalg.norm(points[0][1] - points[1][1]))
        if short in optimal_flexion_deg:
            length = _flexed_length(points, F, np.deg2rad(float(optimal_flexion_deg[short])) - ct_flexion)
        alpha = np.deg2rad(float(mu["pennation_angle"]))
        lopt = float(mu["optimal_fiber_length"])
        tsl = max(length - lopt * np.cos(alpha), 0.2 * length)
        out.append({"name": key, "max_isometric_force": float(mu["max_isometric_force"]),
                    "optimal_fiber_length": lopt, "tendon_slack_length": tsl, "pennation_angle": alpha,
                    "points": local_pts})
    return out


# ------------------------------------------------------------------------------------------------
# the stage
# ------------------------------------------------------------------------------------------------

def run_assemble(meshes_dir, landmarks_json, out_dir, ligaments=None, side: str = "right", implant: bool = True,
                 config_section: dict | None = None) -> dict:
    """Stage: write ``<out_dir>/knee.osim``, ``<out_dir>/geometry/`` and ``<out_dir>/assembly.json``
    (summary with provenance). Everything is built in a temporary sibling folder and moved into
    place only when complete."""
    out_dir = Path(out_dir)
    meshes_dir = Path(meshes_dir)
    if not meshes_dir.is_dir():
        raise InputError(meshes_dir, "meshes", "the segmentation stage's meshes folder", "no such folder")
    tmp = out_dir.with_name(f".{out_dir.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        osim = assemble_knee(meshes_dir, landmarks_json, tmp / "knee.osim", ligaments, side, implant, config_section)
        summary = dict(assemble_knee.last_summary)
        summary["osim"] = str(out_dir / osim.name)
        inputs = {"landmarks": landmarks_json, "ligaments": ligaments or ATLAS_PATH}
        inputs.update({f"mesh_{n}": meshes_dir / f"{n}.stl" for n in MESHES if (meshes_dir / f"{n}.stl").is_file()})
        summary["provenance"] = provenance({"side": side, "implant": implant, **(config_section or {})}, inputs)
        write_json(tmp / "assembly.json", summary)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return summary
