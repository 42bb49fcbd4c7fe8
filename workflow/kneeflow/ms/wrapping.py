"""OpenSim 4.x wrap-surface algorithms in numpy, vectorised over many line segments.

Every function works in the wrap object's own frame (the frame of ``xyz_body_rotation`` and
``translation``) and takes the two end points of a straight path segment as ``(n, 3)`` arrays. It
returns a :class:`WrapSolution`: the OpenSim ``WrapAction`` code per segment, the two tangent
points ``r1`` (nearer ``p1``) and ``r2`` (nearer ``p2``), and the length of the path over the surface
between them; the surface points in between (what OpenSim draws) on request.

The algorithms are those of opensim-core ``OpenSim/Simulation/Wrap`` (Peter Loan's port of the SIMM
wrapping code), reproduced step by step, including their constants, iteration limits, end
conditions and quirks, so that path lengths agree with OpenSim to round-off wherever the iterations
take the same branches:

``wrap_ellipsoid`` (``WrapEllipsoid::wrapLine``)
    Works on coordinates normalised by ``3 / sum(radii)``. No wrap if an end point is inside, if
    the two end points are collinear with the centre, or if the straight line does not cross the
    ellipsoid between the points. Otherwise the wrapping plane goes through ``p1``, ``p2`` and a
    surface point ``c1`` chosen by the ``method``: *midpoint* (closest surface point to the middle
    of the chord inside the ellipsoid), *axial* ("Frans" technique: the chord point where the
    principal axis most parallel to the line is zero, projected in that cross-section) or *hybrid*
    (default: Frans when the line is nearly parallel to a principal axis, the "fan" average of 298
    closest-point directions along the chord when it is not, and a blend in between; mu limits
    0.7073 and 0.9). With a quadrant constraint, ``c1`` is reflected onto the active side (and
    blended towards the bisection by the fan weight). Each tangent point is then found in that plane
    by the damped Gauss-Newton (Levenberg-Marquardt) iteration of ``calcTangentPoint`` (tolerance
    1e-8 on the squared residuals, at most 50 outer iterations), and the surface path is the
    plane/ellipsoid intersection sampled by angle around the point where the plane meets the
    coordinate axis most normal to it (``CalcDistanceOnEllipsoid``: one segment per millimetre of
    chord, at most 499; the wrap length is the sum of the segments; chords under 1 mm are taken
    straight). Constrained wraps whose first or last surface segment points back towards the end
    point are recomputed the far way round. Closest points on the ellipsoid use Eberly's Newton
    iteration (Graphics Gems IV; 64 iterations, |f| < 1e-9) with OpenSim's special cases near the
    coordinate planes.
``wrap_cylinder`` (``WrapCylinder::wrapLine``)
    Cylinder along local z, centred, ``length`` only limiting where tangent points may lie.
    Unconstrained: wraps only if the segment passes within ``radius`` of the axis segment
    (``mandatoryWrap``). With a ``quadrant`` the side is forced (``wrapped`` or ``mandatoryWrap``),
    including the long way round. Tangent candidates in the planes normal to the axis, slid along
    the axis onto the plane through ``p1``, ``p2`` and an apex point, then the helical path length
    sqrt((r theta)^2 + axial^2). The turn angle is signed about +z and a long wrap takes
    2 pi - theta, which for a negative turn is more than a full revolution: that is what OpenSim 4.6
    returns (found by comparison with it; the older ``acos`` code gave 2 pi - |theta|). OpenSim 4.6
    skips the iterative tangent adjustment of ``_make_spiral_path`` for paths with a single wrap
    (``WrapResult::singleWrap``); ``adjust_tangents=True`` (used for paths with several wraps, and
    by the torus) runs it.
``wrap_sphere`` (``WrapSphere::wrapLine``)
    Tangent points in the plane of ``p1``, ``p2`` and the centre, great-circle arc; unconstrained
    wraps are ``wrapped`` (not mandatory) as in OpenSim. OpenSim's far-side arc length is
    ``-(2 pi - angle) r`` (negative); that sign is kept.
``wrap_torus`` (``WrapTorus::wrapLine``)
    Closest point of the line to the torus' centre circle (OpenSim uses MINPACK ``lmdif`` with
    tolerances 1e-4; here a Newton root of the same residual to 1e-12, so results differ from
    OpenSim's by up to ~1 um), then a ``+x``-constrained cylinder of the tube radius and length
    10000 at that point, its +x axis pointing to the torus centre.

Checked against OpenSim 4.6 (single-wrap paths, a few hundred random segments per case:
ellipsoids with hybrid / midpoint / axial methods and a quadrant, cylinders unconstrained and with
quadrants, spheres, tori): the same wrap decisions and lengths equal to 1e-15 m (torus 1e-6 m).

``PathWrap`` semantics (range, method, several wraps on one path, insertion of the two wrap points)
live in :mod:`kneeflow.ms.paths`. Units are those of the inputs (metres in OpenSim models: the
1 mm / 2 mm sampling constants assume metres, as OpenSim does).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..kernels import ellipsoid_closest_points, ellipsoid_fan_direction, ellipsoid_tangent_points

__all__ = [
    "NO_WRAP", "INSIDE_RADIUS", "WRAPPED", "MANDATORY_WRAP", "WRAP_ERROR", "METHODS",
    "WrapSolution", "parse_quadrant", "method_id", "wrap_ellipsoid", "wrap_cylinder", "wrap_sphere",
    "wrap_torus", "wrap_segments", "ellipsoid_closest_point",
]

# WrapObject::WrapAction
NO_WRAP, INSIDE_RADIUS, WRAPPED, MANDATORY_WRAP, WRAP_ERROR = 0, 1, 2, 3, 4
METHODS = {"hybrid": 0, "midpoint": 1, "axial": 2}

# SimmMacros.h
ROUNDOFF_ERROR = 2e-13
# WrapEllipsoid.cpp
ELLIPSOID_TOLERANCE_1 = 1e-4
ELLIPSOID_TINY = 1e-8
MU_BLEND_MIN = 0.7073
MU_BLEND_MAX = 0.9
NUM_FAN_SAMPLES = 300
SV_BOUNDARY_BLEND = 0.3
ELLIPSOID_SEGMENT = 0.001           # desiredSegLength in CalcDistanceOnEllipsoid (m)
ELLIPSOID_MAX_SEGMENTS = 499
# WrapCylinder.cpp
CYL_MAX_ITERATIONS = 100
TANGENCY_THRESHOLD = 0.1 * np.pi / 180.0
SPIRAL_SEGMENT = 0.002              # wrap-point spacing on cylinders and spheres (m)
# WrapMath.cpp
LINE_EPSILON = 1e-5
# WrapTorus.cpp
TORUS_CYL_LENGTH = 10000.0

_CHUNK = 4096                       # instances per block in the memory-heavy steps


@dataclass
class WrapSolution:
    """Result of wrapping ``n`` segments over one kind of surface (local frame of the surface).

    ``code``: WrapAction per segment (0 noWrap, 1 insideRadius, 2 wrapped, 3 mandatoryWrap);
    ``r1``, ``r2``: tangent points (NaN where no wrap); ``length``: surface path length between
    them (0 where no wrap); ``points``: when requested, a list of ``(k, 3)`` surface polylines
    from r1 to r2 (None where no wrap), as OpenSim's ``wrap_pts``.
    """

    code: np.ndarray
    r1: np.ndarray
    r2: np.ndarray
    length: np.ndarray
    points: list | None = None

    @property
    def wraps(self) -> np.ndarray:
        """Segments that wrap (``wrapped`` or ``mandatoryWrap``)."""
        return (self.code == WRAPPED) | (self.code == MANDATORY_WRAP)

    @classmethod
    def empty(cls, n: int, with_points: bool = False) -> "WrapSolution":
        return cls(code=np.zeros(n, dtype=int), r1=np.full((n, 3), np.nan), r2=np.full((n, 3), np.nan),
                   length=np.zeros(n), points=[None] * n if with_points else None)


def parse_quadrant(quadrant: str) -> tuple[int, int]:
    """(wrap axis, wrap sign) of an OpenSim ``quadrant`` string; sign 0 means unconstrained."""
    q = (quadrant or "").strip()
    table = {"-x": (0, -1), "-X": (0, -1), "x": (0, 1), "+x": (0, 1), "X": (0, 1), "+X": (0, 1),
             "-y": (1, -1), "-Y": (1, -1), "y": (1, 1), "+y": (1, 1), "Y": (1, 1), "+Y": (1, 1),
             "-z": (2, -1), "-Z": (2, -1), "z": (2, 1), "+z": (2, 1), "Z": (2, 1), "+Z": (2, 1),
             "all": (0, 0), "ALL": (0, 0), "All": (0, 0), "Unassigned": (0, 0), "": (0, 0)}
    if q not in table:
        raise ValueError(f"quadrant {quadrant!r}: expected all, x, +x, -x, y, +y, -y, z, +z or -z")
    return table[q]


def method_id(method: str) -> int:
    """PathWrap method id: hybrid 0 (default), midpoint 1, axial 2."""
    m = (method or "hybrid").strip().lower()
    if m not in METHODS:
        raise ValueError(f"PathWrap method {method!r}: expected hybrid, midpoint or axial")
    return METHODS[m]


# ---------------------------------------------------------------------------------------------
# small vector helpers (row-wise on (n, 3) arrays)
# ---------------------------------------------------------------------------------------------


def _dot(a, b):
    return np.einsum("...i,...i->...", a, b)


def _norm(a):
    return np.sqrt(_dot(a, a))


def _normalize(a):
    """Mtx::Normalize / WrapMath::NormalizeOrZero: unit vectors (zero where the norm is 0), norms."""
    mag = _norm(a)
    safe = np.where(mag == 0.0, 1.0, mag)
    out = np.where((mag == 0.0)[..., None], 0.0, a / safe[..., None])
    return out, mag


def _unit(a):
    return _normalize(a)[0]


def _dsign(x):
    return np.where(x >= 0.0, 1, -1)


def _acos(x):
    with np.errstate(invalid="ignore"):
        return np.arccos(x)


def _closest_on_line(pt, line_pt, line):
    """WrapMath::GetClosestPointOnLineToPoint: closest point and parameter (in units of |line|)."""
    v1, mag = _normalize(pt - line_pt)
    v2, mag2 = _normalize(np.broadcast_to(line, pt.shape))
    t = _dot(v1, v2) * mag
    closest = line_pt + t[..., None] * v2
    with np.errstate(invalid="ignore", divide="ignore"):
        t = t / mag2
    return closest, t


def _det3(r0, r1, r2):
    return _dot(r0, np.cross(r1, r2))


def _intersect_lines(p1, p2, p3, p4):
    """WrapMath::IntersectLines: closest points of lines p1p2 and p3p4 and their parameters.

    Parallel lines give NaN parameters and NaN points (OpenSim leaves the points unset).
    """
    vec1, mag1 = _normalize(p2 - p1)
    vec2, mag2 = _normalize(p4 - p3)
    cross = np.cross(vec1, vec2)
    denom = _dot(cross, cross)
    parallel = np.abs(denom) <= ROUNDOFF_ERROR
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.where(parallel, np.nan, denom)
        row0 = p3 - p1
        t = _det3(row0, vec1, cross) / d
        pint2 = p3 + t[..., None] * vec2
        s = _det3(row0, vec2, cross) / d
        pint1 = p1 + s[..., None] * vec1
        s = s / mag1
        t = t / mag2
    return pint1, s, pint2, t


def _intersect_seg_plane(pt1, pt2, plane, d):
    """WrapMath::IntersectLineSegPlane: (hit, intersection point)."""
    vec = pt2 - pt1
    dotprod = _dot(vec, plane)
    ok = np.abs(dotprod) >= LINE_EPSILON
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-d - _dot(plane, pt1)) / np.where(ok, dotprod, 1.0)
    ok &= ~((t < -LINE_EPSILON) | (t > 1.0 + LINE_EPSILON))
    return ok, pt1 + t[..., None] * vec


def _rotate_about(axis, angle, v):
    """Rotate vectors v (n, 3) by angle (n,) about unit axis (n, 3) (right hand)."""
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    return v * c + np.cross(axis, v) * s + axis * _dot(axis, v)[..., None] * (1.0 - c)


def _as_rows(x, n, width=None):
    a = np.asarray(x, dtype=float)
    if width is None:
        return np.broadcast_to(a, (n,)).copy()
    return np.broadcast_to(a, (n, width)).copy()


def _as_int(x, n):
    return np.broadcast_to(np.asarray(x, dtype=int), (n,)).copy()


# ---------------------------------------------------------------------------------------------
# ellipsoid: closest points (Eberly, Graphics Gems IV, as WrapEllipsoid implements them)
# ---------------------------------------------------------------------------------------------


def ellipsoid_closest_point(radii, pts, special_axis=-1, previous=None, dims_for_special=None):
    """WrapEllipsoid::findClosestPoint, vectorised: closest points on (x/a)^2+(y/b)^2+(z/c)^2=1.

    ``radii`` (n, 3) or (3,); ``pts`` (n, 3). ``special_axis`` 0/1/2 forces OpenSim's reduction to
    the 2-D cross-section normal to that axis (the point keeps that coordinate;
    ``closestPointToEllipse``); -1 (default) applies it only to coordinates within 2e-13 of zero
    (choosing the cross-section with the smallest radii sum, by ``dims_for_special``, default
    ``radii``). Otherwise Eberly's Newton iteration (Graphics Gems IV; at most 64 steps, stop at
    |f| < 1e-9); where it does not converge OpenSim leaves its output unchanged: those rows
    return ``previous`` (NaN if not given). Each point runs its own loop
    (:func:`kneeflow.kernels.ellipsoid_closest_points`).
    """
    pts = np.ascontiguousarray(pts, dtype=float)
    n = pts.shape[0]
    a = np.ascontiguousarray(_as_rows(radii, n, 3), dtype=float)
    dims = a if dims_for_special is None else np.ascontiguousarray(_as_rows(dims_for_special, n, 3), dtype=float)
    out = np.full((n, 3), np.nan) if previous is None else np.array(previous, dtype=float, copy=True)
    if n == 0:
        return out
    ellipsoid_closest_points(a, dims, pts, _as_int(special_axis, n).astype(np.int64), out, ROUNDOFF_ERROR)
    return out


# ---------------------------------------------------------------------------------------------
# ellipsoid: tangent points (calcTangentPoint) and the surface path (CalcDistanceOnEllipsoid)
# ---------------------------------------------------------------------------------------------


def _calc_tangent_points(pe, r, p, a, vs, vs4):
    """WrapEllipsoid::calcTangentPoint for many problems at once (ellipsoid centred at 0).

    ``pe``: (x/a)^2+... - 1 of the end point ``p``; ``r``: start points (updated copy returned);
    ``vs``, ``vs4``: the wrapping plane vs.x + vs4 = 0. All normalised coordinates. Each problem
    runs OpenSim's damped Gauss-Newton iteration (4 residuals: in the plane, on the surface, and
    the two tangency conditions; damping alpha from 0.01, x4 while the residual grows, /8 after,
    then step doubling while it falls), to ssq <= 1e-8 or 50 outer iterations
    (:func:`kneeflow.kernels.ellipsoid_tangent_points`); an end point on the surface is its own
    tangent point.
    """
    r = np.array(r, dtype=float, copy=True)
    on_surface = np.abs(pe) < 1e-4
    r[on_surface] = p[on_surface]
    work = np.nonzero(~on_surface)[0]
    if work.size == 0:
        return r
    P = np.ascontiguousarray(p[work], dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        p1m = P / np.sqrt(P[:, 0] * P[:, 0] + P[:, 1] * P[:, 1] + P[:, 2] * P[:, 2])[:, None]  # unit (p1 - m), m = 0
    r[work] = ellipsoid_tangent_points(np.ascontiguousarray(r[work]), P, np.ascontiguousarray(a[work] * a[work]),
                                       np.ascontiguousarray(vs[work], dtype=float),
                                       np.ascontiguousarray(vs4[work], dtype=float), np.ascontiguousarray(p1m),
                                       ELLIPSOID_TINY)
    return r


def _ellipsoid_surface_path(r1, r2, a, vs, vs4, far, factor, want_points, need_ends):
    """WrapEllipsoid::CalcDistanceOnEllipsoid (normalised coordinates, centre at 0).

    Returns (length, points or None, w1, w2): the polyline length, the polylines if wanted, and
    the first and last interior polyline vertices (for the wrong-way test; NaN if none).
    """
    n = r1.shape[0]
    length = np.zeros(n)
    points = [None] * n if want_points else None
    w1 = np.full((n, 3), np.nan)
    w2 = np.full((n, 3), np.nan)
    chord = _norm(r1 - r2) / factor
    short = chord < ELLIPSOID_SEGMENT
    length[short] = chord[short] * factor[short]
    if want_points:
        for k in np.nonzero(short)[0]:
            points[k] = np.stack([r1[k], r2[k]])
    long_idx = np.nonzero(~short)[0]
    if long_idx.size == 0:
        return length, points, w1, w2
    with np.errstate(invalid="ignore", divide="ignore"):
        nseg_all = np.minimum((chord / ELLIPSOID_SEGMENT).astype(int), ELLIPSOID_MAX_SEGMENTS)
    for start in range(0, long_idx.size, 1024):
        idx = long_idx[start:start + 1024]
        nseg = nseg_all[idx]
        R1, R2, A, VS, V4 = r1[idx], r2[idx], a[idx], vs[idx], vs4[idx]
        imax = np.argmax(np.abs(VS), axis=1)          # first of equal maxima, as OpenSim's loop
        u = np.zeros_like(R1)
        u[np.arange(idx.size), imax] = 1.0
        with np.errstate(invalid="ignore", divide="ignore"):
            mu = (-V4) / _dot(VS, u)                  # m = 0
        a0 = mu[:, None] * u
        ar1 = _unit(R1 - a0)
        ar2 = _unit(R2 - a0)
        phi0 = _acos(_dot(ar1, ar2))
        dphi = np.where(far[idx], -(2.0 * np.pi - phi0), phi0) / nseg
        vsz = _unit(np.cross(ar1, ar2))
        vsy = np.cross(vsz, ar1)
        n_int = nseg - 1
        kmax = int(n_int.max()) if n_int.size else 0
        if kmax > 0:
            steps = np.arange(1, kmax + 1)
            phi = steps[None, :] * dphi[:, None]             # (m, kmax)
            rvec = np.cos(phi)[..., None] * ar1[:, None, :] + np.sin(phi)[..., None] * vsy[:, None, :]
            f1 = rvec / A[:, None, :]
            f2 = a0 / A
            aa = _dot(f1, f1)
            bb = 2.0 * _dot(f1, f2[:, None, :])
            cc = (_dot(f2, f2) - 1.0)[:, None]
            with np.errstate(invalid="ignore"):
                mu3 = (-bb + np.sqrt(bb * bb - 4.0 * aa * cc)) / (2.0 * aa)
            s = a0[:, None, :] + mu3[..., None] * rvec       # (m, kmax, 3)
            # polyline r1 -> s_1 .. s_{n_int} -> r2
            seg = np.linalg.norm(np.diff(s, axis=1), axis=2) if kmax > 1 else np.zeros((idx.size, 0))
            inner = np.where(steps[None, 1:] <= n_int[:, None], seg, 0.0).sum(axis=1) if kmax > 1 else 0.0
            rows = np.arange(idx.size)
            last = np.clip(n_int - 1, 0, kmax - 1)
            first_seg = _norm(s[:, 0] - R1)
            last_seg = _norm(R2 - s[rows, last])
            total = np.where(n_int > 0, first_seg + inner + last_seg, _norm(R2 - R1))
            length[idx] = total
            has = n_int > 0
            w1[idx[has]] = s[has, 0]
            w2[idx[has]] = s[rows[has], last[has]]
            if want_points:
                for j, k in enumerate(idx):
                    pts = s[j, :n_int[j]] if n_int[j] > 0 else np.zeros((0, 3))
                    points[k] = np.vstack([R1[j], pts, R2[j]])
        else:
            length[idx] = _norm(R2 - R1)
            if want_points:
                for j, k in enumerate(idx):
                    points[k] = np.stack([R1[j], R2[j]])
    return length, points, w1, w2


def _fan_c1(r1, r1r2, a, frans_c1_axis0):
    """The hybrid method's "fan": average direction from chord samples to their closest points
    (:func:`kneeflow.kernels.ellipsoid_fan_direction`, ``NUM_FAN_SAMPLES``)."""
    contiguous = lambda x: np.ascontiguousarray(x, dtype=float)
    return ellipsoid_fan_direction(contiguous(r1), contiguous(r1r2), contiguous(a), contiguous(frans_c1_axis0),
                                   NUM_FAN_SAMPLES, ROUNDOFF_ERROR)


def wrap_ellipsoid(p1, p2, radii, quadrant="all", method="hybrid", want_points=False) -> WrapSolution:
    """``WrapEllipsoid::wrapLine`` for segments p1-p2 (n, 3) in the ellipsoid frame.

    ``radii``: (3,) or per segment (n, 3); ``quadrant``: string, or (axis, sign) per segment as a
    tuple of two (n,) arrays; ``method``: name or per-segment ids (0 hybrid, 1 midpoint, 2 axial).
    """
    p1 = np.atleast_2d(np.asarray(p1, dtype=float))
    p2 = np.atleast_2d(np.asarray(p2, dtype=float))
    n = p1.shape[0]
    dims = _as_rows(radii, n, 3)
    axis, sign = _quadrant_arrays(quadrant, n)
    meth = _method_array(method, n)
    sol = WrapSolution.empty(n, want_points)
    if n == 0:
        return sol
    factor = 3.0 / dims.sum(axis=1)
    P1 = p1 * factor[:, None]
    P2 = p2 * factor[:, None]
    A = dims * factor[:, None]
    p1e = _dot((P1 / A) ** 2, np.ones(3)) - 1.0
    p2e = _dot((P2 / A) ** 2, np.ones(3)) - 1.0
    inside = (p1e < -0.0001) | (p2e < -0.0001)
    sol.code[inside] = INSIDE_RADIUS
    p1p2 = P1 - P2
    ppm = _dot(_unit(P1), _unit(P2)) - 1.0
    ok = ~inside & ~(np.abs(ppm) < 0.0001)
    f1 = p1p2 / A
    f2 = P2 / A
    aa = _dot(f1, f1)
    bb = 2.0 * _dot(f1, f2)
    cc = _dot(f2, f2) - 1.0
    disc = bb * bb - 4.0 * aa * cc
    ok &= ~(disc < 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        sq = np.sqrt(np.where(disc < 0.0, 0.0, disc))
        l1 = (-bb + sq) / (2.0 * aa)
        l2 = (-bb - sq) / (2.0 * aa)
    ok &= (0.0 < l1) & (l1 < 1.0) & (0.0 < l2) & (l2 < 1.0)
    idx = np.nonzero(ok)[0]
    if idx.size == 0:
        return sol
    P1, P2, A, p1p2 = P1[idx], P2[idx], A[idx], p1p2[idx]
    fac, ax, sg, me = factor[idx], axis[idx], sign[idx], meth[idx]
    dims_i = dims[idx]
    m = idx.size
    rows = np.arange(m)
    R1 = P2 + l1[idx, None] * p1p2
    R2 = P2 + l2[idx, None] * p1p2
    r1r2 = R2 - R1
    # ---- wrapping plane
    mu = np.abs(_unit(p1p2))
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (0.0 - R1) / r1r2                                   # t[i] for each axis i
    t_sv = R1[:, None, :] + t[:, :, None] * r1r2[:, None, :]    # (m, 3 axes, 3)
    t_c1 = np.full((m, 3, 3), np.nan)
    for i in range(3):
        t_c1[:, i] = ellipsoid_closest_point(A, t_sv[:, i], special_axis=i, dims_for_special=dims_i)
    best = np.argmax(mu, axis=1)
    mu_b = mu[rows, best]
    t_b = t[rows, best]
    hybrid = me == 0
    axial = me == 2
    midpoint = me == 1
    # fade out Frans solutions whose sv falls near or beyond the chord ends
    fade = hybrid & (mu_b > MU_BLEND_MIN)
    s = np.ones(m)
    s = np.where((t_b < 0.0) | (t_b > 1.0), 0.0,
                 np.where(t_b < SV_BOUNDARY_BLEND, t_b / SV_BOUNDARY_BLEND,
                          np.where(t_b > 1.0 - SV_BOUNDARY_BLEND, (1.0 - t_b) / SV_BOUNDARY_BLEND, 1.0)))
    adj = fade & (s < 1.0)
    mu_b = np.where(adj, MU_BLEND_MIN + s * (mu_b - MU_BLEND_MIN), mu_b)
    c1 = np.full((m, 3), np.nan)
    sv = np.full((m, 3), np.nan)
    frans = (hybrid | axial) & (axial | (mu_b > MU_BLEND_MIN))
    c1[frans] = t_c1[rows[frans], best[frans]]
    sv[frans] = t_sv[rows[frans], best[frans]]
    fan_weight = np.full(m, -np.inf)
    fan = hybrid & (mu_b < MU_BLEND_MAX)
    if fan.any():
        fi = np.nonzero(fan)[0]
        mid = R1[fi] + 0.5 * r1r2[fi]
        vsum = _fan_c1(R1[fi], r1r2[fi], A[fi], t_c1[fi, 0])
        tc0 = mid + vsum
        pure = mu_b[fi] <= MU_BLEND_MIN
        if pure.any():
            fp = fi[pure]
            c1[fp] = ellipsoid_closest_point(A[fp], tc0[pure], previous=c1[fp])
            sv[fp] = mid[pure]
            fan_weight[fp] = 1.0
        if (~pure).any():
            fb = fi[~pure]
            tt = (mu_b[fb] - MU_BLEND_MIN) / (MU_BLEND_MAX - MU_BLEND_MIN)
            one_minus = 1.0 - tt
            tc1 = ellipsoid_closest_point(A[fb], tc0[~pure], previous=t_c1[fb, 1])
            tc2 = tt[:, None] * c1[fb] + one_minus[:, None] * tc1
            sv[fb] = tt[:, None] * sv[fb] + one_minus[:, None] * mid[~pure]
            c1[fb] = ellipsoid_closest_point(A[fb], tc2, previous=c1[fb])
            fan_weight[fb] = one_minus
    if midpoint.any():
        mi = np.nonzero(midpoint)[0]
        sv[mi] = R1[mi] + 0.5 * (R2[mi] - R1[mi])
        c1[mi] = ellipsoid_closest_point(A[mi], sv[mi], previous=c1[mi])
    use_c1 = np.where(axial, (t_b > 0.0) & (t_b < 1.0), True)
    R1 = np.where(use_c1[:, None], c1, R1)
    R2 = np.where(use_c1[:, None], c1, R2)
    # ---- quadrant constraint: flip c1 to the active side
    cons = sg != 0
    if cons.any():
        dist = c1[rows, ax]                                  # m = 0
        flip = cons & (_dsign(dist) != sg)
        if flip.any():
            fl = np.nonzero(flip)[0]
            orig = c1[fl].copy()
            c1[fl, ax[fl]] = -c1[fl, ax[fl]]
            R1[fl] = c1[fl]
            R2[fl] = c1[fl]
            # OpenSim tests EQUAL_WITHIN_ERROR(fanWeight, -Infinity), which is never true
            # (-inf - -inf is NaN), so an unset fan weight stays -inf and no blending follows.
            fw = np.minimum(fan_weight[fl], 1.0)
            blend = fw > 0.0
            if blend.any():
                fb = fl[blend]
                axb = ax[fb]
                bis = (orig[blend, axb] + c1[fb, axb]) / 2.0
                c1[fb, axb] = c1[fb, axb] + fw[blend] * (bis - c1[fb, axb])
                c1[fb] = ellipsoid_closest_point(A[fb], c1[fb].copy(), previous=c1[fb])
    p1c1 = P1 - c1
    vs = _unit(np.cross(p1p2, p1c1))
    vs4 = -_dot(vs, c1)
    pe = np.concatenate([p1e[idx], p2e[idx]])
    rr = _calc_tangent_points(pe, np.concatenate([R1, R2]), np.concatenate([P1, P2]),
                              np.concatenate([A, A]), np.concatenate([vs, vs]), np.concatenate([vs4, vs4]))
    R1, R2 = rr[:m], rr[m:]
    far = np.zeros(m, dtype=bool)
    length, pts, w1, w2 = _ellipsoid_surface_path(R1, R2, A, vs, vs4, far, fac, want_points, cons.any())
    if cons.any():
        has_inner = np.isfinite(w1[:, 0])
        chk = cons & has_inner
        if chk.any():
            r1p1 = _unit(P1 - R1)
            r1w1 = _unit(w1 - R1)
            r2p2 = _unit(P2 - R2)
            r2w2 = _unit(w2 - R2)
            wrong = chk & ((_dot(r1p1, r1w1) > 0.0) | (_dot(r2p2, r2w2) > 0.0))
            if wrong.any():
                wi = np.nonzero(wrong)[0]
                farw = np.ones(wi.size, dtype=bool)
                l2_, p2_, _, _ = _ellipsoid_surface_path(R1[wi], R2[wi], A[wi], vs[wi], vs4[wi], farw,
                                                         fac[wi], want_points, False)
                length[wi] = l2_
                if want_points:
                    for j, k in enumerate(wi):
                        pts[k] = p2_[j]
    sol.code[idx] = MANDATORY_WRAP
    sol.r1[idx] = R1 / fac[:, None]
    sol.r2[idx] = R2 / fac[:, None]
    sol.length[idx] = length / fac
    if want_points:
        for j, k in enumerate(idx):
            sol.points[k] = pts[j] / fac[j]
    return sol


def _quadrant_arrays(quadrant, n):
    if isinstance(quadrant, str):
        ax, sg = parse_quadrant(quadrant)
        return np.full(n, ax), np.full(n, sg)
    ax, sg = quadrant
    return _as_int(ax, n), _as_int(sg, n)


def _method_array(method, n):
    if isinstance(method, str):
        return np.full(n, method_id(method))
    return _as_int(method, n)


# ---------------------------------------------------------------------------------------------
# cylinder
# ---------------------------------------------------------------------------------------------

_P0 = np.array([0.0, 0.0, -1.0])
_DN = np.array([0.0, 0.0, 1.0])


def _axis_point(p):
    """Closest point on the cylinder axis (through p0 = (0,0,-1), direction z), as OpenSim does."""
    return _closest_on_line(p, _P0, _DN)[0]


def _tangent_candidates(p, radius):
    pax = _axis_point(p)
    vv, dist_ax = _normalize(p - pax)
    with np.errstate(invalid="ignore", divide="ignore"):
        sin_theta = radius / dist_ax
        dist = radius * sin_theta
        pp = pax + dist[:, None] * vv
        dist = np.sqrt(radius * radius - dist * dist)
    uu = np.cross(np.broadcast_to(_DN, vv.shape), vv)
    return pax, dist_ax, pp + dist[:, None] * uu, pp - dist[:, None] * uu


def _spiral_point(r1a, axial_vec, uu, sweep, t, radius):
    """A point of the helix: r1a + radius * Rz(t sweep) uu + t axial_vec."""
    ang = t * sweep
    c, s = np.cos(ang), np.sin(ang)
    rad = np.stack([c * uu[:, 0] - s * uu[:, 1], s * uu[:, 0] + c * uu[:, 1], uu[:, 2]], axis=1)
    return r1a + radius[:, None] * rad + t[:, None] * axial_vec


def _spiral_geometry(r1, r2, radius, far):
    """Helix from r1 to r2 as OpenSim 4.6 computes it.

    The turn angle is the signed angle ``s`` from r1 to r2 about the cylinder axis (+z); a long
    (far-side) wrap takes ``2 pi - s``. For s < 0 that is more than a full turn (the short way
    plus one revolution), which is what OpenSim 4.6 returns (checked against it); the older
    ``acos``-based code gave ``2 pi - |s|``. Returns (r1a, axial_vec, uu, theta, sweep, length)
    with ``sweep`` the signed rotation about +z that carries r1 to r2 along the drawn helix.
    """
    r1a = _axis_point(r1)
    r2a = _axis_point(r2)
    axial_vec = r2a - r1a
    axial_dist = _norm(axial_vec)
    uu = (r1 - r1a) / radius[:, None]
    vv = (r2 - r2a) / radius[:, None]
    cos_t = _dot(uu, vv) / (_norm(uu) * _norm(vv))
    zc = uu[:, 0] * vv[:, 1] - uu[:, 1] * vv[:, 0]
    s = _acos(cos_t) * np.where(zc < 0.0, -1.0, 1.0)
    theta = np.where(far, 2.0 * np.pi - s, s)
    sweep = np.where(far, -theta, theta)
    x = radius * theta
    length = np.sqrt(x * x + axial_dist * axial_dist)
    return r1a, axial_vec, uu, theta, sweep, length


def _adjust_tangent_point(pt1, r1, w1):
    """WrapCylinder::_adjust_tangent_point (vectorised): new r1 and whether it moved."""
    pr = _unit(r1 - pt1)
    rw = _unit(w1 - r1)
    alpha = _acos(pr[:, 2])
    omega = _acos(rw[:, 2])
    move = np.abs(alpha - omega) > TANGENCY_THRESHOLD
    if move.any():
        dn = np.broadcast_to(_DN, r1.shape)
        p1a, _ = _closest_on_line(pt1, r1, dn)
        w1a, _ = _closest_on_line(w1, r1, dn)
        _, _, p1aw1a, _ = _intersect_lines(pt1, w1, p1a, w1a)
        new = r1 + 1.5 * (p1aw1a - r1)
        r1 = np.where(move[:, None], new, r1)
    return r1, move


def _make_spiral_path(p1, p2, r1, r2, radius, far, adjust, want_points):
    """WrapCylinder::_make_spiral_path: helical length (and points), optional tangent adjustment."""
    r1 = r1.copy()
    r2 = r2.copy()
    if adjust:
        iterations = np.zeros(r1.shape[0], dtype=int)
        todo = np.arange(r1.shape[0])
        while todo.size:
            r1a, axial_vec, uu, theta, sweep, length = _spiral_geometry(r1[todo], r2[todo], radius[todo], far[todo])
            nseg = np.maximum(np.nan_to_num(length / SPIRAL_SEGMENT).astype(int), 1)
            can = (nseg > 1) & (iterations[todo] < CYL_MAX_ITERATIONS)
            if not can.any():
                break
            c = np.nonzero(can)[0]
            tk = 1.0 / nseg[c]
            w = _spiral_point(r1a[c], axial_vec[c], uu[c], sweep[c], tk, radius[todo][c])
            wt = _spiral_point(r1a[c], axial_vec[c], uu[c], sweep[c], 1.0 - tk, radius[todo][c])
            rows = todo[c]
            n1, m1 = _adjust_tangent_point(p1[rows], r1[rows], w)
            n2, m2 = _adjust_tangent_point(p2[rows], r2[rows], wt)
            r1[rows] = n1
            r2[rows] = n2
            moved = m1 | m2
            iterations[rows[moved]] += 1
            todo = rows[moved]
    r1a, axial_vec, uu, theta, sweep, length = _spiral_geometry(r1, r2, radius, far)
    points = None
    if want_points:
        points = []
        nseg = np.maximum(np.nan_to_num(length / SPIRAL_SEGMENT).astype(int), 1)
        for k in range(r1.shape[0]):
            tt = np.arange(nseg[k] + 1) / nseg[k]
            one = lambda a: np.repeat(np.asarray(a)[None], tt.size, axis=0)   # noqa: E731
            points.append(_spiral_point(one(r1a[k]), one(axial_vec[k]), one(uu[k]), one(sweep[k]), tt,
                                        one(radius[k])))
    return r1, r2, length, points


def wrap_cylinder(p1, p2, radius, length, quadrant="all", adjust_tangents=False,
                  want_points=False) -> WrapSolution:
    """``WrapCylinder::wrapLine`` for segments p1-p2 (n, 3) in the cylinder frame (axis z).

    ``radius`` and ``length`` scalars or (n,); ``quadrant`` a string or (axis, sign) arrays.
    ``adjust_tangents``: run ``_make_spiral_path``'s tangent adjustment (OpenSim does so only when
    drawing, or for paths with several wraps); default False, as OpenSim 4.6 computes single-wrap
    paths without a visualiser.
    """
    p1 = np.atleast_2d(np.asarray(p1, dtype=float))
    p2 = np.atleast_2d(np.asarray(p2, dtype=float))
    n = p1.shape[0]
    R = _as_rows(radius, n)
    Lc = _as_rows(length, n)
    axis, sign = _quadrant_arrays(quadrant, n)
    adjust = np.broadcast_to(np.asarray(adjust_tangents, dtype=bool), (n,))
    sol = WrapSolution.empty(n, want_points)
    if n == 0:
        return sol
    r_sq = R * R
    d1 = _norm(p1 - _axis_point(p1)) ** 2
    d2 = _norm(p2 - _axis_point(p2)) ** 2
    inside = (d1 < r_sq) | (d2 < r_sq)
    sol.code[inside] = INSIDE_RADIUS
    rows_all = np.arange(n)
    cyl_start = np.zeros((n, 3))
    cyl_end = np.zeros((n, 3))
    cyl_start[:, 2] = -0.5 * Lc
    cyl_end[:, 2] = 0.5 * Lc
    near12, t12, near00, _ = _intersect_lines(p1, p2, cyl_start, cyl_end)
    with np.errstate(invalid="ignore"):
        hits = (_norm(near12 - near00) ** 2 < r_sq) & (t12 > 0.0) & (t12 < 1.0)
    constrained = sign != 0
    code = np.full(n, WRAPPED)
    ok = ~inside
    un = ok & ~constrained
    code[un & hits] = MANDATORY_WRAP
    ok &= ~(un & ~hits)
    s1 = _dsign(p1[rows_all, axis])
    s2 = _dsign(p2[rows_all, axis])
    sn = _dsign(near12[rows_all, axis])
    on_side = constrained & ((s1 == sign) | (s2 == sign))
    code[ok & on_side & hits] = MANDATORY_WRAP
    maybe = on_side & ~hits
    potential = maybe & (s1 != s2) & (sn != sign)
    ok &= ~(maybe & ~potential)
    idx = np.nonzero(ok)[0]
    if idx.size == 0:
        return sol
    P1, P2, Rr, ax_, sg_ = p1[idx], p2[idx], R[idx], axis[idx], sign[idx]
    m = idx.size
    rows = np.arange(m)
    p11, p11_dist, r1a, r1b = _tangent_candidates(P1, Rr)
    p22, p22_dist, r2a, r2b = _tangent_candidates(P2, Rr)
    r1 = np.empty((m, 3))
    r2 = np.empty((m, 3))
    far = np.zeros(m, dtype=bool)
    long_wrap = np.zeros(m, dtype=bool)
    cons = sg_ != 0
    if cons.any():
        c = np.nonzero(cons)[0]
        r1am, r1bm, r2am, r2bm = r1a[c] - p11[c], r1b[c] - p11[c], r2a[c] - p22[c], r2b[c] - p22[c]
        alpha = _acos(_dot(r1am, r2bm) / (_norm(r1am) * _norm(r2bm)))
        beta = _acos(_dot(r1bm, r2am) / (_norm(r1bm) * _norm(r2am)))
        sgc, axc = sg_[c], ax_[c]
        cr = np.arange(c.size)
        A1 = _dsign(r1a[c][cr, axc]) == sgc
        B1 = _dsign(r1b[c][cr, axc]) == sgc
        A2 = _dsign(r2a[c][cr, axc]) == sgc
        B2 = _dsign(r2b[c][cr, axc]) == sgc
        gt = alpha > beta
        # choice "b-a": r1 = r1b, r2 = r2a; choice "a-b": r1 = r1a, r2 = r2b
        use_ba = np.zeros(c.size, dtype=bool)
        farc = np.zeros(c.size, dtype=bool)
        both = A1 & B1
        use_ba[both & A2] = True
        farc[both & A2] = ~gt[both & A2]
        farc[both & ~A2] = gt[both & ~A2]
        only_a = A1 & ~B1
        farc[only_a] = gt[only_a]
        only_b = ~A1 & B1
        use_ba[only_b] = True
        farc[only_b] = ~gt[only_b]
        none = ~A1 & ~B1
        s_a2 = none & A2
        use_ba[s_a2] = True
        farc[s_a2] = ~gt[s_a2]
        s_b2 = none & ~A2 & B2
        farc[s_b2] = gt[s_b2]
        s_no = none & ~A2 & ~B2
        use_ba[s_no] = ~gt[s_no]
        farc[s_no] = True
        r1[c] = np.where(use_ba[:, None], r1b[c], r1a[c])
        r2[c] = np.where(use_ba[:, None], r2a[c], r2b[c])
        far[c] = farc
        sum_musc = (r1[c] - P1[c]) + (r2[c] - P2[c])
        sum_r = (r1[c] - p11[c]) + (r2[c] - p22[c])
        long_wrap[c] = _dot(sum_r, sum_musc) < 0.0
    if (~cons).any():
        u = np.nonzero(~cons)[0]
        r1am, r1bm = _unit(r1a[u] - p11[u]), _unit(r1b[u] - p11[u])
        r2am, r2bm = _unit(r2a[u] - p22[u]), _unit(r2b[u] - p22[u])
        d1_, d2_, d3_, d4_ = _dot(r1am, r2am), _dot(r1am, r2bm), _dot(r1bm, r2am), _dot(r1bm, r2bm)
        c1_ = (d1_ > d2_) & (d1_ > d3_) & (d1_ > d4_)
        c2_ = ~c1_ & (d2_ > d3_) & (d2_ > d4_)
        c3_ = ~c1_ & ~c2_ & (d3_ > d4_)
        first_a = c1_ | c2_
        second_a = c1_ | c3_
        r1[u] = np.where(first_a[:, None], r1a[u], r1b[u])
        r2[u] = np.where(second_a[:, None], r2a[u], r2b[u])
    # apex of the wrap and the plane through p1, p2 and the apex
    with np.errstate(invalid="ignore", divide="ignore"):
        tt = p11_dist / (p11_dist + p22_dist)
    mpt = P1 + tt[:, None] * (P2 - P1)
    axispt = _axis_point(mpt)
    l1 = _unit(P1 - axispt)
    l2 = _unit(P2 - axispt)
    pn = _unit(np.cross(l1, l2))
    dn = np.broadcast_to(_DN, pn.shape)
    vert1 = _unit(np.cross(dn, pn))
    vert2 = _unit(np.cross(pn, dn))
    apex1 = axispt + Rr[:, None] * vert1
    apex2 = axispt + Rr[:, None] * vert2
    dist1 = _norm(mpt - apex1) ** 2
    dist2 = _norm(mpt - apex2) ** 2
    pick1 = np.where(far, ~(dist1 < dist2), dist1 < dist2)
    apex = np.where(pick1[:, None], apex1, apex2)
    uu = _unit(P1 - apex)
    vv = _unit(P2 - apex)
    pn = _unit(np.cross(uu, vv))
    d = -_dot(P1, pn)
    hit1, r1p = _intersect_seg_plane(r1 - 10.0 * _DN, r1 + 10.0 * _DN, pn, d)
    hit2, r2p = _intersect_seg_plane(r2 - 10.0 * _DN, r2 + 10.0 * _DN, pn, d)
    # OpenSim passes p22 (a point) as the line direction here; p22 lies on the axis, so this is
    # the axis direction (or zero when p22 is the origin): reproduced as is.
    q1, _ = _closest_on_line(r1p, p11, p22)
    take1 = hit1 & (_norm(q1 - p22) ** 2 < _norm(p11 - p22) ** 2)
    q2, _ = _closest_on_line(r2p, p11, p22)
    take2 = hit2 & (_norm(q2 - p11) ** 2 < _norm(p22 - p11) ** 2)
    r1 = np.where(take1[:, None], r1p, r1)
    r2 = np.where(take2[:, None], r2p, r2)
    half = Lc[idx] / 2.0
    out1 = (r1[:, 2] < -half) | (r1[:, 2] > half)
    out2 = (r2[:, 2] < -half) | (r2[:, 2] > half)
    keep = ~(out1 & out2)
    k = np.nonzero(keep)[0]
    if k.size == 0:
        return sol
    r1k, r2k, Lk, pts = _make_spiral_path(P1[k], P2[k], r1[k], r2[k], Rr[k], long_wrap[k], bool(adjust[idx[k]].any()),
                                          want_points)
    g = idx[k]
    sol.code[g] = code[g]
    sol.r1[g] = r1k
    sol.r2[g] = r2k
    sol.length[g] = Lk
    if want_points:
        for j, gi in enumerate(g):
            sol.points[gi] = pts[j]
    del rows
    return sol


# ---------------------------------------------------------------------------------------------
# sphere
# ---------------------------------------------------------------------------------------------


def _sphere_tangents(p, n_hat, radius):
    """Tangent point candidates from p in the plane with normal n_hat (WrapSphere's r?a, r?b)."""
    y = _unit(-p)
    z = np.cross(n_hat, y)
    pm = _norm(p)
    with np.errstate(invalid="ignore"):
        a1 = np.arcsin(radius / pm)
    # column 1 of [n y z] * Rx(angle) (Make3x3DirCosMatrix rows (1,0,0),(0,c,s),(0,-s,c))
    c, s = np.cos(a1), np.sin(a1)
    col_pos = y * c[:, None] - z * s[:, None]
    col_neg = y * c[:, None] + z * s[:, None]
    scale = (pm * np.cos(a1))[:, None]
    return p + col_pos * scale, p + col_neg * scale


def wrap_sphere(p1, p2, radius, quadrant="all", want_points=False) -> WrapSolution:
    """``WrapSphere::wrapLine`` for segments p1-p2 (n, 3) in the sphere frame."""
    p1 = np.atleast_2d(np.asarray(p1, dtype=float))
    p2 = np.atleast_2d(np.asarray(p2, dtype=float))
    n = p1.shape[0]
    R = _as_rows(radius, n)
    axis, sign = _quadrant_arrays(quadrant, n)
    sol = WrapSolution.empty(n, want_points)
    if n == 0:
        return sol
    inside = (_norm(p1) < R) | (_norm(p2) < R)
    sol.code[inside] = INSIDE_RADIUS
    ri = p1 - p2
    mp = -p2
    a = _dot(ri, ri)
    b = -2.0 * _dot(mp, ri)
    c = _dot(mp, mp) - R * R
    disc = b * b - 4.0 * a * c
    ok = ~inside & ~(disc < 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        sq = np.sqrt(np.where(disc < 0.0, 0.0, disc))
        l1 = (-b + sq) / (2.0 * a)
        l2 = (-b - sq) / (2.0 * a)
    ok &= (0.0 < l1) & (l1 < 1.0) & (0.0 < l2) & (l2 < 1.0) & ~(l1 < l2)
    idx = np.nonzero(ok)[0]
    if idx.size == 0:
        return sol
    P1, P2, Rr, ax_, sg_ = p1[idx], p2[idx], R[idx], axis[idx], sign[idx]
    m = idx.size
    rows = np.arange(m)
    p1p2 = _unit(P1 - P2)
    np2 = _unit(P2)
    hp2 = np.cross(p1p2, np2)
    degenerate = _norm(hp2) < 0.00001
    if degenerate.any():
        # OpenSim falls back on the previous wrap's tangent points here (state this module does
        # not keep): such segments are reported as wrap errors.
        sol.code[idx[degenerate]] = WRAP_ERROR
    nh = _unit(hp2)
    r1a, r1b = _sphere_tangents(P1, nh, Rr)
    r2a, r2b = _sphere_tangents(P2, nh, Rr)
    r1am, r1bm, r2am, r2bm = _unit(r1a), _unit(r1b), _unit(r2a), _unit(r2b)
    j1, j2, j3, j4 = _dot(r1am, r2am), _dot(r1am, r2bm), _dot(r1bm, r2am), _dot(r1bm, r2bm)
    c1_ = (j1 > j2) & (j1 > j3) & (j1 > j4)
    c2_ = ~c1_ & (j2 > j3) & (j2 > j4)
    c3_ = ~c1_ & ~c2_ & (j3 > j4)
    first_a = c1_ | c2_
    second_a = c1_ | c3_
    r1 = np.where(first_a[:, None], r1a, r1b)
    r2 = np.where(second_a[:, None], r2a, r2b)
    code = np.full(m, WRAPPED)
    far = np.zeros(m, dtype=bool)
    keep = ~degenerate
    cons = (sg_ != 0) & keep
    if cons.any():
        s1 = _dsign(P1[rows, ax_])
        s2 = _dsign(P2[rows, ax_])
        on_side = cons & ((s1 == sg_) | (s2 == sg_))
        mm, tt = _closest_on_line(np.zeros_like(P1), P1, p1p2)
        tt = -tt
        hit = (_norm(mm) ** 2 < Rr * Rr) & (tt > 0.0) & (tt < 1.0)
        code[on_side & hit] = MANDATORY_WRAP
        pot = on_side & ~hit & (s1 != s2) & (_dsign(mm[rows, ax_]) != sg_)
        keep &= ~(on_side & ~hit & ~pot)
        redo = cons & keep & ((s1 != sg_) | (s2 != sg_))
        if redo.any():
            wrapaxis = np.zeros((m, 3))
            wrapaxis[rows, ax_] = sg_
            sm = _unit(-P1 - P2)
            pick_a1 = _dot(r1am, sm) > _dot(r1bm, sm)
            pick_a2 = _dot(r2am, sm) > _dot(r2bm, sm)
            nr1 = np.where(pick_a1[:, None], r1a, r1b)
            nr11 = np.where(pick_a1[:, None], r1b, r1a)
            nr2 = np.where(pick_a2[:, None], r2a, r2b)
            nr22 = np.where(pick_a2[:, None], r2b, r2a)
            sm2 = _unit((nr1 - P1) + (nr2 - P2))
            flip = _dot(sm2, wrapaxis) < 0.0
            fr1 = np.where(flip[:, None], nr11, nr1)
            fr2 = np.where(flip[:, None], nr22, nr2)
            r1 = np.where(redo[:, None], fr1, r1)
            r2 = np.where(redo[:, None], fr2, r2)
            sum_musc = (r1 - P1) + (r2 - P2)
            sum_r = r1 + r2
            far = redo & (_dot(sum_r, sum_musc) < 0.0)
    k = np.nonzero(keep)[0]
    r1n, r2n = _unit(r1), _unit(r2)
    angle = _acos(_dot(r1n, r2n))
    angle = np.where(far, -(2.0 * np.pi - angle), angle)
    wlen = Rr * angle
    g = idx[k]
    sol.code[g] = code[k]
    sol.r1[g] = r1[k]
    sol.r2[g] = r2[k]
    sol.length[g] = wlen[k]
    if want_points:
        # OpenSim's own sphere wrap points are mis-scaled (an angle in radians converted from
        # degrees once more); here the drawn arc is the great circle the length refers to.
        axis3 = _unit(np.cross(r1n, r2n))
        for j in k:
            nseg = max(int(abs(wlen[j]) / SPIRAL_SEGMENT), 1)
            sweep = angle[j] if not far[j] else -(2.0 * np.pi - abs(_acos(_dot(r1n[j], r2n[j]))))
            ang = np.linspace(0.0, sweep, nseg + 1)
            pts = _rotate_about(np.repeat(axis3[j:j + 1], ang.size, 0), ang, np.repeat(r1[j:j + 1], ang.size, 0))
            pts[0], pts[-1] = r1[j], r2[j]
            sol.points[idx[j]] = pts
    return sol


# ---------------------------------------------------------------------------------------------
# torus
# ---------------------------------------------------------------------------------------------


def _circle_line_param(p1, p2, radius):
    """Root u of WrapTorus::calcCircleResids (the stationary distance of line point p1 + u n from
    the circle of ``radius`` in z = 0), from u = 0 as OpenSim's lmdif starts."""
    d = p2 - p1
    nrm = _norm(d)
    nv = d / nrm[:, None]
    c2 = 2.0 * _dot(p1, nv)
    c3 = p1[:, 0] * nv[:, 0] + p1[:, 1] * nv[:, 1]
    c4 = nv[:, 0] ** 2 + nv[:, 1] ** 2
    c5 = p1[:, 0] ** 2 + p1[:, 1] ** 2

    def res(u):
        with np.errstate(invalid="ignore", divide="ignore"):
            return c2 + 2.0 * u - 2.0 * radius * (2.0 * c4 * u + 2.0 * c3) / np.sqrt(u * u * c4 + 2.0 * c3 * u + c5)

    u = np.zeros(p1.shape[0])
    h = 1e-7 * np.maximum(1.0, nrm)
    for _ in range(100):
        f = res(u)
        df = (res(u + h) - res(u - h)) / (2.0 * h)
        with np.errstate(invalid="ignore", divide="ignore"):
            step = np.where(np.abs(df) > 1e-300, f / df, 0.0)
        step = np.clip(np.nan_to_num(step), -nrm, nrm)
        u = u - step
        if np.all(np.abs(step) < 1e-12 * np.maximum(1.0, nrm)):
            break
    return u, nv


def wrap_torus(p1, p2, inner_radius, outer_radius, quadrant="all", want_points=False) -> WrapSolution:
    """``WrapTorus::wrapLine``: segments p1-p2 (n, 3) in the torus frame (axis z).

    ``outer_radius`` is the radius of the centre circle of the tube, ``inner_radius`` the tube's
    radius (OpenSim's naming). As OpenSim, the path wraps on the inside of the tube (a ``+x``
    cylinder whose +x axis points to the torus centre); results are reported as ``wrapped``.
    """
    p1 = np.atleast_2d(np.asarray(p1, dtype=float))
    p2 = np.atleast_2d(np.asarray(p2, dtype=float))
    n = p1.shape[0]
    rin = _as_rows(inner_radius, n)
    rout = _as_rows(outer_radius, n)
    axis, sign = _quadrant_arrays(quadrant, n)
    sol = WrapSolution.empty(n, want_points)
    if n == 0:
        return sol
    u1, n1 = _circle_line_param(p1, p2, rout)
    a1 = p1 + u1[:, None] * n1
    u2, n2 = _circle_line_param(p2, p1, rout)
    a2 = p2 + u2[:, None] * n2

    def dist(x):
        rho = np.sqrt(x[:, 0] ** 2 + x[:, 1] ** 2)
        with np.errstate(invalid="ignore"):
            return np.sqrt(_dot(x, x) + rout * rout - 2.0 * rout * rho)

    dist1, dist2 = dist(a1), dist(a2)
    rows = np.arange(n)
    better0 = dist1 < dist2
    cons = sign != 0
    ok = np.ones(n, dtype=bool)
    if cons.any():
        s1 = _dsign(a1[rows, axis]) == sign
        s2 = _dsign(a2[rows, axis]) == sign
        better0 = np.where(cons, np.where(s1 & s2, dist1 < dist2, s1), better0)
        ok = ~cons | s1 | s2
    apt = np.where(better0[:, None], a1, a2)
    mag = np.sqrt(apt[:, 0] ** 2 + apt[:, 1] ** 2)
    closest = np.zeros((n, 3))
    closest[:, 0] = apt[:, 0] * rout / mag
    closest[:, 1] = apt[:, 1] * rout / mag
    cpt = -closest
    xax = _unit(cpt)
    yax = np.broadcast_to(np.array([0.0, 0.0, -1.0]), xax.shape)
    zax = np.cross(xax, yax)
    Rm = np.stack([xax, yax, zax], axis=1)            # rows: cylinder axes in the torus frame
    P = np.einsum("nij,nj->ni", Rm, cpt)
    q1 = np.einsum("nij,nj->ni", Rm, p1) + P
    q2 = np.einsum("nij,nj->ni", Rm, p2) + P
    idx = np.nonzero(ok)[0]
    cyl = wrap_cylinder(q1[idx], q2[idx], rin[idx], TORUS_CYL_LENGTH, quadrant=(np.zeros(idx.size, int),
                                                                               np.ones(idx.size, int)),
                        adjust_tangents=True, want_points=want_points)
    w = cyl.wraps
    g = idx[w]
    back = lambda x, Rg, Pg: np.einsum("nji,nj->ni", Rg, x - Pg)   # noqa: E731
    sol.code[idx] = np.where(w, WRAPPED, np.where(cyl.code == INSIDE_RADIUS, INSIDE_RADIUS, NO_WRAP))
    sol.r1[g] = back(cyl.r1[w], Rm[g], P[g])
    sol.r2[g] = back(cyl.r2[w], Rm[g], P[g])
    sol.length[g] = cyl.length[w]
    if want_points:
        for j, gi in zip(np.nonzero(w)[0], g):
            pts = cyl.points[j]
            sol.points[gi] = np.einsum("ji,kj->ki", Rm[gi], pts - P[gi])
    return sol


# ---------------------------------------------------------------------------------------------
# dispatch
# ---------------------------------------------------------------------------------------------


def wrap_segments(wrap_type: str, dimensions: dict, p1, p2, quadrant="all", method="hybrid",
                  want_points=False, adjust_tangents=False) -> WrapSolution:
    """Wrap segments over a surface of OpenSim type ``wrap_type`` (local frame of the surface).

    ``dimensions`` as :class:`kneeflow.ms.osim.WrapObject`: {radii}, {radius, length}, {radius},
    {inner_radius, outer_radius}; values may be per segment.
    """
    if wrap_type == "WrapEllipsoid":
        return wrap_ellipsoid(p1, p2, dimensions["radii"], quadrant, method, want_points)
    if wrap_type == "WrapCylinder":
        return wrap_cylinder(p1, p2, dimensions["radius"], dimensions["length"], quadrant,
                             adjust_tangents=adjust_tangents, want_points=want_points)
    if wrap_type == "WrapSphere":
        return wrap_sphere(p1, p2, dimensions["radius"], quadrant, want_points)
    if wrap_type == "WrapTorus":
        return wrap_torus(p1, p2, dimensions["inner_radius"], dimensions["outer_radius"], quadrant,
                          want_points)
    raise ValueError(f"unsupported wrap object type {wrap_type!r} (WrapEllipsoid, WrapCylinder, "
                     "WrapSphere, WrapTorus)")
