"""Secondary knee coordinates as functions of knee flexion (a kinematic coupling).

In OpenSim-JAM models (``DM.osim``, ``lenhart2015.osim``) the quadriceps insert on the patella,
which has its own 6-DOF joint ``pf_<side>`` relative to the femur. Locked at its default pose the
patella gives the quadriceps no knee moment arm at all, so the musculoskeletal stage moves the
patellofemoral coordinates (and the five tibiofemoral secondary coordinates) as functions of knee
flexion. This module holds such a coupling (:class:`SecondaryCoupling`), reads a user table
(:func:`coupling_from_table`) and, until the knee-model stage provides one from its equilibrium
solution, derives one from the model's geometry (:func:`derive_patellofemoral_coupling`).

Table format (CSV, one header row, no index column)::

    knee_flex_r,knee_add_r,knee_rot_r,knee_tx_r,knee_ty_r,knee_tz_r,pf_flex_r,...
    -0.174532925,-0.0715101188,...

The first column is the flexion coordinate (radians, strictly increasing); every other column is
one coordinate of the model, named as in the ``.osim`` file, in the model's units: radians for
rotational coordinates, metres for translational ones. Lines starting with ``#`` are comments.
Between the rows each coordinate is a natural cubic spline of flexion (C2, zero curvature at the
ends); beyond the first and last rows it continues linearly with the end slope (so value, slope and
curvature stay continuous). ``derivative`` gives dq/dflex of the same spline.

Derivation (:func:`derive_patellofemoral_coupling`), a quasi-static sagittal-plane model of the
patella as a three-force member (van Eijden TMGJ, Kouwenhoven E, Verburg J, Weijs WA (1986) A
mathematical model of the patellofemoral joint. J Biomech 19:219-229; the same conditions as
Yamaguchi GT, Zajac FE (1989) J Biomech 22:1-10):

* The tibiofemoral secondary coordinates stay at their model defaults (the knee-model stage will
  replace them); ``pf_rot``, ``pf_tilt`` and ``pf_tz`` stay at their defaults too.
* For each flexion angle the three sagittal patellofemoral coordinates ``pf_flex``, ``pf_tx``,
  ``pf_ty`` solve three conditions (all residuals in metres):

  1. *inextensible patellar tendon*: the length of the tendon's resultant line (centroid of the
     strands' patellar attachments to the centroid of their tibial attachments) equals its value
     at the default pose;
  2. *contact with the trochlea*: the soft minimum (log-sum-exp, temperature ``softmin_mm``) of
     the signed distances from the patellar contact-mesh vertices to the femoral contact surface
     equals its value at the default pose (or a given ``gap_m``). Signed distances are exact
     point-to-triangle distances (:class:`~kneeflow.geometry.SurfaceQuery`), positive on the side
     the femoral surface normals face (oriented so that the default-pose patella is outside);
  3. *three-force equilibrium*: the quadriceps resultant (unit force along the mean line of
     action of the quadriceps at their patellar insertions, weighted by maximum isometric force,
     each line leaving the insertion toward the previous path point or, when the straight line
     would cut one of its femoral wrap cylinders, along the tangent to it), the patellar-tendon
     force (along the resultant line) and the contact force (along the mean contact normal at the
     mean contact point, both weighted as the soft minimum) have zero moment about the contact
     point in the femur's sagittal (x-y) plane, with the tendon force taken from the force balance
     tangent to the contact. Equivalently, the three lines of action are concurrent.

  Solved with ``scipy.optimize.least_squares`` (Levenberg-Marquardt), starting from the default
  pose at the model's default flexion, then warm-started from the neighbouring angle (linearly
  extrapolated from the two previous solutions) up and down the grid. An angle whose residual
  stays above ``tol_m`` raises :class:`~kneeflow.errors.InputError` naming the angle and the
  residuals; per-angle residuals, tendon length, minimum signed distance and the force ratios
  F_tendon/F_quadriceps and F_contact/F_quadriceps are kept in ``coupling.diagnostics``.

Details and assumptions: the quadriceps' previous path points on other bodies than the femur
(rectus femoris on the pelvis) are placed at the model's default hip coordinates; wrap cylinders
on the femur whose axis is the femoral z axis are used in the sagittal projection (the tangent
from the insertion, on the side of the cylinder's quadrant), other wrap objects are ignored (and
listed in ``diagnostics["notes"]``). The soft minimum keeps the residual smooth where the nearest
patellar point changes; with ``softmin_mm = 0.03`` the true minimum stays within about 0.05 mm of
its target on DM. Only the patellar points within 12 ``softmin_mm`` (+ ``margin_mm``) of the
nearest take part (farther ones weigh less than exp(-12)); their candidate triangles are kept
while the patella moves less than ``margin_mm / 2`` (each solution is then checked with fresh
searches).
"""

from __future__ import annotations

import csv
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .kinematics import (body_transforms, coordinate_values, joint_transform, path_point_positions,
                         rigid_inverse)
from .osim import OsimModel

__all__ = ["SecondaryCoupling", "coupling_from_table", "derive_patellofemoral_coupling",
           "TIBIOFEMORAL_SECONDARY", "PATELLOFEMORAL"]

