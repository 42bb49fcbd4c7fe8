"""Inverse kinematics: joint coordinates from marker trajectories, frame by frame.

:func:`solve_ik` solves, for every frame, the weighted least-squares problem of OpenSim's
``InverseKinematicsTool`` (marker tasks only)::

    min_q  sum_i w_i || x_i(q) - m_i ||^2      subject to  lower <= q <= upper

over the *free* coordinates (every coordinate that is not locked), ``x_i(q)`` the model
position of marker ``i`` (forward kinematics of :mod:`kneeflow.ms.kinematics`) and ``m_i`` the
measured one. Markers missing in a frame (NaN) are dropped for that frame. The Jacobian is
*analytic*: each free coordinate moves the markers outboard of its joint by a rotation about (or
a translation along) the joint axis in ground, so one forward pass (:class:`KinematicChain`,
batched over the joints of each tree level) gives the marker positions and every column of the
Jacobian (couplers and the optional knee secondary functions enter by the chain rule). The
default solver is a bounded Levenberg-Marquardt (Gauss-Newton steps on the free coordinates
not held at a bound, projected on the bounds = coordinate ranges); ``solver="trf"`` uses
``scipy.optimize.least_squares`` (trust-region reflective) on the same residuals and Jacobian,
which reaches the same optimum about five times slower. Every frame is warm-started from the
previous solution (linearly extrapolated from the two before). The first frame starts from the
model's defaults after a coarse global alignment of the root body (pelvis): a grid over the root
joint's rotational coordinates (45 degree steps), scored on the root-body markers after centroid
alignment (a Kabsch-like search), the translation then set from the centroids; full solves
from the best ``restarts`` distinct orientations; the smallest cost wins (Euler-angle twins:
the smaller angles).

Marker names are matched after normalising case and separators (``R_Knee_Lateral``,
``R.Knee.Lateral`` and ``r-knee-lateral`` are one name, see :func:`normalize_marker_name`); the
mapping used is reported in :attr:`IKResult.marker_mapping`. A model marker (with a non-zero
weight) absent from the trial is an :class:`~kneeflow.errors.InputError` listing all of them,
unless ``allow_missing_markers`` is True or names it. Markers present in the file but without a
single valid sample (all zeros or blanks, flagged by :func:`~kneeflow.ms.motion_io.read_trc`)
are treated as missing, with a warning.

Knee secondary coordinates
--------------------------
Skin markers cannot resolve the small secondary motions of the knee: tibiofemoral ab/adduction,
internal-external rotation and the three translations (``knee_add_r``, ``knee_rot_r``,
``knee_tx_r``, ``knee_ty_r``, ``knee_tz_r``) and every patellofemoral coordinate (``pf_*_r``),
and the left-side equivalents (``knee_*_l`` other than flexion, ``pf_*_l``, ``pf_l_*``). See
:func:`knee_secondary_coordinates` for the rule. By default (``lock_knee_secondary=True``) they
are **locked at their default values**, as the OpenSim reference runs of this project do. Pass
``secondary=f`` with ``f(knee_flex) -> {coordinate: value}`` to make them follow a function of
knee flexion instead (for example a passive envelope from the knee model): the named coordinates
then become dependent on ``secondary_driver`` (default ``knee_flex_r``; ``knee_flex_l`` when all
names end in ``_l``), also inside the optimisation (derivative by central differences of ``f``).
A dict ``{driver coordinate: f}`` drives several knees.

Units: metres, radians (translational coordinates in metres), seconds.
"""

from __future__ import annotations

import bisect
import itertools
import math
import re
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np
from scipy.optimize import least_squares

from ..errors import InputError
from .functions import ROUNDOFF_ERROR as _ROUNDOFF
from .functions import Constant, Function, LinearFunction, MultiplierFunction, SimmSpline
from .kinematics import body_transforms, rigid_inverse
from .motion_io import MarkerTrajectories, write_storage
from .osim import Marker, OsimModel

__all__ = ["solve_ik", "IKResult", "KinematicChain", "normalize_marker_name", "match_marker_names",
           "knee_secondary_coordinates", "DEFAULT_FAR_MARKER_THRESHOLD_M"]

DEFAULT_FAR_MARKER_THRESHOLD_M = 0.03
DEFAULT_TIKHONOV = 0.0


# ---------------------------------------------------------------------------------------------
# marker names
# ---------------------------------------------------------------------------------------------

_SEPARATORS = re.compile(r"[\s._\-:/]+")


def normalize_marker_name(name: str) -> str:
    """Case- and separator-insensitive key: ``R_Knee_Lateral`` and ``R.Knee.Lateral`` -> ``rkneelateral``."""
    return _SEPARATORS.sub("", str(name)).lower()


def match_marker_names(model_names: Sequence[str], file_names: Sequence[str]) -> tuple[dict, list, list]:
    """Match model marker names to file (TRC) marker names.

    An exact match wins; otherwise the normalised names (:func:`normalize_marker_name`) must
    match one file marker only. Returns ``(mapping model -> file, model names not found,
    file names not used)``. Two file markers with the same normalised name, both candidates
    for one model marker, are an ``InputError``.
    """
    exact = set(file_names)
    by_key: dict[str, list[str]] = {}
    for n in file_names:
        by_key.setdefault(normalize_marker_name(n), []).append(n)
    mapping, missing = {}, []
    taken = set()
    for name in model_names:
        if name in exact:
            mapping[name] = name
            taken.add(name)
    for name in model_names:
        if name in mapping:
            continue
        hits = [h for h in by_key.get(normalize_marker_name(name), []) if h not in taken]
        if len(hits) == 1:
            mapping[name] = hits[0]
            taken.add(hits[0])
        elif len(hits) > 1:
            raise InputError(None, f"marker {name!r}", "one marker of that name in the trial (names are "
                             "matched ignoring case and separators)", f"several: {', '.join(hits)}")
        else:
            missing.append(name)
    unused = [n for n in file_names if n not in taken]
    return mapping, missing, unused


def knee_secondary_coordinates(model: OsimModel) -> list[str]:
    """The knee coordinates skin markers cannot resolve (locked by default in :func:`solve_ik`).

    Rule: every coordinate of a patellofemoral joint (joint name starting with ``pf`` or
    containing ``patell``) and every coordinate of a knee joint (joint name containing ``knee``
    or ``tibiofem``) except its flexion (coordinate name containing ``flex`` or ``angle``).
    For the OpenSim-JAM models: ``knee_add/rot/tx/ty/tz_r``, ``pf_*_r`` and ``pf_l_*``.
    """
    out = []
    for c in model.coordinates.values():
        joint = c.joint.lower()
        name = c.name.lower()
        if joint.startswith("pf") or "patell" in joint:
            out.append(c.name)
        elif ("knee" in joint or "tibiofem" in joint) and not ("flex" in name or "angle" in name):
            out.append(c.name)
    return out


# ---------------------------------------------------------------------------------------------
# compiled kinematic chain with analytic Jacobian
# ---------------------------------------------------------------------------------------------

