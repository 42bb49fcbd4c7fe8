"""A knee model: femur fixed, tibia and patella with six degrees of freedom each, held by ligament
strands, articular contact, muscles, gravity and external loads.

The model is expressed in the coordinates of an OpenSim model (:class:`~kneeflow.ms.osim.OsimModel`,
read by the shared OpenSim reader): a 6-DOF tibiofemoral joint (flexion plus five secondary
coordinates, e.g. ``knee_add_r knee_rot_r knee_tx_r knee_ty_r knee_tz_r`` of ``DM.osim``) and a 6-DOF
patellofemoral joint (``pf_flex_r ... pf_tz_r``), so results carry that model's names and sign
conventions. Ligament and muscle path lengths (wrapping included) come from the OpenSim path
evaluator shared with the musculoskeletal stage (:mod:`kneeflow.ms.paths`, verified against
OpenSim 4.6 to 1e-11 mm); Grood & Suntay coordinates are computed from the tibiofemoral joint's
parent (femur) and child (tibia) frames and the patellofemoral joint's child (patella) frame.

Everything in SI units; frames are OpenSim body frames (X anterior, Y superior, Z right).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from ..errors import InputError
from ..meshio import load_mesh
from ..ms.kinematics import body_transforms, coordinate_values, rigid_inverse
from ..ms.muscle_model import RigidTendonMuscles
from ..ms.osim import OsimModel, parse_osim
from ..ms.paths import PathSet
from .contact import ElasticFoundationContact, Layer
from .kinematics import GS_COLUMNS, grood_suntay_coordinates
from .ligaments import StrandSet, bundle_name

log = logging.getLogger("kneeflow.knee")


@dataclass
class ContactPair:
    """An articular contact between a casting mesh on ``casting_body`` and a target on ``target_body``.

    ``casting_in_body``/``target_in_body``: the meshes' frames in their bodies (4x4).
    ``lateral_axis``: unit vector in the casting frame pointing laterally and ``split_point`` a
    point (casting frame) on the medial-lateral dividing plane; triangles on the lateral side
    make the lateral compartment (None: no split).
    """

    name: str
    casting_body: str
    target_body: str
    casting_in_body: np.ndarray
    target_in_body: np.ndarray
    model: object
    lateral_axis: np.ndarray | None = None
    split_point: np.ndarray | None = None

    @property
    def kind(self) -> str:
        """``"fe"`` (finite elements, :mod:`.contact_fe`: it reports stresses) or ``"ef"``."""
        return "fe" if hasattr(self.model, "von_mises") else "ef"

    def compartments(self) -> dict[str, np.ndarray]:
        """Compartment name -> mask of the casting triangles (``total`` always)."""
        centres = self.model.centres_m if hasattr(self.model, "centres_m") else None
        out = {"total": None}
        if self.lateral_axis is not None and centres is not None:
            side = (centres - self.split_point) @ self.lateral_axis
            out["medial"] = side < 0
            out["lateral"] = side >= 0
        return out


@dataclass
class KneeModel:
    """The knee: an OpenSim model, which of its coordinates are free, its strands, muscles and contacts."""

    osim: OsimModel
    side: str
    flexion: str
    tibiofemoral: list[str]
    patellofemoral: list[str]
    femur: str
    tibia: str
    patella: str
    strands: StrandSet
    ligament_paths: PathSet
    muscles: list[str]
    muscle_paths: PathSet
    muscle_model: RigidTendonMuscles | None
    contacts: list[ContactPair]
    femur_frame: np.ndarray            # GS proximal frame in the femur body (4x4)
    tibia_frame: np.ndarray            # GS distal frame in the tibia body
    patella_frame: np.ndarray          # GS distal frame in the patella body
    posture: dict[str, float] = field(default_factory=dict)   # other coordinates (rad, m)
    gravity_bodies: list[str] = field(default_factory=list)
    source: str = ""
    fast_poses: object = None              # KneePoses (set by finalize)
    fast_ligaments: object = None          # KneePathLengths
    fast_muscles: object = None
    fast_wrapping: object = None           # SingleWrapPaths of both families' single-wrap paths
    validation: dict = field(default_factory=dict)

    def finalize(self) -> "KneeModel":
        """Prepare the batched pose and path evaluators (after changing strands, muscles or posture)."""
        from .fastpaths import KneePathLengths, KneePoses
        posture_q = self.coordinate_matrix(0.0, self.default_secondary()[None])[0]
        tf_joint = self.osim.coordinates[self.flexion].joint
        pf_joint = self.osim.coordinates[self.patellofemoral[0]].joint
        dependents = {c.dependent for c in self.osim.constraints if c.enforced}
        coupled = [c for c in [self.flexion] + self.secondary if c in dependents]
        if coupled:
            raise InputError(self.source, "knee coordinates", "independent knee coordinates (not coupled)",
                             ", ".join(coupled))
        self.fast_poses = KneePoses(self.osim, tf_joint, pf_joint, posture_q, self.gravity_bodies)
        self.fast_ligaments = KneePathLengths(self.osim, [self.osim.ligaments[n].path for n in self.strands.names],
                                              list(self.strands.names))
        self.fast_muscles = KneePathLengths(self.osim, [self.osim.muscles[m].path for m in self.muscles],
                                            list(self.muscles))
        from .fastpaths import SingleWrapPaths
        families = (self.fast_ligaments, self.fast_muscles)
        self.fast_wrapping = SingleWrapPaths(self.osim, [f.paths[i] for f in families for i in f.wrap],
                                             [f.names[i] for f in families for i in f.wrap])
        return self

    @property
    def secondary(self) -> list[str]:
        """The 11 secondary coordinates solved by equilibrium: 5 tibiofemoral, then 6 patellofemoral."""
        return list(self.tibiofemoral) + list(self.patellofemoral)

    def default_secondary(self) -> np.ndarray:
        return np.array([self.osim.coordinates[c].default_value for c in self.secondary])

    def coordinate_matrix(self, flexion_rad, secondary: np.ndarray) -> np.ndarray:
        """Full model coordinates (n, n_coords) for flexion (n,) or scalar and secondary (n, 11)."""
        secondary = np.atleast_2d(np.asarray(secondary, dtype=float))
        n = secondary.shape[0]
        names = self.osim.coordinate_names
        values = {c: np.full(n, self.osim.coordinates[c].default_value) for c in names}
        for c, v in self.posture.items():
            values[c] = np.full(n, float(v))
        values[self.flexion] = np.broadcast_to(np.asarray(flexion_rad, dtype=float), (n,)).copy()
        for j, c in enumerate(self.secondary):
            values[c] = secondary[:, j]
        full, _ = coordinate_values(self.osim, values)
        return np.stack([full[c] for c in names], axis=1)

    def poses(self, Q: np.ndarray) -> dict[str, np.ndarray]:
        """Ground poses (n, 4, 4) of every body at full coordinates ``Q`` (n, n_coords)."""
        return body_transforms(self.osim, Q)

    def grood_suntay(self, poses: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Tibiofemoral and patellofemoral Grood & Suntay coordinates, columns ``tf_<name>``, ``pf_<name>``."""
        femur = poses[self.femur] @ self.femur_frame
        out = {}
        tf = grood_suntay_coordinates(femur, poses[self.tibia] @ self.tibia_frame, side=self.side).as_array()
        pf = grood_suntay_coordinates(femur, poses[self.patella] @ self.patella_frame, side=self.side).as_array()
        for k, c in enumerate(GS_COLUMNS):
            out[f"tf_{c}"] = tf[..., k]
        for k, c in enumerate(GS_COLUMNS):
            out[f"pf_{c}"] = pf[..., k]
        return out


