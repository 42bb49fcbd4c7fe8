"""Muscle-tendon and ligament path lengths with OpenSim-compatible wrapping, and moment arms.

``path_lengths(model, paths, q)`` gives the length of each ``GeometryPath`` at coordinate values
``q`` (``(n_frames, n_coords)`` in ``model.coordinate_names`` order, one pose ``(n_coords,)``, or a
dict name -> value(s); missing coordinates take their defaults), as OpenSim 4.x ``GeometryPath``
computes it (``computePath`` / ``applyWrapObjects`` / ``calcLengthAfterPathComputation``):

* the path is the list of *active* points (ConditionalPathPoints inside their coordinate range,
  MovingPathPoints placed by their functions);
* each ``PathWrap`` (in the order listed) considers the segments between the first and last active
  points of its ``range`` (1-based point indices into the PathPointSet, inactive points
  included; values < 1 mean the first / last point). The first segment that crosses the surface
  (``mandatoryWrap``) is wrapped; otherwise, of the segments that may wrap (``wrapped``: quadrant
  constrained surfaces, spheres), the one with the smallest length increase. The two tangent points
  are inserted into the path as "wrap points"; the length between them is the surface path length
  of :mod:`kneeflow.ms.wrapping`, every other segment is straight;
* with two or more wraps, the wraps are applied in turn on the path that already carries the
  previous wraps' points, and the whole pass is repeated (at most 8 times) until the length
  changes by less than 0.5 mm; if the first wrap does not wrap and the second has an end point
  inside its surface, their order is swapped after the first pass (OpenSim's rule). Cylinders
  then run their tangent adjustment (OpenSim's non-``singleWrap`` branch), and distances to wrap
  points use the location of the pass in which OpenSim first read them (its per-state cache of
  ``Point::getLocationInGround`` is not refreshed when a later pass moves a wrap point); both
  reproduce OpenSim 4.6 (checked: two spheres to 1e-12 m; cylinder + ellipsoid (+ sphere) paths to
  ~1e-4 mm typically, ~0.3 mm where the passes oscillate, and not at all in OpenSim's own
  runaway long-wrap cylinder cases).

Wrap objects whose ``active`` flag is false are skipped. The wrap geometry of every segment of
every path and frame of one surface type is computed in a single vectorised call, so many frames
(or many perturbed poses, for moment arms) cost little more than one.

``moment_arms(model, q, muscle_names, coordinate_names)`` gives r = -dL/dq as OpenSim's
``computeMomentArm`` does (default ``method="opensim"``: the virtual-work moment arm of its
``MomentArmSolver``, equal to OpenSim's to ~1e-10 m on DM and Lenhart, wrapping muscles and
patellofemoral coordinates included), or by central differences of the length
(``method="central"``, step 1e-6 rad or m), which differs from it where OpenSim's wrap paths are
not locally shortest or jump (see :func:`moment_arms`). Perturbing an independent coordinate of a ``CoordinateCouplerConstraint``
moves its dependents through the coupling (as OpenSim's ``computeMomentArm`` does); for a
dependent coordinate the partial derivative with that coupler released is returned. The mask marks
the pairs whose path the coordinate can change: it moves some of the bodies carrying the path's
points or wrap surfaces relative to the others, or drives a moving / conditional path point.
"""

from __future__ import annotations

import dataclasses
import weakref
from dataclasses import dataclass

import numpy as np

from .kinematics import body_transforms, coordinate_values
from .osim import GeometryPath, OsimModel, WrapObject
from .wrapping import (INSIDE_RADIUS, MANDATORY_WRAP, NO_WRAP, WRAPPED, method_id, parse_quadrant,
                       wrap_cylinder, wrap_ellipsoid, wrap_sphere, wrap_torus)

__all__ = ["PathSet", "path_lengths", "muscle_tendon_lengths", "ligament_lengths", "moment_arms",
           "spanning_mask", "path_geometry", "DEFAULT_STEP"]

DEFAULT_STEP = 1e-6
CONVERGENCE = 0.0005            # applyWrapObjects: stop when the length changes less (m)
MAX_PASSES = 8


# ---------------------------------------------------------------------------------------------
# compiled path description
# ---------------------------------------------------------------------------------------------


@dataclass
class _Wrap:
    obj: WrapObject
    method: int
    axis: int
    sign: int
    start: int                  # 0-based PathPointSet index range [start, end]
    end: int


@dataclass
class _Path:
    npts: int
    conditional: list[int]      # indices of ConditionalPathPoints
    wraps: list[_Wrap]