def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _linear_form(func: Function) -> tuple[float, float] | None:
    """(slope, intercept) when ``func`` is linear in its argument (Constant: slope 0)."""
    if isinstance(func, Constant):
        return 0.0, float(func.value)
    if isinstance(func, LinearFunction):
        return float(func.slope), float(func.intercept)
    if isinstance(func, MultiplierFunction):
        inner = _linear_form(func.function)
        if inner is not None:
            return func.scale * inner[0], func.scale * inner[1]
    return None


def _eval_scalar(func: Function, x: float, derivative: int) -> float:
    return float(func._eval(np.array([x]), derivative)[0])


class _ScalarFunction:
    """Value and slope of a one-argument function at a scalar, fast for splines (the per-frame
    solver evaluates them thousands of times; numpy's per-call overhead dominates there)."""

    def __init__(self, func: Function):
        self.func = func
        self.scale = 1.0
        while isinstance(func, MultiplierFunction):
            self.scale *= func.scale
            func = func.function
        self.spline = None
        if isinstance(func, SimmSpline):
            self.spline = (func.x.tolist(), func.y.tolist(), func.b.tolist(), func.c.tolist(), func.d.tolist())
        self.inner = func

    def __call__(self, x: float) -> tuple[float, float]:
        if self.spline is None:
            return (self.scale * _eval_scalar(self.inner, x, 0), self.scale * _eval_scalar(self.inner, x, 1))
        xk, y, b, c, d = self.spline
        n = len(xk)
        if x <= xk[0] + _ROUNDOFF:
            if abs(x - xk[0]) <= _ROUNDOFF:
                return self.scale * y[0], self.scale * b[0]
            return self.scale * (y[0] + (x - xk[0]) * b[0]), self.scale * b[0]
        if x >= xk[-1] - _ROUNDOFF:
            if abs(x - xk[-1]) <= _ROUNDOFF:
                return self.scale * y[-1], self.scale * b[-1]
            return self.scale * (y[-1] + (x - xk[-1]) * b[-1]), self.scale * b[-1]
        k = min(max(bisect.bisect_right(xk, x) - 1, 0), n - 2)
        dx = x - xk[k]
        v = y[k] + dx * (b[k] + dx * (c[k] + dx * d[k]))
        dv = b[k] + dx * (2.0 * c[k] + 3.0 * dx * d[k])
        return self.scale * v, self.scale * dv


