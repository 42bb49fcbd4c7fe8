"""Finite-element articular contact: a linear elastic tetrahedral model of the deformable body,
condensed once onto its contact candidates, one small Signorini QP per pose.

Same call contract as :class:`~kneeflow.knee.contact.ElasticFoundationContact`:
``evaluate(casting_to_target)`` takes the 4x4 transform mapping casting-frame points into the
target frame and returns a :class:`~kneeflow.knee.contact.ContactResult` on the casting body's
contact-candidate surface triangles, in the casting frame (SI units: m, N, Pa).

Model (all in the casting body's frame)
---------------------------------------
* Mesh: the closed casting solid is tetrahedralised by Netgen (Schoeberl 1997, Comput Visual Sci
  1:41; LGPL, used as a library) with its STL mesher, which remeshes the surface to a size field
  (``mesh_size_m`` in the bulk, ``contact_mesh_size_m`` on the contact candidates). A surface
  Netgen cannot mesh as given (self-overlapping or noisy triangles, as in decimated CAD exports)
  is first resurfaced (:func:`resurface`: signed distance field, marching cubes, Taubin
  smoothing). Netgen runs in a child interpreter, so that a mesher abort cannot take the caller
  down.
* Elasticity: small-strain isotropic linear elasticity, stiffness K assembled by scikit-fem with
  vector P1 or P2 Lagrange tetrahedra (P2 where volumetric locking of P1 matters as nu -> 0.5,
  e.g. UHMWPE, nu = 0.46; Hughes 1987, *The Finite Element Method*, ch. 4). The fixed boundary
  (an insert's underside on its metal tray) is clamped, u = 0.
* Contact (Signorini 1933; Kikuchi & Oden 1988, *Contact problems in elasticity*, SIAM),
  frictionless, small sliding, normal along each candidate node's surface normal n_i (area-weighted
  over its candidate facets). The pressure p >= 0 is piecewise linear on the reporting triangles:
  the candidate facets (P1), or their four sub-triangles through the edge midpoints (P2, so that
  the pressure has the resolution of the quadratic displacement; cf. Popp et al. 2012, SIAM J Sci
  Comput 34:B421), one value per surface node. With the mortar-type coupling
  G_ij = int N_i psi_j dA (N_i the displacement trace basis, psi_j the pressure hats; Wohlmuth
  2000, SIAM J Numer Anal 38:989) the target's load on the body is -n_i (G p)_i at node i.
* Condensation, once: K is expressed in a normal/tangential frame at the candidate nodes (a
  rotation, same sparsity) and factorised by SuperLU with a fill-reducing order that puts the
  candidates' normal dofs last; the trailing block of the factors is then the Schur complement S
  of K onto those dofs (Golub & Van Loan 2013, sec. 3.2.11), and the compliance is
  C = G' S^-1 G (dense, m x m, symmetric positive definite). The same factors give the full
  displacement of a pose, u = -K^-1 (load), when stresses are asked for.
* Each pose: the overlap d_j = -phi(x_j) of each surface node in the target's signed distance phi
  (the gap along the target's normal, taken as that along the casting normal, exact to second
  order in the small angle between them near contact), the weighted overlap b = M d
  (M_jk = int psi_j psi_k dA); the discrete Signorini conditions

      weighted gap  g = C p - b >= 0,   p >= 0,   p' g = 0

  are the KKT conditions of the convex QP  min 1/2 p' C p - b' p  s.t. p >= 0, solved by OSQP
  (Stellato et al. 2020, Math Prog Comp 12:637), warm-started from the previous pose, then
  polished to the exact solution of its active set (a dense primal active-set step, Cholesky),
  over a working set: the candidates with overlap > -``margin_m`` (the OSQP problem is kept while
  the poses stay inside it). A candidate outside it that the solution would push into the
  target is added and the QP solved again. Cost per pose: tens of ms for ~500 working nodes.
* Output: the pressure of a reporting triangle is the mean of its nodes' pressures (the exact mean
  of the piecewise-linear field); its force is the part of the nodal loads it contributes,
  -sum_i n_i int_t N_i p dA (~ -p A n), so that the triangle forces add up exactly to the nodal
  loads and, at equilibrium, to minus the reaction of the fixed boundary (both in ``extra`` /
  :meth:`FiniteElementContact.reaction_force`).
* Tangent (:meth:`FiniteElementContact.contact_stiffness`): K = -dQ/dq of the generalized contact
  force from the active set's C_AA p_A = (M d)_A, d differentiated through grad phi, plus the
  rotation of the forces with the pose.

Verification (``tests/unit/test_contact_fe.py``, ``benchmarks/fe_contact.py``): a rigid sphere on
an elastic block against Hertz (1882, J reine angew Math 92:156; Johnson 1985, *Contact
Mechanics*, sec. 4.2): a = (3 F R / (4 E*))^(1/3), p0 = 3 F / (2 pi a^2)
= (6 F E*^2 / (pi^3 R^2))^(1/3), delta = a^2 / R, E* = E / (1 - nu^2) for a rigid indenter.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np
import scipy.sparse as sp
import trimesh

from ..geometry import CubicDistanceField, SignedDistanceGrid
from .contact import ContactResult, target_gradient, target_normal, transform_points

__all__ = ["FiniteElementContact", "tetrahedralize", "resurface", "hertz_sphere"]


# --------------------------------------------------------------------------------------------
# Hertz (reference solution)


def hertz_sphere(radius_m: float, youngs_modulus_pa: float, poisson_ratio: float, *,
                 force_n: float | None = None, indentation_m: float | None = None) -> dict:
    """Hertz contact of a rigid sphere on an elastic half-space (Johnson 1985, eqs 4.22-4.23).

    Give the total force (N) or the indentation (m). Returns force_n, indentation_m, contact
    radius a (m), peak pressure p0 (Pa) and E* = E / (1 - nu^2) (Pa); the pressure is
    p(r) = p0 sqrt(1 - r^2 / a^2).
    """
    e_star = youngs_modulus_pa / (1 - poisson_ratio ** 2)
    if (force_n is None) == (indentation_m is None):
        raise ValueError("give exactly one of force_n and indentation_m")
    if indentation_m is not None:
        force_n = 4.0 / 3.0 * e_star * np.sqrt(radius_m) * indentation_m ** 1.5
    a = (3 * force_n * radius_m / (4 * e_star)) ** (1 / 3)
    p0 = (6 * force_n * e_star ** 2 / (np.pi ** 3 * radius_m ** 2)) ** (1 / 3)
    return {"force_n": float(force_n), "indentation_m": float(a * a / radius_m),
            "contact_radius_m": float(a), "peak_pressure_pa": float(p0), "e_star_pa": float(e_star)}


# --------------------------------------------------------------------------------------------
# Meshing (Netgen)

FaceRule = Callable[[np.ndarray], np.ndarray] | np.ndarray | None


def resurface(solid: trimesh.Trimesh, spacing_m: float, smoothing_iterations: int = 10) -> trimesh.Trimesh:
    """A clean closed surface of ``solid``: marching cubes of its signed distance field.

    The field (exact distances within a band of the surface, :class:`SignedDistanceGrid`) is
    signed in the far field by flood fill from the grid's border (outside) and extracted at the
    zero level with marching cubes (Lorensen & Cline 1987) at ``spacing_m``; the largest closed
    component is kept and Taubin-smoothed (lambda|mu, Taubin 1995) to remove the voxel
    faceting. Removes self-overlaps, slivers and noise that stop a surface mesher; smooth parts
    move by O(spacing^2 / radius), sharp edges are rounded over about one spacing. Near the
    surface the sign is that of the closest face's normal, so local defects are repaired but a
    solid given as overlapping closed parts loses their intersection (pass their union).
    """
    from scipy import ndimage
    from skimage.measure import marching_cubes

    grid = SignedDistanceGrid(solid, spacing_m=spacing_m, margin_m=2 * spacing_m, band_m=3 * spacing_m)
    values = grid.values_m.copy()
    far = np.abs(values) >= grid.band_m * (1 - 1e-9)
    labels, _ = ndimage.label(far)
    faces_of_box = [labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, 0], labels[:, :, -1]]
    outside = np.unique(np.concatenate([f.ravel() for f in faces_of_box]))
    values[far & ~np.isin(labels, outside)] = -grid.band_m
    eps = 0.02 * spacing_m  # keep values off the iso-level: no degenerate triangles
    values = np.where(np.abs(values) < eps, np.copysign(eps, values), values)
    vertices, faces, _, _ = marching_cubes(values, 0.0, spacing=(spacing_m,) * 3, allow_degenerate=False)
    surface = trimesh.Trimesh(vertices + grid.origin_m, faces)
    parts = [p for p in surface.split(only_watertight=True)]
    if not parts:
        raise ValueError("resurface: marching cubes gave no closed surface")
    surface = max(parts, key=lambda p: abs(p.volume))
    if smoothing_iterations:
        trimesh.smoothing.filter_taubin(surface, iterations=smoothing_iterations)
    if surface.volume < 0:
        surface.invert()
    return surface


def _netgen_worker(job_path: str) -> None:
    """Child process: Netgen STL meshing (mm) of the job in ``job_path`` (JSON); writes points
    (mm) and tetrahedra (0-based vertex indices) to the job's ``out`` (.npz)."""
    import json

    import netgen.meshing as ngm
    from netgen.stl import STLGeometry

    job = json.loads(Path(job_path).read_text())
    ngm.SetMessageImportance(0)
    geometry = STLGeometry(job["stl"])
    kwargs = {"maxh": job["maxh_mm"], "grading": job["grading"]}
    if job["sizes"]:
        kwargs["meshsizefilename"] = job["sizes"]
    mesh = geometry.GenerateMesh(**kwargs)
    points = np.array([p.p for p in mesh.Points()], dtype=float)
    tets = np.array([[v.nr - 1 for v in e.vertices] for e in mesh.Elements3D()], dtype=np.int64)
    np.savez(job["out"], points=points, tets=tets.reshape(-1, 4))


