"""Rigid registration of implant CAD meshes to the metal segmented from CT.

The implant components in a CT are found by thresholding the metal; marching cubes of the
(blurred) metal mask gives a target surface that is a slightly smoothed copy of the CAD surface
(sharp edges rounded, thin features ~0.1 mm thicker or thinner). This module finds the rigid pose
that maps the CAD mesh onto that target:

1. :func:`initial_pose_from_principal_axes` aligns volume centroids and principal axes of inertia
   (4 proper-rotation candidates over the axis-sign ambiguities);
2. :func:`icp` refines a start pose by trimmed point-to-plane ICP (Chen & Medioni 1992; the
   linearised small-angle least-squares step of Low 2004; trimming after Chetverikov et al. 2002);
3. :func:`register_component` runs ICP from every candidate (or from a given start) and keeps the
   pose with the lowest trimmed RMS residual.

Everything is in metres; a pose is a 4x4 homogeneous matrix mapping CAD coordinates to
image/world coordinates. Sampling is seeded, so results are deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..errors import InputError

__all__ = [
    "RegistrationResult",
    "initial_pose_from_principal_axes",
    "icp",
    "register_component",
    "pose_error",
    "sample_surface",
]

#: The target is sampled this many times more densely than the CAD (closest-point accuracy).
TARGET_OVERSAMPLING = 10
#: Correspondences whose normals differ by more than this are rejected (opposite sides of a
#: thin feature); cos(80 deg).
NORMAL_COMPATIBILITY_COS = float(np.cos(np.radians(80.0)))
#: Minimum number of correspondences for a 6-DOF step.
MIN_CORRESPONDENCES = 12
#: Coarse ICP used by :func:`register_component` to screen the principal-axes candidates.
SCREEN_SAMPLES = 1000
SCREEN_ITERATIONS = 30
SCREEN_TOLERANCE_M = 1e-6
#: Longest cycle of poses (discrete correspondence switching) recognised as convergence.
CYCLE_MAX_LENGTH = 4


@dataclass
class RegistrationResult:
    """Outcome of a rigid registration.

    ``pose`` maps CAD coordinates (m) to image/world coordinates (m). ``rms_m`` is the RMS of the
    point-to-surface (point-to-tangent-plane) residuals over the kept (trimmed) correspondences at
    the final pose; ``p95_m`` is the 95th percentile of the absolute residuals over all
    correspondences. ``converged`` is False when the iteration limit was reached first.
    """

    pose: np.ndarray
    rms_m: float
    p95_m: float
    iterations: int
    converged: bool

    def to_dict(self) -> dict:
        """JSON-ready form (lengths in metres)."""
        return {"pose": np.asarray(self.pose, dtype=float).tolist(), "rms_m": float(self.rms_m),
                "p95_m": float(self.p95_m), "iterations": int(self.iterations),
                "converged": bool(self.converged), "units": "metres; pose maps CAD to world"}


# ----------------------------------------------------------------------------- helpers

def _check_mesh(mesh, field: str) -> trimesh.Trimesh:
    if not isinstance(mesh, trimesh.Trimesh):
        raise InputError(None, field, "a trimesh.Trimesh", type(mesh).__name__)
    if len(mesh.faces) == 0 or not np.isfinite(mesh.vertices).all():
        raise InputError(None, field, "a triangle mesh with faces and finite vertices",
                         f"{len(mesh.faces)} faces")
    if float(mesh.area) <= 0.0:
        raise InputError(None, field, "a mesh with non-zero surface area", "zero area")
    return mesh


def _check_pose(pose, field: str) -> np.ndarray:
    pose = np.asarray(pose, dtype=float)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise InputError(None, field, "a finite 4x4 homogeneous matrix", f"shape {pose.shape}")
    rot = pose[:3, :3]
    if (np.abs(rot @ rot.T - np.eye(3)).max() > 1e-6 or np.linalg.det(rot) <= 0
            or np.abs(pose[3] - [0, 0, 0, 1]).max() > 1e-9):
        raise InputError(None, field, "a rigid transform (proper rotation, last row 0 0 0 1)",
                         "a matrix that is not a proper rigid transform")
    return pose


def _apply(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ pose[:3, :3].T + pose[:3, 3]


def sample_surface(mesh: trimesh.Trimesh, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform random points on ``mesh`` and the normals of the faces they lie on (seeded)."""
    rng = np.random.default_rng(seed)
    areas = np.asarray(mesh.area_faces, dtype=float)
    cdf = np.cumsum(areas)
    faces = np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right")
    faces = np.minimum(faces, len(areas) - 1)
    uv = rng.random((count, 2))
    flip = uv.sum(axis=1) > 1.0
    uv[flip] = 1.0 - uv[flip]
    tri = mesh.vertices[mesh.faces[faces]]
    points = tri[:, 0] + uv[:, :1] * (tri[:, 1] - tri[:, 0]) + uv[:, 1:] * (tri[:, 2] - tri[:, 0])
    return points, np.asarray(mesh.face_normals[faces], dtype=float)