class KinematicChain:
    """Forward kinematics of a set of markers with the analytic Jacobian w.r.t. free coordinates.

    ``free``: coordinate names solved for; ``base``: values of all coordinates (locked ones keep
    theirs); ``dependents``: groups ``(driver, [dependent names], f)`` with
    ``f(v) -> (values, slopes)`` evaluated in order after the free values are set (enforced
    coordinate couplers of the model come first automatically). Joints that carry none of the
    markers are skipped, joints whose coordinates are all fixed are folded into constants, and
    the rest is evaluated batched over joints (one level of the tree at a time).

    Jacobian: a rotation ``s`` about the unit axis ``a`` of a joint (axis expressed in the frame
    left by the joint's previous rotations) turns every point ``x`` outboard of the joint about
    ``w = R_F R_1..R_(k-1) a`` (ground) through the origin of the joint's child frame M,
    ``dx/ds = w x (x - o_M)``; a translation moves them along ``R_F t``. For a reversed joint
    (child body inboard) the signs flip. ``ds/dq`` comes from the axis function and dependent
    coordinates add their ``dq_dep/dq`` by the chain rule.
    """

    def __init__(self, model: OsimModel, marker_names: Sequence[str], free: Sequence[str],
                 base: Mapping[str, float] | None = None, dependents=(),
                 markers: Mapping[str, Marker] | None = None):
        self.model = model
        names = model.coordinate_names
        self.coordinate_names = names
        nq = len(names)
        self.cidx = {n: i for i, n in enumerate(names)}
        base = dict(base or {})
        self.base = np.array([base.get(n, model.coordinates[n].default_value) for n in names], dtype=float)
        self.free_names = list(free)
        self.free = np.array([self.cidx[n] for n in self.free_names], dtype=int)
        self.n_free = len(self.free)

        # dependents: model couplers (in dependency order) then the caller's groups
        groups = []
        for c in self._ordered_couplers(model):
            fn, scale = c.function, c.scale_factor
            if c.independent:
                groups.append((self.cidx[c.independent[0]], [self.cidx[c.dependent]],
                               (lambda v, fn=fn, s=scale: (np.array([s * _eval_scalar(fn, v, 0)]),
                                                           np.array([s * _eval_scalar(fn, v, 1)])))))
            else:
                self.base[self.cidx[c.dependent]] = scale * _eval_scalar(fn, 0.0, 0)
        for driver, deps, fn in dependents:
            groups.append((self.cidx[driver], [self.cidx[d] for d in deps], fn))
        self.groups = groups
        dep_set = {d for _, deps, _ in groups for d in deps}
        clash = [names[i] for i in self.free if i in dep_set]
        if clash:
            raise ValueError(f"coordinates both free and dependent: {', '.join(clash)}")
        active = set(int(i) for i in self.free)
        for driver, deps, _ in groups:
            if driver in active:
                active.update(deps)
        self.active = active
        self._apply_groups(self.base, None)

        # markers and bodies
        mk = markers if markers is not None else model.markers
        self.marker_names = list(marker_names)
        bodies = [model.ground.name, *model.bodies]
        self.bidx = {b: i for i, b in enumerate(bodies)}
        self.n_bodies = len(bodies)
        self.marker_body = np.array([self.bidx[mk[n].body] for n in self.marker_names], dtype=int)
        self.marker_loc = np.array([mk[n].location_in_body for n in self.marker_names],
                                   dtype=float).reshape(-1, 3)

        # the tree: which body each joint places, subtrees, depth
        children: dict[int, list[int]] = {}
        info = []
        for jname in model.joint_order:
            j = model.joints[jname]
            inboard, placed = (j.parent_body, j.child_body) if not j.reversed else (j.child_body, j.parent_body)
            children.setdefault(self.bidx[inboard], []).append(self.bidx[placed])
            info.append((jname, j, self.bidx[inboard], self.bidx[placed]))
        subtree: dict[int, set] = {}

        def collect(b):
            if b not in subtree:
                out = {b}
                for c in children.get(b, []):
                    out |= collect(c)
                subtree[b] = out
            return subtree[b]

        marker_bodies = set(self.marker_body.tolist())
        depth = {self.bidx[model.ground.name]: 0}
        joints = []
        for jname, j, inb, pl in info:
            depth[pl] = depth.get(inb, 0) + 1
            if collect(pl) & marker_bodies:
                joints.append((jname, j, inb, pl))
        nj = len(joints)
        self.joint_names = [jj[0] for jj in joints]
        self.j_inboard = np.array([jj[2] for jj in joints], dtype=int)
        self.j_placed = np.array([jj[3] for jj in joints], dtype=int)
        self.j_parent = np.array([self.bidx[jj[1].parent_body] for jj in joints], dtype=int)
        self.j_child = np.array([self.bidx[jj[1].child_body] for jj in joints], dtype=int)
        self.j_reversed = np.array([jj[1].reversed for jj in joints], dtype=bool)
        self.PF = np.array([jj[1].parent_offset for jj in joints], dtype=float).reshape(nj, 4, 4)
        self.BM = np.array([jj[1].child_offset for jj in joints], dtype=float).reshape(nj, 4, 4)
        self.PF_inv = np.array([rigid_inverse(T) for T in self.PF]).reshape(nj, 4, 4)
        self.BM_inv = np.array([rigid_inverse(T) for T in self.BM]).reshape(nj, 4, 4)
        vec = np.zeros((nj, 6, 3))
        coord = np.full((nj, 6), nq, dtype=int)            # nq: the padding slot (value 0)
        slope = np.zeros((nj, 6))
        intercept = np.zeros((nj, 6))
        nonlinear = []                                     # (joint, axis, function, coordinate)
        entries = []                                       # (joint, axis, coordinate)
        for a, (jname, j, inb, pl) in enumerate(joints):
            for k, ax in enumerate(j.axes):
                vec[a, k] = ax.axis
                c = self.cidx[ax.coordinates[0]] if ax.coordinates else -1
                lin = _linear_form(ax.function)
                if c >= 0 and c in active:
                    if lin is not None:
                        slope[a, k], intercept[a, k] = lin
                        coord[a, k] = c
                    else:
                        nonlinear.append((a, k, _ScalarFunction(ax.function), c))
                    if lin is None or lin[0] != 0.0:
                        entries.append((a, k, c))
                else:       # fixed value
                    v = self.base[c] if c >= 0 else 0.0
                    intercept[a, k] = (lin[0] * v + lin[1]) if lin is not None else _eval_scalar(ax.function, v, 0)
        self.vec = vec
        K = np.zeros((nj, 3, 3, 3))
        for a in range(nj):
            for k in range(3):
                K[a, k] = _skew(vec[a, k])
        self.K = K
        self.K2 = K @ K
        self.coord, self.slope, self.intercept = coord, slope, intercept
        nonconst = sorted({e[0] for e in entries} | {n[0] for n in nonlinear})
        self.nonconst = np.array(nonconst, dtype=int)
        pos = {a: i for i, a in enumerate(nonconst)}
        self.nonlinear = [(pos[a], k, f, c) for a, k, f, c in nonlinear]
        # constant local transforms (placed body in inboard body) at the base values
        self.L0 = self._local_transforms(np.arange(nj), self._axis_values(np.append(self.base, 0.0),
                                                                          np.arange(nj))[0])
        # levels of the tree (joints whose inboard bodies are already placed)
        by_depth: dict[int, list[int]] = {}
        for a, (jname, j, inb, pl) in enumerate(joints):
            by_depth.setdefault(depth[pl], []).append(a)
        self.levels = [np.array(by_depth[d], dtype=int) for d in sorted(by_depth)]
        # Jacobian entries
        self.n_entries = len(entries)
        self.e_joint = np.array([pos[e[0]] for e in entries], dtype=int)     # index into nonconst
        self.e_axis = np.array([e[1] for e in entries], dtype=int)
        self.e_coord = np.array([e[2] for e in entries], dtype=int)
        self.e_rot = self.e_axis < 3
        self.e_sign = np.where(self.j_reversed[[e[0] for e in entries]], -1.0, 1.0) if entries else np.zeros(0)
        mask = np.zeros((len(entries), len(self.marker_names)))
        for e, (a, k, c) in enumerate(entries):
            mask[e] = np.isin(self.marker_body, list(subtree[joints[a][3]]))
        self.entry_mask = mask
        self._D0 = np.zeros((nq, self.n_free))
        self._D0[self.free, np.arange(self.n_free)] = 1.0

    @staticmethod
    def _ordered_couplers(model):
        couplers = [c for c in model.constraints if c.enforced]
        deps = {c.dependent for c in couplers}
        done, out = set(), []
        for _ in range(len(couplers) + 1):
            for c in couplers:
                if c.dependent in done or any(i in deps and i not in done for i in c.independent):
                    continue
                out.append(c)
                done.add(c.dependent)
        return out

    def _apply_groups(self, q: np.ndarray, D: np.ndarray | None):
        for driver, deps, fn in self.groups:
            vals, slopes = fn(q[driver])
            q[deps] = vals
            if D is not None:
                D[deps] = np.outer(slopes, D[driver])

    def _axis_values(self, qpad: np.ndarray, js: np.ndarray):
        s = self.slope[js] * qpad[self.coord[js]] + self.intercept[js]
        ds = self.slope[js].copy()
        return s, ds

    def _local_transforms(self, js: np.ndarray, s: np.ndarray, parts: bool = False):
        """Placed-in-inboard transforms (n, 4, 4) of joints ``js`` for axis values ``s`` (n, 6)."""
        n = len(js)
        sn = np.sin(s[:, :3])[:, :, None, None]
        cs = (1.0 - np.cos(s[:, :3]))[:, :, None, None]
        R = np.eye(3) + sn * self.K[js] + cs * self.K2[js]             # (n, 3, 3, 3)
        P1 = R[:, 0]
        P2 = P1 @ R[:, 1]
        RFM = P2 @ R[:, 2]
        pfm = np.einsum("jk,jkd->jd", s[:, 3:], self.vec[js, 3:])
        X = np.zeros((n, 4, 4))
        X[:, :3, :3] = RFM
        X[:, :3, 3] = pfm
        X[:, 3, 3] = 1.0
        L = np.empty((n, 4, 4))
        rev = self.j_reversed[js]
        if (~rev).any():
            f = js[~rev]
            L[~rev] = self.PF[f] @ X[~rev] @ self.BM_inv[f]
        if rev.any():
            r = js[rev]
            Xi = np.zeros((int(rev.sum()), 4, 4))
            Rt = np.swapaxes(RFM[rev], 1, 2)
            Xi[:, :3, :3] = Rt
            Xi[:, :3, 3] = -np.einsum("jab,jb->ja", Rt, pfm[rev])
            Xi[:, 3, 3] = 1.0
            L[rev] = self.BM[r] @ Xi @ self.PF_inv[r]
        if parts:
            return L, P1, P2
        return L

    def full_coordinates(self, x: np.ndarray) -> np.ndarray:
        """All coordinate values (model order) for free values ``x``."""
        q = self.base.copy()
        q[self.free] = x
        self._apply_groups(q, None)
        return q

    def body_poses(self, x: np.ndarray) -> np.ndarray:
        """Ground poses (n_bodies, 4, 4) of the bodies carrying the markers (others: identity)."""
        return self._forward(x, False)[0]

    def _forward(self, x, jacobian):
        q = self.base.copy()
        q[self.free] = x
        D = None
        if self.groups:
            D = self._D0.copy() if jacobian else None
            self._apply_groups(q, D)
        elif jacobian:
            D = self._D0
        qpad = np.append(q, 0.0)
        nc = self.nonconst
        L = self.L0.copy()
        P1 = P2 = ds = None
        if nc.size:
            s, ds = self._axis_values(qpad, nc)
            for a, k, f, c in self.nonlinear:
                s[a, k], ds[a, k] = f(float(q[c]))
            Lnc, P1, P2 = self._local_transforms(nc, s, parts=True)
            L[nc] = Lnc
        T = np.empty((self.n_bodies, 4, 4))
        T[:] = np.eye(4)
        for lev in self.levels:
            T[self.j_placed[lev]] = T[self.j_inboard[lev]] @ L[lev]
        return T, D, P1, P2, ds

    def evaluate(self, x: np.ndarray, jacobian: bool = True):
        """Marker positions (m, 3) and, with ``jacobian``, d positions / d x (m, 3, n_free)."""
        T, D, P1, P2, ds = self._forward(np.asarray(x, dtype=float), jacobian)
        mb = self.marker_body
        X = np.einsum("mij,mj->mi", T[mb, :3, :3], self.marker_loc) + T[mb, :3, 3]
        if not jacobian:
            return X
        m = X.shape[0]
        E = self.n_entries
        if E == 0:
            return X, np.zeros((m, 3, self.n_free))
        nc = self.nonconst
        ej, ek = self.e_joint, self.e_axis
        jn = nc[ej]                                                 # joint index per entry
        RF = T[self.j_parent[jn], :3, :3] @ self.PF[jn, :3, :3]    # (E, 3, 3)
        u = self.vec[jn, ek].copy()                                 # axis in F (translations)
        rot = self.e_rot
        if rot.any():
            P = np.empty((E, 3, 3))
            P[:] = np.eye(3)
            k1 = rot & (ek == 1)
            k2 = rot & (ek == 2)
            P[k1] = P1[ej[k1]]
            P[k2] = P2[ej[k2]]
            u[rot] = np.einsum("eab,eb->ea", P[rot], u[rot])
        w = np.einsum("eab,eb->ea", RF, u)                         # (E, 3) in ground
        C = np.empty((E, m, 3))
        if rot.any():
            oM = (T[self.j_child[jn[rot]]] @ self.BM[jn[rot]])[:, :3, 3]
            C[rot] = np.cross(w[rot][:, None, :], X[None, :, :] - oM[:, None, :])
        if (~rot).any():
            C[~rot] = w[~rot][:, None, :]
        C *= self.entry_mask[:, :, None]
        g = self.e_sign * ds[ej, ek]
        G = g[:, None] * D[self.e_coord]                            # (E, n_free)
        J = (C.reshape(E, m * 3).T @ G).reshape(m, 3, self.n_free)
        return X, J


