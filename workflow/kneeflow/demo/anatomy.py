"""Parametric native anatomy of the demo right knee: femur, tibia, patella, fibula, leg envelope.

Everything is in metres in the world frame of the demo subject, RAS+: x towards the
subject's right (lateral for this right knee), y anterior, z superior, knee in full
extension, the distal femoral condyles touching z = 0 (the joint line).

Shapes are unions of smooth primitives (ellipsoids from scaled icospheres, capsules,
convex hulls of ellipsoids) combined with manifold3d booleans, so every result is a closed,
oriented 2-manifold. The native femur, tibia and patella are later resected by the implant
module (:mod:`kneeflow.demo.implants`); the fibula is used as is.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import trimesh

__all__ = ["DemoKneeParameters", "perturb_parameters", "femur_native", "tibia_native", "patella_native",
           "fibula_shape", "femoral_condyles", "condyle_hulls", "epicondyle_centres", "leg_envelope",
           "ellipsoid", "capsule_between", "elliptic_cylinder", "box", "convex_hull", "hull_of_points",
           "union", "difference", "intersection", "rotation_xyz_deg", "rigid", "min_gap", "to_manifold",
           "finalize_mesh", "mesh_from_manifold", "weld_float32"]

_SIZE = {"vary": "size"}      # scaled by the subject's size and an individual factor
_PLACE = {"vary": "place"}    # a position: scaled by the subject's size only
_MM = 1e-3


@dataclass(frozen=True)
class DemoKneeParameters:
    """All dimensions of the demo knee (metres, angles in degrees).

    Fields marked ``vary`` in their metadata are randomly perturbed by
    :func:`perturb_parameters` (seeded): "size" fields by a common subject scale and an
    individual factor, "place" fields by the common scale only. Implant design values
    (thicknesses, stem, button) are not perturbed: they are catalogue dimensions.
    """

    # --- femur ---------------------------------------------------------------------------
    condyle_radius_medial_m: float = field(default=22.5 * _MM, metadata=_SIZE)   # sagittal radius
    condyle_radius_lateral_m: float = field(default=21.5 * _MM, metadata=_SIZE)
    condyle_half_width_m: float = field(default=14.5 * _MM, metadata=_SIZE)      # ML semi-axis
    condyle_spacing_m: float = field(default=48.0 * _MM, metadata=_SIZE)         # centre to centre, ML
    condyle_centre_y_m: float = field(default=-14.0 * _MM, metadata=_PLACE)      # posterior of shaft axis
    trochlea_half_width_m: float = field(default=26.0 * _MM, metadata=_SIZE)
    trochlea_half_depth_m: float = field(default=14.0 * _MM, metadata=_SIZE)
    trochlea_half_height_m: float = field(default=24.0 * _MM, metadata=_SIZE)
    trochlea_centre_y_m: float = field(default=8.0 * _MM, metadata=_PLACE)
    trochlea_centre_z_m: float = field(default=30.0 * _MM, metadata=_PLACE)
    trochlear_groove_radius_m: float = field(default=16.0 * _MM, metadata=_SIZE)
    trochlear_groove_depth_m: float = field(default=5.0 * _MM, metadata=_SIZE)
    metaphysis_half_width_m: float = field(default=34.0 * _MM, metadata=_SIZE)
    metaphysis_half_depth_m: float = field(default=17.0 * _MM, metadata=_SIZE)
    metaphysis_half_height_m: float = field(default=34.0 * _MM, metadata=_SIZE)
    metaphysis_centre_z_m: float = field(default=50.0 * _MM, metadata=_PLACE)
    femoral_shaft_radius_m: float = field(default=14.0 * _MM, metadata=_SIZE)
    femoral_shaft_top_m: float = field(default=220.0 * _MM, metadata=_PLACE)
    femoral_valgus_deg: float = 5.0          # anatomical shaft axis, proximal end lateral
    epicondyle_radius_m: float = field(default=6.0 * _MM, metadata=_SIZE)   # protrudes 0.4 r
    # --- tibia ---------------------------------------------------------------------------
    native_plateau_z_m: float = field(default=-4.0 * _MM, metadata=_PLACE)      # joint space below z=0
    plateau_half_width_m: float = field(default=39.0 * _MM, metadata=_SIZE)
    plateau_half_depth_m: float = field(default=26.0 * _MM, metadata=_SIZE)
    plateau_half_height_m: float = field(default=36.0 * _MM, metadata=_SIZE)
    plateau_centre_y_m: float = field(default=-5.0 * _MM, metadata=_PLACE)
    tuberosity_half_width_m: float = field(default=12.0 * _MM, metadata=_SIZE)
    tibial_shaft_radius_m: float = field(default=12.5 * _MM, metadata=_SIZE)
    tibial_shaft_bottom_m: float = field(default=-230.0 * _MM, metadata=_PLACE)
    # --- patella -------------------------------------------------------------------------
    patella_half_width_m: float = field(default=22.5 * _MM, metadata=_SIZE)
    patella_half_height_m: float = field(default=21.0 * _MM, metadata=_SIZE)
    patella_half_thickness_m: float = field(default=11.5 * _MM, metadata=_SIZE)
    patella_centre_x_m: float = field(default=4.0 * _MM, metadata=_PLACE)
    patella_centre_z_m: float = field(default=42.0 * _MM, metadata=_PLACE)
    patella_tilt_deg: float = 4.0            # lateral tilt about the long axis
    # --- fibula --------------------------------------------------------------------------
    fibular_head_radius_m: float = field(default=12.5 * _MM, metadata=_SIZE)
    fibular_shaft_radius_m: float = field(default=7.0 * _MM, metadata=_SIZE)
    fibular_head_drop_m: float = field(default=12.0 * _MM, metadata=_SIZE)     # head top below plateau
    fibula_tibia_gap_m: float = 1.0 * _MM
    # --- leg envelope (CT only) ----------------------------------------------------------
    leg_half_width_m: float = field(default=65.0 * _MM, metadata=_SIZE)
    leg_half_depth_m: float = field(default=60.0 * _MM, metadata=_SIZE)
    leg_centre_x_m: float = 6.0 * _MM
    leg_centre_y_m: float = -5.0 * _MM
    fat_thickness_m: float = 5.0 * _MM
    leg_half_length_m: float = 200.0 * _MM
    ct_half_length_m: float = 155.0 * _MM    # CT field of view about the joint line, along z
    # --- femoral component ---------------------------------------------------------------
    femoral_distal_resection_m: float = 9.0 * _MM
    femoral_posterior_resection_m: float = 9.0 * _MM
    femoral_anterior_resection_m: float = 9.0 * _MM
    femoral_chamfer_resection_m: float = 8.0 * _MM
    anterior_flange_angle_deg: float = 5.0   # anterior cut diverges from the posterior cut
    femoral_cut_height_m: float = 90.0 * _MM  # cuts act below this height above the distal cut
    femoral_lug_radius_m: float = 3.5 * _MM
    femoral_lug_length_m: float = 10.0 * _MM
    femoral_flexion_deg: float = 2.0         # mean pose rotations of the component (seed adds SD)
    femoral_external_rotation_deg: float = 3.0
    # --- tibial tray and insert ----------------------------------------------------------
    tibial_resection_m: float = 9.0 * _MM     # below the native plateau
    tibial_slope_deg: float = 5.0             # posterior slope of the cut
    tray_thickness_m: float = 3.5 * _MM
    tray_inset_m: float = 1.0 * _MM           # tray outline inside the cortex outline
    pcl_notch_radius_m: float = 8.0 * _MM
    stem_length_m: float = 40.0 * _MM         # below the cut
    stem_radius_m: float = 7.0 * _MM
    keel_fin_half_span_m: float = 20.0 * _MM
    keel_fin_depth_m: float = 22.0 * _MM
    keel_fin_thickness_m: float = 3.0 * _MM
    insert_thickness_m: float = 11.0 * _MM    # tray top to the flat rim of the insert
    dish_conformity_m: float = 8.0 * _MM      # dish radii exceed the condyle's by this (+gap)
    tibiofemoral_gap_m: float = 1.0 * _MM     # femoral component to insert (closest point)
    # --- patellar button -----------------------------------------------------------------
    patellar_resection_m: float = 9.5 * _MM
    button_diameter_m: float = 35.0 * _MM
    button_height_m: float = 9.0 * _MM
    button_peg_radius_m: float = 2.5 * _MM
    button_peg_length_m: float = 5.0 * _MM
    patellofemoral_gap_m: float = 1.5 * _MM   # button to femoral component (closest point)
    # --- seeded variation ----------------------------------------------------------------
    subject_scale_sd: float = 0.03            # common size factor (relative SD, clipped at 2 SD)
    shape_sd: float = 0.02                    # individual size factors (relative SD)
    pose_rotation_sd_deg: float = 1.5         # implant pose rotations (clipped at 2 SD)
    # --- mesh resolution -----------------------------------------------------------------
    subdivisions: int = 4                     # icosphere subdivisions of the ellipsoids
    sections: int = 96                        # around capsules and cylinders

    def __post_init__(self):
        from ..errors import InputError

        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                    or not np.isfinite(value):
                raise InputError(None, f"DemoKneeParameters.{f.name}", "a finite number", repr(value))
            if f.name.endswith("_m") and abs(value) > 1.0:
                raise InputError(None, f"DemoKneeParameters.{f.name}", "a length in metres (at most 1 m)",
                                 f"{value!r}, which looks like millimetres")
        if not 2 <= self.subdivisions <= 6 or self.sections < 16:
            raise InputError(None, "DemoKneeParameters.subdivisions/sections",
                             "subdivisions 2..6 and at least 16 sections",
                             f"{self.subdivisions}, {self.sections}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "DemoKneeParameters":
        """Parameters from a mapping (e.g. ``truth/parameters.json`` "nominal" or "realised")."""
        from ..errors import InputError

        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise InputError(None, "DemoKneeParameters", "fields of DemoKneeParameters",
                             f"unknown field(s) {unknown}")
        return cls(**values)


def perturb_parameters(params: DemoKneeParameters, rng: np.random.Generator) -> DemoKneeParameters:
    """Seeded, realistic variation: a common subject scale and small individual size factors."""
    scale = 1.0 + params.subject_scale_sd * float(np.clip(rng.standard_normal(), -2.0, 2.0))
    changes = {}
    for f in dataclasses.fields(params):  # fixed order: the draws are reproducible
        kind = f.metadata.get("vary")
        if kind is None:
            continue
        value = getattr(params, f.name)
        factor = scale
        if kind == "size":
            factor *= 1.0 + params.shape_sd * float(np.clip(rng.standard_normal(), -2.0, 2.0))
        changes[f.name] = float(value * factor)
    return dataclasses.replace(params, **changes)


# ---------------------------------------------------------------------------------------------
# primitives and booleans

def rotation_xyz_deg(angles_deg) -> np.ndarray:
    """3x3 rotation R = Rz @ Ry @ Rx of angles (degrees) about x, y, z (extrinsic x-y-z)."""
    ax, ay, az = np.radians(np.asarray(angles_deg, dtype=float))
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def rigid(rotation=None, translation=None) -> np.ndarray:
    """4x4 homogeneous transform from a 3x3 rotation and a translation (m)."""
    out = np.eye(4)
    if rotation is not None:
        out[:3, :3] = rotation
    if translation is not None:
        out[:3, 3] = translation
    return out


def ellipsoid(centre, semi_axes, rotation=None, subdivisions: int = 4) -> trimesh.Trimesh:
    """Closed ellipsoid: a unit icosphere scaled by ``semi_axes``, rotated, then translated."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    vertices = mesh.vertices * np.asarray(semi_axes, dtype=float)
    if rotation is not None:
        vertices = vertices @ np.asarray(rotation, dtype=float).T
    return trimesh.Trimesh(vertices + np.asarray(centre, dtype=float), mesh.faces, process=False)


