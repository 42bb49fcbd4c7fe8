"""A PyBullet multibody of an :class:`~kneeflow.ms.osim.OsimModel`, one PyBullet joint per moving axis.

``build_multibody(model, client)`` writes a URDF (temporary file, deleted after loading) and
loads it with ``useFixedBase=True``: the base link is OpenSim's ground, and

* every OpenSim ``TransformAxis`` whose value is not constant (it has a coordinate and a function
  of it) becomes one URDF joint, ``revolute`` for a rotation axis, ``prismatic`` for a translation
  axis, on a chain of massless intermediate links (mass ``MASSLESS_KG`` = 1e-9 kg, inertia
  ``MASSLESS_INERTIA`` = 1e-15 kg m^2: PyBullet accepts them; their weight adds about 1e-8 N
  per link to the generalized forces, 1e-9 of a body weight);
* the CustomJoint semantics of :mod:`kneeflow.ms.kinematics` are kept exactly: the chain of an
  OpenSim joint runs from its parent frame F through the three translations (along the axes of F;
  they commute) and then the three rotations in order (each about its axis in the frame left by
  the previous rotation), then on to the child body frame. Constant axes (a ``Constant`` function,
  zero or not) are folded into the fixed origin of the next URDF joint or into the body offset.
  A joint whose child body is the one nearer to ground (``Joint.reversed``) is walked backwards:
  rotations 3, 2, 1 about the negated axes, then the translations along the negated axes;
* the last link of an OpenSim joint's chain carries the OpenSim body: its mass, its mass centre
  and its inertia about the mass centre (URDF ``<inertial>``: origin at the mass centre, oriented
  along the principal axes, principal moments; loaded with ``URDF_USE_INERTIA_FROM_FILE``). The
  principal axes are computed here in double precision: PyBullet's own diagonalisation of a full
  tensor stops at a 1e-6 threshold, and it silently zeroes a tensor that violates the triangle
  inequality (here an InputError). The link frame is the joint's frame M after its last moving
  axis; ``Multibody.link_to_body[body]`` is the fixed pose of the body frame in that link frame.
  A joint without any moving axis (WeldJoint) is a URDF ``fixed`` joint;
* the ground joint (the pelvis' six-axis CustomJoint in the gait models) is thus six joints on
  the fixed base, three prismatic then three revolute. A body without a joint to ground is welded
  to ground at the identity (as :mod:`kneeflow.ms.kinematics` places it).

Precision (PyBullet 3.2.7): the URDF numbers are parsed and the dynamics computed in double
precision (the pendulum and two-link tests agree with closed forms to 1e-15), but
``getLinkState`` reports link frames in single precision (errors ~1e-7 m): a double-precision
check of PyBullet's geometry is its ``calculateJacobian`` against :meth:`Multibody.jacobian_numpy`
(1e-15), and :meth:`Multibody.body_transforms` (numpy forward kinematics of exactly the chain
given to PyBullet) matches :func:`kneeflow.ms.kinematics.body_transforms` to 1e-12.

Axis values follow from the coordinates by the chain rule (``Multibody.axis_values``):
``s = f(q)``, ``sdot = f'(q) qdot``, ``sddot = f''(q) qdot^2 + f'(q) qddot``, and generalized
forces map back as ``tau_q = sum over the axes driven by q of f'(q) tau_axis``
(``Multibody.coordinate_forces``), exact for a coordinate driving several axes (coupled knee
translations). Coordinates are taken as given: coordinate-coupler constraints are not applied
(the caller passes consistent values, as inverse kinematics produces).

Units: SI (m, rad, kg). Coordinates are in ``model.coordinate_names`` order unless
``coordinate_names`` says otherwise.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .functions import Constant, Function
from .kinematics import axis_rotation, rigid_inverse
from .osim import OsimModel

__all__ = ["AxisDof", "LinkSpec", "Multibody", "build_multibody", "MASSLESS_KG", "MASSLESS_INERTIA"]

MASSLESS_KG = 1e-9
MASSLESS_INERTIA = 1e-15
_LIMIT = 1e4        # joint limits written to the URDF (never enforced: inverse dynamics ignores them)


@dataclass
class AxisDof:
    """One degree of freedom of the PyBullet multibody: one moving OpenSim transform axis."""

    index: int                  # position in PyBullet's DOF vectors (calculateInverseDynamics order)
    link: int                   # PyBullet joint/link index
    joint: str                  # OpenSim joint
    axis: str                   # rotation1..3, translation1..3
    coordinate: str
    coordinate_index: int       # in model.coordinate_names
    function: Function
    rotation: bool
    vector: np.ndarray          # unit axis in the URDF joint frame (negated for a reversed joint)


@dataclass
class LinkSpec:
    """A URDF link and the joint that attaches it (PyBullet link index = position in the list)."""

    name: str
    parent: int                 # parent link index, -1 = base (ground)
    origin: np.ndarray          # 4x4 joint frame in the parent link frame
    kind: str                   # "revolute" | "prismatic" | "fixed"
    vector: np.ndarray          # joint axis in the joint frame
    dof: int | None             # AxisDof index, None for a fixed joint
    body: str | None = None     # OpenSim body carried by this link
    mass: float = MASSLESS_KG
    com: np.ndarray = field(default_factory=lambda: np.zeros(3))      # in the link frame
    inertia_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    inertia: np.ndarray = field(default_factory=lambda: np.eye(3) * MASSLESS_INERTIA)


def _translation(v) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = v
    return T


def _rotation(R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    return T


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)), well conditioned near pitch = +-90 deg."""
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if math.hypot(R[0, 0], R[1, 0]) < 1e-12:            # gimbal lock: put everything in roll
        return math.atan2(-R[1, 2], R[1, 1]), pitch, 0.0
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def _is_constant(axis) -> bool:
    return (not axis.coordinates) or isinstance(axis.function, Constant) or axis.function.n_args == 0


