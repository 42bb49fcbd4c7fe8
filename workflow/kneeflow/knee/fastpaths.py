"""Fast evaluation of the knee's body poses and path lengths, vectorised over many trial poses.

The equilibrium solve evaluates the knee at 1 + 2 x 11 perturbed poses per iteration. Only the
tibia and patella (and the bodies rigidly carried by the tibia at the trial's posture, for
gravity) move with the secondary coordinates, so their poses are the femur's (constant over a
simulation) times the joint transforms of the tibiofemoral and patellofemoral joints
(:func:`kneeflow.ms.kinematics.joint_transform`, OpenSim ``CustomJoint`` semantics), computed for
the whole batch at once. Paths made only of fixed ``PathPoint``s with no wrap surface (most
ligament strands, some muscles) are polylines whose lengths are evaluated here directly from
those poses; paths of fixed points over one wrap surface (DM's MCL, capsule, patellar tendon,
quadriceps and gastrocnemius) are wrapped here too, all segments of one surface type in one
vectorised call of :mod:`kneeflow.ms.wrapping` (OpenSim's single-wrap rule, as
:class:`kneeflow.ms.paths.PathSet`); every other path (several wraps, conditional or moving
points) goes through the shared path evaluator on full model coordinates.

:class:`FrozenPaths` is what the equilibrium iterates on: the current paths at a pose, wrap
tangent points included, as polylines of body-fixed points plus the constant surface length
between each wrap's tangent points. Its length equals the path's at that pose and its derivative
is OpenSim's virtual-work one (``MomentArmSolver``: wrap points held on their surface's body), so
its central differences are smooth and cheap. Away from that pose it differs from the exact
length to second order where the wrap's tangent points make the path locally shortest, and to
first order where OpenSim's do not (DM's posterior capsule strands on their ellipsoid: ~0.5 mm
between the virtual-work moment arm and the length derivative, as for the gracilis in the
musculoskeletal stage); the equilibrium refreezes until the residual at a fresh freeze, which
is OpenSim's generalized force, is within tolerance.
"""

from __future__ import annotations

import math

import numpy as np

from ..kernels import polyline_lengths
from ..ms.kinematics import body_transforms, coordinate_values, joint_transform, rigid_inverse
from ..ms.osim import GeometryPath, OsimModel
from ..ms.paths import PathSet, wrap_record
from ..ms.wrapping import MANDATORY_WRAP, WRAPPED, wrap_cylinder, wrap_ellipsoid, wrap_sphere, wrap_torus


def is_polyline(path: GeometryPath) -> bool:
    return not path.wraps and all(p.type == "PathPoint" for p in path.points)


