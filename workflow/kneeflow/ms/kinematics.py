"""Forward kinematics of an :class:`~kneeflow.ms.osim.OsimModel` in numpy, vectorised over frames.

Joint semantics are OpenSim's ``CustomJoint`` (Simbody ``MobilizedBody::FunctionBased``): with
``s_i = f_i(q)`` the value of the i-th ``TransformAxis`` function,

    R_FM = R(s_1, a_1) R(s_2, a_2) R(s_3, a_3)        (a_i the unit rotation axes)
    p_FM = s_4 t_1 + s_5 t_2 + s_6 t_3                (t_i the unit translation axes, in F)

so each rotation is about its axis expressed in the frame produced by the previous rotations
(body-fixed sequence), and the translation is along the axes of the parent frame F. A body's
ground pose is then ``X_G_child = X_G_parent X_PF X_FM(q) X_BM^-1`` (X_PF: the joint's parent
frame in the parent body, X_BM: its child frame in the child body). Dependent coordinates of
enforced ``CoordinateCouplerConstraint``s are computed from their independents first.

Coordinates are passed as a dict ``{name: value or (n,) array}`` (missing names take their
default values) or as an array ``(n_coords,)`` / ``(n_frames, n_coords)`` in
``model.coordinate_names`` order. Scalar input gives (4, 4) transforms, frame-wise input
(n, 4, 4).
"""

from __future__ import annotations

import numpy as np

from .osim import GeometryPath, Joint, OsimModel

__all__ = ["default_coordinates", "coordinate_values", "joint_transform", "body_transforms",
           "frame_transform", "marker_positions", "path_point_positions", "axis_rotation"]


def axis_rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations (n, 3, 3) by ``angle`` (n,) about the unit ``axis`` (right-handed)."""
    a = np.asarray(axis, dtype=float)
    t = np.asarray(angle, dtype=float).reshape(-1)
    c, s = np.cos(t), np.sin(t)
    C = 1.0 - c
    x, y, z = a
    out = np.empty((t.size, 3, 3))
    out[:, 0, 0] = c + x * x * C
    out[:, 0, 1] = x * y * C - z * s
    out[:, 0, 2] = x * z * C + y * s
    out[:, 1, 0] = y * x * C + z * s
    out[:, 1, 1] = c + y * y * C
    out[:, 1, 2] = y * z * C - x * s
    out[:, 2, 0] = z * x * C - y * s
    out[:, 2, 1] = z * y * C + x * s
    out[:, 2, 2] = c + z * z * C
    return out


def _apply_couplers(model: OsimModel, values: dict[str, np.ndarray]) -> None:
    """Set the dependent coordinates of enforced couplers (chains resolved in dependency order)."""
    couplers = [c for c in model.constraints if c.enforced]
    done: set[str] = set()
    dependents = {c.dependent for c in couplers}
    for _ in range(len(couplers) + 1):
        progressed = False
        for c in couplers:
            if c.dependent in done:
                continue
            if any(i in dependents and i not in done for i in c.independent):
                continue
            arg = values[c.independent[0]] if c.independent else np.zeros(1)
            values[c.dependent] = c.scale_factor * np.asarray(c.function.evaluate(arg), dtype=float) \
                * np.ones_like(arg)
            done.add(c.dependent)
            progressed = True
        if not progressed:
            break
    left = [c.name for c in couplers if c.dependent not in done]
    if left:
        raise ValueError(f"coordinate couplers form a cycle: {', '.join(left)}")


def coordinate_values(model: OsimModel, q=None) -> tuple[dict[str, np.ndarray], bool]:
    """All coordinate values as (n,) arrays, couplers applied; and whether the input was one pose."""
    names = model.coordinate_names
    defaults = {n: model.coordinates[n].default_value for n in names}
    if q is None:
        q = {}
    if isinstance(q, dict):
        unknown = [k for k in q if k not in model.coordinates]
        if unknown:
            raise ValueError(f"unknown coordinate(s) for model {model.name}: {', '.join(unknown)}")
        arrays = {k: np.asarray(v, dtype=float) for k, v in q.items()}
        sizes = {a.size for a in arrays.values() if a.ndim > 0}
        if len(sizes) > 1:
            raise ValueError(f"coordinate arrays of different lengths: {sorted(sizes)}")
        single = not sizes
        n = sizes.pop() if sizes else 1
        values = {}
        for name in names:
            v = arrays.get(name, defaults[name])
            values[name] = np.broadcast_to(np.asarray(v, dtype=float).reshape(-1), (n,)).astype(float)
    else:
        arr = np.asarray(q, dtype=float)
        single = arr.ndim == 1
        arr2 = np.atleast_2d(arr)
        if arr2.ndim != 2 or arr2.shape[1] != len(names):
            raise ValueError(f"coordinate array must have shape ({len(names)},) or (n_frames, {len(names)}); "
                             f"got {arr.shape}")
        values = {name: arr2[:, i].copy() for i, name in enumerate(names)}
    _apply_couplers(model, values)
    return values, single


def default_coordinates(model: OsimModel) -> dict[str, float]:
    """The model's default coordinate values (dependent coupler coordinates computed)."""
    values, _ = coordinate_values(model, {})
    return {name: float(v[0]) for name, v in values.items()}