def _constant_value(axis) -> float:
    return float(axis.function.evaluate(0.0))


def _quat_to_matrix(q) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _pose(pos, orn) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _quat_to_matrix(orn)
    T[:3, 3] = pos
    return T


class Multibody:
    """A loaded PyBullet multibody of an OpenSim model (see the module notes).

    Attributes: ``client`` (physics client id), ``body_id``, ``model``, ``dofs`` (list of
    :class:`AxisDof`, PyBullet DOF order), ``links`` (list of :class:`LinkSpec`, PyBullet link
    order), ``body_link`` (OpenSim body -> link index, ground -> -1), ``link_to_body`` (body -> 4x4
    pose of the body frame in its link frame), ``coordinate_names``, ``urdf`` (the URDF text).
    """

    def __init__(self, model: OsimModel, client: int, body_id: int, links: list[LinkSpec],
                 dofs: list[AxisDof], body_link: dict[str, int], link_to_body: dict[str, np.ndarray],
                 urdf: str):
        import pybullet as p
        self._p = p
        self.model = model
        self.client = client
        self.body_id = body_id
        self.links = links
        self.dofs = dofs
        self.body_link = body_link
        self.link_to_body = link_to_body
        self.urdf = urdf
        self.coordinate_names = list(model.coordinate_names)
        self.n_dofs = len(dofs)
        # PyBullet's inertial (centre-of-mass) frame of each link, in the link frame
        self.inertial_frames = []
        for i in range(len(links)):
            info = p.getDynamicsInfo(body_id, i, physicsClientId=client)
            self.inertial_frames.append(_pose(info[3], info[4]))
        self._dof_links = np.array([d.link for d in dofs], dtype=int)
        self._dof_coord = np.array([d.coordinate_index for d in dofs], dtype=int)

    @property
    def axis_map(self) -> dict[tuple[str, str], tuple[str, Function]]:
        """(OpenSim joint, axis name) -> (coordinate, function) for every DOF."""
        return {(d.joint, d.axis): (d.coordinate, d.function) for d in self.dofs}

    # ------------------------------------------------------------------ coordinates -> axes
    def coordinate_columns(self, coordinate_names=None) -> np.ndarray:
        """Column of each model coordinate in an array whose columns are ``coordinate_names``."""
        if coordinate_names is None:
            return np.arange(len(self.coordinate_names))
        names = list(coordinate_names)
        missing = [c for c in self.coordinate_names if c not in names]
        if missing:
            raise InputError(None, "coordinate_names", f"every coordinate of model {self.model.name}",
                             f"missing {', '.join(missing[:8])}" + (" ..." if len(missing) > 8 else ""))
        return np.array([names.index(c) for c in self.coordinate_names], dtype=int)

    def axis_values(self, q, qdot=None, qddot=None, coordinate_names=None):
        """Axis values, rates and accelerations from coordinates by the chain rule.

        ``q`` (c,) or (n, c); returns ``(s, sdot, sddot)`` each (ndof,) or (n, ndof)
        (``sdot``/``sddot`` zero when ``qdot``/``qddot`` are None).
        """
        q = np.asarray(q, dtype=float)
        single = q.ndim == 1
        cols = self.coordinate_columns(coordinate_names)
        Q = np.atleast_2d(q)[:, cols]
        n = Q.shape[0]
        Qd = np.zeros_like(Q) if qdot is None else np.atleast_2d(np.asarray(qdot, float))[:, cols]
        Qdd = np.zeros_like(Q) if qddot is None else np.atleast_2d(np.asarray(qddot, float))[:, cols]
        s = np.empty((n, self.n_dofs))
        sd = np.empty((n, self.n_dofs))
        sdd = np.empty((n, self.n_dofs))
        for k, dof in enumerate(self.dofs):
            x = Q[:, dof.coordinate_index]
            f0 = np.broadcast_to(dof.function.evaluate(x, 0), (n,))
            f1 = np.broadcast_to(dof.function.evaluate(x, 1), (n,))
            f2 = np.broadcast_to(dof.function.evaluate(x, 2), (n,))
            xd = Qd[:, dof.coordinate_index]
            s[:, k] = f0
            sd[:, k] = f1 * xd
            sdd[:, k] = f2 * xd * xd + f1 * Qdd[:, dof.coordinate_index]
        if single:
            return s[0], sd[0], sdd[0]
        return s, sd, sdd

    def axis_slopes(self, q, coordinate_names=None) -> np.ndarray:
        """f'(q) of every DOF: (ndof,) or (n, ndof)."""
        q = np.asarray(q, dtype=float)
        cols = self.coordinate_columns(coordinate_names)
        Q = np.atleast_2d(q)[:, cols]
        out = np.empty((Q.shape[0], self.n_dofs))
        for k, dof in enumerate(self.dofs):
            out[:, k] = np.broadcast_to(dof.function.evaluate(Q[:, dof.coordinate_index], 1), (Q.shape[0],))
        return out[0] if q.ndim == 1 else out

    def coordinate_forces(self, q, tau_axis, coordinate_names=None) -> np.ndarray:
        """Coordinate generalized forces ``tau_q = sum_axes f'(q) tau_axis``: (c,) or (n, c),
        in ``model.coordinate_names`` order."""
        slopes = np.atleast_2d(self.axis_slopes(q, coordinate_names))
        tau = np.atleast_2d(np.asarray(tau_axis, dtype=float))
        out = np.zeros((tau.shape[0], len(self.coordinate_names)))
        np.add.at(out.T, self._dof_coord, (slopes * tau).T)
        return out[0] if np.ndim(tau_axis) == 1 else out

    # ------------------------------------------------------------------ state and poses
    def set_state(self, q, qdot=None, coordinate_names=None) -> None:
        """Set PyBullet's joint positions and velocities from coordinates (chain rule)."""
        s, sd, _ = self.axis_values(np.asarray(q, float).reshape(-1),
                                    None if qdot is None else np.asarray(qdot, float).reshape(-1),
                                    None, coordinate_names)
        self.set_axis_state(s, sd)

    def set_axis_state(self, s, sdot=None) -> None:
        s = np.asarray(s, dtype=float).reshape(-1)
        sd = np.zeros_like(s) if sdot is None else np.asarray(sdot, dtype=float).reshape(-1)
        for k, dof in enumerate(self.dofs):
            self._p.resetJointState(self.body_id, dof.link, float(s[k]), float(sd[k]),
                                    physicsClientId=self.client)

    def link_world_frames(self) -> list[np.ndarray]:
        """PyBullet's world pose (4x4) of every URDF link frame at the current state."""
        states = self._p.getLinkStates(self.body_id, list(range(len(self.links))),
                                       computeForwardKinematics=True, physicsClientId=self.client)
        return [_pose(st[4], st[5]) for st in states]

    def body_poses(self) -> dict[str, np.ndarray]:
        """Ground pose (4x4) of every OpenSim body, ground included, from PyBullet's link states."""
        frames = self.link_world_frames()
        out = {}
        for body, link in self.body_link.items():
            T = np.eye(4) if link < 0 else frames[link]
            out[body] = T @ self.link_to_body[body]
        return out

    def link_transforms(self, s) -> np.ndarray:
        """Forward kinematics of the URDF chain in numpy: link frames (n, n_links, 4, 4) for axis
        values ``s`` (n, ndof) (or (n_links, 4, 4) for (ndof,))."""
        s = np.asarray(s, dtype=float)
        single = s.ndim == 1
        S = np.atleast_2d(s)
        n = S.shape[0]
        out = np.empty((n, len(self.links), 4, 4))
        base = np.tile(np.eye(4), (n, 1, 1))
        for i, link in enumerate(self.links):
            parent = base if link.parent < 0 else out[:, link.parent]
            T = parent @ link.origin
            if link.kind == "revolute":
                M = np.tile(np.eye(4), (n, 1, 1))
                M[:, :3, :3] = axis_rotation(link.vector, S[:, link.dof])
                T = T @ M
            elif link.kind == "prismatic":
                M = np.tile(np.eye(4), (n, 1, 1))
                M[:, :3, 3] = S[:, link.dof, None] * link.vector
                T = T @ M
            out[:, i] = T
        return out[0] if single else out

    def body_transforms(self, s, bodies=None) -> dict[str, np.ndarray]:
        """Ground poses of bodies from axis values (numpy forward kinematics of the chain)."""
        frames = self.link_transforms(np.atleast_2d(s))
        n = frames.shape[0]
        out = {}
        for body in (self.body_link if bodies is None else bodies):
            link = self.body_link[body]
            T = np.tile(np.eye(4), (n, 1, 1)) if link < 0 else frames[:, link]
            out[body] = T @ self.link_to_body[body]
            if np.ndim(s) == 1:
                out[body] = out[body][0]
        return out

    # ------------------------------------------------------------------ dynamics
    def inverse_dynamics_axes(self, s, sdot, sddot) -> np.ndarray:
        """PyBullet ``calculateInverseDynamics`` in axis space (gravity = the client's)."""
        tau = self._p.calculateInverseDynamics(self.body_id, [float(v) for v in s],
                                               [float(v) for v in sdot], [float(v) for v in sddot],
                                               physicsClientId=self.client)
        return np.asarray(tau, dtype=float)

    def frame_jacobian(self, body: str, s) -> tuple[np.ndarray, np.ndarray]:
        """Translational Jacobian (3, ndof) of the origin of the link frame carrying ``body`` and
        rotational Jacobian (3, ndof) of that link, in ground, from PyBullet's ``calculateJacobian``
        at axis values ``s``.

        ``calculateJacobian``'s ``localPosition`` is taken at zero, which (checked against the
        numpy chain to 1e-15 in the tests) is the URDF link-frame origin in PyBullet 3.2.7, not
        the link's centre of mass as its documentation says; loads are therefore transferred to
        the link-frame origin (:meth:`link_origins`) before multiplying by J^T.
        """
        link = self.body_link[body]
        zeros = [0.0] * self.n_dofs
        lin, ang = self._p.calculateJacobian(self.body_id, link, [0.0, 0.0, 0.0],
                                             [float(v) for v in s], zeros, zeros,
                                             physicsClientId=self.client)
        return np.asarray(lin, dtype=float), np.asarray(ang, dtype=float)

    def link_origins(self, body: str, s) -> np.ndarray:
        """Ground position (n, 3) of the origin of the link frame carrying ``body``, for s (n, ndof)."""
        link = self.body_link[body]
        if link < 0:
            return np.zeros((np.atleast_2d(s).shape[0], 3))
        return self.link_transforms(np.atleast_2d(s))[:, link, :3, 3]

    def jacobian_numpy(self, body: str, s, point=None) -> tuple[np.ndarray, np.ndarray]:
        """Analytic Jacobians (3, ndof) of a ground ``point`` moving with ``body`` (default: the
        origin of its link frame) from the numpy chain: a check on PyBullet's geometry."""
        link = self.body_link[body]
        frames = self.link_transforms(np.asarray(s, float).reshape(-1))
        Jv = np.zeros((3, self.n_dofs))
        Jw = np.zeros((3, self.n_dofs))
        if link < 0:
            return Jv, Jw
        p = frames[link][:3, 3] if point is None else np.asarray(point, float)
        ancestors = set()
        k = link
        while k >= 0:
            ancestors.add(k)
            k = self.links[k].parent
        for d in self.dofs:
            if d.link not in ancestors:
                continue
            T = frames[d.link]
            a = T[:3, :3] @ d.vector
            if d.rotation:
                Jw[:, d.index] = a
                Jv[:, d.index] = np.cross(a, p - T[:3, 3])
            else:
                Jv[:, d.index] = a
        return Jv, Jw

    def remove(self) -> None:
        self._p.removeBody(self.body_id, physicsClientId=self.client)