# ------------------------------------------------------------------------------------------------
# building a knee from an .osim file
# ------------------------------------------------------------------------------------------------

def _joint_of(model: OsimModel, coordinate: str):
    joint = model.joints.get(model.coordinates[coordinate].joint)
    if joint is None:
        raise InputError(model.path, f"coordinate {coordinate}", "a coordinate of a joint of the model")
    return joint


def _find_mesh(mesh_file: str, folders: list[Path]) -> Path:
    for folder in folders:
        for candidate in (folder / mesh_file, folder / "geometry" / mesh_file, folder / Path(mesh_file).name):
            if candidate.is_file():
                return candidate
    raise InputError(mesh_file, "contact mesh", f"a mesh file in one of {', '.join(str(f) for f in folders)}",
                     "not found")


def _meshes_outside(geometry_dir, osim: OsimModel, pairs: list[str], folders: list[Path]) -> list[str]:
    """A note (also logged as a warning) for each contact mesh of ``pairs`` that the given
    geometry folder lacks and that was taken from a folder next to the model instead."""
    notes = []
    for name in pairs:
        force = osim.contact_forces[name]
        for mesh_name in (force.casting_mesh, force.target_mesh):
            mesh_file = osim.contact_meshes[mesh_name].mesh_file
            try:
                found = _find_mesh(mesh_file, folders)
            except InputError:
                continue                                  # derived (e.g. an offset cartilage): noted elsewhere
            if Path(os.path.abspath(geometry_dir)) not in Path(os.path.abspath(found)).parents:   # links stay
                notes.append(f"{mesh_file}: not in the geometry folder {geometry_dir}, taken from {found.parent}")
                log.warning("%s", notes[-1])
    return notes