def wrap_record(model: OsimModel, pw, npts: int, where: str) -> _Wrap:
    if pw.wrap_object not in model.wrap_objects:
        raise ValueError(f"{where}: PathWrap refers to wrap object {pw.wrap_object!r}, which the model "
                         f"does not have (it has {', '.join(model.wrap_objects) or 'none'})")
    obj = model.wrap_objects[pw.wrap_object]
    if obj.type not in ("WrapEllipsoid", "WrapCylinder", "WrapSphere", "WrapTorus"):
        raise ValueError(f"{where}: wrap object {obj.name!r} of type {obj.type} is not supported "
                         "(WrapEllipsoid, WrapCylinder, WrapSphere, WrapTorus)")
    axis, sign = parse_quadrant(obj.quadrant)
    r0, r1 = pw.range
    start = r0 - 1 if r0 >= 1 else 0
    end = r1 - 1 if r1 >= 1 else npts - 1
    end = min(end, npts - 1)
    return _Wrap(obj=obj, method=method_id(pw.method), axis=axis, sign=sign, start=start, end=end)


class PathSet:
    """A list of ``GeometryPath``s of one model, prepared for repeated length evaluations.

    ``PathSet(model, paths, names=None)``; ``lengths(q)`` -> (n_frames, n_paths) (or (n_paths,)
    for one pose); ``geometry(q)`` -> per-path polylines (ground frame) including the wrap points
    and the surface points between them, for one pose.

    Point locations, moving-point functions, conditional ranges, wrap-object dimensions and
    ``active`` flags are read at every evaluation (so edits, e.g. calibrated attachments, take
    effect); the path structure (points, PathWraps, their ranges and methods, the surfaces'
    quadrants) is fixed when the PathSet is made (the module functions rebuild it when a path's
    point or wrap list changes).
    """

    def __init__(self, model: OsimModel, paths, names=None):
        self.model = model
        self.paths = list(paths)
        self.names = list(names) if names is not None else [f"path{i}" for i in range(len(self.paths))]
        self._compiled = []
        self._offsets = np.cumsum([0] + [len(gp.points) for gp in self.paths])
        groups: dict[str, list] = {}
        self._moving = []           # (path, point index, PathPoint)
        for ip, gp in enumerate(self.paths):
            if not isinstance(gp, GeometryPath):
                raise TypeError(f"{self.names[ip]}: expected a GeometryPath, got {type(gp).__name__}")
            if len(gp.points) < 2:
                raise ValueError(f"{self.names[ip]}: a path needs at least two points, has {len(gp.points)}")
            cond = [k for k, p in enumerate(gp.points) if p.type == "ConditionalPathPoint"]
            wraps = [wrap_record(model, pw, len(gp.points), self.names[ip]) for pw in gp.wraps]
            self._compiled.append(_Path(npts=len(gp.points), conditional=cond, wraps=wraps))
            for k, p in enumerate(gp.points):
                if p.type == "MovingPathPoint":
                    self._moving.append((ip, k, p))
                else:
                    groups.setdefault(p.body, []).append((ip, k, p))
        # fixed points by body: the PathPoint objects (read at every evaluation, so edited
        # locations, e.g. calibrated attachments, take effect) and their columns
        self._fixed = {b: ([g[2] for g in v], [self._col(g[0], g[1]) for g in v]) for b, v in groups.items()}
        self._signature = _signature(self.paths)

    def _col(self, ip, k):
        return int(self._offsets[ip] + k)

    # -----------------------------------------------------------------------------------------
    def _points(self, values, poses, n):
        """Ground positions of every point of every path: (n, total_points, 3), and activity."""
        total = int(self._offsets[-1])
        pts = np.empty((n, total, 3))
        for body, (points, cols) in self._fixed.items():
            F = np.stack([p.frame_in_body for p in points])
            loc = np.stack([p.location for p in points])
            rows = np.einsum("kij,kj->ki", F[:, :3, :3], loc) + F[:, :3, 3]
            T = poses[body]
            pts[:, cols] = np.einsum("nij,kj->nki", T[:, :3, :3], rows) + T[:, None, :3, 3]
        for ip, k, p in self._moving:
            loc = np.empty((n, 3))
            for a in range(3):
                coord = p.moving_coordinates[a]
                arg = values[coord] if coord else np.zeros(n)
                loc[:, a] = np.broadcast_to(p.location_functions[a].evaluate(arg), (n,))
            in_body = loc @ p.frame_in_body[:3, :3].T + p.frame_in_body[:3, 3]
            T = poses[p.body]
            pts[:, self._offsets[ip] + k] = np.einsum("nij,nj->ni", T[:, :3, :3], in_body) + T[:, :3, 3]
        active = np.ones((n, total), dtype=bool)
        for ip, c in enumerate(self._compiled):
            for k in c.conditional:
                p = self.paths[ip].points[k]
                v = values[p.coordinate]
                active[:, self._offsets[ip] + k] = (v >= p.range[0] - 1e-5) & (v <= p.range[1] + 1e-5)
        return pts, active

    def _state(self, q):
        values, single = coordinate_values(self.model, q)
        n = next(iter(values.values())).size if values else 1
        poses = body_transforms(self.model, {k: v for k, v in values.items()})
        if single or poses[self.model.ground.name].ndim == 2:
            poses = {k: (v[None] if v.ndim == 2 else v) for k, v in poses.items()}
        return values, single, n, poses

    # -----------------------------------------------------------------------------------------
    def lengths(self, q=None, subset=None) -> np.ndarray:
        """Path lengths at ``q``: (n_frames, n_paths), or (n_paths,) for one pose.

        ``subset``: indices of the paths to evaluate (the others are NaN).
        """
        out, single, _ = self._evaluate(q, subset, record=False)
        return out[0] if single else out

    def current_paths(self, q):
        """The current paths at one pose: lengths (n_paths,) and, per path, (points (k, 3) in
        ground, owners), owners[j] = ("point", i) for PathPointSet point i or ("wrap", WrapObject)
        for a tangent point (two consecutive points of one wrap bound its surface part)."""
        out, _, rec = self._evaluate(q, None, record=True)
        if out.shape[0] != 1:
            raise ValueError("current_paths: give one pose")
        return out[0], [(rec[ip][0][1][0], rec[ip][0][2]) for ip in range(len(self.paths))]

    def _evaluate(self, q, subset, record):
        """Lengths (n, n_paths), whether one pose was given, and (if ``record``) the current paths.

        The record is {path: [(frames, points (m, k, 3) ground, owners)]}, owners[j] = ("point", i)
        for PathPointSet point i or ("wrap", WrapObject) for a wrap point.
        """
        values, single, n, poses = self._state(q)
        pts, active = self._points(values, poses, n)
        which = range(len(self.paths)) if subset is None else list(subset)
        out = np.full((n, len(self.paths)), np.nan)
        rec: dict = {} if record else None
        jobs = []                      # single-wrap segment jobs
        for ip in which:
            c = self._compiled[ip]
            o = self._offsets[ip]
            P = pts[:, o:o + c.npts]
            A = active[:, o:o + c.npts]
            if not c.conditional:
                groups = [(np.arange(n), np.ones(c.npts, dtype=bool))]
            else:
                pat, inv = np.unique(A, axis=0, return_inverse=True)
                inv = np.asarray(inv).reshape(-1)
                groups = [(np.nonzero(inv == g)[0], pat[g]) for g in range(pat.shape[0])]
            for frames, mask in groups:
                idx = np.nonzero(mask)[0]
                Pg = P[frames][:, idx]
                seg = np.linalg.norm(np.diff(Pg, axis=1), axis=2) if idx.size > 1 else np.zeros((frames.size, 0))
                straight = seg.sum(axis=1)
                plain = [("point", int(i)) for i in idx]
                if not c.wraps or (len(c.wraps) == 1 and not c.wraps[0].obj.active):
                    out[frames, ip] = straight
                    if record:
                        rec.setdefault(ip, []).append((frames, Pg, plain))
                    continue
                if len(c.wraps) == 1:
                    w = c.wraps[0]
                    sel = idx[(idx >= w.start) & (idx <= w.end)]
                    if sel.size < 2:
                        out[frames, ip] = straight
                        if record:
                            rec.setdefault(ip, []).append((frames, Pg, plain))
                        continue
                    first = int(np.nonzero(idx == sel[0])[0][0])
                    last = int(np.nonzero(idx == sel[-1])[0][0])
                    jobs.append(dict(path=ip, frames=frames, w=w, seg_from=first, seg_to=last, P=Pg, seg=seg,
                                     straight=straight, owners=plain))
                else:
                    for j, f in enumerate(frames):
                        L, items = self._generic_frame(ip, Pg[j], idx, {b: T[f] for b, T in poses.items()},
                                                       want_items=record)
                        out[f, ip] = L
                        if record:
                            own = [("point", it[1]) if it[2] is None else ("wrap", c.wraps[it[2]].obj)
                                   for it in items]
                            rec.setdefault(ip, []).append((np.array([f]), np.array([[it[0] for it in items]]), own))
        if jobs:
            self._solve_single_wrap_jobs(jobs, poses, out, rec)
        return out, single, rec

    # -----------------------------------------------------------------------------------------
    def _solve_single_wrap_jobs(self, jobs, poses, out, rec=None):
        """Vectorised OpenSim single-wrap selection for all (path, frame) groups at once."""
        by_type: dict[str, list] = {}
        for job in jobs:
            w = job["w"]
            T = poses[w.obj.body][job["frames"]] @ w.obj.transform
            R = T[:, :3, :3]
            o = T[:, :3, 3]
            segs = []
            for s in range(job["seg_from"], job["seg_to"]):
                la = np.einsum("nji,nj->ni", R, job["P"][:, s] - o)
                lb = np.einsum("nji,nj->ni", R, job["P"][:, s + 1] - o)
                segs.append((s, la, lb))
            job["segs"] = segs
            by_type.setdefault(w.obj.type, []).append(job)
        for wtype, js in by_type.items():
            entries = [(j, la, lb) for j in js for (_, la, lb) in j["segs"]]
            p1 = np.concatenate([e[1] for e in entries])
            p2 = np.concatenate([e[2] for e in entries])
            cnt = np.array([len(e[0]["frames"]) for e in entries])

            def rep(fn, dtype=float):
                vals = np.array([fn(e[0]["w"]) for e in entries], dtype=dtype)
                return np.repeat(vals, cnt, axis=0)

            quad = (rep(lambda w: w.axis, int), rep(lambda w: w.sign, int))
            dims = lambda key: rep(lambda w: w.obj.dimensions[key])   # noqa: E731
            if wtype == "WrapEllipsoid":
                sol = wrap_ellipsoid(p1, p2, dims("radii"), quad, rep(lambda w: w.method, int))
            elif wtype == "WrapCylinder":
                sol = wrap_cylinder(p1, p2, dims("radius"), dims("length"), quad)
            elif wtype == "WrapSphere":
                sol = wrap_sphere(p1, p2, dims("radius"), quad)
            else:
                sol = wrap_torus(p1, p2, dims("inner_radius"), dims("outer_radius"), quad)
            pos = 0
            for j in js:
                m = len(j["frames"])
                nseg = len(j["segs"])
                code = np.zeros((m, nseg), dtype=int)
                cand = np.zeros((m, nseg))
                r1s = np.zeros((m, nseg, 3))
                r2s = np.zeros((m, nseg, 3))
                for k, (s, la, lb) in enumerate(j["segs"]):
                    sl = slice(pos, pos + m)
                    pos += m
                    code[:, k] = sol.code[sl]
                    r1s[:, k] = sol.r1[sl]
                    r2s[:, k] = sol.r2[sl]
                    # lengths in the wrap frame (a rigid transform keeps distances)
                    cand[:, k] = (np.linalg.norm(la - sol.r1[sl], axis=1) + sol.length[sl]
                                  + np.linalg.norm(sol.r2[sl] - lb, axis=1))
                seg = j["seg"][:, j["seg_from"]:j["seg_to"]]
                change = cand - seg
                mand = code == MANDATORY_WRAP
                has_m = mand.any(axis=1)
                first_m = np.argmax(mand, axis=1)
                ch = np.where((code == WRAPPED) & ~np.isnan(change), change, np.inf)
                best_w = np.argmin(ch, axis=1)
                has_w = np.isfinite(ch[np.arange(m), best_w])
                pick = np.where(has_m, first_m, best_w)
                use = has_m | has_w
                rows = np.arange(m)
                L = j["straight"] + np.where(use, change[rows, pick], 0.0)
                out[j["frames"], j["path"]] = L
                if rec is not None:
                    self._record_single(j, use, pick, r1s[rows, pick], r2s[rows, pick], poses, rec)

    def _record_single(self, j, use, pick, r1l, r2l, poses, rec):
        """Current-path record of a single-wrap job: wrap points inserted after the chosen segment."""
        frames = j["frames"]
        T = poses[j["w"].obj.body][frames] @ j["w"].obj.transform
        r1g = np.einsum("nij,nj->ni", T[:, :3, :3], r1l) + T[:, :3, 3]
        r2g = np.einsum("nij,nj->ni", T[:, :3, :3], r2l) + T[:, :3, 3]
        lst = rec.setdefault(j["path"], [])
        if (~use).any():
            sel = np.nonzero(~use)[0]
            lst.append((frames[sel], j["P"][sel], j["owners"]))
        for pk in np.unique(pick[use]):
            sel = np.nonzero(use & (pick == pk))[0]
            at = j["seg_from"] + int(pk) + 1
            P = j["P"][sel]
            pts = np.concatenate([P[:, :at], r1g[sel, None], r2g[sel, None], P[:, at:]], axis=1)
            own = j["owners"][:at] + [("wrap", j["w"].obj), ("wrap", j["w"].obj)] + j["owners"][at:]
            lst.append((frames[sel], pts, own))

    # -----------------------------------------------------------------------------------------
    def _wrap_one(self, w: _Wrap, Tw, a, b, want_points=False, single=True):
        """Wrap one segment (ground points a, b) over w; returns (code, r1, r2, length, points) in ground."""
        R, o = Tw[:3, :3], Tw[:3, 3]
        la = (R.T @ (a - o))[None]
        lb = (R.T @ (b - o))[None]
        d = w.obj.dimensions
        q = (np.array([w.axis]), np.array([w.sign]))
        t = w.obj.type
        if t == "WrapEllipsoid":
            s = wrap_ellipsoid(la, lb, d["radii"], q, np.array([w.method]), want_points)
        elif t == "WrapCylinder":
            s = wrap_cylinder(la, lb, d["radius"], d["length"], q, adjust_tangents=not single,
                              want_points=want_points)
        elif t == "WrapSphere":
            s = wrap_sphere(la, lb, d["radius"], q, want_points)
        else:
            s = wrap_torus(la, lb, d["inner_radius"], d["outer_radius"], q, want_points)
        code = int(s.code[0])
        if code not in (WRAPPED, MANDATORY_WRAP):
            return code, None, None, 0.0, None
        r1 = R @ s.r1[0] + o
        r2 = R @ s.r2[0] + o
        pts = None
        if want_points and s.points is not None and s.points[0] is not None:
            pts = s.points[0] @ R.T + o
        return code, r1, r2, float(s.length[0]), pts

    def _generic_frame(self, ip, P, idx, poses_f, want_points=False, want_items=False):
        """OpenSim's applyWrapObjects for one path at one pose (any number of wraps).

        ``P``: ground positions of the active points (len(idx), 3); ``idx``: their PathPointSet
        indices. Returns (length, polyline or None), or (length, path items) with ``want_items``.
        """
        c = self._compiled[ip]
        # path items: (ground position, PathPointSet index or None, wrap number or None, wrap length,
        # surface points or None, 1 | 2 for the first | second point of a wrap (0 otherwise))
        path = [(P[k], int(idx[k]), None, 0.0, None, 0) for k in range(len(idx))]
        nw = len(c.wraps)
        order = list(range(nw))
        passes = 1 if nw < 2 else MAX_PASSES
        last_length = np.inf

        # OpenSim caches a point's ground location per state (Point::getLocationInGround), and
        # a PathWrapPoint's cache is filled the first time it is read; later passes move the
        # point (setLocation) without invalidating that cache, so distances to wrap points use
        # the location of the pass in which they were first read. Reproduced here.
        cache: dict = {}

        def ground(item):
            if item[2] is None:
                return item[0]
            key = (item[2], item[5])
            if key not in cache:
                cache[key] = item[0]
            return cache[key]

        def length_of(items):
            L = 0.0
            for u, v in zip(items[:-1], items[1:]):
                if u[2] is not None and v[2] is not None and u[2] == v[2]:
                    L += v[3]
                else:
                    L += float(np.linalg.norm(ground(v) - ground(u)))
            return L

        for it in range(passes):
            result = [NO_WRAP] * nw
            for iw in range(nw):
                wn = order[iw]
                w = c.wraps[wn]
                path = [p for p in path if p[2] != wn]
                if not w.obj.active:
                    continue
                act_idx = [i for i in idx if w.start <= i <= w.end]
                if not act_idx:
                    return length_of(path), (path if want_items else self._polyline(path) if want_points else None)
                smp, emp = act_idx[0], act_idx[-1]
                start = next(i for i, p in enumerate(path) if p[1] == smp)
                end = next(i for i, p in enumerate(path) if p[1] == emp)
                Tw = poses_f[w.obj.body] @ w.obj.transform
                best = None
                best_change = np.inf
                for s in range(start, end):
                    u, v = path[s], path[s + 1]
                    if u[2] is not None and v[2] is not None and u[2] == v[2]:
                        continue          # the surface part of another wrap
                    code, r1, r2, wl, pts = self._wrap_one(w, Tw, u[0], v[0], want_points, single=nw == 1)
                    result[iw] = code
                    if code == MANDATORY_WRAP:
                        best = (s, r1, r2, wl, pts)
                        break
                    if code == WRAPPED:
                        gu, gv = ground(u), ground(v)
                        change = (np.linalg.norm(r1 - gu) + wl + np.linalg.norm(gv - r2)
                                  - np.linalg.norm(gv - gu))
                        if change < best_change:
                            best_change = change
                            best = (s, r1, r2, wl, pts)
                if best is not None:
                    s, r1, r2, wl, pts = best
                    path = path[:s + 1] + [(r1, None, wn, 0.0, None, 1), (r2, None, wn, wl, pts, 2)] + path[s + 1:]
            length = length_of(path)
            if abs(length - last_length) < CONVERGENCE:
                break
            last_length = length
            if it == 0 and nw > 1 and result[0] == NO_WRAP and result[1] == INSIDE_RADIUS:
                order[0], order[1] = order[1], order[0]
                path = [p for p in path if p[2] != 0]
        return length_of(path), (path if want_items else self._polyline(path) if want_points else None)

    @staticmethod
    def _polyline(path):
        out = []
        for k, item in enumerate(path):
            if item[4] is not None and k > 0 and path[k - 1][2] == item[2]:
                out.extend(list(item[4][1:-1]))
            out.append(item[0])
        return np.array(out)

    def geometry(self, q=None) -> list[np.ndarray]:
        """Ground polylines of every path at one pose: points, wrap points and surface points."""
        values, single, n, poses = self._state(q)
        if n != 1:
            raise ValueError("geometry() takes one pose")
        pts, active = self._points(values, poses, 1)
        poses_f = {b: T[0] for b, T in poses.items()}
        out = []
        for ip, c in enumerate(self._compiled):
            o = self._offsets[ip]
            idx = np.nonzero(active[0, o:o + c.npts])[0]
            P = pts[0, o:o + c.npts][idx]
            if not c.wraps:
                out.append(P.copy())
            else:
                out.append(self._generic_frame(ip, P, idx, poses_f, want_points=True)[1])
        return out