def _run_netgen(surface_m: trimesh.Trimesh, max_size_m: float, sizes_m: np.ndarray | None,
                grading: float, timeout_s: float) -> tuple[tuple[np.ndarray, np.ndarray] | None, str]:
    """Netgen on a surface (metres in, metres out) in a child interpreter: ((points, tets), "") or
    (None, why) (Netgen aborts the process on some inputs, so it never runs in the caller's)."""
    import json
    import subprocess
    import sys

    with tempfile.TemporaryDirectory(prefix="kneeflow-netgen-") as tmp:
        tmp = Path(tmp)
        stl = tmp / "solid.stl"
        surface_m.copy().apply_scale(1000.0).export(stl)  # Netgen's tolerances assume mm-sized parts
        sizes_path = None
        if sizes_m is not None and len(sizes_m):
            sizes_path = tmp / "sizes.txt"
            rows = "\n".join(f"{x:.6f} {y:.6f} {z:.6f} {h:.6f}" for x, y, z, h in sizes_m * 1000.0)
            sizes_path.write_text(f"{len(sizes_m)}\n{rows}\n0\n")
        out = tmp / "mesh.npz"
        job = tmp / "job.json"
        job.write_text(json.dumps({"stl": str(stl), "sizes": str(sizes_path) if sizes_path else None,
                                   "maxh_mm": max_size_m * 1000.0, "grading": grading, "out": str(out)}))
        env = dict(os.environ)
        package_root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = package_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        code = "import sys; from kneeflow.knee.contact_fe import _netgen_worker; _netgen_worker(sys.argv[1])"
        try:
            run = subprocess.run([sys.executable, "-c", code, str(job)], env=env, capture_output=True,
                                 text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None, f"timed out after {timeout_s:.0f} s"
        if run.returncode != 0 or not out.is_file():
            return None, f"exit code {run.returncode}: {run.stderr.strip()[-300:]}"
        data = np.load(out)
        if len(data["tets"]) == 0:
            return None, "no tetrahedra"
        return (data["points"] / 1000.0, data["tets"]), ""


def _orient_tets(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Tetrahedra with positive signed volume (two vertices swapped where negative)."""
    p = points[tets]
    volume = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0])
    tets = tets.copy()
    flip = volume < 0
    tets[flip, 1], tets[flip, 2] = tets[flip, 2], tets[flip, 1].copy()
    return tets


def tetrahedralize(solid: trimesh.Trimesh, max_size_m: float, local_sizes_m: np.ndarray | None = None,
                   grading: float = 0.3, resurface_mode: str | bool = "auto",
                   resurface_spacing_m: float | None = None, timeout_s: float = 600.0):
    """Tetrahedral mesh of a closed surface with Netgen: (points (n, 3) m, tets (k, 4)).

    ``max_size_m`` bounds the element size; ``local_sizes_m`` (rows x, y, z, h in metres) sets a
    smaller size near given points (Netgen's mesh-size file; sizes grade with ``grading``).
    ``resurface_mode``: False meshes the surface as given, True resurfaces it first
    (:func:`resurface`), "auto" tries as given and resurfaces when Netgen fails.
    """
    if not solid.is_watertight:
        raise ValueError("tetrahedralize: the solid must be a closed (watertight) triangle mesh")
    if resurface_mode not in ("auto", True, False):
        raise ValueError(f"resurface_mode must be 'auto', True or False, got {resurface_mode!r}")
    attempts = []
    if resurface_mode in ("auto", False):
        attempts.append(lambda: solid)
    if resurface_mode in ("auto", True):
        finest = max_size_m if local_sizes_m is None or not len(local_sizes_m) else float(np.min(local_sizes_m[:, 3]))
        spacing = resurface_spacing_m or float(np.clip(0.75 * finest, 0.3e-3, 1.0e-3))
        attempts.append(lambda: resurface(solid, spacing))
    failures = []
    for surface in attempts:
        result, why = _run_netgen(surface(), max_size_m, local_sizes_m, grading, timeout_s)
        failures.append(why)
        if result is not None:
            points, tets = result
            used = np.unique(tets)
            if len(used) < len(points):  # drop points not used by any tetrahedron
                remap = np.full(len(points), -1)
                remap[used] = np.arange(len(used))
                points, tets = points[used], remap[tets]
            return points, _orient_tets(points, tets)
    raise RuntimeError("tetrahedralize: Netgen could not mesh the solid ("
                       + "; then ".join(failures) + ")"
                       + ("" if resurface_mode in ("auto", True) else "; try resurface_mode='auto'"))


def cached_tetrahedralize(solid: trimesh.Trimesh, max_size_m: float, local_sizes_m: np.ndarray | None = None,
                          grading: float = 0.3, resurface_mode: str | bool = "auto",
                          resurface_spacing_m: float | None = None):
    """:func:`tetrahedralize` through the on-disk cache (:func:`kneeflow.geometry.cache_path`),
    keyed by the surface, every meshing setting and the Netgen version: a knee's insert is meshed
    once, and every later run (a design of experiments, a rerun) reads the same mesh."""
    from importlib.metadata import PackageNotFoundError, version

    from ..geometry import cache_path
    try:
        netgen_version = version("netgen-mesher")
    except PackageNotFoundError:
        netgen_version = "unknown"
    sizes = np.zeros((0, 4)) if local_sizes_m is None else np.asarray(local_sizes_m, float)
    path = cache_path("tets", [solid.vertices, solid.faces, sizes, repr((float(max_size_m), float(grading),
                                                                           resurface_mode, resurface_spacing_m)),
                               netgen_version])
    if path.is_file():
        try:
            data = np.load(path)
            return data["points_m"], data["tets"]
        except (OSError, KeyError, ValueError):
            pass                                    # unreadable entry: mesh again
    points, tets = tetrahedralize(solid, max_size_m, local_sizes_m, grading, resurface_mode, resurface_spacing_m)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}-{os.getpid()}.npz")
        np.savez(tmp, points_m=points, tets=tets)
        os.replace(tmp, path)
    except OSError:
        pass                                        # a read-only cache is not an error
    return points, tets


# --------------------------------------------------------------------------------------------
# The contact model


def _face_rule_mask(rule: FaceRule, centres: np.ndarray, normals: np.ndarray, solid: trimesh.Trimesh,
                    default: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """Evaluate a face rule on faces (centres, normals): None -> default(normals); a callable on
    the centres (n, 3) -> bool; a boolean mask over ``solid``'s faces (transferred by nearest face)."""
    if rule is None:
        return np.asarray(default(normals), bool)
    if callable(rule):
        mask = np.asarray(rule(centres), bool)
        if mask.shape != (len(centres),):
            raise ValueError(f"a face rule callable must return one bool per point, got shape {mask.shape}")
        return mask
    mask = np.asarray(rule, bool)
    if mask.shape != (len(solid.faces),):
        raise ValueError(f"a face mask must have one entry per face of the solid ({len(solid.faces)}), "
                         f"got shape {mask.shape}")
    _, _, face = trimesh.proximity.closest_point(solid, centres)
    return mask[face]


def _reference_surface_integrals(order: str):
    """Reference integrals of one flat facet, per unit facet area, and its reporting sub-triangles.

    Returns ``shape[s, a, b]`` = int_{sub s} N_a psi_b dA / A and ``mass[a, b]`` =
    int psi_a psi_b dA / A, with N_a the displacement trace basis and psi_b the pressure hats of the
    facet's local nodes, and ``sub`` (the local node triples of the sub-triangles, on which psi is
    linear). P1: local nodes = the 3 corners, N = psi = the linear hats, one sub-triangle. P2:
    local nodes 0-2 the corners, 3-5 the midpoints of edges 01, 12, 20; N the quadratic Lagrange
    basis; psi the linear hats of the once-refined facet (4 sub-triangles).
    """
    from skfem.quadrature import get_quadrature
    from skfem.refdom import RefTri

    if order == "P1":
        mass = (np.ones((3, 3)) + np.eye(3)) / 12.0
        return mass[None].copy(), mass, np.array([[0, 1, 2]])
    corners = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    nodes = np.vstack([corners, 0.5 * (corners + corners[[1, 2, 0]])])
    sub = np.array([[0, 3, 5], [3, 1, 4], [5, 4, 2], [3, 4, 5]])
    X, W = get_quadrature(RefTri, 4)          # exact for the cubic products, on the unit right triangle

    def bary(xy):
        return np.stack([1 - xy[0] - xy[1], xy[0], xy[1]])

    shape = np.zeros((4, 6, 6))
    mass = np.zeros((6, 6))
    for s, triple in enumerate(sub):
        v = nodes[triple]
        xy = v[0][:, None] + (v[1] - v[0])[:, None] * X[0] + (v[2] - v[0])[:, None] * X[1]
        w = W * 0.25 / 0.5                    # sub-triangle = 1/4 of the facet; per unit area (A_ref = 1/2)
        lam = bary(xy)
        quadratic = np.vstack([lam * (2 * lam - 1), 4 * lam[0] * lam[1], 4 * lam[1] * lam[2], 4 * lam[2] * lam[0]])
        psi = np.zeros((6, len(W)))
        psi[triple] = bary(X)
        shape[s] = (quadratic * w) @ psi.T
        mass += (psi * w) @ psi.T
    return shape, mass, sub


_BLAS_CONTROLLER = None


def _single_threaded_blas():
    """Context limiting BLAS to one thread (threadpoolctl; the controller is built once)."""
    global _BLAS_CONTROLLER
    from threadpoolctl import ThreadpoolController

    if _BLAS_CONTROLLER is None:
        _BLAS_CONTROLLER = ThreadpoolController()
    return _BLAS_CONTROLLER.limit(limits=1, user_api="blas")


def _tangent_frames(normals: np.ndarray) -> np.ndarray:
    """Orthonormal frames (n, 3, 3) whose first column is each unit normal."""
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    return np.stack([normals, t1, t2], axis=2)


class FiniteElementContact:
    """Finite-element contact of a deformable solid (casting) against a rigid target.

    Parameters
    ----------
    solid : closed trimesh (its body frame, m), the deformable body (insert, button, cartilage).
    target : the rigid opposing surface in its own frame: a trimesh (sampled once as a
        :class:`SignedDistanceGrid` with ``grid_spacing_m``), a :class:`SignedDistanceGrid`, or any
        callable ``points (n, 3) -> signed distance (m)`` (negative inside / behind the surface).
    youngs_modulus_pa, poisson_ratio : isotropic linear elastic material of the solid.
    articular_direction : vector (casting frame) from the solid towards the target; sets the
        defaults of ``fixed`` (faces with n . dir < -cos(``fixed_angle_deg``)) and ``candidates``
        (faces with n . dir > cos(``candidate_angle_deg``)). Needed unless both are given.
    fixed : the clamped boundary: None (the default rule), a callable on face centres
        (n, 3) -> bool, or a boolean mask over ``solid.faces`` (transferred to the tetrahedral
        mesh's surface by nearest face).
    candidates : the contact-candidate surface, same forms as ``fixed`` (never the fixed faces).
    order : "P1" or "P2" (vector Lagrange tetrahedra).
    mesh_size_m, contact_mesh_size_m : element size in the bulk and on the candidate surface
        (default: half the bulk size); ``grading``: Netgen's grading (0..1).
    mesh : optional precomputed (points (n, 3) m, tets (k, 4)) instead of meshing the solid.
    margin_m : candidates with overlap > -margin form the QP's working set.
    resurface_mode, resurface_spacing_m : see :func:`tetrahedralize`.
    qp_tolerance : OSQP's eps_abs = eps_rel on the scaled QP (pressure / E); the polished
        solution is exact on its active set whatever the tolerance. ``osqp_settings`` (a dict
        attribute) overrides OSQP's settings (default: rho 0.1 on the QP scaled to diag 0.1, no
        adaptive rho, no OSQP polishing). BLAS runs single-threaded inside a pose (small dense
        algebra; threads only contend).
    distance_interpolation : how a grid target's distance is read between its nodes: "cubic"
        (default, :class:`~kneeflow.geometry.CubicDistanceField`: C2, so the overlap, the force
        direction and the tangent's turn of the normal are one function's value, gradient and
        Hessian, and the forces are exactly minus the strain energy's gradient) or "trilinear"
        (the grid's own lookup, with the normals of its continuous gradient field: the forces
        then differ from the energy's gradient by O(spacing^2 / R), which measured 1-3 N of
        generalized force at 1.1 kN of contact, and left an equilibrium solve's residual there).

    Attributes: ``points_m``, ``elements`` (the tetrahedral mesh: vertices, (k, 4) vertex
    indices); ``surface_points_m`` and ``triangles`` (the reporting triangles, indices into
    ``surface_points_m``); ``node_position_m`` / ``node_normal`` (the pressure unknowns);
    ``timings_s``.
    """

    #: the applied forces are minus the gradient of the strain energy (:meth:`_energy_forces`)
    conservative = True

    def __init__(self, solid: trimesh.Trimesh, target, youngs_modulus_pa: float, poisson_ratio: float, *,
                 articular_direction=None, fixed: FaceRule = None, candidates: FaceRule = None,
                 order: str = "P1", mesh_size_m: float = 3e-3, contact_mesh_size_m: float | None = None,
                 grading: float = 0.3, mesh: tuple[np.ndarray, np.ndarray] | None = None,
                 fixed_angle_deg: float = 30.0, candidate_angle_deg: float = 60.0,
                 grid_spacing_m: float = 0.5e-3, margin_m: float = 0.2e-3,
                 resurface_mode: str | bool = "auto", resurface_spacing_m: float | None = None,
                 qp_tolerance: float = 1e-4, distance_interpolation: str = "cubic"):
        if order not in ("P1", "P2"):
            raise ValueError(f"order must be 'P1' or 'P2', got {order!r}")
        if distance_interpolation not in ("cubic", "trilinear"):
            raise ValueError(f"distance_interpolation must be 'cubic' or 'trilinear', got {distance_interpolation!r}")
        if not (youngs_modulus_pa > 0 and 0.0 <= poisson_ratio < 0.5):
            raise ValueError(f"need E > 0 and 0 <= nu < 0.5, got E = {youngs_modulus_pa}, nu = {poisson_ratio}")
        if not isinstance(solid, trimesh.Trimesh) or not solid.is_watertight:
            raise ValueError("FiniteElementContact: the solid must be a closed (watertight) trimesh.Trimesh"
                             + (f"; this one ({len(solid.faces)} faces) is not watertight"
                                if isinstance(solid, trimesh.Trimesh) else ""))
        if articular_direction is None and (fixed is None or candidates is None):
            raise ValueError("give articular_direction (casting frame, towards the target) "
                             "unless both fixed and candidates are given")
        if articular_direction is not None:
            direction = np.asarray(articular_direction, float)
            direction = direction / np.linalg.norm(direction)
            cos_fixed, cos_candidate = np.cos(np.radians([fixed_angle_deg, candidate_angle_deg]))
            self._fixed_default = lambda n: n @ direction < -cos_fixed
            self._candidate_default = lambda n: n @ direction > cos_candidate
        else:
            self._fixed_default = self._candidate_default = None
        self.order = order
        self.youngs_modulus_pa = float(youngs_modulus_pa)
        self.poisson_ratio = float(poisson_ratio)
        self.margin_m = float(margin_m)
        self.qp_tolerance = float(qp_tolerance)
        self.osqp_settings: dict = {}
        self.timings_s: dict[str, float] = {}

        if isinstance(target, trimesh.Trimesh):
            t0 = time.perf_counter()
            target = SignedDistanceGrid.cached(target, spacing_m=grid_spacing_m)
            self.timings_s["target_grid"] = time.perf_counter() - t0
        if isinstance(target, SignedDistanceGrid) and distance_interpolation == "cubic":
            target = CubicDistanceField(target)
        if not callable(target):
            raise ValueError("target must be a trimesh, a SignedDistanceGrid or a callable signed distance")
        self.target = target

        t0 = time.perf_counter()
        if mesh is None:
            contact_h = contact_mesh_size_m or 0.5 * mesh_size_m
            sizes = self._size_points(solid, candidates, contact_h)
            points, tets = cached_tetrahedralize(solid, mesh_size_m, sizes, grading, resurface_mode,
                                                 resurface_spacing_m)
        else:
            points = np.asarray(mesh[0], float)
            tets = _orient_tets(points, np.asarray(mesh[1], np.int64))
        self.points_m, self.elements = points, tets
        self.timings_s["mesh"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        self._assemble()
        self.timings_s["assemble"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        self._surface(solid, fixed, candidates)
        self.timings_s["surface"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        self._condense()
        self.timings_s["condense"] = time.perf_counter() - t0

        self._solver = None
        self._working = np.zeros(0, int)
        self._warm_x = np.zeros(len(self.nodes))
        self._warm_y = np.zeros(len(self.nodes))
        self.last_pressure: np.ndarray | None = None
        self._displacement: np.ndarray | None = None

    # ---------------------------------------------------------------- construction

    def _size_points(self, solid, candidates, contact_h):
        """Mesh-size points (x, y, z, h) over the candidate part of the input surface, one per
        cell of a grid of spacing ``contact_h``: the surface is subdivided to 8 ``contact_h``, the
        rule probed at the corners and centre of each piece, and the pieces it holds on subdivided
        to ``contact_h``."""
        def rule(points, index):
            if candidates is None:
                return np.asarray(self._candidate_default(solid.face_normals[index]), bool)
            if callable(candidates):
                return np.asarray(candidates(points), bool)
            return np.asarray(candidates, bool)[index]

        vertices, faces, index = trimesh.remesh.subdivide_to_size(solid.vertices, solid.faces,
                                                                  max_edge=8 * contact_h, return_index=True)
        corners = vertices[faces]
        probes = np.concatenate([corners, corners.mean(axis=1, keepdims=True)], axis=1)
        hit = rule(probes.reshape(-1, 3), np.repeat(index, 4)).reshape(-1, 4).any(axis=1)
        if not hit.any():
            return None
        vertices, faces, fine = trimesh.remesh.subdivide_to_size(vertices, faces[hit], max_edge=contact_h,
                                                                 return_index=True)
        centres = vertices[faces].mean(axis=1)
        points = centres[rule(centres, index[hit][fine])]
        if len(points) == 0:
            return None
        _, keep = np.unique(np.floor(points / contact_h).astype(np.int64), axis=0, return_index=True)
        points = points[np.sort(keep)]
        return np.column_stack([points, np.full(len(points), contact_h)])

    def _assemble(self) -> None:
        """Stiffness K of the tetrahedral mesh (scikit-fem, vector P1/P2, isotropic linear elasticity)."""
        import skfem
        from skfem.models.elasticity import lame_parameters, linear_elasticity

        self.mesh = skfem.MeshTet(self.points_m.T.copy(), self.elements.T.copy())
        scalar = skfem.ElementTetP1() if self.order == "P1" else skfem.ElementTetP2()
        self.basis = skfem.Basis(self.mesh, skfem.ElementVector(scalar), intorder=2 if self.order == "P2" else 1)
        self._lame = lame_parameters(self.youngs_modulus_pa, self.poisson_ratio)
        self.K = skfem.asm(linear_elasticity(*self._lame), self.basis).tocsr()
        # scikit-fem numbers the dofs of node k (vertices, then edges for P2) 3k, 3k+1, 3k+2
        nv, components = self.mesh.nvertices, np.arange(3)[:, None]
        expected_edges = 3 * (nv + np.arange(self.mesh.nedges)) + components
        if not (np.array_equal(self.basis.nodal_dofs, 3 * np.arange(nv) + components)
                and (self.order == "P1" or np.array_equal(self.basis.edge_dofs, expected_edges))):
            raise RuntimeError("unexpected scikit-fem dof numbering")

    def _outward(self, tris: np.ndarray, owner: np.ndarray) -> np.ndarray:
        """Boundary facets (rows of vertex indices) ordered so that their normal points out of their tetrahedron."""
        p = self.points_m
        a, b, c = p[tris[:, 0]], p[tris[:, 1]], p[tris[:, 2]]
        inward = p[self.elements[owner]].mean(axis=1) - a
        flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), inward) > 0
        tris = tris.copy()
        tris[flip, 1], tris[flip, 2] = tris[flip, 2], tris[flip, 1].copy()
        return tris

    def _surface(self, solid, fixed, candidates) -> None:
        """Fixed and candidate facets, the surface nodes, their normals, G, M and the reporting triangles."""
        mesh, points = self.mesh, self.points_m
        boundary = mesh.boundary_facets()
        facet_tris = self._outward(mesh.facets[:, boundary].T, mesh.f2t[0, boundary])
        corners = points[facet_tris]
        centres = corners.mean(axis=1)
        cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        normals = cross / np.linalg.norm(cross, axis=1, keepdims=True)
        is_fixed = _face_rule_mask(fixed, centres, normals, solid, self._fixed_default)
        is_candidate = _face_rule_mask(candidates, centres, normals, solid, self._candidate_default) & ~is_fixed
        if not is_fixed.any():
            raise ValueError("FiniteElementContact: the fixed boundary is empty (check fixed / articular_direction)")
        if not is_candidate.any():
            raise ValueError("FiniteElementContact: the contact-candidate set is empty "
                             "(check candidates / articular_direction / candidate_angle_deg)")
        self.fixed_dofs = np.unique(self.basis.get_dofs(facets=boundary[is_fixed]).all())
        self.free_dofs = np.setdiff1d(np.arange(self.basis.N), self.fixed_dofs)

        # surface nodes of the candidate facets: vertices (id v), and for P2 edge midpoints (id nv + e)
        tris = facet_tris[is_candidate]
        area = 0.5 * np.linalg.norm(cross[is_candidate], axis=1)
        normal = normals[is_candidate]
        nv = mesh.nvertices
        local = tris
        if self.order == "P2":
            edge_keys = mesh.edges[0].astype(np.int64) * nv + mesh.edges[1]   # stored with ends sorted
            sorter = np.argsort(edge_keys)
            lo = np.minimum(tris, np.roll(tris, -1, axis=1)).astype(np.int64)    # edges 01, 12, 20
            hi = np.maximum(tris, np.roll(tris, -1, axis=1))
            keys = lo * nv + hi
            local = np.concatenate([tris, nv + sorter[np.searchsorted(edge_keys, keys, sorter=sorter)]], axis=1)
        ids, inverse = np.unique(local, return_inverse=True)
        local = inverse.reshape(local.shape)                       # facet's local node -> surface node
        is_edge = ids >= nv
        position = np.empty((len(ids), 3))
        position[~is_edge] = points[ids[~is_edge]]
        ends = mesh.edges[:, ids[is_edge] - nv]
        position[is_edge] = 0.5 * (points[ends[0]] + points[ends[1]])
        node_normal = np.zeros((len(ids), 3))
        np.add.at(node_normal, local, (area[:, None] * normal)[:, None, :])
        node_normal /= np.linalg.norm(node_normal, axis=1, keepdims=True)
        node_dof0 = 3 * ids                                        # first dof of each surface node
        free = ~np.isin(node_dof0, self.fixed_dofs)                # clamping fixes all 3 dofs of a node
        if not free.any():
            raise ValueError("FiniteElementContact: every candidate node is on the fixed boundary")

        # G_ij = int N_i psi_j dA (displacement node i, pressure node j), M_jk = int psi_j psi_k dA
        shape_ref, mass_ref, sub = _reference_surface_integrals(self.order)
        k = local.shape[1]
        weights = area[:, None, None, None] * shape_ref[None]       # (facet, sub, a, b)
        rows = np.broadcast_to(local[:, None, :, None], weights.shape)
        cols = np.broadcast_to(local[:, None, None, :], weights.shape)
        G_all = sp.csr_matrix((weights.ravel(), (rows.ravel(), cols.ravel())), shape=(len(ids),) * 2)
        mrows = np.broadcast_to(local[:, :, None], (len(tris), k, k))
        mcols = np.broadcast_to(local[:, None, :], (len(tris), k, k))
        M_all = sp.csr_matrix(((area[:, None, None] * mass_ref[None]).ravel(), (mrows.ravel(), mcols.ravel())),
                              shape=(len(ids),) * 2)

        active = np.flatnonzero(free)
        index_of = np.full(len(ids), -1)
        index_of[active] = np.arange(len(active))
        self.surface_points_m = position
        self.surface_normal = node_normal
        self._surface_dof0 = node_dof0
        self.nodes = active                                        # the pressure unknowns (surface node ids)
        self.node_position_m = position[active]
        self.node_normal = node_normal[active]
        self._G_all = G_all[:, active].tocsr()                     # all surface nodes x pressure unknowns
        self.G = self._G_all[active]                               # free surface nodes x pressure unknowns
        self.M = M_all[active][:, active].tocsr()
        self._node_area = np.asarray(self.M.sum(axis=1)).ravel()    # int psi_j dA: tributary areas
        # reporting triangles and the share of each displacement node's load per triangle
        n_sub = len(sub)
        self.triangles = local[:, sub].reshape(-1, 3)               # into surface_points_m
        self.triangle_area_m2 = np.repeat(area / n_sub, n_sub)
        self.triangle_normal = np.repeat(normal, n_sub, axis=0)
        self.triangle_centre_m = position[self.triangles].mean(axis=1)
        self._triangle_pressure_nodes = index_of[self.triangles]    # -1: a fixed node (p = 0)
        self._triangle_weights = weights.reshape(-1, k, k)          # (triangle, a, b)
        self._triangle_local = np.repeat(local, n_sub, axis=0)      # (triangle, k) surface nodes

    def _condense(self) -> None:
        """Factorise K once (normal/tangential frame at the candidates, their normal dofs last) and
        form the compliance C = G' S^-1 G from the Schur complement S in the factors' trailing block."""
        from scipy.linalg import solve_triangular
        from scipy.sparse.linalg import splu

        free = self.free_dofs
        n_nodes = self.basis.N // 3
        # rotation to (n, t1, t2) at the candidate nodes: u = R u'
        frames = np.broadcast_to(np.eye(3), (n_nodes, 3, 3)).copy()
        cand_nodes = self._surface_dof0[self.nodes] // 3
        frames[cand_nodes] = _tangent_frames(self.node_normal)
        block = np.arange(self.basis.N).reshape(-1, 3)
        R = sp.csr_matrix((frames.ravel(), (np.repeat(block, 3, axis=1).ravel(), np.tile(block, (1, 3)).ravel())),
                          shape=(self.basis.N,) * 2)
        self._R = R
        K_free = (R.T @ self.K @ R).tocsr()[free][:, free]
        # a fill-reducing order of the free nodes (SuperLU's minimum degree on the node graph)
        free_nodes = free[::3] // 3
        node_graph = self.K[3 * free_nodes][:, 3 * free_nodes].tocsc()   # a principal submatrix: SPD
        node_order = splu(node_graph, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                          options={"SymmetricMode": True}).perm_c
        node_order = np.argsort(node_order)                              # nodes in elimination order
        position_of = np.full(self.basis.N, -1)
        position_of[free] = np.arange(len(free))
        order = position_of[(3 * free_nodes[node_order])[:, None] + np.arange(3)].ravel()
        normal_dofs = position_of[3 * cand_nodes]                        # normal dof of each pressure node
        order = np.concatenate([order[~np.isin(order, normal_dofs)], normal_dofs])
        A = K_free[order][:, order].tocsc()
        lu = splu(A, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        n, m = A.shape[0], len(normal_dofs)
        if not (np.array_equal(lu.perm_r, np.arange(n)) and np.array_equal(lu.perm_c, np.arange(n))):
            raise RuntimeError("SuperLU reordered the condensed system; cannot read the Schur complement")
        L = lu.L[n - m:, n - m:].toarray()
        U = lu.U[n - m:, n - m:].toarray()
        G = self.G.toarray()                                               # rows: the pressure nodes' normal dofs
        C = G.T @ solve_triangular(U, solve_triangular(L, G, lower=True, unit_diagonal=True), lower=False)
        self._C = 0.5 * (C + C.T)
        self._lu, self._order = lu, order
        self.fill = int(lu.L.nnz + lu.U.nnz)

    # ---------------------------------------------------------------- the QP

    def _setup(self, working: np.ndarray) -> None:
        """OSQP for min 1/2 x'(C_w / c)x + q'x, x >= 0 on the working set w (x = p / E, c = 10 mean diag C_w)."""
        import osqp

        C = self._C[np.ix_(working, working)]
        self._scale = 10.0 * float(np.mean(np.diag(C)))   # diag ~0.1: OSQP's rho = 0.1 acts as rho = 1 on diag 1
        n = len(working)
        settings = {"verbose": False, "polishing": False, "warm_starting": True, "eps_abs": self.qp_tolerance,
                    "eps_rel": self.qp_tolerance, "max_iter": 20000, "adaptive_rho": False}
        settings.update(self.osqp_settings)
        self._solver = osqp.OSQP()
        self._solver.setup(sp.triu(sp.csc_matrix(C / self._scale), format="csc"), np.zeros(n),
                           sp.identity(n, format="csc"), np.zeros(n), np.full(n, np.inf), **settings)
        self._working = working

    def _polish(self, working: np.ndarray, b: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, int]:
        """Exact solution from OSQP's approximate one: a primal active-set iteration (solve
        C_AA p_A = b_A by Cholesky on the loaded set A, drop nodes with p < 0, add nodes with a
        negative weighted gap; as OSQP's own polishing, Stellato et al. 2020 sec. 4, with LAPACK on
        the dense C). Returns the pressure on ``working`` and the iterations (0: kept OSQP's)."""
        from scipy.linalg import LinAlgError, cho_factor, cho_solve

        bw = b[working]
        loaded = p > 1e-6 * max(float(p.max(initial=0.0)), 1e-300)
        scale = float(np.abs(bw).max())
        for iteration in range(1, 30):
            x = np.zeros(len(working))
            nodes = working[loaded]
            if loaded.any():
                try:
                    x[loaded] = cho_solve(cho_factor(self._C[np.ix_(nodes, nodes)]), bw[loaded])
                except LinAlgError:
                    return p, 0
            negative = loaded & (x < 0)
            if negative.any():
                loaded &= ~negative
                continue
            # C x over the loaded columns only (x is zero elsewhere): no working x working copy
            gap = x[loaded] @ self._C[np.ix_(nodes, working)] - bw              # C symmetric: rows
            penetrating = ~loaded & (gap < -1e-10 * scale)
            if not penetrating.any():
                return x, iteration
            loaded |= penetrating
        return p, 0

    def _weighted_gap(self, pressure: np.ndarray, b: np.ndarray) -> np.ndarray:
        """g = C p - b at every pressure node, from the loaded nodes' rows of C only (C symmetric)."""
        loaded = np.flatnonzero(pressure)
        return pressure[loaded] @ self._C[loaded] - b

    def _solve_qp(self, b: np.ndarray, near: np.ndarray, wider: np.ndarray) -> tuple[np.ndarray, dict]:
        """min 1/2 p'Cp - b'p, p >= 0 over the working set (OSQP, warm-started, then polished),
        grown until no candidate outside it penetrates; pressure (Pa) on all pressure nodes."""
        p_ref = self.youngs_modulus_pa
        info = {"qp_solves": 0, "osqp_iterations": 0, "rebuilt": False}
        # warm active set: the last pose's loaded nodes polished to this pose's exact solution (the
        # primal active-set iteration of :meth:`_polish`, a few Cholesky solves for nearby poses);
        # OSQP only when that does not end in a solution satisfying every candidate's conditions
        if self.last_pressure is not None and np.any(self.last_pressure > 0):
            working = np.union1d(near, np.flatnonzero(self.last_pressure > 0))
            p_working, iterations = self._polish(working, b, self.last_pressure[working])
            if iterations:
                pressure = np.zeros(len(self.nodes))
                pressure[working] = p_working
                gap = self._weighted_gap(pressure, b)
                gap[working] = 0.0
                if not np.any(gap < -1e-10 * float(np.abs(b).max())):
                    info.update(polish_iterations=iterations, warm_active_set=True, working_set=int(len(working)))
                    return pressure, info
        working = self._working
        if self._solver is None or not np.isin(near, working).all() or len(working) > 3 * len(near) + 64:
            # rebuild over a wider set (overlap > -2 margin), so that the next poses reuse it
            self._setup(np.union1d(near, wider))
            info["rebuilt"] = True
        pressure = np.zeros(len(self.nodes))
        for _ in range(50):
            working = self._working
            self._solver.update(q=-b[working] / (p_ref * self._scale))
            self._solver.warm_start(x=self._warm_x[working], y=self._warm_y[working])
            res = self._solver.solve(raise_error=False)
            info["qp_solves"] += 1
            info["osqp_iterations"] += int(res.info.iter)
            info["status"] = res.info.status
            if res.x is None or not np.all(np.isfinite(res.x)):
                raise RuntimeError(f"OSQP failed: {res.info.status}")
            x = np.maximum(res.x, 0.0)
            self._warm_x[:] = 0.0
            self._warm_y[:] = 0.0
            self._warm_x[working] = x
            self._warm_y[working] = res.y
            p_working, info["polish_iterations"] = self._polish(working, b, x * p_ref)
            pressure[:] = 0.0
            pressure[working] = p_working
            gap = self._weighted_gap(pressure, b)                           # of all candidates
            gap[working] = 0.0
            bad = np.flatnonzero(gap < -1e-10 * float(np.abs(b).max()))
            if len(bad) == 0:
                break
            self._setup(np.union1d(working, bad))
            info["rebuilt"] = True
        info["working_set"] = int(len(self._working))
        return pressure, info

    # ---------------------------------------------------------------- per pose

    def evaluate(self, casting_to_target: np.ndarray) -> ContactResult:
        """Contact at the pose ``casting_to_target`` (4x4, casting-frame points -> target frame).

        ``extra``: node_pressure_pa / node_overlap_m (per pressure node), nodal_force_sum_n (the
        sum of the nodal loads, = sum of triangle_force_n), contact_area_m2 (the tributary area,
        int psi_j dA, of the loaded nodes: the area where the pressure's nodal values are positive,
        without the overestimate of counting every triangle with one loaded node), active_nodes
        (indices into the pressure nodes with p > 0, for :meth:`contact_stiffness`), working_set,
        qp_solves, osqp_iterations, status, time_s.
        """
        t0 = time.perf_counter()
        T = np.asarray(casting_to_target, float)
        overlap = -np.asarray(self.target(transform_points(T, self.node_position_m)), float)
        depth = -np.asarray(self.target(transform_points(T, self.triangle_centre_m)), float)
        near = np.flatnonzero(overlap > -self.margin_m)
        info = {"working_set": 0, "qp_solves": 0, "osqp_iterations": 0}
        pressure = np.zeros(len(self.nodes))
        if len(near) and (overlap > 0).any():
            with _single_threaded_blas():
                pressure, info = self._solve_qp(self.M @ overlap, near, np.flatnonzero(overlap > -2 * self.margin_m))
        self.last_pressure = pressure
        self._displacement = None
        result = self._result(pressure, depth)
        self._energy_forces(result, T, pressure, overlap)
        result.extra.update(info)
        loaded = pressure > 1e-9 * max(float(pressure.max(initial=0.0)), 1e-300)
        result.extra["contact_area_m2"] = float(self._node_area[loaded].sum())
        result.extra.update({"node_overlap_m": overlap, "active_nodes": np.flatnonzero(pressure > 0),
                             "time_s": time.perf_counter() - t0})
        return result

    def _energy_forces(self, result: ContactResult, T: np.ndarray, pressure: np.ndarray, overlap: np.ndarray) -> None:
        """The strain energy and the forces that are minus its gradient, on ``result``.

        The solved pressure minimises 1/2 p'Cp - b'p over p >= 0 with b = M d (d_m = -phi(T x_m),
        the overlap at pressure node m), so the strain energy is E = 1/2 p'Cp = 1/2 p'(M d) and,
        by the envelope theorem, dE/dd = M p =: w. With dd_m = -grad phi(T x_m) . d(T x_m), minus
        the gradient of E over the pose is the work of the point forces w_m grad phi(T x_m) at the
        nodes x_m: along the rigid target's normal, as frictionless contact against a rigid body.
        (On a grid read trilinearly its continuous gradient field,
        :func:`~kneeflow.knee.contact.target_normal`, stands for grad phi, whose own jumps across
        the cells' faces, and the forces are the energy's gradient to O(spacing^2 / R); on the
        default cubic field they are exactly.) The forces along the casting's
        own normals (the triangle forces, reported) are not a gradient where the two surfaces'
        normals differ, and an equilibrium solve guided by the energy then stalls (the demo insert
        near 58 deg of flexion, its internal rotation flipping by 2 deg between frames)."""
        w = self.M @ pressure
        nodes = np.flatnonzero(w != 0.0)
        points = self.node_position_m[nodes]
        grad = target_normal(self.target, transform_points(T, points)) if len(nodes) else np.zeros((0, 3))
        result.work_points_m = points
        result.work_forces_n = (w[nodes, None] * grad) @ T[:3, :3]       # casting frame: R' grad
        result.extra["energy_j"] = 0.5 * float(pressure @ (self.M @ overlap))

    def contact_stiffness(self, result: ContactResult, casting_to_target: np.ndarray, dX_dq: np.ndarray,
                          *, geometric: bool = True) -> np.ndarray:
        """Contact tangent K = -dQ/dq (n, n; N/m, N, N m per unit of q) at the pose of ``result``.

        Q_i = sum_m w_m g_m . v_mi: the applied forces of :meth:`_energy_forces` (w = M p, g_m =
        grad phi(X x_m), target frame), v_mi = A_i [x_m; 1] (X = ``casting_to_target``, A =
        ``dX_dq`` (n, 4, 4), x_m the pressure nodes; g: :func:`~kneeflow.knee.contact.target_normal`);
        dA/dq is neglected. On the active set (``result.extra["active_nodes"]``, p > 0) the
        polished pressure solves C_AA p_A = (M d)_A, d_m = -phi(X x_m), so dp_A = C_AA^-1 M_A D with D_mj = dd_m/dq_j = -grad phi . v_mj, and
        the material part is the strain energy's Hessian at fixed normals,

            K = -(g . V)' M_{:A} C_AA^-1 M_{A:} D   (symmetric, positive semi-definite where g is
                                                    grad phi: an analytic target; to O(h^2 / R)
                                                    on a distance grid of spacing h),

        (Cholesky of C_AA), plus with ``geometric=True`` (default, the exact derivative) the turn
        of the target's normal along the motion, K_ij -= sum_m w_m v_mi . H_m v_mj (H_m = dg/dx at
        X x_m). Cost: one Cholesky of C_AA and a few small products (well under one
        :meth:`evaluate`).
        """
        from scipy.linalg import LinAlgError, cho_factor, cho_solve

        X = np.asarray(casting_to_target, float)
        A = np.asarray(dX_dq, float)
        n = A.shape[0]
        pressure = np.asarray(result.extra["node_pressure_pa"], float)
        active = result.extra.get("active_nodes")
        active = np.flatnonzero(pressure > 0) if active is None else np.asarray(active, int)
        if len(active) == 0:
            return np.zeros((n, n))
        M_A = self.M[active]
        support = np.unique(M_A.indices)                                  # nodes coupled to A by M
        x = np.c_[self.node_position_m[support], np.ones(len(support))]
        points = transform_points(X, x[:, :3])
        normal, hessian = target_normal(self.target, points, derivative=True)  # (s, 3), (s, 3, 3)
        V = np.einsum("iab,mb->mia", A[:, :3, :], x)                       # v_mi (s, n, 3)
        gradient = target_gradient(self.target, points, normal=normal)    # the gap's own
        D = -np.einsum("ma,mia->mi", gradient, V)                          # (s, n)
        coupling = M_A[:, support].toarray()                              # (|A|, s)
        rhs = coupling @ D                                                # (M D)_A (|A|, n)
        C = self._C[np.ix_(active, active)]
        with _single_threaded_blas():                                     # small dense algebra
            try:
                dp = cho_solve(cho_factor(C), rhs)
            except LinAlgError:
                dp = np.linalg.lstsq(C, rhs, rcond=None)[0]
        K = -np.einsum("ma,mia->mi", normal, V).T @ (coupling.T @ dp)
        if geometric:
            w = (self.M @ pressure)[support]
            turned = w[:, None, None] * np.matmul(V, hessian)               # (s, n, 3): w_m v_mi' H_m
            K -= turned.transpose(1, 0, 2).reshape(n, -1) @ V.transpose(1, 0, 2).reshape(n, -1).T
        return K

    def _result(self, pressure: np.ndarray, depth: np.ndarray) -> ContactResult:
        p_all = np.zeros(len(self.surface_points_m))
        p_all[self.nodes] = pressure
        tri_pressure = p_all[self.triangles].mean(axis=1)
        # triangle t's share of the nodal loads: -sum_a n_a sum_b w[t, a, b] p_b
        share = np.einsum("tab,tb->ta", self._triangle_weights, p_all[self._triangle_local])
        force = -np.einsum("ta,tac->tc", share, self.surface_normal[self._triangle_local])
        nodal = -(self._G_all @ pressure)[:, None] * self.surface_normal
        return ContactResult(pressure_pa=tri_pressure, depth_m=depth, triangle_force_n=force,
                             triangle_area_m2=self.triangle_area_m2, triangle_centre_m=self.triangle_centre_m,
                             extra={"node_pressure_pa": pressure, "nodal_force_sum_n": nodal.sum(axis=0)})

    # ---------------------------------------------------------------- the casting surface

    @property
    def centres_m(self) -> np.ndarray:
        """Centres (m, casting frame) of the reporting triangles, the rows of every result's
        per-triangle arrays: the name :class:`~kneeflow.knee.contact.ElasticFoundationContact`
        gives its casting triangles', so that a pair's medial/lateral compartments
        (:meth:`~kneeflow.knee.model.ContactPair.compartments`) and the model checks
        (:mod:`~kneeflow.knee.validate`) treat both kinds alike."""
        return self.triangle_centre_m

    @property
    def normals(self) -> np.ndarray:
        """Outward unit normals (casting frame) of the reporting triangles (as :attr:`centres_m`)."""
        return self.triangle_normal

    # ---------------------------------------------------------------- fields of a solved pose

    def _pressure_of(self, result) -> np.ndarray:
        if result is None:
            if self.last_pressure is None:
                raise ValueError("no pose solved yet: call evaluate() first")
            return self.last_pressure
        if isinstance(result, ContactResult):
            return np.asarray(result.extra["node_pressure_pa"], float)
        pressure = np.asarray(result, float)
        if pressure.shape != (len(self.nodes),):
            raise ValueError(f"expected a ContactResult of this model or {len(self.nodes)} nodal pressures")
        return pressure

    def load(self, result=None) -> np.ndarray:
        """Nodal load vector (N, scikit-fem dof numbering) of a solved pose (the last by default)."""
        f = np.zeros(self.basis.N)
        nodal = -(self._G_all @ self._pressure_of(result))[:, None] * self.surface_normal
        f[self._surface_dof0[:, None] + np.arange(3)] = nodal
        return f

    def displacement(self, result=None) -> np.ndarray:
        """Displacement dof vector (m, scikit-fem numbering) of a solved pose (the last by default):
        K u = load with u = 0 on the fixed boundary (the factors of the condensation)."""
        if result is None and self._displacement is not None:
            return self._displacement
        f = self._R.T @ self.load(result)                  # in the rotated frame
        rhs = f[self.free_dofs][self._order]
        u_rot = np.zeros(self.basis.N)
        u_rot[self.free_dofs[self._order]] = self._lu.solve(rhs)
        u = self._R @ u_rot
        if result is None:
            self._displacement = u
        return u

    def vertex_displacement(self, result=None) -> np.ndarray:
        """Displacement (m) of each mesh vertex, (n, 3)."""
        return self.displacement(result)[self.basis.nodal_dofs].T

    def reaction_force(self, result=None) -> np.ndarray:
        """Total force (N, casting frame) the fixed boundary exerts on the body: r = K u - f at the
        fixed dofs, summed per component (at equilibrium, minus the total contact force)."""
        u = self.displacement(result)
        r = self.K[self.fixed_dofs] @ u - self.load(result)[self.fixed_dofs]
        return np.bincount(self.fixed_dofs % 3, r, minlength=3)

    def von_mises(self, result=None) -> np.ndarray:
        """Von Mises stress (Pa) per tetrahedron of a solved pose (the last by default; or a
        ContactResult of this model): sigma = lambda tr(eps) I + 2 mu eps, s = dev(sigma),
        sigma_vm = sqrt(3/2 s:s), volume mean over the element's quadrature points."""
        grad = self.basis.interpolate(self.displacement(result)).grad    # (3, 3, elements, points)
        eps = 0.5 * (grad + grad.transpose(1, 0, 2, 3))
        lam, mu = self._lame
        identity = np.eye(3)[:, :, None, None]
        trace = np.einsum("iiep->ep", eps)
        sigma = 2 * mu * eps + lam * trace * identity
        dev = sigma - np.einsum("iiep->ep", sigma) / 3 * identity
        vm = np.sqrt(1.5 * np.einsum("ijep,ijep->ep", dev, dev))
        dx = self.basis.dx
        return (vm * dx).sum(axis=1) / dx.sum(axis=1)

    def save_npz(self, path, result=None) -> None:
        """Write the tetrahedral mesh (points_m, tets), the reporting triangles (surface_points_m,
        triangles) and, for a solved pose, the vertex displacement (m), the von Mises stress per
        tetrahedron (Pa) and the nodal pressure (Pa)."""
        data = {"points_m": self.points_m, "tets": self.elements, "surface_points_m": self.surface_points_m,
                "triangles": self.triangles}
        if result is not None or self.last_pressure is not None:
            data.update(displacement_m=self.vertex_displacement(result), von_mises_pa=self.von_mises(result),
                        node_pressure_pa=self._pressure_of(result), pressure_nodes=self.nodes)
        np.savez_compressed(path, **data)