def _load_contact_mesh(mesh_file: str, folders: list[Path], derived_meshes: dict, field: str,
                       assumptions: list[str]) -> trimesh.Trimesh:
    """A contact mesh from the geometry folders, or, when the file is missing and
    ``derived_meshes`` names it, derived as stated there (recorded in ``assumptions``)."""
    try:
        return load_mesh(_find_mesh(mesh_file, folders), units="m", field=field)
    except InputError:
        spec = derived_meshes.get(mesh_file) or derived_meshes.get(Path(mesh_file).name)
        if spec is None:
            raise
    offset = float(spec["offset_m"])
    if not (0 < offset < 0.02):
        raise InputError(None, f"derived mesh {mesh_file}: offset_m", "a thickness in metres, 0 < t < 0.02", offset)
    source = load_mesh(_find_mesh(spec["offset_of"], folders), units="m", field=f"{field} (source surface)")
    mesh = offset_surface(source, offset)
    assumptions.append(f"{mesh_file} not found: derived by offsetting {spec['offset_of']} by {offset * 1e3:.2f} mm "
                       "along its outward vertex normals (a uniform cartilage layer of that thickness)")
    return mesh


def offset_surface(surface: trimesh.Trimesh, offset_m: float) -> trimesh.Trimesh:
    """``surface`` moved by ``offset_m`` along its vertex normals (outward: the side its face
    normals point to), e.g. an articular cartilage surface from a subchondral bone surface."""
    return trimesh.Trimesh(surface.vertices + offset_m * surface.vertex_normals, surface.faces, process=False)


def layer_thickness(meta, mesh: trimesh.Trimesh, folders: list[Path], assumptions: list[str],
                    default_m: float | None = None):
    """Thickness (m) of a contact mesh's layer: per triangle for ``use_variable_thickness`` with
    its back (bone) mesh (the distance from each triangle centre to the back surface, clipped to
    [min_thickness, max_thickness], as OpenSim-JAM's variable thickness but by closest distance
    instead of a ray along the normal), else the file's uniform ``thickness`` (or ``default_m``)."""
    uniform = float(default_m if default_m is not None else meta.thickness)
    if not meta.use_variable_thickness:
        return uniform
    if not meta.mesh_back_file:
        assumptions.append(f"{meta.name}: variable thickness without a back mesh: uniform {uniform * 1e3:.2f} mm")
        return uniform
    try:
        back = load_mesh(_find_mesh(meta.mesh_back_file, folders), units="m", field=f"back mesh of {meta.name}")
    except InputError:
        assumptions.append(f"{meta.name}: back mesh {meta.mesh_back_file} not found: uniform thickness "
                           f"{uniform * 1e3:.2f} mm")
        return uniform
    from ..geometry import SurfaceQuery, cache_path
    path = cache_path("thickness", [mesh.vertices, mesh.faces, back.vertices, back.faces])
    if path.is_file():
        distance = np.load(path)["distance_m"]
    else:
        distance = SurfaceQuery(back).distance(np.asarray(mesh.triangles_center))
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(path, distance_m=distance)
        except OSError:
            pass
    low = meta.min_thickness if meta.min_thickness is not None else 0.0
    high = meta.max_thickness if meta.max_thickness is not None else np.inf
    thickness = np.clip(distance, max(low, 1e-5), high)
    assumptions.append(f"{meta.name}: variable thickness from {meta.mesh_back_file} (closest distance, "
                       f"clipped to [{low * 1e3:g}, {high * 1e3:g}] mm): median {np.median(thickness) * 1e3:.2f} mm")
    return thickness