def capsule_between(p0, p1, radius: float, sections: int = 96) -> trimesh.Trimesh:
    """Capsule of ``radius`` whose hemisphere centres are the points ``p0`` and ``p1``."""
    p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    # built at unit radius, then scaled: trimesh merges vertices closer than 1e-8, which at
    # millimetre scale would weld the rings near the poles and open the mesh
    mesh = trimesh.creation.capsule(height=length / radius, radius=1.0, count=[sections, sections // 2])
    mesh.apply_scale(radius)
    align = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis / length)
    align[:3, 3] = (p0 + p1) / 2.0
    mesh.apply_transform(align)
    return mesh


def elliptic_cylinder(centre, semi_x: float, semi_y: float, half_length: float,
                      sections: int = 192) -> trimesh.Trimesh:
    """Elliptic cylinder along z centred at ``centre``."""
    mesh = trimesh.creation.cylinder(radius=1.0, height=2.0 * half_length, sections=sections)
    mesh.vertices[:, 0] *= semi_x
    mesh.vertices[:, 1] *= semi_y
    mesh.vertices += np.asarray(centre, dtype=float)
    return mesh


def box(lo, hi) -> trimesh.Trimesh:
    """Axis-aligned box between corners ``lo`` and ``hi``."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    return trimesh.creation.box(extents=hi - lo, transform=rigid(translation=(lo + hi) / 2.0))


def convex_hull(*meshes: trimesh.Trimesh) -> trimesh.Trimesh:
    """Convex hull of the vertices of several meshes, as a closed outward-oriented mesh."""
    return hull_of_points(np.vstack([m.vertices for m in meshes]))


def hull_of_points(points) -> trimesh.Trimesh:
    """Convex hull (qhull) of points, closed and outward oriented.

    Points are first welded on a 0.1 micrometre grid, and the qhull triangles are used as they
    are (no further vertex merging), so near-duplicate input points cannot pinch the surface.
    """
    from scipy.spatial import ConvexHull

    pts = np.unique(np.round(np.asarray(points, dtype=float), 7), axis=0)
    hull = ConvexHull(pts)
    faces = hull.simplices.copy()
    tri = pts[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", normals, hull.equations[:, :3]) < 0
    faces[flip] = faces[flip][:, ::-1]
    used, inverse = np.unique(faces, return_inverse=True)
    mesh = trimesh.Trimesh(pts[used], inverse.reshape(-1, 3), process=False)
    if not mesh.is_watertight:
        raise RuntimeError("demo geometry: a convex hull is not closed")
    return mesh


def _clean(mesh: trimesh.Trimesh, what: str) -> trimesh.Trimesh:
    # manifold3d output is already an indexed 2-manifold: do not merge vertices (process=False)
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces), process=False)
    if len(mesh.faces) == 0 or not mesh.is_watertight:
        raise RuntimeError(f"demo geometry: {what} produced an empty or open mesh")
    return mesh


def union(meshes, what: str = "union") -> trimesh.Trimesh:
    return _clean(trimesh.boolean.union(list(meshes), engine="manifold", check_volume=False), what)


def difference(a: trimesh.Trimesh, *b: trimesh.Trimesh, what: str = "difference") -> trimesh.Trimesh:
    return _clean(trimesh.boolean.difference([a, *b], engine="manifold", check_volume=False), what)


def intersection(a: trimesh.Trimesh, b: trimesh.Trimesh, what: str = "intersection") -> trimesh.Trimesh:
    return _clean(trimesh.boolean.intersection([a, b], engine="manifold", check_volume=False), what)


def to_manifold(mesh: trimesh.Trimesh):
    from manifold3d import Manifold, Mesh

    return Manifold(mesh=Mesh(vert_properties=np.asarray(mesh.vertices, dtype=np.float32),
                              tri_verts=np.asarray(mesh.faces, dtype=np.uint32)))


def weld_float32(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh as an STL file stores it and a reader rebuilds it: float32 vertices welded by
    trimesh's own rule (``merge_vertices``), faces that collapse to a line or point dropped."""
    out = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float32).astype(float),
                          np.asarray(mesh.faces), process=False)
    out.merge_vertices()
    faces = out.faces
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    out.update_faces(keep)
    out.remove_unreferenced_vertices()
    return trimesh.Trimesh(np.asarray(out.vertices), np.asarray(out.faces), process=False)