@dataclass
class _SolveInfo:
    x: np.ndarray
    cost: float          # 1/2 sum r^2 (scipy's convention)
    nfev: int
    njev: int
    status: int          # > 0 converged, 0 iteration limit


def _projected_lm(fun, x0, lo, hi, xtol=1e-6, ftol=1e-12, gtol=1e-12, max_nfev=200) -> _SolveInfo:
    """Bounded Levenberg-Marquardt: Gauss-Newton steps damped by ``lambda * diag(J'J)`` on the
    coordinates not held at a bound by the gradient (active set), projected onto the bounds.

    ``fun(x) -> (r, J)``. Stops when the largest step component is below ``xtol`` (rad or m),
    the cost falls by less than ``ftol`` relatively, or the projected gradient is below ``gtol``.
    """
    x = np.minimum(np.maximum(np.asarray(x0, dtype=float), lo), hi)
    r, J = fun(x)
    F = float(r @ r)
    nfev = njev = 1
    lam = 1e-8
    status = 0
    n = x.size
    while nfev < max_nfev:
        g = J.T @ r
        at_lo = (x <= lo) & (g > 0)
        at_hi = (x >= hi) & (g < 0)
        free = ~(at_lo | at_hi)
        gf = g[free]
        if gf.size == 0 or float(np.max(np.abs(gf))) <= gtol * max(1.0, F):
            status = 1
            break
        A = J[:, free].T @ J[:, free]
        d = np.diag(A).copy()
        d = np.maximum(d, 1e-12 * max(1.0, float(d.max())))
        while True:
            try:
                step = np.linalg.solve(A + lam * np.diag(d), -gf)
            except np.linalg.LinAlgError:
                lam = max(lam * 10.0, 1e-6)
                continue
            dx = np.zeros(n)
            dx[free] = step
            x_new = np.minimum(np.maximum(x + dx, lo), hi)
            r_new, J_new = fun(x_new)
            nfev += 1
            F_new = float(r_new @ r_new)
            if F_new <= F:
                break
            lam *= 10.0
            if lam > 1e12 or nfev >= max_nfev:
                break
        if F_new > F:
            status = 2 if lam > 1e12 else 0       # no descent possible: at a (local) minimum
            break
        njev += 1
        moved = float(np.max(np.abs(x_new - x)))
        decrease = F - F_new
        x, r, J, F = x_new, r_new, J_new, F_new
        lam = max(lam * 0.1, 1e-12)
        if moved <= xtol:
            status = 3
            break
        if decrease <= ftol * F:
            status = 4
            break
    return _SolveInfo(x=x, cost=0.5 * F, nfev=nfev, njev=njev, status=status)


# ---------------------------------------------------------------------------------------------
# result
# ---------------------------------------------------------------------------------------------