CONTACT_MODELS = ("ef", "fe", "none")


#: pair roles a ``contact`` mapping may name instead of a pair (any OpenSim-JAM knee: the pair
#: cast on the tibia, the insert or tibial cartilage, and the pair cast on the patella)
CONTACT_ROLES = ("tibiofemoral", "patellofemoral")


def contact_models(contact, pairs: list[str], source=None, roles: dict[str, str] | None = None) -> dict[str, str]:
    """The contact model of each pair: ``contact`` is one of :data:`CONTACT_MODELS` for all, or a
    mapping {pair name or role: model} with an optional ``default`` entry (e.g. ``{knee_contact: fe,
    pf_contact: ef}``, or by role ``{tibiofemoral: fe, patellofemoral: ef}``, where only the tibial
    insert is a closed solid). ``roles``: pair name -> one of :data:`CONTACT_ROLES`; a pair's own
    entry wins over its role's, its role's over ``default``."""
    if isinstance(contact, str):
        contact = {"default": contact}
    contact = dict(contact)
    roles = dict(roles or {})
    unknown = sorted(set(contact) - set(pairs) - {"default"} - set(CONTACT_ROLES))
    if unknown:
        raise InputError(source, f"contact: {', '.join(unknown)}", f"contact pairs of the model ({', '.join(pairs)}), "
                         f"{', '.join(CONTACT_ROLES)} or default", "unknown pair")
    fallback = contact.get("default", "ef")
    out = {p: str(contact.get(p, contact.get(roles.get(p), fallback))) for p in pairs}
    bad = {p: m for p, m in out.items() if m not in CONTACT_MODELS}
    if bad:
        raise InputError(source, "contact", "'ef', 'fe' or 'none' (for all pairs or per pair)", repr(bad))
    return out


def named_contact_pairs(contact, pairs: list[str]) -> set[str]:
    """The pairs whose model ``contact`` names for them: by the pair's own name, or one model for
    every pair (a string). A role's or the ``default`` entry is a preference: a finite-element
    role default falls back to elastic foundation where no solid carries the pair's surface
    (:func:`knee_from_osim`); a named pair's does not."""
    if isinstance(contact, str):
        return set(pairs)
    return {p for p in pairs if p in dict(contact)}


def _contact_roles(osim, pairs: list[str], tibia: str, patella: str) -> dict[str, str]:
    """Each pair's role (:data:`CONTACT_ROLES`) by the bodies of its two meshes."""
    roles = {}
    for name in pairs:
        force = osim.contact_forces[name]
        bodies = {osim.contact_meshes[force.casting_mesh].body, osim.contact_meshes[force.target_mesh].body}
        if patella in bodies:
            roles[name] = "patellofemoral"
        elif tibia in bodies:
            roles[name] = "tibiofemoral"
    return roles