TIBIOFEMORAL_SECONDARY = ("knee_add", "knee_rot", "knee_tx", "knee_ty", "knee_tz")
PATELLOFEMORAL = ("pf_flex", "pf_rot", "pf_tilt", "pf_tx", "pf_ty", "pf_tz")
_SOLVED = ("pf_flex", "pf_tx", "pf_ty")


# --------------------------------------------------------------------------------------------
# the coupling
# --------------------------------------------------------------------------------------------

def _natural_spline_moments(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Second derivatives at the knots of the natural cubic spline through (x, y); y (n, m)."""
    n = len(x)
    M = np.zeros_like(y)
    if n < 3:
        return M
    h = np.diff(x)
    A = np.zeros((n - 2, n - 2))
    i = np.arange(n - 2)
    A[i, i] = 2.0 * (h[:-1] + h[1:])
    A[i[1:], i[1:] - 1] = h[1:-1]
    A[i[:-1], i[:-1] + 1] = h[1:-1]
    slopes = np.diff(y, axis=0) / h[:, None]
    rhs = 6.0 * (slopes[1:] - slopes[:-1])
    M[1:-1] = np.linalg.solve(A, rhs)
    return M


@dataclass
class SecondaryCoupling:
    """Secondary coordinates tabulated over knee flexion; a natural cubic spline between rows.

    ``flexion`` (n,) rad, strictly increasing; ``values`` maps each coupled coordinate name to its
    (n,) table (rad or m). ``source`` says how the table was made (``"table: <path>"`` or
    ``"derived: ..."``); ``diagnostics`` holds per-angle solver results of a derived coupling (not
    written to CSV).
    """

    flexion: np.ndarray
    values: dict[str, np.ndarray]
    source: str = ""
    flexion_coordinate: str = "knee_flex_r"
    diagnostics: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        self.flexion = np.asarray(self.flexion, dtype=float).reshape(-1)
        self.values = {str(k): np.asarray(v, dtype=float).reshape(-1) for k, v in self.values.items()}
        where = self.source[len("table: "):] if self.source.startswith("table: ") else None
        if self.flexion.size < 2:
            raise InputError(where, self.flexion_coordinate, "at least 2 flexion values",
                             str(self.flexion.size))
        if not np.all(np.isfinite(self.flexion)) or np.any(np.diff(self.flexion) <= 0):
            raise InputError(where, self.flexion_coordinate,
                             "finite, strictly increasing flexion values (rad)",
                             np.array2string(self.flexion, precision=4, threshold=8))
        if self.flexion_coordinate in self.values:
            raise InputError(where, self.flexion_coordinate,
                             "the flexion coordinate only as the first column",
                             "it also among the coupled coordinates")
        for name, v in self.values.items():
            if v.shape != self.flexion.shape:
                raise InputError(where, name, f"{self.flexion.size} values (one per flexion row)",
                                 str(v.size))
            if not np.all(np.isfinite(v)):
                raise InputError(where, name, "finite numbers", "NaN or infinity")
        self._y = (np.column_stack([self.values[k] for k in self.values]) if self.values
                   else np.zeros((self.flexion.size, 0)))
        self._M = _natural_spline_moments(self.flexion, self._y)

    # ---- evaluation --------------------------------------------------------------------------
    @property
    def coordinates(self) -> list[str]:
        """The coupled coordinate names (the flexion coordinate excluded)."""
        return list(self.values)

    @property
    def range(self) -> tuple[float, float]:
        """Flexion range (rad) of the table; outside it the coupling extrapolates linearly."""
        return float(self.flexion[0]), float(self.flexion[-1])

    def _spline(self, flex, order: int) -> np.ndarray:
        """Value (order 0), first or second derivative of every column: (n_points, n_coords)."""
        x, y, M = self.flexion, self._y, self._M
        t = np.asarray(flex, dtype=float).reshape(-1)
        k = np.clip(np.searchsorted(x, t, side="right") - 1, 0, len(x) - 2)
        h = (x[k + 1] - x[k])[:, None]
        a = (x[k + 1][:, None] - t[:, None]) / h      # weight of the left knot
        b = 1.0 - a
        yl, yr, Ml, Mr = y[k], y[k + 1], M[k], M[k + 1]
        if order == 0:
            out = a * yl + b * yr + ((a ** 3 - a) * Ml + (b ** 3 - b) * Mr) * h * h / 6.0
        elif order == 1:
            out = (yr - yl) / h + ((1 - 3 * a ** 2) * Ml + (3 * b ** 2 - 1) * Mr) * h / 6.0
        elif order == 2:
            out = a * Ml + b * Mr
        else:
            raise ValueError("order must be 0, 1 or 2")
        # linear continuation beyond the table (natural spline: zero curvature at the ends)
        lo, hi = t < x[0], t > x[-1]
        if lo.any() or hi.any():
            h0, h1 = x[1] - x[0], x[-1] - x[-2]
            s0 = (y[1] - y[0]) / h0 - (2 * M[0] + M[1]) * h0 / 6.0
            s1 = (y[-1] - y[-2]) / h1 + (M[-2] + 2 * M[-1]) * h1 / 6.0
            if order == 0:
                out[lo] = y[0] + (t[lo] - x[0])[:, None] * s0
                out[hi] = y[-1] + (t[hi] - x[-1])[:, None] * s1
            elif order == 1:
                out[lo] = s0
                out[hi] = s1
            else:
                out[lo] = 0.0
                out[hi] = 0.0
        return out

    def _as_dict(self, flex, table: np.ndarray) -> dict:
        shape = np.shape(flex)
        if shape == ():
            return {name: float(table[0, j]) for j, name in enumerate(self.values)}
        return {name: table[:, j].reshape(shape) for j, name in enumerate(self.values)}

    def evaluate(self, knee_flex) -> dict:
        """Coupled coordinate values at ``knee_flex`` (rad, scalar or array): ``{name: value}``."""
        return self._as_dict(knee_flex, self._spline(knee_flex, 0))

    def derivative(self, knee_flex, order: int = 1) -> dict:
        """d^order q / dflex^order of every coupled coordinate at ``knee_flex`` (order 1 or 2)."""
        if order not in (1, 2):
            raise ValueError("order must be 1 or 2")
        return self._as_dict(knee_flex, self._spline(knee_flex, order))

    def coordinates_at(self, knee_flex) -> dict:
        """The flexion coordinate and the coupled ones, ready for :mod:`kneeflow.ms.kinematics`."""
        out = {self.flexion_coordinate: (float(knee_flex) if np.shape(knee_flex) == ()
                                         else np.asarray(knee_flex, dtype=float))}
        out.update(self.evaluate(knee_flex))
        return out

    # ---- files -------------------------------------------------------------------------------
    def to_csv(self, path) -> Path:
        """Write the table (see the module docstring); via a temporary name, then renamed."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w", newline="") as fh:
            writer = csv.writer(fh, lineterminator="\n")
            writer.writerow([self.flexion_coordinate, *self.values])
            for i in range(self.flexion.size):
                writer.writerow([repr(float(self.flexion[i]))]
                                + [repr(float(self.values[k][i])) for k in self.values])
        os.replace(tmp, path)
        return path

    @classmethod
    def from_csv(cls, path) -> "SecondaryCoupling":
        """Read a table written by :meth:`to_csv` or by hand (see the module docstring)."""
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "file", "an existing CSV table of secondary coordinates", "no such file")
        with open(path, newline="") as fh:
            numbered = [(n, line) for n, line in enumerate(fh, start=1)
                        if line.strip() and not line.lstrip().startswith("#")]
        rows = [(n, r) for (n, _), r in zip(numbered, csv.reader(line for _, line in numbered))]
        if not rows:
            raise InputError(path, "header", "a header row: knee_flex_<side>, then coordinate names",
                             "an empty file")
        header = [h.strip() for h in rows[0][1]]
        if len(header) < 2 or not header[0].startswith("knee_flex"):
            raise InputError(path, "header", "first column knee_flex_<side> (rad), then one column "
                             "per coordinate", ",".join(header[:4]))
        dup = sorted({h for h in header if header.count(h) > 1})
        if dup or any(not h for h in header):
            raise InputError(path, "header", "unique, non-empty column names",
                             ",".join(dup) or "an empty name")
        data = []
        for line_no, row in rows[1:]:
            if len(row) != len(header):
                raise InputError(path, f"line {line_no}", f"{len(header)} values", str(len(row)))
            try:
                data.append([float(c) for c in row])
            except ValueError:
                raise InputError(path, f"line {line_no}", "numbers", ",".join(row)) from None
        if len(data) < 2:
            raise InputError(path, "rows", "at least 2 rows of flexion and coordinate values",
                             str(len(data)))
        arr = np.asarray(data)
        return cls(flexion=arr[:, 0], values={h: arr[:, j] for j, h in enumerate(header) if j > 0},
                   source=f"table: {path}", flexion_coordinate=header[0])

    def check_model(self, model: OsimModel, path=None) -> None:
        """InputError unless every column is a coordinate of ``model``."""
        unknown = [c for c in [self.flexion_coordinate, *self.values] if c not in model.coordinates]
        if unknown:
            raise InputError(path or self.source, "columns", f"coordinates of model {model.name}",
                             ", ".join(unknown))