@dataclass
class IKResult:
    """Inverse-kinematics solution of a trial.

    ``q`` holds every model coordinate (``coordinate_names`` order; radians / metres), locked
    and dependent ones included, so a row is a complete pose. Marker errors are distances (m)
    between model and measured markers, NaN where the marker is missing in that frame;
    ``marker_rms`` is sqrt(mean of squared distances) over the frame's markers (OpenSim's
    ``marker_error_RMS``), ``marker_max`` the largest and ``worst_marker`` its name.
    ``iterations`` counts Jacobian evaluations (one per solver iteration), ``nfev`` residual
    evaluations. ``marker_mapping`` maps model marker names to the trial's names.
    """

    time_s: np.ndarray
    coordinate_names: list[str]
    q: np.ndarray
    free_coordinates: list[str]
    locked_coordinates: dict[str, float]
    dependent_coordinates: dict[str, str]
    marker_names: list[str]
    marker_mapping: dict[str, str]
    weights: dict[str, float]
    marker_error: np.ndarray
    marker_rms: np.ndarray
    marker_max: np.ndarray
    worst_marker: list[str]
    iterations: np.ndarray
    nfev: np.ndarray
    success: np.ndarray
    cost: np.ndarray
    model_positions: np.ndarray
    measured_positions: np.ndarray
    wall_time_s: float = 0.0
    missing_markers: list[str] = field(default_factory=list)
    unused_trial_markers: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    source: str | None = None
    unobservable_coordinates: list[str] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return int(len(self.time_s))

    def coordinate(self, name: str) -> np.ndarray:
        """(n_frames,) values of one coordinate."""
        return self.q[:, self.coordinate_names.index(name)]

    def as_dict(self) -> dict[str, np.ndarray]:
        return {n: self.q[:, i] for i, n in enumerate(self.coordinate_names)}

    @property
    def per_marker_rms(self) -> dict[str, float]:
        """RMS distance (m) of each marker over the frames where it is present."""
        out = {}
        for j, n in enumerate(self.marker_names):
            e = self.marker_error[:, j]
            e = e[np.isfinite(e)]
            out[n] = float(np.sqrt(np.mean(e ** 2))) if e.size else float("nan")
        return out

    @property
    def per_marker_mean(self) -> dict[str, float]:
        out = {}
        for j, n in enumerate(self.marker_names):
            e = self.marker_error[:, j]
            e = e[np.isfinite(e)]
            out[n] = float(np.mean(e)) if e.size else float("nan")
        return out

    def flag_far_markers(self, threshold_m: float = DEFAULT_FAR_MARKER_THRESHOLD_M) -> list[dict]:
        """Markers whose mean model-measured distance over the trial exceeds ``threshold_m``.

        One dict per marker, farthest first: ``marker`` (model name), ``trial_name``,
        ``mean_error_m``, ``rms_error_m``, ``max_error_m``, ``n_frames`` and, when the measured
        marker lies nearer (on average) to another model marker than to its own,
        ``nearest_model_marker`` and ``nearest_distance_m`` (a hint of swapped labels).
        """
        out = []
        for j, n in enumerate(self.marker_names):
            e = self.marker_error[:, j]
            ok = np.isfinite(e)
            if not ok.any():
                continue
            mean = float(np.mean(e[ok]))
            if not mean > threshold_m:
                continue
            item = {"marker": n, "trial_name": self.marker_mapping.get(n, n), "mean_error_m": mean,
                    "rms_error_m": float(np.sqrt(np.mean(e[ok] ** 2))), "max_error_m": float(np.max(e[ok])),
                    "n_frames": int(ok.sum())}
            meas = self.measured_positions[ok, j]                        # (k, 3)
            dist = np.linalg.norm(self.model_positions[ok] - meas[:, None, :], axis=2)   # (k, m)
            mean_to = np.nanmean(dist, axis=0)
            mean_to[j] = np.inf
            other = int(np.argmin(mean_to))
            if mean_to[other] < mean:
                item["nearest_model_marker"] = self.marker_names[other]
                item["nearest_distance_m"] = float(mean_to[other])
            out.append(item)
        out.sort(key=lambda d: -d["mean_error_m"])
        return out

    def summary(self, threshold_m: float = DEFAULT_FAR_MARKER_THRESHOLD_M) -> dict:
        """JSON-able QC summary (marker errors, far markers, solver statistics, timing)."""
        rms = self.marker_rms[np.isfinite(self.marker_rms)]
        mx = self.marker_max[np.isfinite(self.marker_max)]
        return {
            "n_frames": self.n_frames,
            "time_range_s": [float(self.time_s[0]), float(self.time_s[-1])] if self.n_frames else [],
            "n_markers": len(self.marker_names),
            "n_free_coordinates": len(self.free_coordinates),
            "free_coordinates": list(self.free_coordinates),
            "locked_coordinates": dict(self.locked_coordinates),
            "dependent_coordinates": dict(self.dependent_coordinates),
            "unobservable_coordinates": list(self.unobservable_coordinates),
            "marker_rms_m": {"mean": float(rms.mean()) if rms.size else None,
                             "median": float(np.median(rms)) if rms.size else None,
                             "max": float(rms.max()) if rms.size else None},
            "marker_max_m": {"mean": float(mx.mean()) if mx.size else None,
                             "max": float(mx.max()) if mx.size else None},
            "per_marker_rms_m": self.per_marker_rms,
            "far_markers": self.flag_far_markers(threshold_m),
            "far_marker_threshold_m": threshold_m,
            "marker_mapping": {k: v for k, v in self.marker_mapping.items() if k != v},
            "missing_markers": list(self.missing_markers),
            "unused_trial_markers": list(self.unused_trial_markers),
            "iterations": {"mean": float(np.mean(self.iterations)) if self.n_frames else None,
                           "max": int(np.max(self.iterations)) if self.n_frames else None},
            "frames_not_converged": int(np.sum(~self.success)),
            "wall_time_s": self.wall_time_s,
            "warnings": list(self.warnings),
        }

    def write_mot(self, path, model: OsimModel | None = None, in_degrees: bool = True):
        """Write the coordinates as an OpenSim motion file (rotations in degrees by default).

        Which columns are rotations is taken from ``model`` (its coordinates' motion types);
        without a model nothing is converted and ``inDegrees=no`` is written.
        """
        values = self.q.copy()
        if model is not None and in_degrees:
            for i, n in enumerate(self.coordinate_names):
                if model.coordinates[n].motion_type == "rotational":
                    values[:, i] = np.degrees(values[:, i])
        else:
            in_degrees = False
        return write_storage(path, self.time_s, self.coordinate_names, values, in_degrees=in_degrees,
                             name="inverse_kinematics")


# ---------------------------------------------------------------------------------------------
# the solver
# ---------------------------------------------------------------------------------------------

def _secondary_groups(model: OsimModel, secondary, secondary_driver, h: float = 1e-6):
    """[(driver, [names], f(v) -> (values, slopes))] from the ``secondary`` argument."""
    if secondary is None:
        return []
    if callable(secondary):
        if secondary_driver is None:
            keys0 = list(secondary(0.0))
            secondary_driver = "knee_flex_l" if keys0 and all(k.endswith("_l") for k in keys0) else "knee_flex_r"
        table = {secondary_driver: secondary}
    elif isinstance(secondary, Mapping):
        table = dict(secondary)
    else:
        raise TypeError("secondary must be a callable(knee_flex) -> dict or a dict {driver: callable}")
    groups = []
    for driver, fn in table.items():
        if driver not in model.coordinates:
            raise InputError(model.path, "secondary driver", "a coordinate of the model", repr(driver))
        v0 = float(model.coordinates[driver].default_value)
        names = list(fn(v0))
        bad = [n for n in names if n not in model.coordinates]
        if bad:
            raise InputError(model.path, "secondary coordinates", "coordinates of the model", ", ".join(bad))

        def f(v, fn=fn, names=names):
            a = fn(float(v))
            b = fn(float(v) + h)
            c = fn(float(v) - h)
            vals = np.array([float(a[n]) for n in names])
            slopes = np.array([(float(b[n]) - float(c[n])) / (2 * h) for n in names])
            return vals, slopes
        groups.append((driver, names, f))
    return groups


def _frame_selection(markers: MarkerTrajectories, frames, time_range) -> np.ndarray:
    idx = np.arange(markers.n_frames)
    if frames is not None:
        idx = idx[frames] if isinstance(frames, slice) else np.asarray(frames, dtype=int)
    if time_range is not None:
        t0, t1 = time_range
        t = markers.time_s[idx]
        idx = idx[(t >= t0 - 1e-9) & (t <= t1 + 1e-9)]
    if idx.size == 0:
        span = (f"the trial's {markers.time_s[0]:g}-{markers.time_s[-1]:g} s" if markers.n_frames
                else "a trial with frames")
        if time_range is not None:
            raise InputError(markers.source, "time range (--time-range, ms.time_range_s)",
                             f"times within {span}", f"{time_range[0]:g}-{time_range[1]:g} s: no frame")
        raise InputError(markers.source, "frames", f"at least one frame of {span}", f"none selected ({frames})")
    return idx