# ---------------------------------------------------------------------------------------------
# building
# ---------------------------------------------------------------------------------------------


def _chain_elements(joint):
    """Elementary transforms of a joint from its inboard to its outboard body:
    list of ("fixed", 4x4) | ("revolute"/"prismatic", axis, vector)."""
    elems = []
    axes = joint.axes
    rot, trans = axes[:3], axes[3:]

    def rot_elem(axis, sign):
        if _is_constant(axis):
            v = _constant_value(axis)
            return ("fixed", _rotation(axis_rotation(sign * axis.axis, np.array([v]))[0]))
        return ("revolute", axis, sign * axis.axis)

    def trans_elem(axis, sign):
        if _is_constant(axis):
            return ("fixed", _translation(sign * _constant_value(axis) * axis.axis))
        return ("prismatic", axis, sign * axis.axis)

    if not joint.reversed:
        elems.append(("fixed", joint.parent_offset))
        elems += [trans_elem(a, 1.0) for a in trans]
        elems += [rot_elem(a, 1.0) for a in rot]
        elems.append(("fixed", rigid_inverse(joint.child_offset)))
    else:
        elems.append(("fixed", joint.child_offset))
        elems += [rot_elem(a, -1.0) for a in reversed(rot)]
        elems += [trans_elem(a, -1.0) for a in trans]
        elems.append(("fixed", rigid_inverse(joint.parent_offset)))
    return elems