def coupling_from_table(path, model: OsimModel | None = None) -> SecondaryCoupling:
    """A user-configured coupling table (CSV, see the module docstring); checked against ``model``."""
    coupling = SecondaryCoupling.from_csv(path)
    if model is not None:
        coupling.check_model(model, path)
    return coupling


# --------------------------------------------------------------------------------------------
# geometry helpers
# --------------------------------------------------------------------------------------------

def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def _cross2(a, b) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


class _SignedSurface:
    """Signed distances of points to an (open) surface, exact point-to-triangle.

    Closest points among the triangles of the ``k`` nearest centroids (as
    :class:`~kneeflow.geometry.SurfaceQuery`); the sign is that of the closest face's normal
    (times ``orientation``), the outward normal the vertex normals interpolated at the closest
    point (continuous along the surface).
    A *patch* fixes the points and their candidate triangles at one pose so that the many
    evaluations of a solve near that pose skip the tree searches.
    """

    def __init__(self, mesh):
        from ..geometry import SurfaceQuery

        self.query = SurfaceQuery(mesh)
        self.normals = np.asarray(self.query.mesh.face_normals)
        self.faces = np.asarray(self.query.mesh.faces)
        self.vertex_normals = np.asarray(self.query.mesh.vertex_normals)
        self.orientation = 1.0
        # no point of a triangle is farther than this from its centroid, so a point's distance
        # to the nearest centroid exceeds its distance to the surface by at most this much
        tri = self.query.triangles
        self.cover = float(np.linalg.norm(tri - tri.mean(axis=1, keepdims=True), axis=2).max())

    def _near(self, points: np.ndarray, band_m: float) -> np.ndarray:
        """Indices of the points that may lie within ``band_m`` of the nearest one (a superset)."""
        tree = self.query.tree
        # an upper bound of the nearest distance from a sparse subset, then one bounded search
        bound = tree.query(points[::16], k=1)[0].min() + band_m + self.cover
        centroid_d, _ = tree.query(points, k=1, distance_upper_bound=bound)
        return np.flatnonzero(centroid_d <= centroid_d.min() + band_m + self.cover)

    def _closest(self, points: np.ndarray, rows: np.ndarray, tris: np.ndarray):
        """Signed distance, closest point and outward normal of each point over its candidates.

        ``rows``/``tris``: candidate pairs (point row, triangle), grouped by row, every row present.
        """
        import trimesh

        closest = trimesh.triangles.closest_point(self.query.triangles[tris], points[rows])
        dist = np.linalg.norm(closest - points[rows], axis=1)
        starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
        d = np.minimum.reduceat(dist, starts)
        hit = dist == d[rows]                  # a pair of each row attaining its minimum
        pick = np.empty(len(points), dtype=int)
        pick[rows[hit]] = np.flatnonzero(hit)
        c = closest[pick]
        face = tris[pick]
        sign = np.where(np.einsum("ij,ij->i", points - c, self.normals[face]) * self.orientation < 0,
                        -1.0, 1.0)
        # the outward normal at the closest point, interpolated from the vertex normals (smooth
        # along the surface, unlike the face normals, and defined for touching points)
        bary = trimesh.triangles.points_to_barycentric(self.query.triangles[face], c)
        n = np.einsum("ij,ijk->ik", bary, self.vertex_normals[self.faces[face]])
        n *= self.orientation / np.linalg.norm(n, axis=1, keepdims=True)
        return sign * d, c, n

    def patch(self, points: np.ndarray, band_m: float, margin_m: float = 0.0):
        """The points within ``band_m`` of the nearest one and their candidate triangles.

        Returns ``(indices, rows, triangles)``: each point keeps the candidates within its
        distance + ``margin_m``, those that can be its closest triangle while it moves less than
        ``margin_m / 2``.
        """
        import trimesh

        k = self.query.k
        depth = 0.0
        for _ in range(6):
            # a penetrating point is as far from the surface as it is deep: widen the search
            # until it covers the deepest one
            near = self._near(points, band_m + depth)
            _, index = self.query.tree.query(points[near], k=k)
            index = index.reshape(len(near), k)
            block = np.repeat(points[near], k, axis=0)
            closest = trimesh.triangles.closest_point(self.query.triangles[index.ravel()], block)
            dist = np.linalg.norm(closest - block, axis=1).reshape(len(near), k)
            best = dist.argmin(axis=1)
            rows = np.arange(len(near))
            d = dist[rows, best]
            side = np.einsum("ij,ij->i", points[near] - closest.reshape(len(near), k, 3)[rows, best],
                             self.normals[index[rows, best]] * self.orientation)
            sd = np.where(side < 0, -d, d)
            if -sd.min() <= depth + 1e-9:
                break
            depth = -sd.min()
        keep = np.flatnonzero(sd <= sd.min() + band_m)
        need = dist[keep] <= d[keep][:, None] + margin_m + 1e-12
        return near[keep], np.nonzero(need)[0], index[keep][need]

    def evaluate(self, points: np.ndarray, band_m: float, patch=None):
        """Signed distances, closest points and outward normals of the points near contact.

        Without ``patch``: the points within ``band_m`` of the nearest (fresh tree searches);
        with one: its points and candidate triangles (``points`` is then the full set).
        """
        if patch is None:
            patch = self.patch(points, band_m)
        idx, rows, tris = patch
        return self._closest(points[idx], rows, tris)