def solve_ik(model: OsimModel, markers: MarkerTrajectories, weights: Mapping[str, float] | None = None,
             free_coordinates: Sequence[str] | None = None, locked: Mapping[str, float] | None = None, *,
             secondary: Callable | Mapping[str, Callable] | None = None, secondary_driver: str | None = None,
             lock_knee_secondary: bool = True, allow_missing_markers: bool | Iterable[str] = False,
             model_markers: Mapping[str, Marker] | None = None, default_weight: float = 1.0,
             bounds: str | None = "range", frames=None, time_range=None,
             initial: Mapping[str, float] | np.ndarray | None = None, restarts: int = 3,
             solver: str = "lm", xtol: float = 1e-5, ftol: float = 1e-12, gtol: float = 1e-12,
             max_nfev: int = 200, tikhonov: float = DEFAULT_TIKHONOV) -> IKResult:
    """Per-frame weighted least-squares inverse kinematics (see the module notes).

    Parameters
    ----------
    model : the model (its markers, or ``model_markers`` e.g. from
        :func:`~kneeflow.ms.osim.parse_marker_set`).
    markers : the trial (metres, NaN = missing), e.g. from :func:`~kneeflow.ms.motion_io.read_trc`.
    weights : marker weights by model or trial name (normalised matching); markers not named get
        ``default_weight``; weight 0 leaves a marker out.
    free_coordinates : the coordinates to solve for (default: every coordinate not locked in
        the model, not in ``locked``, not a knee secondary coordinate when
        ``lock_knee_secondary``, and not dependent on another coordinate).
    locked : ``{coordinate: value}`` held fixed (radians / metres). Other non-free coordinates
        keep their default values.
    secondary, secondary_driver : knee secondary coordinates as a function of flexion (module notes).
    allow_missing_markers : True, or the names of model markers that may be absent from the trial.
    bounds : ``"range"`` (every free coordinate within its range), ``"clamped"`` (only clamped
        coordinates, OpenSim's rule) or None.
    frames, time_range : a subset of the trial (a slice / indices, and/or ``(t0, t1)`` seconds).
    initial : starting pose of the first frame (dict or full coordinate array); default: the
        model defaults with a global alignment of the root body and ``restarts`` restarts.
    restarts : number of distinct root orientations tried on the first frame.
    solver : ``"lm"`` (default): bounded Levenberg-Marquardt on the analytic Jacobian, stopping
        when no coordinate moves more than ``xtol`` (rad or m) in an iteration, or the cost
        falls by less than ``ftol`` relatively; ``"trf"``: ``scipy.optimize.least_squares``
        (trust-region reflective; ``xtol``/``ftol``/``gtol`` in scipy's sense), slower.
    max_nfev : residual evaluations per frame at most.
    tikhonov : weight (m^2 per rad^2, or per m^2) of an optional term ``tikhonov * |q - q_prev|^2``
        added to the objective, ``q_prev`` the previous frame's solution (first frame: its start
        pose, i.e. the model defaults, root joint not penalised). Default 0 (off, the plain
        least-squares optimum). It pins directions the markers leave flat; it does not make the
        solution follow OpenSim's in weakly determined arm coordinates (benchmarks/ik_vs_opensim.py,
        ``tikhonov_check``: OpenSim stops before the optimum there). ``cost`` stays the marker term.

    Coordinates that move no marker (no marker outboard of their joint, e.g. a head without
    markers) stay at their start values; they are listed in ``unobservable_coordinates``.
    """
    t_start = time.perf_counter()
    markers_dict = dict(model_markers) if model_markers is not None else dict(model.markers)
    names = model.coordinate_names
    cidx = {n: i for i, n in enumerate(names)}
    notes: list[str] = []

    # ---- weights and marker matching
    model_marker_names = list(markers_dict)
    norm_model = {normalize_marker_name(n): n for n in model_marker_names}
    w = {n: float(default_weight) for n in model_marker_names}
    if weights:
        unknown = []
        for key, value in weights.items():
            target = key if key in markers_dict else norm_model.get(normalize_marker_name(key))
            if target is None:
                unknown.append(str(key))
                continue
            if not (np.isfinite(value) and value >= 0):
                raise InputError(markers.source, f"weights[{key!r}]", "a finite weight >= 0", repr(value))
            w[target] = float(value)
        if unknown:
            raise InputError(model.path, "marker weights", "names of markers of the model",
                             ", ".join(unknown))
    wanted = [n for n in model_marker_names if w[n] > 0]
    mapping, missing, unused = match_marker_names(wanted, markers.names)
    if missing:
        if allow_missing_markers is True:
            allowed = set(missing)
        elif allow_missing_markers:
            allowed_keys = {normalize_marker_name(a) for a in allow_missing_markers}
            allowed = {m for m in missing if normalize_marker_name(m) in allowed_keys}
        else:
            allowed = set()
        not_allowed = [m for m in missing if m not in allowed]
        if not_allowed:
            raise InputError(markers.source, "markers",
                             "every model marker used by inverse kinematics (or allow_missing_markers "
                             "naming it)", f"{len(not_allowed)} absent: {', '.join(not_allowed)}")
        notes.append(f"model markers absent from the trial (allowed): {', '.join(missing)}")
    sel = _frame_selection(markers, frames, time_range)
    used = [n for n in wanted if n in mapping]
    col = [markers.names.index(mapping[n]) for n in used]
    meas_all = markers.positions_m[sel][:, col, :]
    present = np.isfinite(meas_all).all(axis=2)
    never = [n for j, n in enumerate(used) if not present[:, j].any()]
    if never:
        zero = set(markers.all_zero_markers)
        msg = (f"{len(never)} marker(s) have no valid sample in the frames solved and are treated as "
               f"missing: {', '.join(mapping[n] for n in never)}"
               + (" (no valid sample in the whole trial: every frame 0 or blank)"
                  if any(mapping[n] in zero for n in never) else ""))
        warnings.warn(f"{markers.source}: {msg}", stacklevel=2)
        notes.append(msg)
        keep = [j for j, n in enumerate(used) if n not in never]
        used = [used[j] for j in keep]
        col = [col[j] for j in keep]
        meas_all = meas_all[:, keep, :]
        present = present[:, keep]
    if not used:
        raise InputError(markers.source, "markers", "at least one model marker with data", "none")

    # ---- which coordinates are free, locked, dependent
    locked = dict(locked or {})
    bad = [k for k in locked if k not in model.coordinates]
    if bad:
        raise InputError(model.path, "locked coordinates", "coordinates of the model", ", ".join(bad))
    groups = _secondary_groups(model, secondary, secondary_driver)
    dependent = {c.dependent: c.independent[0] if c.independent else "" for c in model.constraints if c.enforced}
    for driver, deps, _ in groups:
        for d in deps:
            dependent[d] = driver
    secondary_names = set(knee_secondary_coordinates(model)) if lock_knee_secondary else set()
    if free_coordinates is None:
        free = [n for n in names if not model.coordinates[n].locked and n not in locked
                and n not in secondary_names and n not in dependent]
    else:
        bad = [n for n in free_coordinates if n not in model.coordinates]
        if bad:
            raise InputError(model.path, "free coordinates", "coordinates of the model", ", ".join(bad))
        clash = [n for n in free_coordinates if n in dependent]
        if clash:
            raise InputError(model.path, "free coordinates", "independent coordinates (not driven by a "
                             "coupler or the secondary function)", ", ".join(clash))
        free = [n for n in names if n in set(free_coordinates)]
    base = {n: model.coordinates[n].default_value for n in names}
    base.update({k: float(v) for k, v in locked.items()})
    locked_out = {n: float(base[n]) for n in names if n not in free and n not in dependent}

    chain = KinematicChain(model, used, free, base, [(d, n, f) for d, n, f in groups], markers=markers_dict)
    lo = np.full(len(free), -np.inf)
    hi = np.full(len(free), np.inf)
    for k, n in enumerate(free):
        c = model.coordinates[n]
        if bounds == "range" or (bounds == "clamped" and c.clamped):
            lo[k], hi[k] = c.range
    w_used = np.array([w[n] for n in used])
    sqrt_w = np.sqrt(w_used)
    _, J0 = chain.evaluate(np.minimum(np.maximum(np.array([base[n] for n in free], dtype=float), lo), hi))
    unobservable = [n for k, n in enumerate(free) if not np.any(J0[:, :, k])]
    if unobservable:
        notes.append("coordinates that move no marker (kept at their start values): " + ", ".join(unobservable))

    def clip(x):
        return np.minimum(np.maximum(x, lo), hi)

    n_sel = len(sel)
    m = len(used)
    Q = np.full((n_sel, len(names)), np.nan)
    err = np.full((n_sel, m), np.nan)
    model_pos = np.full((n_sel, m, 3), np.nan)
    iters = np.zeros(n_sel, dtype=int)
    nfev = np.zeros(n_sel, dtype=int)
    ok = np.zeros(n_sel, dtype=bool)
    cost = np.full(n_sel, np.nan)

    def solve_frame(x0, meas, valid, free_mask=None, anchor=None, reg=None):
        target = meas[valid]
        sw = sqrt_w[valid][:, None]
        cache = {}
        if anchor is None or reg is None or not np.any(reg > 0):
            anchor = None
        else:
            sreg = np.sqrt(reg) if free_mask is None else np.sqrt(reg[free_mask])
            anc = anchor if free_mask is None else anchor[free_mask]
            Jreg = np.diag(sreg)

        def run(xs):
            key = xs.tobytes()
            if cache.get("key") != key:
                xf = xs if free_mask is None else _expand(xs)
                X, J = chain.evaluate(xf)
                cache["key"] = key
                cache["r"] = ((X[valid] - target) * sw).ravel()
                Jv = J[valid] * sw[:, :, None]
                Jv = Jv.reshape(-1, chain.n_free)
                cache["J"] = Jv if free_mask is None else Jv[:, free_mask]
                if anchor is not None:
                    # Tikhonov term: sqrt(lambda) (q - q_anchor), keeps flat directions put
                    cache["r"] = np.concatenate([cache["r"], sreg * (xs - anc)])
                    cache["J"] = np.vstack([cache["J"], Jreg])
            return cache

        if free_mask is not None:
            xbase = x0.copy()

            def _expand(xs):
                out = xbase.copy()
                out[free_mask] = xs
                return out
            start = x0[free_mask]
            lb, ub = lo[free_mask], hi[free_mask]
        else:
            start = x0
            lb, ub = lo, hi
        start = np.minimum(np.maximum(start, lb), ub)
        if solver == "lm":
            res = _projected_lm(lambda xs: (run(xs)["r"], run(xs)["J"]), start, lb, ub, xtol=xtol, ftol=ftol,
                                gtol=gtol, max_nfev=max_nfev)
        else:
            res = least_squares(lambda xs: run(xs)["r"], start, jac=lambda xs: run(xs)["J"], bounds=(lb, ub),
                                method="trf", xtol=xtol, ftol=ftol, gtol=gtol, max_nfev=max_nfev,
                                x_scale=1.0)
        x = res.x
        if free_mask is not None:
            x = _expand(x)
        return x, res

    # ---- first frame: start pose
    x_default = clip(np.array([base[n] for n in free], dtype=float))
    if initial is not None:
        if isinstance(initial, Mapping):
            x_default = clip(np.array([float(initial.get(n, base[n])) for n in free]))
        else:
            arr = np.asarray(initial, dtype=float)
            x_default = clip(arr[[cidx[n] for n in free]])
    first = 0
    while first < n_sel and not present[first].any():
        first += 1
    candidates = [x_default]
    if initial is None and first < n_sel:
        candidates = _root_alignment_candidates(model, chain, free, x_default, meas_all[first], present[first],
                                                lo, hi, max(1, restarts))
    x_prev = x_default
    reg = np.full(len(free), float(tikhonov)) if tikhonov and tikhonov > 0 else None
    if first < n_sel:
        root_rot = _root_rotation_coordinates(model, free)
        # first frame: the Tikhonov anchor is the start pose (the model defaults, as OpenSim
        # starts there), except for the root joint, whose global alignment is free
        reg0 = None
        if reg is not None:
            reg0 = reg.copy()
            reg0[_root_coordinates(model, free)] = 0.0
        best = None
        for cand in candidates:
            x, res = solve_frame(cand, meas_all[first], present[first], anchor=cand, reg=reg0)
            norm = float(np.sum(_wrap(x[root_rot]) ** 2))
            if (best is None or res.cost < best[1].cost - 1e-9 * (1 + best[1].cost)
                    or (res.cost <= best[1].cost + 1e-9 * (1 + best[1].cost) and norm < best[2])):
                best = (x, res, norm)
        x_prev = best[0]
        x_prev = _canonical_root(model, chain, free, x_prev, root_rot, lo, hi)

    # ---- all frames, warm-started
    x_prev2 = None
    for i in range(n_sel):
        valid = present[i]
        if not valid.any():
            Q[i] = chain.full_coordinates(x_prev)
            notes.append(f"frame {int(sel[i])}: no marker present; previous pose kept")
            x_prev2 = None
            continue
        # warm start: the previous solution, linearly extrapolated from the one before
        start = x_prev if x_prev2 is None else clip(2.0 * x_prev - x_prev2)
        x, res = solve_frame(start, meas_all[i], valid, anchor=x_prev, reg=reg)
        x_prev2, x_prev = x_prev, x
        Q[i] = chain.full_coordinates(x)
        X = chain.evaluate(x, jacobian=False)
        model_pos[i] = X
        d = np.linalg.norm(X - meas_all[i], axis=1)
        d[~valid] = np.nan
        err[i] = d
        iters[i] = res.njev if res.njev is not None else res.nfev
        nfev[i] = res.nfev
        ok[i] = res.status > 0
        cost[i] = float(np.sum((w_used * d ** 2)[valid]))      # marker term only (no Tikhonov term)
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.nanmean(err ** 2, axis=1)) if m else np.full(n_sel, np.nan)
        mx = np.nanmax(np.where(np.isfinite(err), err, -np.inf), axis=1)
    mx[~np.isfinite(mx)] = np.nan
    worst = [used[int(np.nanargmax(e))] if np.isfinite(e).any() else "" for e in err]
    if not ok.all():
        notes.append(f"{int((~ok).sum())} frame(s) stopped at max_nfev={max_nfev} before converging")
    dependent_out = {d: drv for d, drv in dependent.items()}
    return IKResult(time_s=markers.time_s[sel].copy(), coordinate_names=list(names), q=Q,
                    free_coordinates=list(free), locked_coordinates=locked_out,
                    dependent_coordinates=dependent_out, marker_names=list(used),
                    marker_mapping={n: mapping[n] for n in used}, weights={n: w[n] for n in used},
                    marker_error=err, marker_rms=rms, marker_max=mx, worst_marker=worst, iterations=iters,
                    nfev=nfev, success=ok, cost=cost, model_positions=model_pos,
                    measured_positions=meas_all, wall_time_s=time.perf_counter() - t_start,
                    missing_markers=list(missing), unused_trial_markers=list(unused), warnings=notes,
                    source=markers.source, unobservable_coordinates=unobservable)


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def _unit_rotation(model: OsimModel, coordinate: str) -> bool:
    """True when the coordinate only drives rotation axes with slope +-1 (so q and q + 2 pi are
    the same pose)."""
    j = model.joints[model.coordinates[coordinate].joint]
    found = False
    for k, ax in enumerate(j.axes):
        if coordinate in ax.coordinates:
            lin = _linear_form(ax.function)
            if k >= 3 or lin is None or abs(abs(lin[0]) - 1.0) > 1e-12:
                return False
            found = True
    return found