# ---------------------------------------------------------------------------------------------
# module-level API
# ---------------------------------------------------------------------------------------------

_CACHE: dict = {}


def _signature(paths):
    """What a PathSet's compiled structure depends on (point and wrap lists, point types)."""
    return tuple((id(gp.points), len(gp.points), id(gp.wraps), len(gp.wraps),
                  tuple((p.type, p.body) for p in gp.points),
                  tuple((w.wrap_object, w.method, tuple(w.range)) for w in gp.wraps)) for gp in paths)


def _pathset(model: OsimModel, paths, names=None) -> PathSet:
    """A cached PathSet (point locations and wrap dimensions are read at every evaluation; the
    cache is dropped when a path's structure changes)."""
    key = (id(model), tuple(id(p) for p in paths))
    hit = _CACHE.get(key)
    if hit is not None:
        ref, ps = hit
        if ref() is model and ps._signature == _signature(paths):
            return ps
    ps = PathSet(model, paths, names)
    if len(_CACHE) > 32:
        _CACHE.clear()
    try:
        _CACHE[key] = (weakref.ref(model), ps)
    except TypeError:
        pass
    return ps


def path_lengths(model: OsimModel, paths, q=None) -> np.ndarray:
    """Lengths (n_frames, n_paths) of ``GeometryPath``s (muscles' or ligaments' ``.path``) at ``q``.

    One pose (a (n_coords,) array or a dict of scalars) gives (n_paths,).
    """
    return _pathset(model, list(paths)).lengths(q)