def _softmin(d: np.ndarray, tau: float):
    m = d.min()
    w = np.exp(-(d - m) / tau)
    s = w.sum()
    return m - tau * math.log(s), w / s


def _wrap_direction_2d(P, O, center, radius, prefer):
    """Unit direction (2-D) leaving P toward O, around a circle when the straight segment cuts it."""
    PO = O - P
    L2 = PO @ PO
    straight = PO / math.sqrt(L2) if L2 > 0 else PO
    CP = P - center
    dP = math.hypot(*CP)
    if dP <= radius or np.hypot(*(O - center)) <= radius or L2 == 0:
        return straight, False
    t = np.clip(((center - P) @ PO) / L2, 0.0, 1.0)
    closest = P + t * PO
    if np.hypot(*(closest - center)) >= radius:
        return straight, False
    if prefer is None:
        prefer = closest - center
    phi = math.atan2(CP[1], CP[0])
    alpha = math.acos(radius / dP)
    cands = [center + radius * np.array([math.cos(phi + s * alpha), math.sin(phi + s * alpha)])
             for s in (1.0, -1.0)]
    T = max(cands, key=lambda c: (c - center) @ prefer)
    return _unit(T - P), True


_QUADRANT = {"x": (0, 1.0), "+x": (0, 1.0), "-x": (0, -1.0), "y": (1, 1.0), "+y": (1, 1.0), "-y": (1, -1.0)}