class KneePoses:
    """Ground poses of the knee's bodies for batches of secondary coordinates at one posture."""

    def __init__(self, osim: OsimModel, tf_joint: str, pf_joint: str, posture_q: np.ndarray, moving: list[str]):
        self.osim = osim
        self.tf = osim.joints[tf_joint]
        self.pf = osim.joints[pf_joint]
        if self.tf.reversed or self.pf.reversed or self.tf.parent_body != self.pf.parent_body:
            raise ValueError("knee joints must both be children of the femur (not reversed)")
        base = body_transforms(osim, posture_q)
        self.femur = base[self.tf.parent_body]
        tibia = base[self.tf.child_body]
        # bodies carried by the tibia at this posture (foot), as fixed transforms in the tibia
        self.carried = {b: rigid_inverse(tibia) @ base[b] for b in moving
                        if b not in (self.tf.child_body, self.pf.child_body)}
        # every other body stays where the posture puts it
        self.fixed = {b: T for b, T in base.items()
                      if b not in self.carried and b not in (self.tf.child_body, self.pf.child_body)}
        self.tf_parent = self.femur @ self.tf.parent_offset
        self.pf_parent = self.femur @ self.pf.parent_offset
        self.tf_child_inv = rigid_inverse(self.tf.child_offset)
        self.pf_child_inv = rigid_inverse(self.pf.child_offset)

    def __call__(self, values: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
        """Poses (n, 4, 4) of the femur, tibia, patella and carried bodies for coordinate values."""
        tibia = self.tf_parent @ joint_transform(self.tf, values, n) @ self.tf_child_inv
        patella = self.pf_parent @ joint_transform(self.pf, values, n) @ self.pf_child_inv
        poses = {b: np.broadcast_to(T, (n, 4, 4)) for b, T in self.fixed.items()}
        poses[self.tf.child_body] = tibia
        poses[self.pf.child_body] = patella
        for b, rel in self.carried.items():
            poses[b] = tibia @ rel
        return poses


def is_single_wrap(model: OsimModel, path: GeometryPath) -> bool:
    """Fixed points only, exactly one wrap, on an active surface."""
    return (len(path.wraps) == 1 and all(p.type == "PathPoint" for p in path.points)
            and path.wraps[0].wrap_object in model.wrap_objects
            and model.wrap_objects[path.wraps[0].wrap_object].active)


def _local_point(pt) -> np.ndarray:
    return pt.frame_in_body[:3, :3] @ pt.location + pt.frame_in_body[:3, 3]


class FrozenPaths:
    """Lengths of polylines through body-fixed points plus a constant per path, vectorised.

    ``local`` (n, k, 3) points in their bodies, ``body_index`` (n, k) into ``bodies``,
    ``valid`` (n, k - 1) the segments that count (padding and the surface part of a wrap are
    not), ``constant_m`` (n,) the surface lengths. :meth:`lengths` (m poses) -> (m, n).
    """

    def __init__(self, bodies: list[str], local: np.ndarray, body_index: np.ndarray, valid: np.ndarray,
                 constant_m: np.ndarray):
        self.bodies, self.local, self.body_index = bodies, local, body_index
        self.valid, self.constant_m = valid, constant_m
        self.n = local.shape[0]
        # the points of each body, as flat indices into (n * k)
        flat_body = body_index.reshape(-1)
        self._by_body = [(b, np.flatnonzero(flat_body == i)) for i, b in enumerate(bodies)]
        self._flat_local = local.reshape(-1, 3)
        self._local = np.ascontiguousarray(local, dtype=float)
        self._body_index = np.ascontiguousarray(body_index, dtype=np.int64)
        self._valid = np.ascontiguousarray(valid, dtype=np.bool_)
        self._constant = np.ascontiguousarray(np.broadcast_to(constant_m, (self.n,)), dtype=float)

    def points(self, poses: dict[str, np.ndarray]) -> np.ndarray:
        """Ground positions (m, n_paths, k, 3)."""
        m = next(iter(poses.values())).shape[0]
        out = np.empty((m, self._flat_local.shape[0], 3))
        for b, idx in self._by_body:
            T = poses[b]
            out[:, idx] = self._flat_local[idx] @ T[:, :3, :3].transpose(0, 2, 1) + T[:, None, :3, 3]
        return out.reshape(m, self.n, -1, 3)

    def lengths(self, poses: dict[str, np.ndarray]) -> np.ndarray:
        """Lengths (m, n_paths) at m poses (:func:`kneeflow.kernels.polyline_lengths`)."""
        m = next(iter(poses.values())).shape[0]
        if self.n == 0:
            return np.zeros((m, 0))
        T = np.stack([np.broadcast_to(poses[b], (m, 4, 4)) for b in self.bodies])          # (bodies, m, 4, 4)
        return polyline_lengths(np.ascontiguousarray(T[:, :, :3, :3]), np.ascontiguousarray(T[:, :, :3, 3]),
                                self._local, self._body_index, self._valid, self._constant)

    @classmethod
    def from_items(cls, items: list[list[tuple[str, np.ndarray]]], surface: list[list[bool]],
                   constant_m: np.ndarray) -> "FrozenPaths":
        """From per path lists of (body, local point) and per segment flags (True: surface part)."""
        bodies = sorted({b for path in items for b, _ in path})
        index = {b: i for i, b in enumerate(bodies)}
        k = max((len(p) for p in items), default=2)
        n = len(items)
        local = np.zeros((n, k, 3))
        body_index = np.zeros((n, k), dtype=int)
        valid = np.zeros((n, k - 1), dtype=bool)
        if n:
            # every point in one assignment, then the padding repeats each path's last point
            count = np.array([len(p) for p in items])
            row = np.repeat(np.arange(n), count)
            column = np.arange(row.size) - np.repeat(np.cumsum(count) - count, count)
            local[row, column] = np.array([x for path in items for _, x in path], dtype=float).reshape(-1, 3)
            body_index[row, column] = [index[b] for path in items for b, _ in path]
            last = np.minimum(np.arange(k)[None, :], (count - 1)[:, None])
            local = local[np.arange(n)[:, None], last]
            body_index = body_index[np.arange(n)[:, None], last]
            segment = np.repeat(np.arange(n), count - 1)
            valid[segment, np.arange(segment.size) - np.repeat(np.cumsum(count - 1) - (count - 1), count - 1)] = \
                ~np.array([f for flags in surface for f in flags], dtype=bool)
        out = cls(bodies, local, body_index, valid, np.asarray(constant_m, float))
        out.items, out.surface = items, surface
        return out


class SingleWrapPaths:
    """Paths of fixed ``PathPoint``s over one wrap surface, wrapped for all paths at once.

    OpenSim's single-wrap rule (``GeometryPath::applyWrapObjects`` with one wrap; the same as
    :class:`kneeflow.ms.paths.PathSet`): of the segments within the wrap's point range, the first
    that must wrap (``mandatoryWrap``) is wrapped, else the one whose wrap adds the least length;
    the tangent points enter the path and the surface length between them is added.
    :meth:`evaluate` returns the lengths at one pose and the :class:`FrozenPaths` items of the
    current paths.
    """

    def __init__(self, osim: OsimModel, paths: list[GeometryPath], names: list[str]):
        self.n = len(paths)
        self.paths = paths
        self.records = [wrap_record(osim, p.wraps[0], len(p.points), nm) for p, nm in zip(paths, names)]
        self.raw = polyline_paths(paths)
        # candidate segments (path, segment) grouped by surface type
        self.groups: dict[str, dict] = {}
        for i, w in enumerate(self.records):
            g = self.groups.setdefault(w.obj.type, {"path": [], "segment": []})
            for seg in range(w.start, w.end):
                g["path"].append(i)
                g["segment"].append(seg)
        for g in self.groups.values():
            g["path"] = np.array(g["path"], dtype=int)
            g["segment"] = np.array(g["segment"], dtype=int)

    def evaluate(self, poses: dict[str, np.ndarray], row: int = 0, subset: np.ndarray | None = None):
        """Lengths (n,) at pose ``row`` of ``poses`` and, per path, the current path items
        [(body, local point)], surface flags per segment and the surface length. ``subset``: a
        boolean mask of the paths to wrap (the others come back as None items, NaN length)."""
        one = {b: T[row:row + 1] for b, T in poses.items()}
        X = self.raw.points(one)[0]                                          # (n, k, 3) ground
        straight = self.raw.lengths(one)[0]
        best_change = np.zeros(self.n)
        chosen: list = [None] * self.n
        for wtype, full in self.groups.items():
            g = full if subset is None else {k: v[subset[full["path"]]] for k, v in full.items()
                                             if k in ("path", "segment")}
            if not len(g["path"]):
                continue
            recs = [self.records[i] for i in g["path"]]
            Tw = np.stack([poses[w.obj.body][row] @ w.obj.transform for w in recs])
            a = X[g["path"], g["segment"]]
            b = X[g["path"], g["segment"] + 1]
            R, o = Tw[:, :3, :3], Tw[:, :3, 3]
            la = np.einsum("nji,nj->ni", R, a - o)
            lb = np.einsum("nji,nj->ni", R, b - o)
            quad = (np.array([w.axis for w in recs]), np.array([w.sign for w in recs]))
            if wtype == "WrapEllipsoid":
                sol = wrap_ellipsoid(la, lb, np.array([w.obj.dimensions["radii"] for w in recs]), quad,
                                     np.array([w.method for w in recs]))
            elif wtype == "WrapCylinder":
                sol = wrap_cylinder(la, lb, np.array([w.obj.dimensions["radius"] for w in recs]),
                                    np.array([w.obj.dimensions["length"] for w in recs]), quad)
            elif wtype == "WrapSphere":
                sol = wrap_sphere(la, lb, np.array([w.obj.dimensions["radius"] for w in recs]), quad)
            else:
                sol = wrap_torus(la, lb, np.array([w.obj.dimensions["inner_radius"] for w in recs]),
                                 np.array([w.obj.dimensions["outer_radius"] for w in recs]), quad)
            change = (np.linalg.norm(la - sol.r1, axis=1) + sol.length + np.linalg.norm(sol.r2 - lb, axis=1)
                      - np.linalg.norm(lb - la, axis=1))
            # per path: the first mandatory wrap, else the least length increase among wrapped
            # (plain Python scalars: the same comparisons, without numpy's per-element cost)
            codes, changes = sol.code.tolist(), change.tolist()
            for e, (i, s) in enumerate(zip(g["path"].tolist(), g["segment"].tolist())):
                code = codes[e]
                current = chosen[i]
                if current is not None and current[0] == "mandatory":
                    continue
                if code == MANDATORY_WRAP:
                    chosen[i] = ("mandatory", e, s, wtype)
                    best_change[i] = change[e]
                elif code == WRAPPED and not math.isnan(changes[e]) and (current is None or changes[e] < best_change[i]):
                    chosen[i] = ("wrapped", e, s, wtype)
                    best_change[i] = change[e]
            full["solution"] = sol
        lengths = straight + np.where([c is not None for c in chosen], best_change, 0.0)
        items, surface, constant = [], [], np.zeros(self.n)
        for i in range(self.n):
            if subset is not None and not subset[i]:
                items.append(None)
                surface.append(None)
                lengths[i] = np.nan
                continue
            path = list(self.raw.items[i])
            flags = [False] * (len(path) - 1)
            if chosen[i] is not None:
                _, e, s, wtype = chosen[i]
                sol, w = self.groups[wtype]["solution"], self.records[i]
                M = w.obj.transform
                r1 = M[:3, :3] @ sol.r1[e] + M[:3, 3]
                r2 = M[:3, :3] @ sol.r2[e] + M[:3, 3]
                path = path[:s + 1] + [(w.obj.body, r1), (w.obj.body, r2)] + path[s + 1:]
                flags = flags[:s] + [False, True, False] + flags[s + 1:]
                constant[i] = float(sol.length[e])
            items.append(path)
            surface.append(flags)
        return lengths, items, surface, constant


def polyline_paths(paths: list[GeometryPath]) -> FrozenPaths:
    """Fixed-point, non-wrapping paths as :class:`FrozenPaths` (no surface parts): their exact
    lengths from body poses, vectorised over poses and paths."""
    items = [[(pt.body, _local_point(pt)) for pt in p.points] for p in paths]
    return FrozenPaths.from_items(items, [[False] * (len(p.points) - 1) for p in paths], np.zeros(len(paths)))


class KneePathLengths:
    """Lengths (m, n_paths) of a list of paths: polylines and single-wrap paths here, the rest
    through a PathSet. Point locations are read when the object is made (rebuild it, through
    :meth:`KneeModel.finalize`, after editing attachments)."""

    def __init__(self, osim: OsimModel, paths: list[GeometryPath], names: list[str]):
        self.osim = osim
        self.poly = [i for i, p in enumerate(paths) if is_polyline(p)]
        self.wrap = [i for i, p in enumerate(paths) if not is_polyline(p) and is_single_wrap(osim, p)]
        self.other = [i for i, p in enumerate(paths) if i not in self.poly and i not in self.wrap]
        self.n = len(paths)
        self.names = list(names)
        self.paths = list(paths)
        self.polylines = polyline_paths([paths[i] for i in self.poly])
        self.single_wrap = SingleWrapPaths(osim, [paths[i] for i in self.wrap], [names[i] for i in self.wrap]) \
            if self.wrap else None
        self.pathset = PathSet(osim, [paths[i] for i in self.other], [names[i] for i in self.other]) \
            if self.other else None
        self.wrap_pathset = PathSet(osim, [paths[i] for i in self.wrap], [names[i] for i in self.wrap]) \
            if self.wrap else None

    def lengths(self, poses: dict[str, np.ndarray], Q: np.ndarray | None) -> np.ndarray:
        """Exact lengths at every pose of the batch (wrapping through the PathSet)."""
        m = next(iter(poses.values())).shape[0]
        out = np.empty((m, self.n))
        if self.poly:
            out[:, self.poly] = self.polylines.lengths(poses)
        if self.wrap:
            out[:, self.wrap] = self.wrap_pathset.lengths(Q)
        if self.other:
            out[:, self.other] = self.pathset.lengths(Q)
        return out

    @property
    def needs_full_coordinates(self) -> bool:
        """Whether :meth:`lengths` needs full model coordinates (wrapping through the PathSet)."""
        return bool(self.other or self.wrap)

    @property
    def freeze_needs_full_coordinates(self) -> bool:
        """Whether :meth:`freeze` does (only for paths neither polylines nor single-wrap)."""
        return bool(self.other)

    def freeze(self, poses: dict[str, np.ndarray], Q: np.ndarray | None, row: int = 0,
               keep: np.ndarray | None = None, previous: "FrozenPaths | None" = None, wrapped=None):
        """Exact lengths (n,) at pose ``row`` and the :class:`FrozenPaths` of the current paths.

        ``keep`` (boolean over the paths) with ``previous``: single-wrap paths to carry over from
        the previous freeze instead of wrapping them again (slack strands: their force is zero
        either way); their lengths come back as the previous frozen lengths at this pose.
        ``wrapped``: this object's single-wrap results already computed (:func:`freeze_together`)."""
        items: list = [None] * self.n
        surface: list = [None] * self.n
        constant = np.zeros(self.n)
        lengths = np.empty(self.n)
        for k, i in enumerate(self.poly):        # the polylines' items never change
            items[i], surface[i] = self.polylines.items[k], self.polylines.surface[k]
        if self.poly:
            lengths[self.poly] = self.polylines.lengths({b: T[row:row + 1] for b, T in poses.items()})[0]
        if self.wrap:
            carry = None
            if keep is not None and previous is not None:
                carry = np.asarray(keep, bool)[self.wrap]
            L, its, flags, const = wrapped if wrapped is not None else \
                self.single_wrap.evaluate(poses, row, None if carry is None else ~carry)
            lengths[self.wrap] = L
            for k, i in enumerate(self.wrap):
                if carry is not None and carry[k]:
                    items[i], surface[i], constant[i] = previous.items[i], previous.surface[i], previous.constant_m[i]
                else:
                    items[i], surface[i], constant[i] = its[k], flags[k], const[k]
        if self.other:
            L, current = self.pathset.current_paths(Q[row])
            lengths[self.other] = L
            for k, i in enumerate(self.other):
                pts, owners = current[k]
                path, flags = [], []
                for j, ((kind, ref), x) in enumerate(zip(owners, pts)):
                    body = ref.body if kind == "wrap" else self.paths[i].points[ref].body
                    path.append((body, (rigid_inverse(poses[body][row]) @ np.r_[x, 1.0])[:3]))
                    if j:
                        flags.append(kind == "wrap" and owners[j - 1][0] == "wrap" and owners[j - 1][1] is ref)
                items[i], surface[i] = path, flags
                straight = sum(np.linalg.norm(pts[j + 1] - pts[j]) for j in range(len(pts) - 1) if not flags[j])
                constant[i] = L[k] - straight
        frozen = FrozenPaths.from_items(items, surface, constant)
        if np.isnan(lengths).any():
            carried = np.isnan(lengths)
            lengths[carried] = frozen.lengths({b: T[row:row + 1] for b, T in poses.items()})[0][carried]
        return lengths, frozen

    def freezable(self, secondary: list[str]) -> bool:
        """Whether every path's points are fixed on bodies given the secondary coordinates (no
        moving or conditional point driven by one of them), so that a frozen path is exact to
        first order."""
        for i in self.other:
            for pt in self.paths[i].points:
                driven = list(getattr(pt, "moving_coordinates", None) or []) + [getattr(pt, "coordinate", None)]
                if any(c in secondary for c in driven if c):
                    return False
        return True


def freeze_together(families: list["KneePathLengths"], poses: dict[str, np.ndarray], Q: np.ndarray | None,
                    keeps: list, previous: list, combined: "SingleWrapPaths | None" = None) -> list:
    """:meth:`KneePathLengths.freeze` of several path families (ligaments, muscles) with all their
    single-wrap paths wrapped in one call of ``combined`` (a SingleWrapPaths over the families'
    single-wrap paths in order): the wrap solvers iterate until their slowest segment converges,
    so one call costs about what the slowest family's would. Returns [(lengths, FrozenPaths)]."""
    if combined is None or combined.n == 0:
        return [f.freeze(poses, Q, keep=k, previous=p) for f, k, p in zip(families, keeps, previous)]
    subset = np.concatenate([~np.asarray(k, bool)[f.wrap] if (k is not None and p is not None)
                             else np.ones(len(f.wrap), bool) for f, k, p in zip(families, keeps, previous)])
    L, items, flags, const = combined.evaluate(poses, 0, None if subset.all() else subset)
    out, start = [], 0
    for f, k, p in zip(families, keeps, previous):
        n = len(f.wrap)
        part = (L[start:start + n], items[start:start + n], flags[start:start + n], const[start:start + n])
        out.append(f.freeze(poses, Q, keep=k, previous=p, wrapped=part if n else None))
        start += n
    return out


def secondary_values(osim: OsimModel, posture_q: np.ndarray, names: list[str], flexion: str,
                     flexion_rad: float, secondary: np.ndarray) -> dict[str, np.ndarray]:
    """Coordinate values (dict of (m,) arrays) for the joint transforms: posture, flexion, secondary."""
    m = secondary.shape[0]
    values, _ = coordinate_values(osim, posture_q)
    out = {c: np.full(m, float(v[0])) for c, v in values.items()}
    out[flexion] = np.full(m, float(flexion_rad))
    for j, c in enumerate(names):
        out[c] = secondary[:, j]
    return out
