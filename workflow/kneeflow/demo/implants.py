"""Total knee replacement of the demo knee: bone cuts and implant components in CAD frames.

Every component is built in its own CAD frame (metres) and placed in the world by a 4x4
pose (CAD -> world). CAD frame axes follow the anatomy of this right knee: x towards the
subject's right (lateral), y anterior, z proximal; only the origin and a small rotation
(the surgeon's placement) differ from the world axes.

- Femoral component (CoCr): origin at the centre of the distal cut. The five cuts (distal,
  posterior, anterior with a few degrees of flange divergence, anterior and posterior
  chamfers) are planes at fixed resection depths below the native surface, measured along
  each cut normal in the component frame. The component is the native distal femur outside
  the cut polyhedron (so its articular surface is the native one, a shell of about the
  resection depths, open between the condyles posteriorly like a cruciate-retaining design),
  plus two fixation lugs. The femur is the native femur inside the cut polyhedron minus the lugs.
- Tibial tray (Ti/CoCr): origin at the centre of the tibial cut, z along the cut normal (so the
  tray frame carries the posterior slope). A plate matching the cut outline (inset from the
  cortex, with a posterior cruciate notch), a tapered central stem and two keel fins. The
  tibia is the native tibia below the cut minus stem and fins.
- Tibial insert (UHMWPE): defined in the TRAY's CAD frame (its pose is the tray's pose); a
  block on the tray with two shallow dishes, each positioned so that its closest distance to
  the femoral component is ``tibiofemoral_gap_m``.
- Patellar button (UHMWPE): origin at the centre of its base on the patellar cut, dome towards
  -y (posterior, towards the femur), three pegs into the patella.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from .anatomy import (DemoKneeParameters, box, capsule_between, difference, ellipsoid, hull_of_points,
                      intersection, min_gap, rigid, to_manifold, union)

__all__ = ["FemoralResult", "TibialResult", "PatellarResult", "resect_femur", "resect_tibia",
           "tibial_insert", "resurface_patella", "femoral_cut_planes"]

_MM = 1e-3
_BIG = 0.1   # half-size (m) of the cutting solids in the directions they are not bounded


def _transform(mesh: trimesh.Trimesh, matrix: np.ndarray) -> trimesh.Trimesh:
    out = mesh.copy()
    out.apply_transform(matrix)
    return out


def _largest_body(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, int]:
    """The largest connected body of a mesh and how many bodies it had."""
    bodies = mesh.split(only_watertight=False)
    if len(bodies) <= 1:
        return mesh, len(bodies)
    bodies = sorted(bodies, key=lambda b: -abs(b.volume))
    return bodies[0], len(bodies)


def _hull_points(points) -> trimesh.Trimesh:
    return hull_of_points(points)


def _ring(centre, radius: float, normal_axis: int, n: int = 64) -> np.ndarray:
    """Points of a circle of ``radius`` about ``centre`` perpendicular to a coordinate axis."""
    # half-step phase: no ring vertex lies on the x or y axes or on the keel fins' directions
    t = (np.arange(n) + 0.5) * (2.0 * np.pi / n)
    a, b = [i for i in range(3) if i != normal_axis]
    pts = np.zeros((n, 3))
    pts[:, a] = radius * np.cos(t)
    pts[:, b] = radius * np.sin(t)
    return pts + np.asarray(centre, dtype=float)


# ---------------------------------------------------------------------------------------------
# femur

@dataclass
class FemoralResult:
    femur: trimesh.Trimesh             # resected femur minus lug holes (world)
    component_cad: trimesh.Trimesh     # femoral component (CAD frame)
    pose: np.ndarray                   # CAD -> world
    cut_planes: dict                   # name -> (unit normal, offset) in CAD: n . q <= offset is kept
    cut_polygon_yz: np.ndarray         # (6, 2) profile of the cut polyhedron in CAD (y, z), m
    bodies_dropped: int                # slivers of the cut removed from the component (0 expected)


def femoral_cut_planes(native: trimesh.Trimesh, rotation: np.ndarray, p: DemoKneeParameters):
    """Five cut planes of the femoral component, in the component's CAD frame, and the pose.

    ``rotation`` is the component's orientation in the world (CAD -> world). Returns
    (pose, planes, polygon): planes name -> (unit normal, offset) with n . q <= offset on
    the kept-bone side; polygon the (y, z) profile of the cut polyhedron from the posterior
    cut (top) to the anterior cut (top).
    """
    verts = np.asarray(native.vertices) @ rotation          # native femur in rotated axes
    distal = verts[verts[:, 2] < verts[:, 2].min() + 60.0 * _MM]
    a = np.radians(p.anterior_flange_angle_deg)
    s2 = np.sqrt(0.5)
    normals = {
        "distal": np.array([0.0, 0.0, -1.0]),
        "posterior_chamfer": np.array([0.0, -s2, -s2]),
        "posterior": np.array([0.0, -1.0, 0.0]),
        "anterior": np.array([0.0, np.cos(a), -np.sin(a)]),
        "anterior_chamfer": np.array([0.0, s2, -s2]),
    }
    depth = {"distal": p.femoral_distal_resection_m, "posterior": p.femoral_posterior_resection_m,
             "anterior": p.femoral_anterior_resection_m, "anterior_chamfer": p.femoral_chamfer_resection_m,
             "posterior_chamfer": p.femoral_chamfer_resection_m}
    offsets = {k: float(np.max(distal @ n)) - depth[k] for k, n in normals.items()}

    def meet(k1, k2):
        n1, n2 = normals[k1][1:], normals[k2][1:]
        return np.linalg.solve(np.array([n1, n2]), np.array([offsets[k1], offsets[k2]]))

    b = meet("posterior", "posterior_chamfer")
    c = meet("posterior_chamfer", "distal")
    d = meet("distal", "anterior_chamfer")
    e = meet("anterior_chamfer", "anterior")
    if not (b[1] > c[1] and c[0] < d[0] and e[1] > d[1] and b[0] < c[0] and e[0] > d[0]):
        raise RuntimeError("demo geometry: the femoral chamfer cuts do not cut the corners between "
                           "the distal, anterior and posterior cuts; check the resection depths")
    x_mid = 0.5 * (distal[:, 0].min() + distal[:, 0].max())
    origin = np.array([x_mid, 0.5 * (c[0] + d[0]), -offsets["distal"]])
    pose = rigid(rotation, rotation @ origin)
    planes = {k: (n, offsets[k] - float(n @ origin)) for k, n in normals.items()}
    shift = origin[1:]
    z_top = p.femoral_cut_height_m + 5.0 * _MM   # overlaps the box above (see _cut_solid)

    def at_top(key):   # continue the posterior / anterior cut line up to z_top
        n = normals[key][1:]
        y = (planes[key][1] - n[1] * z_top) / n[0]
        return np.array([y, z_top])

    poly = np.array([b - shift, c - shift, d - shift, e - shift])
    polygon = np.vstack([at_top("posterior"), poly, at_top("anterior")])
    return pose, planes, polygon


def _cut_solid(polygon_yz: np.ndarray, p: DemoKneeParameters) -> trimesh.Trimesh:
    """Kept side of the femoral cuts (CAD): the convex prism of the profile, and everything above."""
    pts = np.vstack([np.column_stack([np.full(len(polygon_yz), x), polygon_yz]) for x in (-_BIG, _BIG)])
    prism = _hull_points(pts)
    above = box((-1.2 * _BIG, -2.0 * _BIG, p.femoral_cut_height_m), (1.2 * _BIG, 2.0 * _BIG, 6.0 * _BIG))
    return union([prism, above], what="femoral cut solid")


def resect_femur(native: trimesh.Trimesh, p: DemoKneeParameters, rotation: np.ndarray,
                 condyle_centres_world: np.ndarray) -> FemoralResult:
    """Five-cut resection of the native femur and the femoral component (CAD) that replaces it."""
    pose, planes, polygon = femoral_cut_planes(native, rotation, p)
    inv = np.linalg.inv(pose)
    native_cad = _transform(native, inv)
    kept_solid = _cut_solid(polygon, p)
    kept = intersection(native_cad, kept_solid, what="resected femur")
    removed = difference(native_cad, kept_solid, what="femoral component shell")
    removed, n_bodies = _largest_body(removed)
    lugs = []
    centres_cad = condyle_centres_world @ inv[:3, :3].T + inv[:3, 3]
    r = p.femoral_lug_radius_m
    for centre in centres_cad:
        x = float(centre[0]) * 0.92
        lugs.append(capsule_between((x, 0.0, -2.0 * _MM), (x, 0.0, p.femoral_lug_length_m - r), r,
                                    sections=48))
    component = union([removed, *lugs], what="femoral component")
    femur_cad = difference(kept, *lugs, what="femoral lug holes")
    femur_cad, _ = _largest_body(femur_cad)
    return FemoralResult(femur=_transform(femur_cad, pose), component_cad=component, pose=pose,
                         cut_planes=planes, cut_polygon_yz=polygon, bodies_dropped=n_bodies - 1)


# ---------------------------------------------------------------------------------------------
# tibia

@dataclass
class TibialResult:
    tibia: trimesh.Trimesh             # resected tibia minus stem and keel (world)
    tray_cad: trimesh.Trimesh          # tibial tray (CAD frame)
    pose: np.ndarray                   # CAD -> world
    outline: object                    # manifold3d.CrossSection of the tray plate (CAD x, y)
    stem_cad: trimesh.Trimesh          # stem and keel fins (CAD frame)


def _manifold_to_trimesh(man) -> trimesh.Trimesh:
    mesh = man.to_mesh()
    out = trimesh.Trimesh(np.asarray(mesh.vert_properties[:, :3], dtype=float),
                          np.asarray(mesh.tri_verts, dtype=np.int64), process=False)
    if not out.is_watertight:
        raise RuntimeError("demo geometry: an extruded outline is not closed")
    return out


def resect_tibia(native: trimesh.Trimesh, p: DemoKneeParameters, rotation: np.ndarray) -> TibialResult:
    """Tibial cut (below the native plateau, posterior slope in ``rotation``) and the tray."""
    from manifold3d import CrossSection, JoinType

    mm = _MM
    centre = np.array([0.0, p.plateau_centre_y_m, p.native_plateau_z_m - p.tibial_resection_m])
    pose = rigid(rotation, centre)
    native_cad = _transform(native, np.linalg.inv(pose))
    section = to_manifold(native_cad).slice(0.0)
    polys = section.to_polygons()
    if not polys:
        raise RuntimeError("demo geometry: the tibial cut misses the tibia")
    # re-centre the tray frame on the centroid of the cut outline
    pts = np.vstack(polys)
    cx, cy = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    pose = rigid(rotation, centre + rotation @ np.array([cx, cy, 0.0]))
    native_cad = _transform(native, np.linalg.inv(pose))
    section = to_manifold(native_cad).slice(0.0)
    outline = section.offset(-p.tray_inset_m, JoinType.Round, 2.0, 96)
    (x0, y0, x1, y1) = outline.bounds()
    notch = CrossSection.circle(p.pcl_notch_radius_m, 64).translate((0.5 * (x0 + x1), y0))
    outline = outline - notch
    plate = _manifold_to_trimesh(outline.extrude(p.tray_thickness_m))
    t = p.tray_thickness_m
    r = p.stem_radius_m
    stem = _hull_points(np.vstack([_ring((0, 0, 0.5 * t), r, 2, 96),
                                   _ring((0, 0, -(p.stem_length_m - 8.0 * mm)), r, 2, 96),
                                   _ring((0, 0, -(p.stem_length_m - 1.0 * mm)), 0.45 * r, 2, 64),
                                   _ring((0, 0, -p.stem_length_m), 0.25 * r, 2, 32)]))
    fins = []
    h = 0.5 * p.keel_fin_thickness_m
    for sign in (-1.0, 1.0):
        ang = np.radians(15.0)
        d = np.array([sign * np.cos(ang), -np.sin(ang), 0.0])   # fins swept slightly posteriorly
        nrm = np.array([-d[1], d[0], 0.0])
        root_top = 2.0 * mm * d + np.array([0, 0, 0.5 * t])
        tip_top = p.keel_fin_half_span_m * d + np.array([0, 0, 0.5 * t])
        root_bottom = 2.0 * mm * d + np.array([0, 0, -p.keel_fin_depth_m])
        tip_bottom = 0.35 * p.keel_fin_half_span_m * d + np.array([0, 0, -p.keel_fin_depth_m])
        corners = [root_top, tip_top, root_bottom, tip_bottom]
        fins.append(_hull_points([c + s * h * nrm for c in corners for s in (-1.0, 1.0)]))
    keel = union([stem, *fins], what="tibial stem and keel")
    tray = union([plate, keel], what="tibial tray")
    below = box((-_BIG, -_BIG, -4.0 * _BIG), (_BIG, _BIG, 0.0))
    resected = intersection(native_cad, below, what="resected tibia")
    tibia_cad = difference(resected, keel, what="tibial stem hole")
    tibia_cad, _ = _largest_body(tibia_cad)
    return TibialResult(tibia=_transform(tibia_cad, pose), tray_cad=tray, pose=pose, outline=outline,
                        stem_cad=keel)


def tibial_insert(p: DemoKneeParameters, tibial: TibialResult, component_world: trimesh.Trimesh,
                  condyles_world: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                  condyle_hulls_world: list[trimesh.Trimesh]) -> tuple[trimesh.Trimesh, dict]:
    """Insert in the tray's CAD frame: a block on the tray with one shallow dish per condyle.

    ``condyles_world``: (centre, semi-axes, rotation) of the native condyle ellipsoids, whose
    surfaces are the component's articular surface; ``condyle_hulls_world`` the convex condyles.
    Each dish is the union of an ellipsoid ``dish_conformity_m`` + ``tibiofemoral_gap_m`` larger
    than its condyle, its bottom ``tibiofemoral_gap_m`` below the condyle's, and of the convex
    condyle dilated by the gap, so the insert is nowhere closer than the gap to the condyles.
    """
    t = p.tray_thickness_m
    blank = _manifold_to_trimesh(tibial.outline.extrude(p.insert_thickness_m))
    blank.apply_translation([0.0, 0.0, t])
    inv = np.linalg.inv(tibial.pose)
    gap = p.tibiofemoral_gap_m
    extra = p.dish_conformity_m
    sphere = trimesh.creation.icosphere(subdivisions=1)
    ball = np.asarray(sphere.vertices)
    # the inscribed polyhedron of the unit sphere comes no closer than this to its centre
    ball_inradius = float(np.min(np.einsum("ij,ij->i", sphere.face_normals, ball[sphere.faces[:, 0]])))
    cutters = []
    for (centre, semi, rot), hull in zip(condyles_world, condyle_hulls_world):
        # the dish bottom is 0.25 mm deeper than the dilated condyle's, so that the two carving
        # surfaces cross instead of touching tangentially (which leaves degenerate slivers)
        dish = ellipsoid(np.asarray(centre) + (extra - 0.25 * _MM) * np.array([0.0, 0.0, 1.0]),
                         np.asarray(semi) + gap + extra,
                         rot, subdivisions=p.subdivisions + 1)
        offsets = (gap / ball_inradius) * ball
        dilated = _hull_points((np.asarray(hull.vertices)[:, None, :] + offsets[None, :, :]).reshape(-1, 3))
        cutters += [_transform(dish, inv), _transform(dilated, inv)]
    insert = difference(blank, *cutters, what="insert dishes")
    insert, _ = _largest_body(insert)
    gap_found = min_gap(_transform(insert, tibial.pose), component_world, search_m=0.02)
    if gap_found < 0.98 * gap:
        raise RuntimeError(f"demo geometry: the insert comes within {gap_found * 1e3:.2f} mm of the "
                           f"femoral component (target {gap * 1e3:.2f} mm)")
    return insert, {"insert_component_gap_m": gap_found}


# ---------------------------------------------------------------------------------------------
# patella

@dataclass
class PatellarResult:
    patella: trimesh.Trimesh           # resected patella minus peg holes (world)
    button_cad: trimesh.Trimesh        # patellar button (CAD frame)
    pose: np.ndarray                   # CAD -> world
    gap_m: float                       # button to femoral component


def resurface_patella(native_centred: trimesh.Trimesh, p: DemoKneeParameters, rotation: np.ndarray,
                      centre_guess: np.ndarray, component_world: trimesh.Trimesh,
                      max_iterations: int = 30, tolerance_m: float = 0.01 * _MM) -> PatellarResult:
    """Resect the patella posteriorly, add a dome button, slide it onto the femoral component.

    ``native_centred`` is the native patella about its centre; ``rotation`` the button's
    orientation (CAD -> world). The whole resurfaced patella is translated along the world y
    axis from ``centre_guess`` (which must clear the femur) until the button's closest distance
    to the femoral component is ``patellofemoral_gap_m``.
    """
    n_post = rotation @ np.array([0.0, -1.0, 0.0])            # button axis, towards the femur
    support = float(np.max(np.asarray(native_centred.vertices) @ n_post))
    origin_local = (support - p.patellar_resection_m) * n_post
    pose_local = rigid(rotation, origin_local)                 # button CAD -> patella-centred frame
    native_cad = _transform(native_centred, np.linalg.inv(pose_local))
    kept = intersection(native_cad, box((-_BIG, 0.0, -_BIG), (_BIG, _BIG, _BIG)), what="resected patella")
    a, h = 0.5 * p.button_diameter_m, p.button_height_m
    radius = (a * a + h * h) / (2.0 * h)
    sphere = ellipsoid((0.0, radius - h, 0.0), (radius, radius, radius), subdivisions=p.subdivisions + 1)
    dome = intersection(sphere, box((-_BIG, -_BIG, -_BIG), (_BIG, 0.0, _BIG)), what="patellar dome")
    pegs = []
    rp = p.button_peg_radius_m
    for ang in (90.0, 210.0, 330.0):
        x, z = 0.55 * a * np.cos(np.radians(ang)), 0.55 * a * np.sin(np.radians(ang))
        pegs.append(capsule_between((x, -1.0 * _MM, z), (x, p.button_peg_length_m - rp, z), rp, sections=48))
    button = union([dome, *pegs], what="patellar button")
    patella_cad = difference(kept, *pegs, what="patellar peg holes")
    centre = np.array(centre_guess, dtype=float)
    g = np.inf
    for _ in range(max_iterations):
        pose = rigid(translation=centre) @ pose_local
        g = min_gap(_transform(button, pose), component_world, search_m=0.05)
        if g >= 0.05 - 1e-9:
            raise RuntimeError("demo geometry: the patella start position is too far from the femur")
        if abs(g - p.patellofemoral_gap_m) <= tolerance_m:
            break
        if g <= 0.0:
            raise RuntimeError("demo geometry: the patella start position overlaps the femoral component")
        centre[1] -= g - p.patellofemoral_gap_m
    pose = rigid(translation=centre) @ pose_local
    return PatellarResult(patella=_transform(patella_cad, pose), button_cad=button, pose=pose, gap_m=g)