@dataclass
class _Quadriceps:
    name: str
    weight: float
    local: np.ndarray                 # insertion in the patella body
    origin_side: np.ndarray           # previous path point, femur frame, per angle (n_angles, 3)
    wraps: list                       # (center_xy, radius, prefer_xy or None, R2 (2x2 femur->cyl))


# --------------------------------------------------------------------------------------------
# derivation
# --------------------------------------------------------------------------------------------

def _require(model, cond, field, expected, found=None):
    if not cond:
        raise InputError(model.path, field, expected, found)


def _load_mesh(model, geometry_dir, contact_mesh, override):
    import trimesh

    if override is not None:
        if isinstance(override, trimesh.Trimesh):
            mesh = override.copy()
        else:
            p = Path(override)
            _require(model, p.is_file(), f"contact mesh {contact_mesh.name}", "an existing STL file", str(p))
            mesh = trimesh.load(p, force="mesh", process=False)
    else:
        p = Path(geometry_dir) / contact_mesh.mesh_file
        if not p.is_file():
            raise InputError(p, f"ContactMesh {contact_mesh.name}/mesh_file", "an existing mesh file "
                             f"in {geometry_dir}", "no such file")
        mesh = trimesh.load(p, force="mesh", process=False)
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices) * np.asarray(contact_mesh.scale_factors),
                           np.asarray(mesh.faces), process=True)      # STL corners merged
    mesh.apply_transform(contact_mesh.transform)       # into the body frame
    return mesh


def _find_contact_meshes(model, femur, patella):
    for force in model.contact_forces.values():
        pair = [model.contact_meshes.get(force.casting_mesh), model.contact_meshes.get(force.target_mesh)]
        if None in pair:
            continue
        bodies = {m.body: m for m in pair}
        if set(bodies) == {femur, patella}:
            return bodies[femur], bodies[patella]
    on_f = [m for m in model.contact_meshes.values() if m.body == femur]
    on_p = [m for m in model.contact_meshes.values() if m.body == patella]
    _require(model, len(on_f) == 1 and len(on_p) == 1, "contact meshes",
             f"one contact mesh on {femur} and one on {patella} (or a contact force between them)",
             f"{len(on_f)} and {len(on_p)}")
    return on_f[0], on_p[0]