def knee_from_osim(path: str | os.PathLike, side: str = "right", contact: str | dict = "ef",
                   geometry_dir: str | os.PathLike | None = None, muscles: list[str] | None = None,
                   posture: dict[str, float] | None = None, contact_settings: dict | None = None,
                   fe_settings: dict | None = None, derived_meshes: dict | None = None) -> KneeModel:
    """Build a :class:`KneeModel` from an OpenSim-JAM model such as ``DM.osim`` or ``lenhart2015.osim``.

    Expects a 6-DOF tibiofemoral joint (``knee_<s>``: flexion + 5 coordinates) and a 6-DOF
    patellofemoral joint (``pf_<s>``), ``Blankevoort1991Ligament`` strands and, for contact,
    ``Smith2018ArticularContactForce`` pairs of ``Smith2018ContactMesh`` meshes (material and
    thickness from the file). ``contact``: ``"ef"`` (elastic foundation, the file's formulation)
    or ``"fe"`` (finite element of the casting body, :mod:`kneeflow.knee.contact_fe`), or ``"none"``,
    for every pair or per pair (:func:`contact_models`). Elastic-foundation forces act along the
    casting mesh's normals (OpenSim-JAM) unless ``contact_settings`` say ``force_direction``, or a
    pair is finite element: then along the target's normals, conservative like the FE pair.
    Finite elements need a closed solid whose boundary carries the casting surface (an insert,
    :func:`_casting_solid`); where a role's or the default entry asks for them and there is none
    (a native knee's cartilage on bone) the pair is elastic foundation, stated in the assumptions
    and the log; a pair named for ``fe`` without one is an error.
    ``muscles``: the muscles acting on the knee (default: every muscle with a path point on the
    tibia or patella or a body distal to them). ``derived_meshes``: contact mesh file -> {"offset_of":
    surface file, "offset_m": thickness} for a mesh the model names but the data lack (Lenhart's
    femoral cartilage from the subchondral bone surface); every such assumption is listed in
    ``knee.validation["assumptions"]``.
    """
    path = Path(path)
    osim = parse_osim(path, skip_unsupported=True)
    s = side[0]
    tf_joint, pf_joint = f"knee_{s}", f"pf_{s}"
    for j in (tf_joint, pf_joint):
        if j not in osim.joints:
            raise InputError(path, f"joint {j}", "a 6-DOF tibiofemoral joint knee_<side> and patellofemoral "
                             "joint pf_<side> (OpenSim-JAM)", f"joints: {', '.join(osim.joints)}")
    tfj, pfj = osim.joints[tf_joint], osim.joints[pf_joint]
    if len(tfj.coordinates) != 6 or len(pfj.coordinates) != 6:
        raise InputError(path, f"joints {tf_joint}/{pf_joint}", "six coordinates each",
                         f"{len(tfj.coordinates)} and {len(pfj.coordinates)}")
    flexion = tfj.coordinates[0]
    femur, tibia, patella = tfj.parent_body, tfj.child_body, pfj.child_body
    ligaments = [n for n, lig in osim.ligaments.items() if lig.applies_force]
    strands = StrandSet(ligaments, [bundle_name(n) for n in ligaments],
                        [osim.ligaments[n].linear_stiffness for n in ligaments],
                        [osim.ligaments[n].slack_length for n in ligaments],
                        [osim.ligaments[n].transition_strain for n in ligaments])
    ligament_paths = PathSet(osim, [osim.ligaments[n].path for n in ligaments], ligaments)
    distal = _distal_bodies(osim, tibia) | {patella}
    if muscles is None:
        muscles = [m for m, mus in osim.muscles.items()
                   if mus.applies_force and any(p.body in distal for p in mus.path.points)
                   and any(p.body not in distal for p in mus.path.points)]
    missing = [m for m in muscles if m not in osim.muscles]
    if missing:
        raise InputError(path, "muscles", "muscles of the model", ", ".join(missing))
    muscle_paths = PathSet(osim, [osim.muscles[m].path for m in muscles], muscles)
    muscle_model = RigidTendonMuscles([osim.muscles[m] for m in muscles]) if muscles else None
    folders = [Path(geometry_dir)] if geometry_dir else []
    folders += [path.parent, path.parent / "geometry"]
    contacts = []
    settings = dict(contact_settings or {})
    derived = dict(derived_meshes or {})
    assumptions: list[str] = []
    active = [n for n, f in osim.contact_forces.items() if f.applies_force]
    pair_models = contact_models(contact, active, path, roles=_contact_roles(osim, active, tibia, patella))
    cast_meshes, solids = {}, {}
    for name in (n for n in active if pair_models[n] != "none"):
        cast = osim.contact_meshes[osim.contact_forces[name].casting_mesh]
        cast_meshes[name] = _load_contact_mesh(cast.mesh_file, folders, derived, f"contact mesh {cast.name}",
                                               assumptions)
        if pair_models[name] != "fe":
            continue
        solid, nearest, unusable = _casting_solid(osim, cast, cast_meshes[name], folders)
        if solid is not None:
            solids[name] = solid
            continue
        if unusable:
            found = f"{unusable[0]}, which carries it, is not a closed solid: {unusable[1]}"
        else:
            found = (f"the nearest closed mesh, {nearest[0]}, {nearest[1] * 1e3:.2f} mm from it: a cartilage layer "
                     "on bone" if nearest else "no closed mesh on that frame")
        if name in named_contact_pairs(contact, active):
            raise InputError(unusable[0] if unusable else cast.mesh_file, f"contact: {name}: fe",
                             f"a closed solid on frame {cast.frame} whose boundary carries the contact surface "
                             f"{cast.mesh_file} (the deformable part, e.g. an insert; median distance <= "
                             f"{FE_SURFACE_ON_SOLID_M * 1e3:g} mm), or contact ef for this pair", found)
        pair_models[name] = "ef"
        note = (f"{name}: elastic foundation, not the finite elements its role's (or the default) entry asks for: "
                f"no closed solid carries {cast.mesh_file}; {found}")
        assumptions.append(note)
        log.warning(note)
    # beside a finite-element pair, elastic-foundation forces along the target's normal: every
    # contact force is then a potential's gradient and each equilibrium that potential's minimum
    # (with OpenSim-JAM's casting normal beside an FE insert the demo's Newton solve stalls)
    ef_direction = "target" if "fe" in pair_models.values() else "casting"
    for name, force in osim.contact_forces.items():
        if not force.applies_force or pair_models[name] == "none":
            continue
        contact = pair_models[name]
        cast = osim.contact_meshes[force.casting_mesh]
        target = osim.contact_meshes[force.target_mesh]
        cast_mesh = cast_meshes[name]
        target_mesh = _load_contact_mesh(target.mesh_file, folders, derived, f"contact mesh {target.name}",
                                         assumptions)
        if contact == "ef":
            two_layer = force.use_lumped_contact_model is False
            layer = Layer(cast.elastic_modulus, cast.poissons_ratio,
                          layer_thickness(cast, cast_mesh, folders, assumptions))
            other = None
            if two_layer:
                spec = derived.get(target.mesh_file) or derived.get(Path(target.mesh_file).name)
                if spec is not None and target.mesh_file in " ".join(assumptions):
                    target_h = float(spec["offset_m"])       # the derived layer's thickness
                else:
                    target_h = layer_thickness(target, target_mesh, folders, assumptions)
                    if np.ndim(target_h):
                        # the target's thickness where each casting triangle meets it is not
                        # tracked: its median over the target surface
                        assumptions.append(f"{target.name}: target layer at its median thickness "
                                           f"{float(np.median(target_h)) * 1e3:.2f} mm")
                        target_h = float(np.median(target_h))
                other = Layer(target.elastic_modulus, target.poissons_ratio, target_h)
            law = "nonlinear" if (force.elastic_foundation_formulation or "linear") == "nonlinear" else "linear"
            pair_model = ElasticFoundationContact(cast_mesh, target_mesh, layer, other, law=law,
                                                  grid_spacing_m=settings.get("grid_spacing_m", 0.5e-3),
                                                  force_direction=settings.get("force_direction", ef_direction))
        elif contact == "fe":
            from .contact_fe import FiniteElementContact  # noqa: PLC0415 (optional, heavier)
            solid = solids[name]
            direction = cast_mesh.area_faces @ cast_mesh.face_normals
            pair_model = FiniteElementContact(solid, target_mesh, cast.elastic_modulus, cast.poissons_ratio,
                                              articular_direction=direction / np.linalg.norm(direction),
                                              **(fe_settings or {}))
        else:
            raise InputError(None, "contact", "'ef' or 'fe'", repr(contact))
        lateral, split = None, None
        if cast.body == tibia:
            # medial/lateral by the tibial Z axis (right: +Z lateral) through the casting centroid
            R = rigid_inverse(cast.transform)[:3, :3]
            lateral = R @ np.array([0.0, 0.0, 1.0 if s == "r" else -1.0])
            split = cast_mesh.triangles_center.mean(axis=0)
        contacts.append(ContactPair(name, cast.body, target.body, cast.transform, target.transform,
                                    pair_model, lateral, split))
    knee = KneeModel(
        osim=osim, side=side, flexion=flexion, tibiofemoral=list(tfj.coordinates[1:]),
        patellofemoral=list(pfj.coordinates), femur=femur, tibia=tibia, patella=patella,
        strands=strands, ligament_paths=ligament_paths, muscles=list(muscles), muscle_paths=muscle_paths,
        muscle_model=muscle_model, contacts=contacts, femur_frame=tfj.parent_offset,
        tibia_frame=tfj.child_offset, patella_frame=pfj.child_offset, posture=dict(posture or {}),
        gravity_bodies=sorted(distal), source=str(path)).finalize()
    if geometry_dir:
        assumptions += _meshes_outside(geometry_dir, osim, active, folders)
    from .validate import check_contact_geometry, check_ligament_attachments
    knee.validation = {"contact": check_contact_geometry(knee),
                       "ligament_attachments": check_ligament_attachments(knee, folders),
                       "assumptions": sorted(set(assumptions))}
    return knee