def joint_transform(joint: Joint, values: dict[str, np.ndarray], n: int) -> np.ndarray:
    """X_FM (n, 4, 4): the joint's child frame M in its parent frame F."""
    s = []
    for axis in joint.axes:
        if axis.coordinates:
            arg = values[axis.coordinates[0]]
            v = axis.function.evaluate(arg)
        else:
            v = axis.function.evaluate(np.zeros(n))
        s.append(np.broadcast_to(np.asarray(v, dtype=float).reshape(-1), (n,)))
    X = np.tile(np.eye(4), (n, 1, 1))
    R = axis_rotation(joint.axes[0].axis, s[0])
    R = R @ axis_rotation(joint.axes[1].axis, s[1])
    R = R @ axis_rotation(joint.axes[2].axis, s[2])
    X[:, :3, :3] = R
    X[:, :3, 3] = (s[3][:, None] * joint.axes[3].axis + s[4][:, None] * joint.axes[4].axis
                   + s[5][:, None] * joint.axes[5].axis)
    return X


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid 4x4 transforms (..., 4, 4): [R^T, -R^T p; 0, 1]."""
    out = np.zeros_like(T)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _body_transforms_batch(model: OsimModel, values: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    eye = np.tile(np.eye(4), (n, 1, 1))
    poses = {model.ground.name: eye}
    for name in model.joint_order:
        joint = model.joints[name]
        X_FM = joint_transform(joint, values, n)
        if not joint.reversed:
            poses[joint.child_body] = (poses[joint.parent_body] @ joint.parent_offset @ X_FM
                                       @ rigid_inverse(joint.child_offset))
        else:
            poses[joint.parent_body] = (poses[joint.child_body] @ joint.child_offset @ rigid_inverse(X_FM)
                                        @ rigid_inverse(joint.parent_offset))
    for body in model.bodies:
        poses.setdefault(body, eye.copy())      # orphan body: OpenSim's FreeJoint at zero
    return poses


def body_transforms(model: OsimModel, q=None) -> dict[str, np.ndarray]:
    """Ground pose of every body (ground included): (4, 4) per body, or (n, 4, 4) frame-wise."""
    values, single = coordinate_values(model, q)
    n = next(iter(values.values())).size if values else 1
    poses = _body_transforms_batch(model, values, n)
    return {k: (v[0] if single else v) for k, v in poses.items()}


def frame_transform(model: OsimModel, frame_path: str, q=None, poses: dict | None = None) -> np.ndarray:
    """Ground pose of a frame (body, ground or offset frame, by path or unique name)."""
    frame = model.frame(frame_path)
    if poses is None:
        poses = body_transforms(model, q)
    return poses[frame.body] @ frame.transform


def marker_positions(model: OsimModel, q=None) -> np.ndarray:
    """Ground positions of the markers, in ``model.markers`` order: (n_markers, 3) or (n, n_markers, 3)."""
    values, single = coordinate_values(model, q)
    n = next(iter(values.values())).size if values else 1
    poses = _body_transforms_batch(model, values, n)
    out = np.empty((n, len(model.markers), 3))
    for i, marker in enumerate(model.markers.values()):
        T = poses[marker.body]
        out[:, i] = T[:, :3, :3] @ marker.location_in_body + T[:, :3, 3]
    return out[0] if single else out


def path_point_positions(model: OsimModel, path: GeometryPath, q=None) -> tuple[np.ndarray, np.ndarray]:
    """Ground positions of a path's points and whether each is active.

    Returns ``(points, active)`` of shapes (n_points, 3) and (n_points,), or (n, n_points, 3) and
    (n, n_points) frame-wise. ConditionalPathPoints are active within their coordinate range
    (+-1e-5, as OpenSim); MovingPathPoints are placed by their location functions. Wrapping is
    not applied.
    """
    values, single = coordinate_values(model, q)
    n = next(iter(values.values())).size if values else 1
    poses = _body_transforms_batch(model, values, n)
    pts = np.empty((n, len(path.points), 3))
    active = np.ones((n, len(path.points)), dtype=bool)
    for i, p in enumerate(path.points):
        if p.type == "MovingPathPoint":
            loc = np.empty((n, 3))
            for k in range(3):
                coord = p.moving_coordinates[k]
                arg = values[coord] if coord else np.zeros(n)
                loc[:, k] = np.broadcast_to(p.location_functions[k].evaluate(arg), (n,))
        else:
            loc = np.broadcast_to(p.location, (n, 3))
        if p.type == "ConditionalPathPoint":
            v = values[p.coordinate]
            active[:, i] = (v >= p.range[0] - 1e-5) & (v <= p.range[1] + 1e-5)
        in_body = np.einsum("ij,nj->ni", p.frame_in_body[:3, :3], loc) + p.frame_in_body[:3, 3]
        T = poses[p.body]
        pts[:, i] = np.einsum("nij,nj->ni", T[:, :3, :3], in_body) + T[:, :3, 3]
    if single:
        return pts[0], active[0]
    return pts, active