def muscle_tendon_lengths(model: OsimModel, q=None, muscle_names=None) -> np.ndarray:
    """Muscle-tendon (path) lengths (n_frames, n_muscles), in ``model.muscles`` order by default."""
    names = list(model.muscles) if muscle_names is None else list(muscle_names)
    _check_names(names, model.muscles, "muscle")
    return _pathset(model, [model.muscles[m].path for m in names], names).lengths(q)


def ligament_lengths(model: OsimModel, q=None, ligament_names=None) -> np.ndarray:
    """Ligament path lengths (n_frames, n_ligaments), in ``model.ligaments`` order by default."""
    names = list(model.ligaments) if ligament_names is None else list(ligament_names)
    _check_names(names, model.ligaments, "ligament")
    return _pathset(model, [model.ligaments[m].path for m in names], names).lengths(q)


def path_geometry(model: OsimModel, path: GeometryPath, q=None) -> np.ndarray:
    """Ground polyline (k, 3) of one path at one pose, wrap points and surface points included."""
    return _pathset(model, [path]).geometry(q)[0]


def _check_names(names, table, what):
    missing = [n for n in names if n not in table]
    if missing:
        raise ValueError(f"unknown {what}(s): {', '.join(missing)}")


def _full_q(model: OsimModel, q) -> tuple[np.ndarray, bool]:
    """Coordinates as (n, n_coords) in model order (couplers applied) and whether one pose was given."""
    values, single = coordinate_values(model, q)
    Q = np.stack([values[c] for c in model.coordinate_names], axis=1)
    return Q, single