def _centroid_and_axes(mesh: trimesh.Trimesh, volumetric: bool) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and principal axes (columns, ascending moment) of the solid or of its surface."""
    if volumetric:
        props = trimesh.triangles.mass_properties(mesh.triangles, crosses=mesh.triangles_cross,
                                                  skip_inertia=False)
        centre = np.asarray(props["center_mass"], dtype=float)
        inertia = np.asarray(props["inertia"], dtype=float)
        if float(props["volume"]) < 0.0:  # inside-out winding: same centroid, negated tensor
            inertia = -inertia
        moments, vectors = np.linalg.eigh(inertia)
        # eigh of the inertia tensor gives ascending moments: column 0 = axis of least inertia
        return centre, vectors
    # thin-shell fallback for open meshes: area-weighted second moments of the triangle centroids
    areas = mesh.area_faces
    cents = mesh.triangles_center
    centre = (areas[:, None] * cents).sum(0) / areas.sum()
    d = cents - centre
    cov = (areas[:, None, None] * (d[:, :, None] * d[:, None, :])).sum(0) / areas.sum()
    inertia = np.trace(cov) * np.eye(3) - cov
    moments, vectors = np.linalg.eigh(inertia)
    return centre, vectors


def _is_solid(mesh: trimesh.Trimesh) -> bool:
    """Closed mesh with non-zero enclosed volume (either winding: the inertia is sign-corrected)."""
    return bool(mesh.is_watertight) and abs(float(mesh.volume)) > 0.0


def _is_inside_out(mesh: trimesh.Trimesh) -> bool:
    """True for a closed mesh whose faces are wound so that its normals point inwards."""
    return bool(mesh.is_watertight) and float(mesh.volume) < 0.0


def _rms_motion(pose_a: np.ndarray, pose_b: np.ndarray, points: np.ndarray) -> float:
    """RMS distance between ``points`` mapped by two poses."""
    d = _apply(pose_a, points) - _apply(pose_b, points)
    return float(np.sqrt((d ** 2).sum(axis=1).mean()))


def _volume_centroid(mesh: trimesh.Trimesh) -> np.ndarray:
    return _centroid_and_axes(mesh, _is_solid(mesh))[0]


# ----------------------------------------------------------------------------- API

def initial_pose_from_principal_axes(cad: trimesh.Trimesh, target: trimesh.Trimesh) -> list[np.ndarray]:
    """Candidate initial poses aligning centroids and principal axes of inertia.

    The CAD volume centroid is mapped onto the target volume centroid and the CAD principal axes
    of inertia (ordered by moment) onto the target's. Each axis is defined up to sign; of the 8
    sign combinations the 4 that give a proper rotation (det = +1) are returned, as 4x4 poses
    mapping CAD to target coordinates. When either mesh is not a closed solid, the centroid and
    axes of both are taken from their surfaces (thin shells) so the two are comparable. The
    candidates are meaningful only when the three principal moments are distinct.
    """
    _check_mesh(cad, "cad")
    _check_mesh(target, "target")
    volumetric = _is_solid(cad) and _is_solid(target)
    c_cad, a_cad = _centroid_and_axes(cad, volumetric)
    c_tgt, a_tgt = _centroid_and_axes(target, volumetric)
    need = np.sign(np.linalg.det(a_tgt) * np.linalg.det(a_cad))
    poses = []
    for s0 in (1.0, -1.0):
        for s1 in (1.0, -1.0):
            s2 = need * s0 * s1  # det(diag(s)) must equal det(A_t) det(A_c)
            rot = a_tgt @ np.diag([s0, s1, s2]) @ a_cad.T
            pose = np.eye(4)
            pose[:3, :3] = rot
            pose[:3, 3] = c_tgt - rot @ c_cad
            poses.append(pose)
    return poses


class _TargetSurface:
    """Dense oriented sample of the target surface with a KD-tree (closest points + planes)."""

    def __init__(self, target: trimesh.Trimesh, count: int, seed: int):
        pts, nrm = sample_surface(target, count, seed=seed + 7919)
        vnrm = np.asarray(target.vertex_normals, dtype=float)
        if _is_inside_out(target):
            # e.g. marching cubes with the other gradient convention: make the normals outward
            nrm, vnrm = -nrm, -vnrm
        # the vertices are exact surface points too; give them the area-weighted vertex normals
        self.points = np.vstack([pts, np.asarray(target.vertices, dtype=float)])
        self.normals = np.vstack([nrm, vnrm])
        self.tree = cKDTree(self.points)

    def correspond(self, points: np.ndarray, normals: np.ndarray):
        _, idx = self.tree.query(points, k=1)
        q = self.points[idx]
        n = self.normals[idx]
        r = np.einsum("ij,ij->i", points - q, n)
        compatible = np.einsum("ij,ij->i", normals, n) > NORMAL_COMPATIBILITY_COS
        return q, n, r, compatible


def _trim(residuals: np.ndarray, valid: np.ndarray, trim_fraction: float) -> np.ndarray:
    """Mask of the kept correspondences: valid ones with the smallest |residual|."""
    idx = np.flatnonzero(valid)
    keep = max(int(np.floor(trim_fraction * len(residuals))), 1)
    keep = min(keep, len(idx))
    mask = np.zeros(len(residuals), dtype=bool)
    if keep == 0:
        return mask
    order = np.argsort(np.abs(residuals[idx]), kind="stable")
    mask[idx[order[:keep]]] = True
    return mask


def icp(cad: trimesh.Trimesh, target: trimesh.Trimesh, initial_pose: np.ndarray,
        max_iterations: int = 100, tolerance_m: float = 1e-7, trim_fraction: float = 0.9,
        n_samples: int = 5000, seed: int = 0) -> RegistrationResult:
    """Trimmed point-to-plane ICP of the CAD surface against the target surface.

    ``n_samples`` points are sampled (seeded, area-uniform) on the CAD surface. The target is
    represented by a dense oriented sample (``TARGET_OVERSAMPLING`` x ``n_samples`` points with
    face normals, plus its vertices with vertex normals) in a KD-tree. Each iteration:

    * transforms the CAD points and normals by the current pose and finds the nearest target
      sample of each; the residual is the signed distance to that sample's tangent plane;
    * rejects pairs whose normals differ by more than 80 deg (opposite faces of thin features);
    * keeps the ``trim_fraction`` of all pairs with the smallest |residual| (trimmed ICP: the worst
      ``1 - trim_fraction`` are ignored, which absorbs rounded edges and partial overlap);
    * solves the linearised (small-angle) point-to-plane least-squares problem
      ``min sum (n . (p + w x p + t - q))^2`` for the rotation vector ``w`` and translation ``t``,
      and applies the exact rotation ``exp(w)``.

    It stops (``converged=True``) when the RMS displacement of the CAD samples in one step is below
    ``tolerance_m``, or when the iteration returns to within ``tolerance_m`` of a pose of 2 to
    ``CYCLE_MAX_LENGTH`` steps before (a limit cycle of the discrete correspondences; the pose of
    the cycle with the lowest trimmed RMS is kept); otherwise after ``max_iterations``
    (``converged=False``).
    """
    _check_mesh(cad, "cad")
    _check_mesh(target, "target")
    pose = _check_pose(initial_pose, "initial_pose").copy()
    if not (0.0 < float(trim_fraction) <= 1.0):
        raise InputError(None, "trim_fraction", "a fraction in (0, 1]", repr(trim_fraction))
    if int(n_samples) < MIN_CORRESPONDENCES:
        raise InputError(None, "n_samples", f"an integer >= {MIN_CORRESPONDENCES}", repr(n_samples))
    if int(max_iterations) < 1:
        raise InputError(None, "max_iterations", "an integer >= 1", repr(max_iterations))
    if not (float(tolerance_m) > 0.0):
        raise InputError(None, "tolerance_m", "a positive length in metres", repr(tolerance_m))

    src_pts, src_nrm = sample_surface(cad, int(n_samples), seed=seed)
    surface = _TargetSurface(target, TARGET_OVERSAMPLING * int(n_samples), seed=seed)

    converged = False
    iterations = 0
    history: list[np.ndarray] = []   # poses at which correspondences were computed
    history_rms: list[float] = []
    for iterations in range(1, int(max_iterations) + 1):
        p = _apply(pose, src_pts)
        pn = src_nrm @ pose[:3, :3].T
        q, n, r, ok = surface.correspond(p, pn)
        keep = _trim(r, ok, trim_fraction)
        if keep.sum() < MIN_CORRESPONDENCES:
            break
        history.append(pose)
        history_rms.append(float(np.sqrt(np.mean(r[keep] ** 2))))
        pk, nk, rk = p[keep], n[keep], r[keep]
        centre = pk.mean(axis=0)  # linearise about the centroid for conditioning
        a = np.hstack([np.cross(pk - centre, nk), nk])
        scale = np.sqrt((np.linalg.norm(pk - centre, axis=1) ** 2).mean())
        a[:, :3] /= scale
        x, *_ = np.linalg.lstsq(a, -rk, rcond=None)
        w = x[:3] / scale
        t = x[3:]
        step_rot = Rotation.from_rotvec(w).as_matrix()
        step = np.eye(4)
        step[:3, :3] = step_rot
        step[:3, 3] = centre + t - step_rot @ centre
        pose = step @ pose
        if _rms_motion(step @ history[-1], history[-1], src_pts) < tolerance_m:
            converged = True
            break
        # discrete correspondences can make the iteration cycle between a few nearby poses:
        # a return to a pose of 2..CYCLE_MAX_LENGTH steps ago is convergence; keep the best pose
        cycle = next((lag for lag in range(2, CYCLE_MAX_LENGTH + 1) if len(history) >= lag
                      and _rms_motion(pose, history[-lag], src_pts) < tolerance_m), None)
        if cycle is not None:
            members = range(len(history) - cycle, len(history))
            pose = history[min(members, key=lambda i: history_rms[i])]
            converged = True
            break

    p = _apply(pose, src_pts)
    pn = src_nrm @ pose[:3, :3].T
    _, _, r, ok = surface.correspond(p, pn)
    keep = _trim(r, ok, trim_fraction)
    rms = float(np.sqrt(np.mean(r[keep] ** 2))) if keep.any() else float("inf")
    p95 = float(np.percentile(np.abs(r), 95))
    return RegistrationResult(pose=pose, rms_m=rms, p95_m=p95, iterations=iterations,
                              converged=converged)


def register_component(cad: trimesh.Trimesh, target: trimesh.Trimesh,
                       initial_pose: np.ndarray | None = None, **kw) -> RegistrationResult:
    """Register ``cad`` to ``target``; keyword arguments go to :func:`icp`.

    Without ``initial_pose``, ICP is run from each of the 4 principal-axes candidates
    (:func:`initial_pose_from_principal_axes`) and the result with the lowest trimmed RMS is kept
    (ties: the first candidate). To keep this cheap the candidates are screened with a coarse
    ICP (at most ``SCREEN_SAMPLES`` points and ``SCREEN_ITERATIONS`` iterations), and only the
    best one is refined with the full settings. With ``initial_pose``, ICP runs from it only.
    """
    if initial_pose is not None:
        return icp(cad, target, initial_pose, **kw)
    coarse = dict(kw)
    coarse["n_samples"] = min(int(kw.get("n_samples", 5000)), SCREEN_SAMPLES)
    coarse["max_iterations"] = min(int(kw.get("max_iterations", 100)), SCREEN_ITERATIONS)
    coarse["tolerance_m"] = max(float(kw.get("tolerance_m", 1e-7)), SCREEN_TOLERANCE_M)
    best = None
    for start in initial_pose_from_principal_axes(cad, target):
        result = icp(cad, target, start, **coarse)
        if best is None or result.rms_m < best.rms_m:
            best = result
    return icp(cad, target, best.pose, **kw)


def pose_error(estimated: np.ndarray, true: np.ndarray, cad: trimesh.Trimesh) -> dict:
    """Errors of an estimated CAD-to-world pose against the true one.

    Returns ``translation_m``: distance between the CAD volume centroid mapped by each pose (m);
    ``rotation_rad`` / ``rotation_deg``: angle of the relative rotation ``R_est R_true^T``.
    """
    est = _check_pose(estimated, "estimated")
    tru = _check_pose(true, "true")
    _check_mesh(cad, "cad")
    c = _volume_centroid(cad)
    translation = float(np.linalg.norm(_apply(est, c[None])[0] - _apply(tru, c[None])[0]))
    rel = est[:3, :3] @ tru[:3, :3].T
    angle = float(Rotation.from_matrix(rel).magnitude())
    return {"translation_m": translation, "rotation_rad": angle, "rotation_deg": float(np.degrees(angle))}


def perturbed_poses(true_pose: np.ndarray, centre: np.ndarray, count: int, seed: int,
                    translation_m: float = 5e-3, rotation_deg: float = 5.0) -> list[np.ndarray]:
    """Poses off ``true_pose`` by exactly ``translation_m`` and ``rotation_deg`` (about ``centre``).

    Directions of the offset and of the rotation axis are random (seeded): the starts of
    the registration-accuracy checks (5 mm and 5 deg in the acceptance tests).
    """
    rng = np.random.default_rng(seed)
    starts = []
    for _ in range(count):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        delta = np.eye(4)
        delta[:3, :3] = Rotation.from_rotvec(np.deg2rad(rotation_deg) * axis).as_matrix()
        delta[:3, 3] = centre - delta[:3, :3] @ centre + translation_m * direction
        starts.append(delta @ np.asarray(true_pose, dtype=float))
    return starts
