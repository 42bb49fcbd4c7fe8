"""Fast evaluation of the knee's body poses and path lengths, vectorised over many trial poses.

The equilibrium solve evaluates the knee at 1 + 2 x 11 perturbed poses per iteration. Only the
tibia and patella (and the bodies rigidly carried by the tibia at the trial's posture, for
gravity) move with the secondary coordinates, so their poses are the femur's (constant over a
simulation) times the joint transforms of the tibiofemoral and patellofemoral joints
(:func:`kneeflow.ms.kinematics.joint_transform`, OpenSim ``CustomJoint`` semantics), computed for
the whole batch at once. Paths made only of fixed ``PathPoint``s with no wrap surface (most
ligament strands, some muscles) are polylines whose lengths are evaluated here directly from
those poses; every other path (wrapping, conditional or moving points) goes through the shared
OpenSim path evaluator (:class:`kneeflow.ms.paths.PathSet`) on full model coordinates.
"""

from __future__ import annotations

import numpy as np

from ..ms.kinematics import body_transforms, coordinate_values, joint_transform, rigid_inverse
from ..ms.osim import GeometryPath, OsimModel
from ..ms.paths import PathSet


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


class PolylinePaths:
    """Lengths of fixed-point, non-wrapping paths from body poses, vectorised over poses and paths."""

    def __init__(self, paths: list[GeometryPath]):
        self.n = len(paths)
        counts = [len(p.points) for p in paths]
        self.max_points = max(counts) if counts else 0
        bodies = sorted({pt.body for p in paths for pt in p.points})
        self.bodies = bodies
        self.local = np.zeros((self.n, self.max_points, 3))
        self.body_index = np.zeros((self.n, self.max_points), dtype=int)
        self.valid = np.zeros((self.n, self.max_points - 1 if self.max_points else 0), dtype=bool)
        for i, p in enumerate(paths):
            for k, pt in enumerate(p.points):
                self.local[i, k] = pt.frame_in_body[:3, :3] @ pt.location + pt.frame_in_body[:3, 3]
                self.body_index[i, k] = bodies.index(pt.body)
            for k in range(counts[i], self.max_points):          # pad with the last point
                self.local[i, k] = self.local[i, counts[i] - 1]
                self.body_index[i, k] = self.body_index[i, counts[i] - 1]
            self.valid[i, :counts[i] - 1] = True

    def points(self, poses: dict[str, np.ndarray]) -> np.ndarray:
        """Ground positions (m, n_paths, max_points, 3)."""
        T = np.stack([poses[b] for b in self.bodies], axis=1)               # (m, n_bodies, 4, 4)
        Tp = T[:, self.body_index]                                           # (m, n, k, 4, 4)
        return np.einsum("mnkij,nkj->mnki", Tp[..., :3, :3], self.local) + Tp[..., :3, 3]

    def lengths(self, poses: dict[str, np.ndarray]) -> np.ndarray:
        """(m, n_paths)."""
        if self.n == 0:
            m = next(iter(poses.values())).shape[0]
            return np.zeros((m, 0))
        x = self.points(poses)
        seg = np.linalg.norm(np.diff(x, axis=2), axis=-1)
        return (seg * self.valid).sum(axis=-1)


class KneePathLengths:
    """Lengths (m, n_paths) of a list of paths, polylines here and the rest through a PathSet."""

    def __init__(self, osim: OsimModel, paths: list[GeometryPath], names: list[str]):
        self.osim = osim
        self.poly = [i for i, p in enumerate(paths) if is_polyline(p)]
        self.other = [i for i, p in enumerate(paths) if not is_polyline(p)]
        self.n = len(paths)
        self.polylines = PolylinePaths([paths[i] for i in self.poly])
        self.pathset = PathSet(osim, [paths[i] for i in self.other], [names[i] for i in self.other]) \
            if self.other else None

    def lengths(self, poses: dict[str, np.ndarray], Q: np.ndarray | None) -> np.ndarray:
        m = next(iter(poses.values())).shape[0]
        out = np.empty((m, self.n))
        if self.poly:
            out[:, self.poly] = self.polylines.lengths(poses)
        if self.other:
            out[:, self.other] = self.pathset.lengths(Q)
        return out

    @property
    def needs_full_coordinates(self) -> bool:
        return bool(self.other)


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