#: a closed mesh is the deformable solid of a finite-element pair when the casting contact surface
#: lies on its boundary: median distance of the surface's triangle centres at most this (m). An
#: insert's contact surface is cut from it (DM, the demo: <= 0.002 mm); a native cartilage surface
#: lies a cartilage thickness above its bone (Lenhart's tibia: 1.3 mm), and meshing the bone as the
#: deformable part would give it the cartilage's modulus
FE_SURFACE_ON_SOLID_M = 0.25e-3


def _casting_solid(osim: OsimModel, cast, surface: trimesh.Trimesh, folders: list[Path]
                   ) -> tuple[trimesh.Trimesh | None, tuple[str, float] | None, tuple[str, str] | None]:
    """The closed solid (e.g. the tibial insert) whose boundary carries a casting contact surface:
    among the casting body's meshes on the contact mesh's frame, the closed one nearest the
    surface, if within :data:`FE_SURFACE_ON_SOLID_M`, in the contact mesh's frame (finite-element
    contact needs the whole deformable part). Returns (solid or None, (nearest closed mesh file,
    its median distance in m) or None, (file, why) of a mesh that carries the surface but is open
    beyond repair, or None)."""
    from ..geometry import SurfaceQuery
    best, nearest, unusable = None, None, None
    for geom in osim.bodies[cast.body].geometry:
        if not geom.mesh_file or geom.frame != cast.frame or geom.mesh_file == cast.mesh_file:
            continue
        try:
            mesh = load_mesh(_find_mesh(geom.mesh_file, folders), units="m", field=f"{cast.body} geometry")
        except InputError:
            continue
        open_beyond_repair = None
        if not mesh.is_watertight:
            from ..meshio import repair_closed_mesh
            try:
                mesh, _ = repair_closed_mesh(mesh, geom.mesh_file, f"{cast.body} geometry")
            except InputError as exc:
                open_beyond_repair = str(exc.found)
        d = float(np.median(SurfaceQuery(mesh).distance(surface.triangles_center[::10])))
        if open_beyond_repair is not None:
            if d <= FE_SURFACE_ON_SOLID_M:
                unusable = (geom.mesh_file, open_beyond_repair)
        elif nearest is None or d < nearest[1]:
            best, nearest = mesh, (geom.mesh_file, d)
    return (best if nearest is not None and nearest[1] <= FE_SURFACE_ON_SOLID_M else None), nearest, unusable


def _distal_bodies(model: OsimModel, body: str) -> set[str]:
    """``body`` and every body whose joint chain passes through it."""
    children: dict[str, list[str]] = {}
    for j in model.joints.values():
        children.setdefault(j.parent_body, []).append(j.child_body)
    out, stack = set(), [body]
    while stack:
        b = stack.pop()
        if b in out:
            continue
        out.add(b)
        stack.extend(children.get(b, []))
    return out