def derive_patellofemoral_coupling(model: OsimModel, geometry_dir, side: str = "r",
                                   flexion_deg=np.arange(-10, 121, 5), *,
                                   femur_mesh=None, patella_mesh=None, gap_m: float | None = None,
                                   tendon: list[str] | None = None, quadriceps: list[str] | None = None,
                                   softmin_mm: float = 0.03, margin_mm: float = 0.3,
                                   tol_m: float = 1e-6, max_nfev: int = 200) -> SecondaryCoupling:
    """Patellofemoral (and, at their defaults, tibiofemoral secondary) coordinates over flexion.

    ``model``: an OpenSim-JAM-like model with joints ``knee_<side>`` (femur -> tibia) and
    ``pf_<side>`` (femur -> patella), six coordinates each, a contact mesh on the femur and one on
    the patella (the pair of a contact force between them, if there is one), patellar-tendon
    ligaments and quadriceps inserting on the patella. ``geometry_dir``: the folder of the contact
    mesh files. ``flexion_deg``: the table's rows (degrees, increasing). The conditions are in the
    module docstring.

    Options: ``femur_mesh``/``patella_mesh`` replace the model's contact meshes (path or trimesh,
    in the frame of the mesh they replace); ``gap_m`` replaces the default-pose contact distance
    (negative: a penetration depth; the soft-minimum target is set so that the true minimum is
    ``gap_m`` at the default pose's spread of distances); ``tendon`` names the patellar-tendon
    ligaments (default: every ligament between the patella and the tibia) and ``quadriceps`` the
    muscles (default: every muscle with a path point on the patella); ``softmin_mm`` and
    ``margin_mm`` as in the module docstring; ``tol_m``: the largest residual accepted.

    Returns a :class:`SecondaryCoupling` over ``flexion_deg`` with all 11 secondary coordinates
    (``source`` starting ``"derived: "``); ``diagnostics`` holds per-row arrays
    (``knee_flex_deg``, ``residual_tendon_m``, ``residual_contact_m``, ``residual_moment_m``,
    ``nfev``, ``patch_rebuilds``, ``tendon_length_m``, ``tendon_length_change_m``,
    ``strand_length_change_mean_m``, ``min_signed_distance_m``, ``penetration_m``,
    ``tendon_to_quadriceps_force``, ``contact_to_quadriceps_force``, ``quadriceps_wrapped``) and
    the solution at the model's default flexion, the targets, the tendon strands and quadriceps
    used, notes and the run time. Raises :class:`InputError` for a model or files that do not
    fit, and for a flexion angle whose residual stays above ``tol_m``.
    """
    from scipy.optimize import least_squares

    started = time.perf_counter()
    knee_name, pf_name = f"knee_{side}", f"pf_{side}"
    _require(model, knee_name in model.joints and pf_name in model.joints, "jointset",
             f"joints {knee_name} and {pf_name}", ", ".join(sorted(model.joints)))
    knee, pf = model.joints[knee_name], model.joints[pf_name]
    flex_name = f"knee_flex_{side}"
    tf_names = [f"{c}_{side}" for c in TIBIOFEMORAL_SECONDARY]
    pf_names = [f"{c}_{side}" for c in PATELLOFEMORAL]
    solved = [f"{c}_{side}" for c in _SOLVED]
    missing = [c for c in [flex_name, *tf_names, *pf_names] if c not in model.coordinates]
    _require(model, not missing, "coordinates", f"the knee coordinates {flex_name}, {', '.join(tf_names)} "
             f"and {', '.join(pf_names)}", "missing " + ", ".join(missing))
    _require(model, set(pf_names) <= set(pf.coordinates), f"jointset/{pf_name}",
             f"a 6-DOF joint with coordinates {', '.join(pf_names)}", ", ".join(pf.coordinates))
    femur, tibia, patella = knee.parent_body, knee.child_body, pf.child_body
    _require(model, pf.parent_body == femur and not pf.reversed and not knee.reversed,
             f"jointset/{pf_name}", f"parent body {femur} (the parent of {knee_name})", pf.parent_body)

    defaults = {n: float(v[0]) for n, v in coordinate_values(model, {})[0].items()}
    flex0 = defaults[flex_name]

    # ---- contact surfaces ----------------------------------------------------------------------
    fem_cm, pat_cm = _find_contact_meshes(model, femur, patella)
    fem = _load_mesh(model, geometry_dir, fem_cm, femur_mesh)
    pat = _load_mesh(model, geometry_dir, pat_cm, patella_mesh)
    pat_points = np.asarray(pat.vertices, dtype=float)          # patella body frame
    surface = _SignedSurface(fem)
    tau = softmin_mm * 1e-3
    band = 12.0 * tau               # farther points weigh < exp(-12) in the soft minimum
    margin = margin_mm * 1e-3       # a patch serves while the patella moves < margin / 2

    # ---- patellar tendon -------------------------------------------------------------------------
    if tendon is None:
        tendon = [n for n, lig in model.ligaments.items()
                  if {lig.path.points[0].body, lig.path.points[-1].body} == {patella, tibia}]
    _require(model, bool(tendon), "ligaments", f"patellar-tendon strands between {patella} and {tibia}",
             "none")
    pat_att, tib_att = [], []
    for name in tendon:
        _require(model, name in model.ligaments, "ligaments", f"a ligament named {name}", "none")
        ends = [model.ligaments[name].path.points[i] for i in (0, -1)]
        by_body = {p.body: p for p in ends}
        _require(model, set(by_body) == {patella, tibia}, f"ligament {name}",
                 f"one end on {patella} and one on {tibia}", ", ".join(p.body for p in ends))
        for body, out in ((patella, pat_att), (tibia, tib_att)):
            p = by_body[body]
            out.append(_apply(p.frame_in_body, p.location[None])[0])
    pat_att, tib_att = np.asarray(pat_att), np.asarray(tib_att)
    pat_c, tib_c = pat_att.mean(axis=0), tib_att.mean(axis=0)

    # ---- per-angle poses of the femur-fixed quantities ------------------------------------------
    flex_deg_in = np.asarray(flexion_deg, dtype=float).reshape(-1)
    flex_grid = np.deg2rad(flex_deg_in)
    _require(model, flex_grid.size >= 2 and np.all(np.diff(flex_grid) > 0), "flexion_deg",
             "at least two strictly increasing flexion angles", str(np.asarray(flexion_deg)))
    angles = np.concatenate([[flex0], flex_grid])             # index 0: the default flexion
    q_all = {flex_name: angles}
    poses = body_transforms(model, q_all)
    inv_fem = rigid_inverse(poses[femur])
    X_ft = inv_fem @ poses[tibia]                              # tibia in femur, per angle
    tib_c_f = np.einsum("nij,j->ni", X_ft[:, :3, :3], tib_c) + X_ft[:, :3, 3]
    tib_att_f = np.einsum("nij,kj->nki", X_ft[:, :3, :3], tib_att) + X_ft[:, :3, 3][:, None]

    if quadriceps is None:
        quadriceps = [n for n, m in model.muscles.items() if any(p.body == patella for p in m.path.points)]
    _require(model, bool(quadriceps), "muscles", f"muscles inserting on {patella}", "none")
    inv_pat = rigid_inverse(poses[patella])
    quads: list[_Quadriceps] = []
    notes: list[str] = []
    for name in quadriceps:
        _require(model, name in model.muscles, "muscles", f"a muscle named {name}", "none")
        mus = model.muscles[name]
        pts, active = path_point_positions(model, mus.path, q_all)
        on_pat = [i for i, p in enumerate(mus.path.points) if p.body == patella]
        first = None
        for i in on_pat:
            prev = [j for j in range(i) if active[0, j]]
            if prev and mus.path.points[prev[-1]].body != patella:
                first, before = i, prev[-1]
                break
        _require(model, first is not None, f"muscle {name}",
                 f"a path point on {patella} after a point on another body", "none")
        local = _apply(inv_pat[0], pts[0, first][None])[0]
        origin = np.einsum("nij,nj->ni", inv_fem[:, :3, :3], pts[:, before]) + inv_fem[:, :3, 3]
        wraps = []
        for w in mus.path.wraps:
            obj = model.wrap_objects.get(w.wrap_object)
            if obj is None or not obj.active:
                continue
            axis = obj.transform[:3, 2]
            if obj.type != "WrapCylinder" or obj.body != femur or abs(axis[2]) < 1 - 1e-6:
                notes.append(f"{name}: wrap {w.wrap_object} ({obj.type} on {obj.body}) ignored")
                continue
            R2 = obj.transform[:2, :2].T                       # femur x-y -> cylinder x-y
            q = obj.quadrant.strip().lower()
            prefer = None
            if q in _QUADRANT:
                k, s = _QUADRANT[q]
                prefer = np.zeros(2)
                prefer[k] = s
            wraps.append((obj.transform[:2, 3].copy(), float(obj.dimensions["radius"]), prefer, R2))
        quads.append(_Quadriceps(name, float(mus.max_isometric_force), local, origin, wraps))
    weights = np.array([qd.weight for qd in quads])
    weights = weights / weights.sum()

    # ---- the residual ----------------------------------------------------------------------------
    fixed_values = {n: np.array([defaults[n]]) for n in pf.coordinates}

    def patella_in_femur(x):
        values = dict(fixed_values)
        for n, v in zip(solved, x):
            values[n] = np.array([v])
        return pf.parent_offset @ joint_transform(pf, values, 1)[0] @ rigid_inverse(pf.child_offset)

    def geometry(x, a, patch=None):
        X = patella_in_femur(x)
        pts_all = _apply(X, pat_points)
        sd, c, n = surface.evaluate(pts_all, band + margin, None if patch is None else patch(pts_all))
        smin, w = _softmin(sd, tau)
        C = (w[:, None] * c).sum(axis=0)
        N = _unit((w[:, None] * n).sum(axis=0)[:2])
        Pt = _apply(X, pat_c[None])[0]
        t_vec = tib_c_f[a] - Pt
        L = float(np.linalg.norm(t_vec))
        u_t = _unit(t_vec[:2])
        u_q = np.zeros(2)
        P_q = np.zeros(2)
        wrapped = []
        for qd, wq in zip(quads, weights):
            I = _apply(X, qd.local[None])[0]
            u = _unit(qd.origin_side[a, :2] - I[:2])
            hit = False
            for center, radius, prefer, R2 in qd.wraps:
                Ic, Oc = R2 @ (I[:2] - center), R2 @ (qd.origin_side[a, :2] - center)
                uc, hit = _wrap_direction_2d(Ic, Oc, np.zeros(2), radius, prefer)
                if hit:
                    u = R2.T @ uc
                    break
            wrapped.append(hit)
            u_q += wq * u
            P_q += wq * I[:2]
        u_q = _unit(u_q)
        tangent = np.array([-N[1], N[0]])
        denom = u_t @ tangent
        F_t = -(u_q @ tangent) / denom if abs(denom) > 1e-9 else np.inf
        moment = _cross2(P_q - C[:2], u_q) + F_t * _cross2(Pt[:2] - C[:2], u_t)
        F_c = -((u_q + F_t * u_t) @ N)
        return dict(X=X, L=L, smin=smin, hard_min=float(sd.min()), moment=float(moment), F_t=float(F_t),
                    F_c=float(F_c), C=C, N=N, u_q=u_q, u_t=u_t, wrapped=wrapped, n_near=len(sd))

    # default pose: targets; orient the femoral surface so the patella starts outside
    x_default = np.array([defaults[n] for n in solved])
    pts0 = _apply(patella_in_femur(x_default), pat_points)
    d_all = surface.query.distance(pts0)
    k0 = surface.query.k
    sd0, _, _ = surface._closest(pts0, np.repeat(np.arange(len(pts0)), k0),
                                 surface.query.tree.query(pts0, k=k0)[1].ravel())
    if np.median(sd0) < 0:
        surface.orientation = -1.0
        notes.append("femoral contact normals flipped (they faced into the femur)")
    g0 = geometry(x_default, 0)
    L0 = g0["L"]
    s0 = g0["smin"] if gap_m is None else float(gap_m) - (g0["hard_min"] - g0["smin"])
    L_strands0 = np.linalg.norm(tib_att_f[0] - _apply(patella_in_femur(x_default), pat_att), axis=1)

    class _Patch:
        """The patella points near contact and their candidate triangles, rebuilt whenever the
        patella has moved more than ``margin / 2`` from where it was built: a point left out
        was more than ``band + margin`` above the nearest, so it stays more than ``band`` above
        it; so the residual is the same as with fresh searches, at a fraction of the cost."""

        def __init__(self):
            self.points = None
            self.rebuilds = 0

        def __call__(self, pts_all):
            if self.points is not None:
                moved = np.max(np.linalg.norm(pts_all - self.points, axis=1))
                if moved <= 0.5 * margin:
                    return self.current
            self.current = surface.patch(pts_all, band + margin, margin)
            self.points = pts_all.copy()
            self.rebuilds += 1
            return self.current

    def residual(x, a, patch):
        g = geometry(x, a, patch)
        return np.array([g["L"] - L0, g["smin"] - s0, g["moment"]])

    scale = np.array([0.05, 0.005, 0.005])

    def solve(a, x_start):
        patch = _Patch()
        sol = least_squares(residual, x_start, args=(a, patch), method="lm", x_scale=scale,
                            xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=max_nfev)
        g = geometry(sol.x, a, None)               # checked with fresh searches
        sol.fun = np.array([g["L"] - L0, g["smin"] - s0, g["moment"]])
        sol.geometry, sol.rebuilds = g, patch.rebuilds
        return sol

    n = angles.size
    X_sol = np.full((n, 3), np.nan)
    info = [None] * n
    sol = solve(0, x_default)
    X_sol[0], info[0] = sol.x, sol
    order_up = [i for i in range(1, n) if angles[i] >= flex0]
    order_down = sorted([i for i in range(1, n) if angles[i] < flex0], key=lambda i: -angles[i])
    for order in (order_up, order_down):
        prev = [0]
        for i in order:
            a1 = prev[-1]
            earlier = [j for j in prev if abs(angles[j] - angles[a1]) > 1e-9]
            if earlier:                                  # linear extrapolation of the last two
                a2 = earlier[-1]
                slope = (X_sol[a1] - X_sol[a2]) / (angles[a1] - angles[a2])
                start = X_sol[a1] + slope * (angles[i] - angles[a1])
            else:
                start = X_sol[a1]
            sol = solve(i, start)
            if np.max(np.abs(sol.fun)) > tol_m:      # retry from the plain warm start
                retry = solve(i, X_sol[prev[-1]])
                if np.max(np.abs(retry.fun)) < np.max(np.abs(sol.fun)):
                    sol = retry
            X_sol[i], info[i] = sol.x, sol
            prev.append(i)
            if np.max(np.abs(sol.fun)) > tol_m:
                raise InputError(model.path, f"patellofemoral coupling at {flex_name} = "
                                 f"{np.rad2deg(angles[i]):.1f} deg",
                                 f"residuals (tendon length, contact distance, moment) below {tol_m:g} m",
                                 np.array2string(sol.fun, precision=3))
    res0 = info[0].fun
    if np.max(np.abs(res0)) > tol_m:
        raise InputError(model.path, f"patellofemoral coupling at default {flex_name} = "
                         f"{np.rad2deg(flex0):.3f} deg", f"residuals below {tol_m:g} m",
                         np.array2string(res0, precision=3))

    # ---- diagnostics and the table --------------------------------------------------------------
    rows = range(1, n)
    diag = {k: [] for k in ("knee_flex_deg", "residual_tendon_m", "residual_contact_m", "residual_moment_m",
                            "nfev", "patch_rebuilds", "tendon_length_m", "tendon_length_change_m",
                            "strand_length_change_mean_m",
                            "min_signed_distance_m", "penetration_m", "tendon_to_quadriceps_force",
                            "contact_to_quadriceps_force", "quadriceps_wrapped")}
    for i in rows:
        g = info[i].geometry
        Ls = np.linalg.norm(tib_att_f[i] - _apply(g["X"], pat_att), axis=1)
        diag["knee_flex_deg"].append(float(flex_deg_in[i - 1]))
        for k, v in zip(("residual_tendon_m", "residual_contact_m", "residual_moment_m"), info[i].fun):
            diag[k].append(float(v))
        diag["nfev"].append(int(info[i].nfev))
        diag["patch_rebuilds"].append(int(info[i].rebuilds))
        diag["tendon_length_m"].append(g["L"])
        diag["tendon_length_change_m"].append(g["L"] - L0)
        diag["strand_length_change_mean_m"].append(float(np.mean(Ls - L_strands0)))
        diag["min_signed_distance_m"].append(g["hard_min"])
        diag["penetration_m"].append(max(0.0, -g["hard_min"]))
        diag["tendon_to_quadriceps_force"].append(g["F_t"])
        diag["contact_to_quadriceps_force"].append(g["F_c"])
        diag["quadriceps_wrapped"].append(int(sum(g["wrapped"])))
    diag = {k: np.asarray(v) for k, v in diag.items()}
    diag.update({
        "default_flexion_rad": flex0,
        "default_pose_residual_moment_m": g0["moment"],
        "default_flexion_solution": dict(zip(solved, X_sol[0].tolist())),
        "default_flexion_residuals": res0.tolist(),
        "tendon_length_default_m": L0,
        "contact_distance_default_m": float(d_all.min()),
        "contact_target_softmin_m": s0,
        "tendon_strands": list(tendon),
        "quadriceps": [qd.name for qd in quads],
        "notes": notes,
        "seconds": time.perf_counter() - started,
    })

    values = {}
    for nme in tf_names:
        values[nme] = np.full(flex_grid.size, defaults[nme])
    for nme in pf_names:
        if nme in solved:
            values[nme] = X_sol[1:, solved.index(nme)].copy()
        else:
            values[nme] = np.full(flex_grid.size, defaults[nme])
    gap_text = (f"default-pose contact distance {d_all.min() * 1e3:.3f} mm" if gap_m is None
                else f"contact distance {gap_m * 1e3:.3f} mm")
    source = (f"derived: patella as a three-force member (van Eijden et al. 1986), inextensible patellar "
              f"tendon ({len(tendon)} strands, resultant {L0 * 1e3:.2f} mm), {gap_text} between "
              f"{pat_cm.mesh_file} and {fem_cm.mesh_file}; {', '.join(solved)} solved, other "
              f"patellofemoral and tibiofemoral secondary coordinates at model defaults; model {model.path}")
    return SecondaryCoupling(flexion=flex_grid, values=values, source=source,
                             flexion_coordinate=flex_name, diagnostics=diag)