def _principal(I: np.ndarray, model: OsimModel, body: str) -> tuple[np.ndarray, np.ndarray]:
    """Principal moments and axes (proper rotation, columns) of a body's inertia about its mass
    centre, computed here in double precision: PyBullet's own diagonalisation (Jacobi, threshold
    1e-6) would lose accuracy, and it silently zeroes an inertia violating the triangle
    inequality. A violation within rounding (1e-9 of the trace) is clamped; a larger one, or a
    negative principal moment, is an InputError (Simbody refuses such a body too)."""
    if not np.any(I - np.diag(np.diag(I))):
        principal, axes = np.diag(I).copy(), np.eye(3)
    else:
        principal, axes = np.linalg.eigh(I)
        if np.linalg.det(axes) < 0:
            axes[:, 2] = -axes[:, 2]
    tol = 1e-9 * max(float(np.sum(np.abs(principal))), 1e-300)
    for k in range(3):
        others = principal[(k + 1) % 3] + principal[(k + 2) % 3]
        if principal[k] < -tol or principal[k] > others + tol:
            raise InputError(model.path, f"/bodyset/{body}/inertia",
                             "a physically possible inertia about the mass centre (principal moments "
                             "non-negative and each no larger than the sum of the other two)",
                             " ".join(f"{v:.6g}" for v in principal))
    principal = np.maximum(principal, 0.0)
    for k in range(3):
        others = principal[(k + 1) % 3] + principal[(k + 2) % 3]
        principal[k] = min(principal[k], others)
    return principal, axes