def spanning_mask(model: OsimModel, paths, coordinate_names, q=None) -> np.ndarray:
    """(n_paths, n_coords) True where the coordinate can change the path's length.

    A coordinate spans a path when it moves one of the bodies carrying the path's points or wrap
    surfaces relative to another of them (tested numerically at ``q`` (default pose if None) with
    perturbations of +-0.1 rad/m, couplers applied), or drives one of its moving or conditional
    points.
    """
    values, _ = coordinate_values(model, q)
    q0 = {k: float(np.asarray(v).reshape(-1)[0]) for k, v in values.items()}
    base = body_transforms(model, q0)
    bodies_of = []
    coords_of = []
    for gp in paths:
        b = {p.body for p in gp.points}
        for pw in gp.wraps:
            if pw.wrap_object in model.wrap_objects:
                b.add(model.wrap_objects[pw.wrap_object].body)
        bodies_of.append(sorted(b))
        cs = set()
        for p in gp.points:
            if p.type == "ConditionalPathPoint" and p.coordinate:
                cs.add(p.coordinate)
            if p.type == "MovingPathPoint":
                cs.update(c for c in p.moving_coordinates if c)
        coords_of.append(cs)
    mask = np.zeros((len(paths), len(coordinate_names)), dtype=bool)
    free = [c.dependent for c in model.constraints if c.enforced]
    for k, cname in enumerate(coordinate_names):
        trial = []
        for delta in (0.1, -0.1):
            qd = dict(q0)
            qd[cname] = q0[cname] + delta
            mdl = model
            if cname in free:
                mdl = dataclasses.replace(model, constraints=[c for c in model.constraints
                                                              if c.dependent != cname])
            trial.append(body_transforms(mdl, qd))
        depends = {cname}
        for c in model.constraints:
            if c.enforced and cname in c.independent:
                depends.add(c.dependent)
        for ip, bl in enumerate(bodies_of):
            if coords_of[ip] & depends:
                mask[ip, k] = True
                continue
            ref = bl[0]
            inv0 = np.linalg.inv(base[ref])
            for moved in trial:
                inv1 = np.linalg.inv(moved[ref])
                if any(np.abs(inv1 @ moved[b] - inv0 @ base[b]).max() > 1e-12 for b in bl[1:]):
                    mask[ip, k] = True
                    break
    return mask