def _root_coordinates(model: OsimModel, free: Sequence[str]) -> list[int]:
    """Indices (in ``free``) of the free coordinates of the joint to ground."""
    ground = model.ground.name
    fidx = {n: k for k, n in enumerate(free)}
    for jname in model.joint_order:
        j = model.joints[jname]
        if ground in (j.parent_body, j.child_body):
            return [fidx[c] for c in j.coordinates if c in fidx]
    return []


def _root_rotation_coordinates(model: OsimModel, free: Sequence[str]) -> list[int]:
    """Indices (in ``free``) of the free rotational coordinates of the joint to ground."""
    return [k for k in _root_coordinates(model, free) if model.coordinates[free[k]].motion_type == "rotational"]


def _canonical_root(model, chain: KinematicChain, free, x, root_rot, lo, hi):
    """The same first-frame pose with the root joint's angles as small as possible: each angle
    wrapped to [-pi, pi) and, for three rotations, the Euler twin (a + pi, pi - b, c + pi)
    when it gives the same body poses with smaller angles (both checked on the chain)."""
    x = x.copy()
    unit = [k for k in root_rot if _unit_rotation(model, free[k])]
    for k in unit:                        # e.g. pelvis_rot -184 deg -> 176 deg
        w = float(_wrap(x[k]))
        if lo[k] <= w <= hi[k]:
            x[k] = w
    if len(unit) == 3 and unit == root_rot:
        a, b, c = unit
        twin = x.copy()
        twin[a], twin[b], twin[c] = _wrap(x[a] + math.pi), _wrap(math.pi - x[b]), _wrap(x[c] + math.pi)
        inside = np.all((twin >= lo) & (twin <= hi))
        if inside and np.sum(twin[unit] ** 2) < np.sum(x[unit] ** 2) - 1e-12:
            P, Q = chain.body_poses(x), chain.body_poses(twin)
            if np.abs(P - Q).max() < 1e-9:
                x = twin
    return x