def _plan(model: OsimModel):
    """Links, DOFs and body placement of the multibody (no PyBullet needed)."""
    links: list[LinkSpec] = []
    dofs: list[AxisDof] = []
    ground = model.ground.name
    body_link = {ground: -1}
    link_to_body = {ground: np.eye(4)}
    coord_index = {c: i for i, c in enumerate(model.coordinate_names)}
    for jname in model.joint_order:
        joint = model.joints[jname]
        inboard = joint.child_body if joint.reversed else joint.parent_body
        outboard = joint.parent_body if joint.reversed else joint.child_body
        parent = body_link[inboard]
        pending = link_to_body[inboard].copy()
        for elem in _chain_elements(joint):
            if elem[0] == "fixed":
                pending = pending @ elem[1]
                continue
            kind, axis, vector = elem
            dof = AxisDof(index=len(dofs), link=len(links), joint=jname, axis=axis.name,
                          coordinate=axis.coordinates[0], coordinate_index=coord_index[axis.coordinates[0]],
                          function=axis.function, rotation=axis.rotation, vector=np.asarray(vector, float))
            links.append(LinkSpec(name=f"{jname}.{axis.name}", parent=parent, origin=pending, kind=kind,
                                  vector=dof.vector, dof=dof.index))
            dofs.append(dof)
            parent = len(links) - 1
            pending = np.eye(4)
        if parent == body_link[inboard]:        # no moving axis: a fixed joint to the body
            links.append(LinkSpec(name=f"{jname}.weld", parent=parent, origin=pending, kind="fixed",
                                  vector=np.array([0.0, 0.0, 1.0]), dof=None))
            parent = len(links) - 1
            pending = np.eye(4)
        body_link[outboard] = parent
        link_to_body[outboard] = pending
    for bname in model.bodies:                  # orphan bodies: welded to ground at the identity
        if bname not in body_link:
            links.append(LinkSpec(name=f"{bname}.orphan", parent=-1, origin=np.eye(4), kind="fixed",
                                  vector=np.array([0.0, 0.0, 1.0]), dof=None))
            body_link[bname] = len(links) - 1
            link_to_body[bname] = np.eye(4)
    # body inertia on the carrying link
    for bname, body in model.bodies.items():
        link = links[body_link[bname]]
        X = link_to_body[bname]
        link.body = bname
        link.mass = float(body.mass) if body.mass > 0 else MASSLESS_KG
        link.com = X[:3, :3] @ np.asarray(body.mass_center, float) + X[:3, 3]
        I = np.asarray(body.inertia, float)
        I = 0.5 * (I + I.T)
        if not np.any(I):
            I = np.eye(3) * MASSLESS_INERTIA
        principal, axes = _principal(I, model, bname)
        link.inertia_rotation = X[:3, :3] @ axes
        link.inertia = np.diag(principal)
        link.name = bname
    names = [lk.name for lk in links]
    if len(set(names)) != len(names) or ground in names:
        raise InputError(model.path, "body/joint names", "names that give unique URDF link names",
                         "a clash between a body name and '<joint>.<axis>'")
    return links, dofs, body_link, link_to_body