def moment_arms(model: OsimModel, q, muscle_names=None, coordinate_names=None, step: float = DEFAULT_STEP,
                paths=None, mask=None, method: str = "opensim"):
    """Moment arms r = -dL/dq of muscles about coordinates.

    ``method="opensim"`` (default): the virtual-work moment arm of OpenSim's ``MomentArmSolver``
    (unit tension along every path segment joining two different bodies, wrap points held fixed
    on the wrap surface's body, moving points with their location functions), which is what
    ``GeometryPath.computeMomentArm`` returns and the generalized force a path's tension applies
    in OpenSim. It needs only kinematic derivatives (central differences of body poses, step
    ``step``), so it is smooth, unaffected by the wrap algorithms' iteration tolerances and
    switching, and cheaper. ``method="central"``: central differences of the path length itself,
    step ``step`` (rad or m). The two agree wherever the wrap algorithm's tangent points make the
    path locally shortest. They differ where OpenSim's are not (0.6 mm RMS for DM's gracilis on
    its midpoint-method ellipsoid; up to ~2 mm RMS for the quadriceps over the knee-extensor
    cylinders about patellar translations) and where OpenSim's path length jumps (a quadrant
    cylinder switching sides): there "central" returns the derivative of that jump.

    Returns ``(arms, mask)``: arms (n_frames, n_muscles, n_coords) in m (m/m for translational
    coordinates), zero where the mask is False; mask (n_muscles, n_coords) from
    :func:`spanning_mask`. ``paths`` may replace the muscles by any list of GeometryPaths
    (``muscle_names`` then labels them). One pose gives (n_muscles, n_coords).
    """
    if method not in ("central", "opensim"):
        raise ValueError(f"method {method!r}: expected 'central' or 'opensim'")
    if paths is None:
        names = list(model.muscles) if muscle_names is None else list(muscle_names)
        _check_names(names, model.muscles, "muscle")
        paths = [model.muscles[m].path for m in names]
    else:
        paths = list(paths)
        names = list(muscle_names) if muscle_names is not None else [f"path{i}" for i in range(len(paths))]
    coords = list(model.coordinate_names) if coordinate_names is None else list(coordinate_names)
    _check_names(coords, model.coordinates, "coordinate")
    Q, single = _full_q(model, q)
    n = Q.shape[0]
    if mask is None:
        mask = spanning_mask(model, paths, coords, q=None)
    mask = np.asarray(mask, dtype=bool)
    arms = np.zeros((n, len(paths), len(coords)))
    dependents = {c.dependent for c in model.constraints if c.enforced}
    col = {c: i for i, c in enumerate(model.coordinate_names)}
    base = _pathset(model, paths, names)
    record = None
    if method == "opensim":
        _, _, record = base._evaluate(Q, np.nonzero(mask.any(axis=1))[0], record=True)
        poses0 = body_transforms(model, Q)
        inv0 = {b: np.linalg.inv(T) for b, T in poses0.items()}
    for k, cname in enumerate(coords):
        sub = np.nonzero(mask[:, k])[0]
        if sub.size == 0:
            continue
        mdl = model
        if cname in dependents:
            mdl = dataclasses.replace(model, constraints=[c for c in model.constraints if c.dependent != cname])
        Qp = Q.copy()
        Qm = Q.copy()
        Qp[:, col[cname]] += step
        Qm[:, col[cname]] -= step
        if method == "central":
            ps = base if mdl is model else PathSet(mdl, paths, names)
            L = ps.lengths(np.vstack([Qp, Qm]), subset=sub)
            arms[:, sub, k] = -(L[:n, sub] - L[n:, sub]) / (2.0 * step)
        else:
            vp, _ = coordinate_values(mdl, Qp)
            vm, _ = coordinate_values(mdl, Qm)
            Tp = body_transforms(mdl, Qp)
            Tm = body_transforms(mdl, Qm)
            for ip in sub:
                for frames, pts, owners in record.get(ip, []):
                    arms[frames, ip, k] = _virtual_work(base, ip, frames, pts, owners, Tp, Tm, inv0, vp, vm, step)
    if single:
        return arms[0], mask
    return arms, mask