def finalize_mesh(mesh: trimesh.Trimesh, what: str) -> trimesh.Trimesh:
    """Clean a boolean result so that it survives being written to STL and read back closed.

    Booleans leave sub-micrometre edges behind; they are collapsed (manifold3d ``simplify``,
    1 micrometre), then vertices are rounded to float32 and welded as an STL reader would,
    and faces that collapse are dropped. The result must be closed and consistently wound.
    """
    out = weld_float32(mesh_from_manifold(to_manifold(mesh).simplify(1e-6)))
    reread = trimesh.Trimesh(out.vertices, out.faces, process=True)
    if not (out.is_watertight and out.is_winding_consistent and reread.is_watertight):
        raise RuntimeError(f"demo geometry: {what} does not stay closed when written to STL")
    return out


def mesh_from_manifold(man) -> trimesh.Trimesh:
    m = man.to_mesh()
    return trimesh.Trimesh(np.asarray(m.vert_properties[:, :3], dtype=float),
                           np.asarray(m.tri_verts, dtype=np.int64), process=False)


def min_gap(a: trimesh.Trimesh, b: trimesh.Trimesh, search_m: float = 0.05) -> float:
    """Smallest distance (m) between two closed meshes, 0 if they touch or overlap.

    Capped at ``search_m``. The closest vertex pair (k-d tree) bounds the gap from above, so
    manifold3d's exact search (whose cost grows quickly with its radius) is run only that far.
    """
    from scipy.spatial import cKDTree

    va, vb = np.asarray(a.vertices), np.asarray(b.vertices)
    bound = float(cKDTree(va).query(vb, k=1)[0].min()) if len(va) and len(vb) else search_m
    search = min(search_m, bound * (1.0 + 1e-6) + 1e-9)
    return min(float(to_manifold(a).min_gap(to_manifold(b), search)), search_m)