def _root_alignment_candidates(model, chain: KinematicChain, free, x0, meas, valid, lo, hi, n_best):
    """Starting points for the first frame: the root joint's rotations on a grid, scored by the
    root-body markers after centroid alignment, the translation then set from the centroids;
    the ``n_best`` best grid points (the model defaults are always among the candidates)."""
    ground = model.ground.name
    root = None
    for jname in model.joint_order:
        j = model.joints[jname]
        if j.parent_body == ground or j.child_body == ground:
            root = j
            break
    if root is None:
        return [x0]
    root_body = root.child_body if root.parent_body == ground else root.parent_body
    fidx = {n: k for k, n in enumerate(free)}
    rot = [fidx[c] for c in root.coordinates if c in fidx and model.coordinates[c].motion_type == "rotational"]
    trans = [fidx[c] for c in root.coordinates if c in fidx and model.coordinates[c].motion_type == "translational"]
    if not rot:
        return [x0]
    on_root = chain.marker_body == chain.bidx[root_body]
    sel = on_root & valid
    if sel.sum() < 3:
        sel = valid
    if sel.sum() < 3:
        return [x0]
    M = meas[sel]
    Mc = M.mean(axis=0)
    grid_1d = np.linspace(-math.pi, math.pi, 8, endpoint=False)
    combos = np.array(list(itertools.product(*[grid_1d for _ in rot])))
    xs = np.tile(x0, (len(combos), 1))
    xs[:, rot] = combos
    xs = np.minimum(np.maximum(xs, lo), hi)
    # all grid poses in one batched forward-kinematics call
    full = np.tile(chain.full_coordinates(x0), (len(xs), 1))
    full[:, chain.free] = xs
    poses = body_transforms(model, full)
    bodies = [model.ground.name, *model.bodies]
    T = np.stack([poses[b] for b in bodies], axis=1)                    # (N, n_bodies, 4, 4)
    mb = chain.marker_body[sel]
    Tm = T[:, mb]
    X = np.einsum("nmij,mj->nmi", Tm[:, :, :3, :3], chain.marker_loc[sel]) + Tm[:, :, :3, 3]
    Xc = X.mean(axis=1, keepdims=True)
    scores = np.sum(((X - Xc) - (M - Mc)[None]) ** 2, axis=(1, 2))
    norms = np.sum(_wrap(xs[:, rot]) ** 2, axis=1)
    # distinct root orientations only (Euler-angle twins give the same orientation): per
    # orientation the smallest angles, orientations by score
    R = np.round(T[:, chain.bidx[root_body], :3, :3], 6) + 0.0
    groups: dict[bytes, list] = {}
    for i in np.lexsort((norms, scores)):
        key = R[i].tobytes()
        if key not in groups:
            groups[key] = [None, scores[i], xs[i], norms[i]]
        elif norms[i] < groups[key][3]:
            groups[key][2], groups[key][3] = xs[i], norms[i]
    groups = sorted(groups.values(), key=lambda g: g[1])
    out = []
    for _, score, x, _ in groups:
        x = x.copy()
        if len(trans) == 3:
            # translation from the centroids: d(centroid) = J_trans dt (exact for linear axes)
            X, J = chain.evaluate(x)
            Jt = J[sel][:, :, trans].mean(axis=0)        # (3, 3)
            try:
                x[trans] = x[trans] + np.linalg.solve(Jt, Mc - X[sel].mean(axis=0))
            except np.linalg.LinAlgError:
                pass
        out.append(np.minimum(np.maximum(x, lo), hi))
        if len(out) >= n_best:
            break
    if not any(np.allclose(o, x0) for o in out):
        out.append(x0)
    return out