def _virtual_work(ps: PathSet, ip, frames, pts, owners, Tp, Tm, inv0, vp, vm, step):
    """OpenSim MomentArmSolver for one current-path structure: sum over segments joining different
    bodies of dir . (v_start - v_end), point velocities per unit coordinate speed."""
    gp = ps.paths[ip]
    m, K = pts.shape[0], pts.shape[1]
    vel = np.zeros((m, K, 3))
    bodies = []
    for j, (kind, ref) in enumerate(owners):
        if kind == "wrap":
            body = ref.body
            moving = None
        else:
            pp = gp.points[ref]
            body = pp.body
            moving = pp if pp.type == "MovingPathPoint" else None
        bodies.append(body)
        if moving is None:
            x = pts[:, j]
            M0 = inv0[body][frames]
            loc = np.einsum("nij,nj->ni", M0[:, :3, :3], x) + M0[:, :3, 3]
            xp = np.einsum("nij,nj->ni", Tp[body][frames][:, :3, :3], loc) + Tp[body][frames][:, :3, 3]
            xm = np.einsum("nij,nj->ni", Tm[body][frames][:, :3, :3], loc) + Tm[body][frames][:, :3, 3]
        else:
            def place(values, T):
                loc = np.empty((frames.size, 3))
                for a in range(3):
                    coord = moving.moving_coordinates[a]
                    arg = values[coord][frames] if coord else np.zeros(frames.size)
                    loc[:, a] = np.broadcast_to(moving.location_functions[a].evaluate(arg), (frames.size,))
                ib = loc @ moving.frame_in_body[:3, :3].T + moving.frame_in_body[:3, 3]
                Tb = T[body][frames]
                return np.einsum("nij,nj->ni", Tb[:, :3, :3], ib) + Tb[:, :3, 3]
            xp, xm = place(vp, Tp), place(vm, Tm)
        vel[:, j] = (xp - xm) / (2.0 * step)
    r = np.zeros(m)
    for j in range(K - 1):
        if bodies[j] == bodies[j + 1]:
            continue
        d = pts[:, j + 1] - pts[:, j]
        nrm = np.linalg.norm(d, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = d / np.where(nrm < np.finfo(float).eps, np.nan, nrm)[:, None]
        r += np.einsum("ni,ni->n", u, vel[:, j] - vel[:, j + 1])
    return r