def _f(x: float) -> str:
    return repr(float(x))


def _origin(T: np.ndarray) -> str:
    r, pch, y = _rpy(T[:3, :3])
    return (f'<origin xyz="{_f(T[0, 3])} {_f(T[1, 3])} {_f(T[2, 3])}" '
            f'rpy="{_f(r)} {_f(pch)} {_f(y)}"/>')


def _escape(name: str) -> str:
    return (name.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            .replace('"', "&quot;"))


def urdf_text(model: OsimModel, links: list[LinkSpec]) -> str:
    lines = ['<?xml version="1.0"?>', f'<robot name="{_escape(model.name or "osim")}">',
             f'  <link name="{_escape(model.ground.name)}"><inertial><mass value="0"/>'
             f'<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>']
    for lk in links:
        T = np.eye(4)
        T[:3, :3] = lk.inertia_rotation
        T[:3, 3] = lk.com
        I = lk.inertia
        lines.append(f'  <link name="{_escape(lk.name)}"><inertial>{_origin(T)}<mass value="{_f(lk.mass)}"/>'
                     f'<inertia ixx="{_f(I[0, 0])}" ixy="{_f(I[0, 1])}" ixz="{_f(I[0, 2])}" '
                     f'iyy="{_f(I[1, 1])}" iyz="{_f(I[1, 2])}" izz="{_f(I[2, 2])}"/></inertial></link>')
    for lk in links:
        parent = model.ground.name if lk.parent < 0 else links[lk.parent].name
        v = lk.vector
        body = (f'<parent link="{_escape(parent)}"/><child link="{_escape(lk.name)}"/>{_origin(lk.origin)}')
        if lk.kind == "fixed":
            lines.append(f'  <joint name="{_escape(lk.name)}.joint" type="fixed">{body}</joint>')
        else:
            lines.append(f'  <joint name="{_escape(lk.name)}.joint" type="{lk.kind}">{body}'
                         f'<axis xyz="{_f(v[0])} {_f(v[1])} {_f(v[2])}"/>'
                         f'<limit lower="{-_LIMIT}" upper="{_LIMIT}" effort="0" velocity="0"/>'
                         f'<dynamics damping="0" friction="0"/></joint>')
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def build_multibody(model: OsimModel, client: int) -> Multibody:
    """Load the model into PyBullet client ``client`` as a fixed-base multibody (module notes)."""
    import pybullet as p

    links, dofs, body_link, link_to_body = _plan(model)
    text = urdf_text(model, links)
    fd, path = tempfile.mkstemp(suffix=".urdf", prefix="kneeflow_")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        flags = p.URDF_USE_INERTIA_FROM_FILE | p.URDF_MAINTAIN_LINK_ORDER
        body_id = p.loadURDF(path, useFixedBase=True, flags=flags, physicsClientId=client)
    finally:
        os.unlink(path)
    if body_id < 0:
        raise InputError(model.path, "multibody", "a model PyBullet can load", "loadURDF failed")
    # PyBullet's link order and DOF order must be the planned ones
    n_joints = p.getNumJoints(body_id, physicsClientId=client)
    if n_joints != len(links):
        raise RuntimeError(f"PyBullet loaded {n_joints} links, {len(links)} were written")
    movable = []
    for i in range(n_joints):
        info = p.getJointInfo(body_id, i, physicsClientId=client)
        name = info[12].decode()
        if name != links[i].name:
            raise RuntimeError(f"PyBullet link {i} is {name!r}, expected {links[i].name!r}")
        if info[2] != p.JOINT_FIXED:
            movable.append((info[4], i))
        # zero damping/friction everywhere (PyBullet's defaults would affect forward dynamics only)
        p.changeDynamics(body_id, i, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                         physicsClientId=client)
    order = [i for _, i in sorted(movable)]
    if order != [d.link for d in dofs]:
        raise RuntimeError("PyBullet's DOF order differs from the planned one")
    return Multibody(model, client, body_id, links, dofs, body_link, link_to_body, text)