# ---------------------------------------------------------------------------------------------
# bones

def femoral_condyles(p: DemoKneeParameters) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Posterior-distal condyle ellipsoids (centre, semi-axes, rotation), 'medial' and 'lateral'.

    Their surfaces are the articular surfaces of the native femur, hence of the femoral
    component; the medial condyle is at -x (this is a right knee). Distal-most points at z = 0.
    """
    out = {}
    for name, sign, radius in (("medial", -1.0, p.condyle_radius_medial_m),
                               ("lateral", 1.0, p.condyle_radius_lateral_m)):
        out[name] = (np.array([sign * p.condyle_spacing_m / 2.0, p.condyle_centre_y_m, radius]),
                     np.array([p.condyle_half_width_m, radius, radius]), np.eye(3))
    return out


def condyle_hulls(p: DemoKneeParameters) -> dict[str, trimesh.Trimesh]:
    """Each condyle as a convex solid: the posterior condyle ellipsoid hulled with a flatter
    distal-anterior extension facet leading into the trochlea ('medial', 'lateral')."""
    sub, mm = p.subdivisions, _MM
    out = {}
    for name, (centre, semi, _) in femoral_condyles(p).items():
        sign = np.sign(centre[0])
        xc, radius, hw = centre[0], semi[1], semi[0]
        posterior = ellipsoid(centre, semi, subdivisions=sub)
        # its anterior surface stays ~4 mm behind the trochlea's front, which leads anteriorly
        facet_y = p.trochlea_centre_y_m + 0.38 * p.trochlea_half_depth_m - 0.25 * radius - 4.0 * mm
        facet = ellipsoid((xc - sign * 2.0 * mm, facet_y, 0.62 * radius + 0.3 * mm),
                          (0.9 * hw, 0.62 * p.trochlea_half_depth_m + 0.25 * radius, 0.58 * radius),
                          subdivisions=sub)
        out[name] = convex_hull(posterior, facet)
    return out


def epicondyle_centres(p: DemoKneeParameters) -> dict[str, np.ndarray]:
    """Centres of the epicondyle bumps ('medial' at -x, 'lateral' at +x), world frame."""
    out = {}
    for name, (centre, semi, _) in femoral_condyles(p).items():
        sign = np.sign(centre[0])
        out[name] = np.array([sign * (abs(centre[0]) + semi[0] - 0.6 * p.epicondyle_radius_m),
                              p.condyle_centre_y_m + 0.4 * semi[1], 1.1 * semi[1]])
    return out


def femur_native(p: DemoKneeParameters) -> trimesh.Trimesh:
    """Native distal femur and shaft: condyles, trochlea with groove, metaphysis, shaft."""
    sub, mm = p.subdivisions, _MM
    parts = list(condyle_hulls(p).values())
    r = p.epicondyle_radius_m
    for centre in epicondyle_centres(p).values():
        parts.append(ellipsoid(centre, (r, 1.4 * r, 1.6 * r), subdivisions=sub))
    trochlea = ellipsoid((1.0 * mm, p.trochlea_centre_y_m, p.trochlea_centre_z_m),
                         (p.trochlea_half_width_m, p.trochlea_half_depth_m, p.trochlea_half_height_m),
                         subdivisions=sub + 1)
    # the groove: a cylinder along the trochlea, slightly medial, cutting groove_depth into its front
    front = p.trochlea_centre_y_m + p.trochlea_half_depth_m
    axis_y = front + p.trochlear_groove_radius_m - p.trochlear_groove_depth_m
    groove = capsule_between((-1.0 * mm, axis_y - 8 * mm, p.trochlea_centre_z_m - 60 * mm),
                             (-1.0 * mm, axis_y + 8 * mm, p.trochlea_centre_z_m + 60 * mm),
                             p.trochlear_groove_radius_m, sections=p.sections)
    parts.append(difference(trochlea, groove, what="trochlear groove"))
    # metaphyseal flare funnelling into the shaft (convex hull of the flare and a shaft section);
    # its anterior surface stays behind the anterior cut, so the cut does not notch the cortex
    top = p.femoral_shaft_top_m - p.femoral_shaft_radius_m
    tilt = np.tan(np.radians(p.femoral_valgus_deg))
    shaft_y = -2.0 * mm

    def shaft_point(z):
        return np.array([tilt * (z - p.metaphysis_centre_z_m), shaft_y, z])

    flare = ellipsoid((0.0, 11.0 * mm - p.metaphysis_half_depth_m, p.metaphysis_centre_z_m),
                      (p.metaphysis_half_width_m, p.metaphysis_half_depth_m, p.metaphysis_half_height_m),
                      subdivisions=sub)
    neck_z = p.metaphysis_centre_z_m + 80.0 * mm
    # slightly thinner than the shaft, so the two surfaces cross instead of touching tangentially
    r_disc = 0.96 * p.femoral_shaft_radius_m
    shaft_disc = ellipsoid(shaft_point(neck_z), (r_disc, r_disc, 2.0 * mm), subdivisions=sub)
    parts.append(convex_hull(flare, shaft_disc))
    parts.append(capsule_between(shaft_point(neck_z - 10.0 * mm), shaft_point(top),
                                 p.femoral_shaft_radius_m, sections=p.sections))
    return union(parts, what="femur")


def tibia_native(p: DemoKneeParameters) -> trimesh.Trimesh:
    """Native proximal tibia (plateau, metaphysis, tuberosity) and shaft, not yet resected.

    The plateau is an ellipsoid whose top is trimmed at the native plateau level (with a
    7 degree native posterior slope); the resection removes all of it anyway.
    """
    sub, mm = p.subdivisions, _MM
    zc = p.native_plateau_z_m - 16.0 * mm
    plateau = ellipsoid((0.0, p.plateau_centre_y_m, zc),
                        (p.plateau_half_width_m, p.plateau_half_depth_m, p.plateau_half_height_m),
                        subdivisions=sub + 1)
    slope = np.radians(7.0)
    n = np.array([0.0, -np.sin(slope), np.cos(slope)])
    origin = np.array([0.0, p.plateau_centre_y_m, p.native_plateau_z_m])
    top_cut = trimesh.creation.box(extents=[0.3, 0.3, 0.3])
    top_cut.apply_translation([0.0, 0.0, 0.15])
    top_cut.apply_transform(rigid(trimesh.geometry.align_vectors([0, 0, 1], n)[:3, :3], origin))
    plateau = difference(plateau, top_cut, what="native plateau")
    # metaphysis: the plateau funnelling into the shaft (convex hull with a shaft section)
    shaft_xy = np.array([0.0, p.plateau_centre_y_m - 1.0 * mm])
    neck_z = zc - 90.0 * mm
    r_disc = p.tibial_shaft_radius_m
    shaft_disc = ellipsoid((*shaft_xy, neck_z), (0.96 * r_disc, 0.9 * r_disc, 2.0 * mm), subdivisions=sub)
    proximal = convex_hull(plateau, shaft_disc)
    tw = p.tuberosity_half_width_m
    tuberosity = ellipsoid((4.0 * mm, p.plateau_centre_y_m + 0.74 * p.plateau_half_depth_m, zc - 26.0 * mm),
                           (tw, 0.7 * tw, 1.6 * tw), subdivisions=sub)
    shaft = capsule_between((*shaft_xy, neck_z + 10.0 * mm),
                            (*shaft_xy, p.tibial_shaft_bottom_m + p.tibial_shaft_radius_m),
                            p.tibial_shaft_radius_m, sections=p.sections)
    return union([proximal, tuberosity, shaft], what="tibia")


def patella_native(p: DemoKneeParameters) -> trimesh.Trimesh:
    """Native patella centred at the origin (anatomical axes), inferior apex, lateral tilt.

    Placed later (translation) so that the resurfaced patella clears the femoral component.
    """
    sub, mm = p.subdivisions, _MM
    body = ellipsoid((0.0, 0.0, 0.0), (p.patella_half_width_m, p.patella_half_thickness_m,
                                       p.patella_half_height_m), subdivisions=sub + 1)
    apex = ellipsoid((0.0, 1.5 * mm, -0.62 * p.patella_half_height_m),
                     (0.55 * p.patella_half_width_m, 0.7 * p.patella_half_thickness_m,
                      0.65 * p.patella_half_height_m), subdivisions=sub)
    mesh = union([body, apex], what="patella")
    # lateral tilt: the lateral (+x) edge turns posteriorly, a rotation about the long axis (z)
    mesh.apply_transform(rigid(rotation_xyz_deg((0.0, 0.0, -p.patella_tilt_deg))))
    return mesh


def fibula_shape(p: DemoKneeParameters) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Fibula (head and shaft) at its nominal place, and the unit direction it is pushed along.

    The caller translates it along the returned lateral-posterior direction until its gap to
    the tibia is ``fibula_tibia_gap_m``.
    """
    sub, mm = p.subdivisions, _MM
    r = p.fibular_head_radius_m
    head_top = p.native_plateau_z_m - p.fibular_head_drop_m
    centre = np.array([0.72 * p.plateau_half_width_m, p.plateau_centre_y_m - 0.55 * p.plateau_half_depth_m,
                       head_top - 1.05 * r])
    head = ellipsoid(centre, (r, 0.95 * r, 1.05 * r), subdivisions=sub)
    bottom = np.array([centre[0] - 4.0 * mm, centre[1] + 4.0 * mm, p.tibial_shaft_bottom_m + 15 * mm])
    neck = centre + np.array([0.0, 0.0, -1.6 * r])
    shaft = capsule_between(neck, bottom, p.fibular_shaft_radius_m, sections=p.sections // 2)
    neck_part = capsule_between(centre, neck, 0.62 * r, sections=p.sections // 2)
    direction = np.array([0.8, -1.0, 0.0])
    return union([head, neck_part, shaft], what="fibula"), direction / np.linalg.norm(direction)


def leg_envelope(p: DemoKneeParameters) -> list[tuple[trimesh.Trimesh, str]]:
    """Soft-tissue leg for the CT: outer fat layer and inner soft tissue, elliptic cylinders."""
    centre = (p.leg_centre_x_m, p.leg_centre_y_m, 0.0)
    fat = elliptic_cylinder(centre, p.leg_half_width_m, p.leg_half_depth_m, p.leg_half_length_m)
    soft = elliptic_cylinder(centre, p.leg_half_width_m - p.fat_thickness_m,
                             p.leg_half_depth_m - p.fat_thickness_m, p.leg_half_length_m - 1.0 * _MM)
    return [(fat, "fat"), (soft, "soft_tissue")]
