"""Anatomical landmarks and joint frames of the knee from segmented surface meshes.

Inputs are closed meshes of the femur, tibia, patella and fibula (and optionally the placed
femoral component and tibial tray) in one world frame, in metres, in **any orientation**: the
axes of a CT can be oblique, so nothing here assumes that the world axes are anatomical. Every
direction is derived from the geometry, which makes the result covariant: rotating and moving
all meshes rotates and moves every landmark and frame the same way.

Method
------
1. **Long axes** -- the axis of least principal inertia of the femur and of the tibia (the solid
   for closed meshes). The *knee end* of the femur is the end nearest the tibia, and that of the
   tibia the end nearest the femur; superior (+Y) points from the knee end to the far end of the
   femur, and from the far end to the knee end of the tibia.
2. **Rough anatomical directions** -- anterior is the direction from the distal femur to the
   patella centroid, perpendicular to the femoral long axis; +Z (to the subject's right, the
   OpenSim convention for both sides) is then ``X x Y`` of that right-handed frame. The fibula,
   lateral to the tibia, checks the ``side``: lateral is +Z for a right knee and -Z for a left
   one, and a disagreement is an :class:`~kneeflow.errors.InputError` (wrong side or mirrored
   meshes). (Only the sign of the fibula direction is used, because the fibula is
   postero-lateral.)
3. **Flexion axis (cylinder fit)** -- following the cylindrical-axis description of the
   posterior femoral condyles (Eckhoff DG et al. 2005, J Bone Joint Surg Am 87-A Suppl 2:71;
   Kurosawa H et al. 1985, J Biomech 18:487, who fitted spheres/circles to the posterior
   condyles), a single cylinder is fitted (scipy ``least_squares``: axis direction, axis point,
   radius) to the posterior-condyle surface: the vertices within ``CONDYLE_WINDOW_M`` (30 mm) of
   the distal-most point, posterior to the distal centroid, whose normals point posteriorly and
   not mediolaterally, and whose normal ray leaves the mesh freely (outer surface only: this
   drops the inner box and pegs of a femoral component). The femoral component replaces the
   condyles when it is given and is then used instead of the bone. The fit starts from the rough ML axis and a sagittal circle fit,
   uses a robust (soft-L1) loss, then drops residuals beyond ``CONDYLE_OUTLIER_SIGMAS`` robust
   SDs and refits by ordinary least squares.
4. **Epicondyles** -- the most medial and most lateral vertices of the distal femur bone (within
   ``EPICONDYLE_WINDOW_M`` of its distal-most point) along the cylinder axis.
5. **Knee centre** -- the point of the cylinder axis midway between the projections of the two
   epicondyles onto it.
6. **Tibial plateau** -- the upward-facing faces (normal within ``PLATEAU_MAX_TILT_DEG`` of the
   tibial long axis) within ``PLATEAU_WINDOW_M`` of the proximal-most point of the tibia, or of
   the tibial tray when given (its top replaces the plateau), that are not covered by other
   faces of the same mesh (same occlusion test as for the condyles; this drops e.g. the lower
   part of a tray made of stacked solids). An area-weighted least-squares
   plane gives the centre (area-weighted centroid) and normal (oriented superior); the in-plane
   major axis of the same faces is the plateau's mediolateral direction.
7. **Frames** (4x4, columns X, Y, Z, origin; X anterior, Y superior, Z right; Grood ES & Suntay
   WJ 1983, A joint coordinate system for the clinical description of three-dimensional motions:
   application to the knee, J Biomech Eng 105:136-144): femur: Z = cylinder axis (pointing
   right), Y = femoral long axis orthogonalised to Z, X = Y x Z, origin = knee centre. Tibia:
   Y = tibial long axis (superior), Z = plateau ML direction orthogonalised to Y (pointing
   right), X = Y x Z, origin = plateau centre. The Grood & Suntay flexion axis is the femoral Z
   and the internal-external rotation axis the tibial Y.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from ..errors import InputError

__all__ = ["KneeLandmarks", "knee_landmarks"]

#: Posterior condyle surface used for the cylinder fit: height above the distal-most point (m).
CONDYLE_WINDOW_M = 0.030
#: Minimum posterior component of a condyle-surface normal (cos 70 deg: normals within 70 deg of
#: posterior in the sagittal sense).
CONDYLE_MIN_POSTERIOR = float(np.cos(np.radians(70.0)))
#: Maximum mediolateral component of a condyle-surface normal (excludes condyle side walls and the
#: intercondylar notch walls).
CONDYLE_MAX_ML = float(np.sin(np.radians(40.0)))
#: Occlusion test of condyle points (outer surface only): ray marched along the normal.
OCCLUSION_START_M = 1.5e-3
OCCLUSION_STEP_M = 1.0e-3
OCCLUSION_REACH_M = 0.040
OCCLUSION_RADIUS_M = 1.0e-3
OCCLUSION_DENSITY_PER_M2 = 2.0e6
OCCLUSION_MAX_SAMPLES = 400_000
#: Robust SDs beyond which a condyle point is dropped before the final least-squares fit.
CONDYLE_OUTLIER_SIGMAS = 3.0
#: Soft-L1 scale of the robust cylinder fit (m).
CONDYLE_ROBUST_SCALE_M = 0.5e-3
#: Distal femur searched for the epicondyles: height above the distal-most bone point (m).
EPICONDYLE_WINDOW_M = 0.050
#: Distal femur used as the reference for the patella direction (m).
DISTAL_FEMUR_WINDOW_M = 0.060
#: Proximal tibia (or tray) searched for the plateau: depth below its proximal-most point (m).
PLATEAU_WINDOW_M = 0.020
PLATEAU_WINDOW_TRAY_M = 0.012
#: Largest angle between a plateau face normal and the tibial long axis (deg).
PLATEAU_MAX_TILT_DEG = 35.0
#: Ends of a bone for the knee-end test: fraction of its length at each extreme.
END_FRACTION = 0.1
#: Smallest offset (m) of the patella from the femoral axis / fibula from the tibial axis that
#: still defines a direction.
MIN_OFFSET_M = 2e-3


@dataclass
class KneeLandmarks:
    """Knee landmarks and joint frames in the world frame of the input meshes (metres).

    ``femur_frame`` / ``tibia_frame``: 4x4, columns X (anterior), Y (superior), Z (to the
    subject's right, for both sides), origin; the femur frame's origin is ``knee_centre`` and
    its Z the condyle axis, the tibia frame's origin ``tibial_plateau_centre`` and its Y the tibial
    long axis. ``condyle_axis_point`` is the point of the fitted cylinder axis nearest the centroid
    of the fitted points; ``condyle_axis_direction`` is unit and points to the subject's right;
    ``condyle_radius_m`` / ``condyle_fit_rms_m`` are the cylinder radius and the area-weighted RMS
    radial residual of the inlier points. ``tibial_plateau_normal`` is unit and points superior.
    """

    side: str
    femur_frame: np.ndarray
    tibia_frame: np.ndarray
    condyle_axis_point: np.ndarray
    condyle_axis_direction: np.ndarray
    condyle_radius_m: float
    condyle_fit_rms_m: float
    medial_epicondyle: np.ndarray
    lateral_epicondyle: np.ndarray
    knee_centre: np.ndarray
    tibial_plateau_centre: np.ndarray
    tibial_plateau_normal: np.ndarray

    def transformed(self, transform: np.ndarray) -> "KneeLandmarks":
        """The same landmarks after a rigid (proper, det +1) ``transform`` (4x4) of the world frame."""
        t = np.asarray(transform, dtype=float)
        rot, off = t[:3, :3], t[:3, 3]

        def point(p):
            return rot @ p + off

        return KneeLandmarks(
            side=self.side, femur_frame=t @ self.femur_frame, tibia_frame=t @ self.tibia_frame,
            condyle_axis_point=point(self.condyle_axis_point),
            condyle_axis_direction=rot @ self.condyle_axis_direction,
            condyle_radius_m=self.condyle_radius_m, condyle_fit_rms_m=self.condyle_fit_rms_m,
            medial_epicondyle=point(self.medial_epicondyle),
            lateral_epicondyle=point(self.lateral_epicondyle),
            knee_centre=point(self.knee_centre),
            tibial_plateau_centre=point(self.tibial_plateau_centre),
            tibial_plateau_normal=rot @ self.tibial_plateau_normal)

    def to_dict(self) -> dict:
        """JSON-ready dictionary: lengths in metres, directions unit vectors, frames 4x4 row-major."""

        def arr(a):
            return [float(x) for x in np.ravel(a)]

        def frame(f):
            return [[float(x) for x in row] for row in np.asarray(f)]

        return {
            "units": "lengths in metres (world frame of the input meshes); directions are unit "
                     "vectors; frames are 4x4 homogeneous matrices (row-major) whose columns are "
                     "the X, Y, Z axes and the origin in world coordinates",
            "convention": "OpenSim body-frame axes: X anterior, Y superior, Z to the subject's "
                          "right (for both sides); joint coordinate system after Grood & Suntay "
                          "1983, J Biomech Eng 105:136",
            "side": self.side,
            "femur_frame": {"matrix": frame(self.femur_frame),
                            "description": "origin knee centre; Z condyle (flexion) axis pointing "
                                           "right; Y femoral long axis orthogonalised; X = Y x Z"},
            "tibia_frame": {"matrix": frame(self.tibia_frame),
                            "description": "origin tibial plateau centre; Y tibial long axis "
                                           "(superior); Z plateau mediolateral direction "
                                           "orthogonalised, pointing right; X = Y x Z"},
            "condyle_axis": {"point_m": arr(self.condyle_axis_point),
                             "direction": arr(self.condyle_axis_direction),
                             "radius_m": float(self.condyle_radius_m),
                             "fit_rms_m": float(self.condyle_fit_rms_m),
                             "description": "axis of the cylinder fitted to the posterior "
                                            "condyles (direction points to the subject's right)"},
            "medial_epicondyle_m": {"point": arr(self.medial_epicondyle),
                                    "description": "most medial point of the distal femur along "
                                                   "the condyle axis"},
            "lateral_epicondyle_m": {"point": arr(self.lateral_epicondyle),
                                     "description": "most lateral point of the distal femur along "
                                                    "the condyle axis"},
            "knee_centre_m": {"point": arr(self.knee_centre),
                              "description": "point of the condyle axis midway between the "
                                             "projections of the epicondyles"},
            "tibial_plateau": {"centre_m": arr(self.tibial_plateau_centre),
                               "normal": arr(self.tibial_plateau_normal),
                               "description": "area-weighted plane fit to the upward-facing "
                                              "proximal tibia (or tibial tray top); normal "
                                              "points superior"},
        }


# ----------------------------------------------------------------------------- helpers

def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _perp(v: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Component of ``v`` perpendicular to unit ``axis``."""
    return v - np.dot(v, axis) * axis


def _check_mesh(mesh, field: str, required: bool = True) -> trimesh.Trimesh | None:
    if mesh is None and not required:
        return None
    if not isinstance(mesh, trimesh.Trimesh):
        raise InputError(None, field, "a trimesh.Trimesh surface mesh in metres",
                         type(mesh).__name__)
    if len(mesh.faces) < 4 or not np.isfinite(mesh.vertices).all() or float(mesh.area) <= 0:
        raise InputError(None, field, "a non-degenerate triangle mesh with finite vertices",
                         f"{len(mesh.faces)} faces")
    return mesh


def _centroid_and_axes(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and principal axes of inertia (columns, ascending moments).

    Uses the solid for closed meshes (either winding) and the surface (thin shell) otherwise.
    """
    if mesh.is_watertight and abs(float(mesh.volume)) > 0.0:
        props = trimesh.triangles.mass_properties(mesh.triangles, crosses=mesh.triangles_cross)
        centre = np.asarray(props["center_mass"], dtype=float)
        inertia = np.asarray(props["inertia"], dtype=float) * np.sign(props["volume"])
    else:
        areas = mesh.area_faces
        cents = mesh.triangles_center
        centre = (areas[:, None] * cents).sum(0) / areas.sum()
        d = cents - centre
        cov = np.einsum("n,ni,nj->ij", areas, d, d) / areas.sum()
        inertia = np.trace(cov) * np.eye(3) - cov
    _, vectors = np.linalg.eigh(inertia)
    return centre, vectors


def _outward_face_normals(mesh: trimesh.Trimesh) -> np.ndarray:
    """Face normals, flipped when a closed mesh is wound inside out."""
    normals = np.asarray(mesh.face_normals, dtype=float)
    if mesh.is_watertight and float(mesh.volume) < 0:
        normals = -normals
    return normals


def _outward_vertex_normals(mesh: trimesh.Trimesh) -> np.ndarray:
    normals = np.asarray(mesh.vertex_normals, dtype=float)
    if mesh.is_watertight and float(mesh.volume) < 0:
        normals = -normals
    return normals


def _area_centroid(mesh: trimesh.Trimesh, mask: np.ndarray | None = None) -> np.ndarray:
    areas = mesh.area_faces if mask is None else mesh.area_faces[mask]
    cents = mesh.triangles_center if mask is None else mesh.triangles_center[mask]
    return (areas[:, None] * cents).sum(0) / areas.sum()


def _long_axis(bone: trimesh.Trimesh, neighbour: trimesh.Trimesh, field: str):
    """Least-inertia axis of ``bone`` oriented from its end nearest ``neighbour`` to its far end.

    Returns (unit axis, centroid, knee-end point)."""
    centre, axes = _centroid_and_axes(bone)
    axis = axes[:, 0]
    s = (bone.vertices - centre) @ axis
    length = s.max() - s.min()
    tree = cKDTree(neighbour.vertices)
    ends = []
    for mask in (s >= s.max() - END_FRACTION * length, s <= s.min() + END_FRACTION * length):
        pts = bone.vertices[mask]
        ends.append((float(tree.query(pts, k=1)[0].min()), pts.mean(axis=0)))
    (d_plus, end_plus), (d_minus, end_minus) = ends
    if np.isclose(d_plus, d_minus, rtol=1e-3, atol=1e-4):
        raise InputError(None, field, "a long bone with one end nearer the knee than the other",
                         f"both ends {d_plus * 1e3:.1f} mm from the neighbouring bone")
    if d_plus < d_minus:  # the + end is the knee end: superior points the other way
        return -axis, centre, end_plus
    return axis, centre, end_minus


def _surface_sample(mesh: trimesh.Trimesh, faces: np.ndarray, density_per_m2: float) -> np.ndarray:
    """Deterministic area-uniform points on the given faces (barycentric, fixed seed: covariant)."""
    areas = mesh.area_faces[faces]
    count = int(min(max(areas.sum() * density_per_m2, 1.0), OCCLUSION_MAX_SAMPLES))
    rng = np.random.default_rng(0)
    cdf = np.cumsum(areas)
    pick = np.minimum(np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right"), len(areas) - 1)
    uv = rng.random((count, 2))
    flip = uv.sum(axis=1) > 1.0
    uv[flip] = 1.0 - uv[flip]
    tri = mesh.vertices[mesh.faces[faces[pick]]]
    return tri[:, 0] + uv[:, :1] * (tri[:, 1] - tri[:, 0]) + uv[:, 1:] * (tri[:, 2] - tri[:, 0])


def _unoccluded(mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray,
                face_mask: np.ndarray, reach: float = None) -> np.ndarray:
    """True where the ray from a surface point along its outward normal leaves the mesh freely.

    Keeps the outer surface and drops inner faces that happen to face the wanted way (e.g. the
    fixation pegs and box of a femoral component, or the lower of two stacked tray parts): the
    ray is marched in ``OCCLUSION_STEP_M`` steps from ``OCCLUSION_START_M`` to ``reach``
    (default ``OCCLUSION_REACH_M``), and it is occluded when a dense surface sample of the faces
    in ``face_mask`` lies within ``OCCLUSION_RADIUS_M`` of it.
    """
    reach = OCCLUSION_REACH_M if reach is None else reach
    faces = np.flatnonzero(face_mask)
    sample = np.vstack([_surface_sample(mesh, faces, OCCLUSION_DENSITY_PER_M2),
                        mesh.vertices[np.unique(mesh.faces[faces])]])
    tree = cKDTree(sample)
    steps = np.arange(OCCLUSION_START_M, reach + 1e-12, OCCLUSION_STEP_M)
    probes = points[:, None, :] + steps[None, :, None] * normals[:, None, :]
    counts = tree.query_ball_point(probes.reshape(-1, 3), r=OCCLUSION_RADIUS_M, return_length=True)
    return counts.reshape(len(points), len(steps)).sum(axis=1) == 0


def _fit_circle_2d(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic (Kasa) circle fit: centre and radius."""
    a = np.column_stack([2 * xy, np.ones(len(xy))])
    b = (xy ** 2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    centre = sol[:2]
    return centre, float(np.sqrt(max(sol[2] + centre @ centre, 0.0)))


def _fit_cylinder(points: np.ndarray, weights: np.ndarray, x0: np.ndarray, y0: np.ndarray,
                  z0: np.ndarray, field: str):
    """Least-squares cylinder; start axis ``z0`` (rough ML), in the frame (x0, y0, z0).

    Parameters: tilt of the axis (a, b: d = unit(z0 + a x0 + b y0)), axis point in the plane
    through the point centroid perpendicular to z0 (u, v), radius. Returns (point, direction,
    radius, rms, inlier mask).
    """
    origin = points.mean(axis=0)
    rel = points - origin
    local = np.column_stack([rel @ x0, rel @ y0])
    c2, r0 = _fit_circle_2d(local)
    sw = np.sqrt(weights / weights.mean())

    def geometry(p):
        d = _unit(z0 + p[0] * x0 + p[1] * y0)
        c = origin + p[2] * x0 + p[3] * y0
        return c, d

    def residuals(p, pts, w):
        c, d = geometry(p)
        v = pts - c
        dist = np.linalg.norm(v - np.outer(v @ d, d), axis=1)
        return w * (dist - p[4])

    p0 = np.array([0.0, 0.0, c2[0], c2[1], r0])
    tight = dict(xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=2000, x_scale="jac")
    fit = least_squares(residuals, p0, args=(points, sw), loss="soft_l1",
                        f_scale=CONDYLE_ROBUST_SCALE_M, **tight)
    res = residuals(fit.x, points, np.ones(len(points)))
    sigma = 1.4826 * np.median(np.abs(res - np.median(res)))
    inliers = np.abs(res) <= CONDYLE_OUTLIER_SIGMAS * max(sigma, 1e-5)
    if inliers.sum() < 20:
        raise InputError(None, field, "a posterior condyle surface that a cylinder fits",
                         f"only {int(inliers.sum())} points within {CONDYLE_OUTLIER_SIGMAS} SD")
    fit = least_squares(residuals, fit.x, args=(points[inliers], sw[inliers]), **tight)
    c, d = geometry(fit.x)
    centroid = points[inliers].mean(axis=0)
    c = c + np.dot(centroid - c, d) * d  # the axis point nearest the centroid of the fitted points
    res = residuals(fit.x, points[inliers], np.ones(int(inliers.sum())))
    rms = float(np.sqrt(np.average(res ** 2, weights=weights[inliers])))
    return c, d, float(abs(fit.x[4])), rms, inliers


# ----------------------------------------------------------------------------- API

def knee_landmarks(femur: trimesh.Trimesh, tibia: trimesh.Trimesh, patella: trimesh.Trimesh,
                   fibula: trimesh.Trimesh, side: str, femoral_component: trimesh.Trimesh | None = None,
                   tibial_tray: trimesh.Trimesh | None = None) -> KneeLandmarks:
    """Landmarks and femur/tibia frames of one knee (see the module docstring for the method).

    All meshes in one world frame, metres, any orientation. ``side`` is 'right' or 'left'. When
    given, ``femoral_component`` replaces the femoral condyles in the cylinder fit and
    ``tibial_tray`` replaces the tibial plateau.
    """
    femur = _check_mesh(femur, "femur")
    tibia = _check_mesh(tibia, "tibia")
    patella = _check_mesh(patella, "patella")
    fibula = _check_mesh(fibula, "fibula")
    femoral_component = _check_mesh(femoral_component, "femoral_component", required=False)
    tibial_tray = _check_mesh(tibial_tray, "tibial_tray", required=False)
    side_norm = str(side).strip().lower() if isinstance(side, str) else None
    if side_norm in ("r", "right"):
        side_norm = "right"
    elif side_norm in ("l", "left"):
        side_norm = "left"
    else:
        raise InputError(None, "side", "'right' or 'left'", repr(side))

    # 1. long axes
    y_fem, _, _ = _long_axis(femur, tibia, "femur")
    y_tib = -_long_axis(tibia, femur, "tibia")[0]  # the tibia's knee end is its superior end

    # 2. rough anatomical directions
    h_fem = femur.vertices @ y_fem
    distal_mask = femur.triangles_center @ y_fem <= h_fem.min() + DISTAL_FEMUR_WINDOW_M
    distal_centre = _area_centroid(femur, distal_mask)
    to_patella = _perp(_centroid_and_axes(patella)[0] - distal_centre, y_fem)
    if np.linalg.norm(to_patella) < MIN_OFFSET_M:
        raise InputError(None, "patella", "a patella anterior to the distal femur",
                         f"patella centroid {np.linalg.norm(to_patella) * 1e3:.1f} mm from the "
                         "femoral axis")
    x_rough = _unit(to_patella)
    z_rough = np.cross(x_rough, y_fem)  # right-handed: X x Y = Z (to the subject's right)
    tib_centre = _centroid_and_axes(tibia)[0]
    to_fibula = _perp(_centroid_and_axes(fibula)[0] - tib_centre, y_tib)
    if np.linalg.norm(to_fibula) < MIN_OFFSET_M:
        raise InputError(None, "fibula", "a fibula lateral to the tibia",
                         f"fibula centroid {np.linalg.norm(to_fibula) * 1e3:.1f} mm from the "
                         "tibial axis")
    lateral_is_right = float(np.dot(to_fibula, z_rough)) > 0
    if lateral_is_right != (side_norm == "right"):
        found = "right" if lateral_is_right else "left"
        raise InputError(None, "side", f"the side of the meshes ('{found}': the fibula lies to the "
                         f"subject's {found} of the tibia when anterior is towards the patella)",
                         repr(side))

    # 3. cylinder fit to the posterior condyles
    condyles = femoral_component if femoral_component is not None else femur
    field = "femoral_component" if femoral_component is not None else "femur"
    verts = np.asarray(condyles.vertices, dtype=float)
    vnorm = _outward_vertex_normals(condyles)
    height = verts @ y_fem
    window = height <= height.min() + CONDYLE_WINDOW_M
    window_faces = condyles.triangles_center @ y_fem <= height.min() + CONDYLE_WINDOW_M
    ap_ref = _area_centroid(condyles, window_faces) @ x_rough
    select = (window & (verts @ x_rough < ap_ref)
              & (vnorm @ -x_rough > CONDYLE_MIN_POSTERIOR)
              & (np.abs(vnorm @ z_rough) < CONDYLE_MAX_ML))
    near = condyles.triangles_center @ y_fem <= height.min() + CONDYLE_WINDOW_M + OCCLUSION_REACH_M
    select[select] = _unoccluded(condyles, verts[select], vnorm[select], near)
    if select.sum() < 50:
        raise InputError(None, field, "a distal femur with posterior condyles (posterior-facing "
                         f"surface within {CONDYLE_WINDOW_M * 1e3:.0f} mm of its distal end)",
                         f"{int(select.sum())} posterior-facing vertices")
    vertex_area = np.bincount(condyles.faces.ravel(), weights=np.repeat(condyles.area_faces / 3, 3),
                              minlength=len(verts))
    y_perp = _unit(_perp(y_fem, z_rough))
    axis_point, axis_dir, radius, rms, _ = _fit_cylinder(
        verts[select], vertex_area[select], np.cross(y_perp, z_rough), y_perp, z_rough, field)
    if np.dot(axis_dir, z_rough) < 0:
        axis_dir = -axis_dir

    # 4. epicondyles (bone, distal region), 5. knee centre
    epi_mask = h_fem <= h_fem.min() + EPICONDYLE_WINDOW_M
    epi_pts = femur.vertices[epi_mask]
    along = epi_pts @ axis_dir
    right_pt, left_pt = epi_pts[np.argmax(along)], epi_pts[np.argmin(along)]
    lateral, medial = (right_pt, left_pt) if side_norm == "right" else (left_pt, right_pt)
    mid = 0.5 * (lateral + medial)
    knee_centre = axis_point + np.dot(mid - axis_point, axis_dir) * axis_dir

    # 6. tibial plateau
    top = tibial_tray if tibial_tray is not None else tibia
    depth = PLATEAU_WINDOW_TRAY_M if tibial_tray is not None else PLATEAU_WINDOW_M
    fn = _outward_face_normals(top)
    fc = top.triangles_center
    h_top = top.vertices @ y_tib
    near = fc @ y_tib >= h_top.max() - depth - OCCLUSION_START_M
    up = near & (fn @ y_tib > np.cos(np.radians(PLATEAU_MAX_TILT_DEG)))
    up[up] = _unoccluded(top, fc[up], fn[up], near, reach=depth + OCCLUSION_START_M)
    if up.sum() < 10:
        raise InputError(None, "tibial_tray" if tibial_tray is not None else "tibia",
                         "a proximal surface facing superiorly", f"{int(up.sum())} faces")
    areas = top.area_faces[up]
    plateau_centre = (areas[:, None] * fc[up]).sum(0) / areas.sum()
    d = fc[up] - plateau_centre
    cov = np.einsum("n,ni,nj->ij", areas, d, d) / areas.sum()
    _, evec = np.linalg.eigh(cov)
    plateau_normal = evec[:, 0] if np.dot(evec[:, 0], y_tib) > 0 else -evec[:, 0]
    ml = evec[:, 2]
    z_tib = _unit(_perp(ml, y_tib))
    if np.dot(z_tib, axis_dir) < 0:
        z_tib = -z_tib

    # 7. frames
    femur_frame = _frame(_unit(_perp(y_fem, axis_dir)), axis_dir, knee_centre)
    tibia_frame = _frame(y_tib, z_tib, plateau_centre)
    return KneeLandmarks(side=side_norm, femur_frame=femur_frame, tibia_frame=tibia_frame,
                         condyle_axis_point=axis_point, condyle_axis_direction=axis_dir,
                         condyle_radius_m=radius, condyle_fit_rms_m=rms,
                         medial_epicondyle=np.array(medial, dtype=float),
                         lateral_epicondyle=np.array(lateral, dtype=float), knee_centre=knee_centre,
                         tibial_plateau_centre=plateau_centre, tibial_plateau_normal=plateau_normal)


def _frame(y: np.ndarray, z: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """4x4 frame from unit Y and unit Z (perpendicular): X = Y x Z."""
    frame = np.eye(4)
    frame[:3, 0] = np.cross(y, z)
    frame[:3, 1] = y
    frame[:3, 2] = z
    frame[:3, 3] = origin
    return frame
