"""Grood & Suntay joint coordinate system for the tibiofemoral and patellofemoral joints.

Grood ES, Suntay WJ (1983) A joint coordinate system for the clinical description of
three-dimensional motions: application to the knee. J Biomech Eng 105:136-144.

Frames follow OpenSim: X anterior, Y superior, Z to the right. The proximal ("fixed") frame P
(femur) and the distal frame D (tibia, or patella) are 4x4 transforms in a common frame (e.g.
ground or the femur body). Axes:

* e1: P's Z axis (the femoral medial-lateral, flexion axis), body-fixed in P;
* e3: D's Y axis (the tibial long axis), body-fixed in D;
* e2 = e3 x e1 / |e3 x e1|: the floating (anterior) axis.

Angles (right knee; for a left knee ``side="left"`` mirrors the signs of adduction, internal
rotation and the medial-lateral translation, so that the same names keep their clinical meaning):

* flexion: from P's X axis to e2, about -e1 (positive in knee flexion, tibia rotating posteriorly);
* adduction (varus): arcsin(e1 . e3) (positive when the distal tibia moves medially);
* internal rotation: from e2 to D's X axis, about e3 (positive when the tibia's anterior turns medially).

The rotation is then R = Rz(-flexion) Rx(adduction) Ry(internal) (right knee). Translations are
the GS decomposition of the distal origin's position relative to the proximal one,
o_D - o_P = q1 e1 + q2 e2 + q3 e3: q1 along e1 (lateral positive for the right knee), q2 along e2
(anterior), q3 along e3 (superior; negative when the tibia sits below the femoral origin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Column names (SI) for Grood & Suntay coordinates, in the order of :func:`grood_suntay_coordinates`.
GS_COLUMNS = ("flexion_rad", "adduction_rad", "internal_rotation_rad",
              "lateral_translation_m", "anterior_translation_m", "superior_translation_m")


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _side_sign(side: str) -> float:
    if side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    return 1.0 if side == "right" else -1.0


@dataclass(frozen=True)
class GroodSuntay:
    """Grood & Suntay coordinates (rad, m) of one pose, or arrays of them over frames."""

    flexion_rad: np.ndarray
    adduction_rad: np.ndarray
    internal_rotation_rad: np.ndarray
    lateral_translation_m: np.ndarray
    anterior_translation_m: np.ndarray
    superior_translation_m: np.ndarray

    def as_array(self) -> np.ndarray:
        """(..., 6) in the order of :data:`GS_COLUMNS`."""
        return np.stack([np.asarray(getattr(self, c)) for c in GS_COLUMNS], axis=-1)


def grood_suntay_coordinates(proximal: np.ndarray, distal: np.ndarray, side: str = "right") -> GroodSuntay:
    """Grood & Suntay coordinates of ``distal`` relative to ``proximal`` (4x4 or (n, 4, 4) each)."""
    s = _side_sign(side)
    P = np.asarray(proximal, dtype=float)
    D = np.asarray(distal, dtype=float)
    P, D = np.broadcast_arrays(P, D)
    # the distal frame in the proximal frame
    Rp = P[..., :3, :3]
    R = np.einsum("...ji,...jk->...ik", Rp, D[..., :3, :3])
    h = np.einsum("...ji,...j->...i", Rp, D[..., :3, 3] - P[..., :3, 3])
    e1 = np.array([0.0, 0.0, 1.0])
    e3 = R[..., :, 1]
    xd = R[..., :, 0]
    e2 = np.cross(e3, e1)
    e2 /= np.linalg.norm(e2, axis=-1, keepdims=True)
    flexion = np.arctan2(-e2[..., 1], e2[..., 0])
    adduction = s * np.arcsin(np.clip(e3[..., 2], -1.0, 1.0))
    internal = s * np.arctan2(np.einsum("...i,...i->...", np.cross(e2, xd), e3), np.einsum("...i,...i->...", e2, xd))
    # o_D - o_P = q1 e1 + q2 e2 + q3 e3 (e1, e3 not orthogonal in general)
    basis = np.stack([np.broadcast_to(e1, e2.shape), e2, e3], axis=-1)
    q = np.linalg.solve(basis, h[..., None])[..., 0]
    return GroodSuntay(flexion, adduction, internal, s * q[..., 0], q[..., 1], q[..., 2])


def grood_suntay_pose(coordinates, proximal: np.ndarray | None = None, side: str = "right") -> np.ndarray:
    """The distal frame (4x4) with the given GS coordinates (a :class:`GroodSuntay` of scalars or a
    sequence in :data:`GS_COLUMNS` order) relative to ``proximal`` (identity by default)."""
    s = _side_sign(side)
    values = coordinates.as_array() if isinstance(coordinates, GroodSuntay) else np.asarray(coordinates, float)
    flexion, adduction, internal, lateral, anterior, superior = [float(v) for v in values]
    R = _rz(-flexion) @ _rx(s * adduction) @ _ry(s * internal)
    e1 = np.array([0.0, 0.0, 1.0])
    e3 = R[:, 1]
    e2 = np.cross(e3, e1)
    e2 /= np.linalg.norm(e2)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = s * lateral * e1 + anterior * e2 + superior * e3
    if proximal is not None:
        T = np.asarray(proximal, dtype=float) @ T
    return T
