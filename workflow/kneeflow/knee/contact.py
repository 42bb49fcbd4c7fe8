"""Articular contact: one interface, two models (elastic foundation here, finite element in
:mod:`kneeflow.knee.contact_fe`).

A contact pair is a *casting* surface (the deformable side: insert, patellar button or cartilage;
a triangle mesh in its body frame, normals pointing out of the body, towards the opposing
surface) and a *target* surface (rigid: femoral component or opposing cartilage; in its own body
frame, sampled once as a :class:`~kneeflow.geometry.SignedDistanceGrid`). A model's
``evaluate(casting_to_target)`` takes the 4x4 transform mapping casting-frame points into the
target frame and returns a :class:`ContactResult` on the casting mesh, in the casting frame.

Elastic foundation (Bei & Fregly 2004; as Smith et al. 2018, OpenSim-JAM
``Smith2018ArticularContactForce``): the depth d of each casting triangle centre inside the
target, the layer's thickness h, modulus E and Poisson ratio nu give the pressure

* linear:     p = K d / h
* nonlinear:  p = -K ln(1 - d / h)             (Blankevoort et al. 1991, J Biomech 24:1019)

with K = (1 - nu) E / ((1 + nu)(1 - 2 nu)) (the confined-compression modulus). Two layers
(cartilage on both sides, each its own E, nu, h) act in series: for the linear law
p = d / (h1/K1 + h2/K2); for the nonlinear law the split d = d1 + d2 with equal pressures is
solved per triangle (Newton). The force on each casting triangle is p A along -n (into the
casting body).

The depth is the signed distance of the triangle centre to the target surface (not a ray along
the casting normal as in OpenSim-JAM): the two agree where the surfaces are nearly parallel,
which is the articular case; at sharp target edges (a punch's rim) the distance field gives the
distance to the nearest face instead.

``contact_stiffness(result, X, dX_dq)`` (both models) is the analytic tangent K = -dQ/dq of the
generalized contact force Q_i = sum_k f_k . dx_k/dq_i (target frame), neglecting d2X/dq2.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from ..geometry import CubicDistanceField, SignedDistanceGrid


def confined_compression_modulus(youngs_modulus_pa: float, poisson_ratio: float) -> float:
    """K = (1 - nu) E / ((1 + nu)(1 - 2 nu)) (Pa): the modulus of a laterally confined layer."""
    if not (0.0 <= poisson_ratio < 0.5):
        raise ValueError(f"Poisson ratio must be in [0, 0.5), got {poisson_ratio}")
    nu = poisson_ratio
    return (1 - nu) * youngs_modulus_pa / ((1 + nu) * (1 - 2 * nu))


@dataclass(frozen=True)
class Layer:
    """An elastic layer on one side of a contact: Young's modulus (Pa), Poisson ratio, thickness (m)."""

    youngs_modulus_pa: float
    poisson_ratio: float
    thickness_m: float

    @property
    def modulus_pa(self) -> float:
        return confined_compression_modulus(self.youngs_modulus_pa, self.poisson_ratio)


@dataclass
class ContactResult:
    """Contact on the casting mesh at one pose, in the casting body's frame (SI units).

    ``pressure_pa`` and ``depth_m`` are per casting triangle; ``triangle_force_n`` is the force
    the target exerts on each casting triangle; ``force_n``/``moment_nm`` their sum and moment
    about the casting frame's origin (the force on the target body is the opposite).
    ``work_points_m`` / ``work_forces_n`` (casting frame): the point forces whose virtual work is
    the generalized contact force (:meth:`applied_forces`); None: the triangle forces at the
    triangle centres.
    """

    pressure_pa: np.ndarray
    depth_m: np.ndarray
    triangle_force_n: np.ndarray
    triangle_area_m2: np.ndarray
    triangle_centre_m: np.ndarray
    extra: dict = field(default_factory=dict)
    work_points_m: np.ndarray | None = None
    work_forces_n: np.ndarray | None = None

    def applied_forces(self) -> tuple[np.ndarray, np.ndarray]:
        """(points (k, 3) m, forces (k, 3) N), casting frame: the forces the contact applies in the
        equilibrium (finite-element contact: the nodal forces that are minus the gradient of its
        strain energy; elastic foundation: the loaded triangles' forces at their centres)."""
        if self.work_forces_n is not None:
            return self.work_points_m, self.work_forces_n
        loaded = np.flatnonzero(self.pressure_pa > 0)
        return self.triangle_centre_m[loaded], self.triangle_force_n[loaded]

    @property
    def force_n(self) -> np.ndarray:
        return self.triangle_force_n.sum(axis=0)

    @property
    def moment_nm(self) -> np.ndarray:
        return np.cross(self.triangle_centre_m, self.triangle_force_n).sum(axis=0)

    def summary(self, mask: np.ndarray | None = None) -> dict:
        """Force magnitude (N), vector (N), contact area (m^2), peak, area-weighted 95th percentile
        and mean pressure (Pa) and centre of pressure (m, casting frame) over the triangles in
        ``mask`` (all by default). The percentile is the robust peak: a single rim triangle can
        carry the maximum (finite-element contact at the edge of the candidate surface).
        """
        m = slice(None) if mask is None else np.asarray(mask, bool)
        p = self.pressure_pa[m]
        a = self.triangle_area_m2[m]
        f = self.triangle_force_n[m]
        loaded = p > 0
        magnitude = np.linalg.norm(f, axis=1)
        total = float(magnitude.sum())
        cop = (self.triangle_centre_m[m] * magnitude[:, None]).sum(axis=0) / total if total > 0 \
            else np.full(3, np.nan)
        return {"force_n": float(np.linalg.norm(f.sum(axis=0))), "force_vector_n": f.sum(axis=0),
                "area_m2": float(a[loaded].sum()), "peak_pressure_pa": float(p.max(initial=0.0)),
                "pressure_p95_pa": _weighted_quantile(p[loaded], a[loaded], 0.95),
                "mean_pressure_pa": float((p[loaded] * a[loaded]).sum() / a[loaded].sum()) if loaded.any() else 0.0,
                "centre_of_pressure_m": cop}


def _weighted_quantile(values: np.ndarray, weights: np.ndarray, q: float) -> float:
    """The q-quantile of ``values`` with ``weights`` (0 for no values): the smallest value whose
    cumulative weight reaches q of the total."""
    if len(values) == 0:
        return 0.0
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, q * cumulative[-1])])


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 homogeneous transform to points (n, 3)."""
    return points @ T[:3, :3].T + T[:3, 3]


def target_gradient(target, points: np.ndarray, step_m: float = 1e-6, normal: np.ndarray | None = None) -> np.ndarray:
    """grad phi (n, 3) of a target signed distance at points (n, 3): a :class:`SignedDistanceGrid`'s
    or :class:`CubicDistanceField`'s own (the derivative of its trilinear or cubic field), else
    central differences of ``target(points)``. ``normal``: :func:`target_normal` at the same
    points, if already known; on a cubic field it is the gradient itself (not looked up again)."""
    points = np.asarray(points, float)
    if normal is not None and isinstance(target, CubicDistanceField):
        return normal
    if isinstance(target, (SignedDistanceGrid, CubicDistanceField)):
        return target(points, gradient=True)[1]
    offsets = step_m * np.vstack([np.eye(3), -np.eye(3)])                     # (6, 3)
    values = np.asarray(target((points[None] + offsets[:, None]).reshape(-1, 3)), float).reshape(6, -1)
    return ((values[:3] - values[3:]) / (2 * step_m)).T


def target_normal(target, points: np.ndarray, derivative: bool = False, step_m: float = 1e-6):
    """The direction field (n, 3) along which a rigid target pushes at points (n, 3): grad phi,
    continuous (a :class:`SignedDistanceGrid`'s :meth:`~SignedDistanceGrid.normal_field`, a
    :class:`CubicDistanceField`'s exact gradient, else :func:`target_gradient`), and with
    ``derivative`` its Jacobian (n, 3, 3), [a, b] = d g_a / d x_b (the field's own, else central
    differences over ``step_m``)."""
    points = np.asarray(points, float)
    if isinstance(target, (SignedDistanceGrid, CubicDistanceField)):
        return target.normal_field(points, derivative)
    field = target_gradient(target, points)
    if not derivative:
        return field
    shifted = (points[None] + step_m * np.vstack([np.eye(3), -np.eye(3)])[:, None]).reshape(-1, 3)
    g = target_gradient(target, shifted).reshape(6, len(points), 3)
    return field, ((g[:3] - g[3:]) / (2 * step_m)).transpose(1, 2, 0)


def force_rotation_stiffness(dX_dq: np.ndarray, centres_m: np.ndarray, forces_n: np.ndarray) -> np.ndarray:
    """K_ij = -sum_k (A_i [c_k; 1]) . (A_j[:3, :3] F_k) (n, n): forces F_k fixed in the casting
    frame (N) turning with the pose, at points c_k (m, casting frame); A = ``dX_dq`` (n, 4, 4)."""
    A = np.asarray(dX_dq, float)
    moments = np.c_[centres_m, np.ones(len(centres_m))].T @ np.asarray(forces_n, float)   # (4, 3)
    return -np.einsum("iab,jac,bc->ij", A[:, :3, :], A[:, :3, :3], moments)


class ElasticFoundationContact:
    """Elastic-foundation contact of a casting mesh against a rigid (or layered) target.

    ``casting_layer`` is the deformable layer of the casting side; ``target_layer``, when given,
    makes it a two-layer (series) foundation. ``law`` is ``"linear"`` or ``"nonlinear"``. A
    layer's thickness is a scalar or one value per casting triangle (variable thickness, e.g.
    cartilage over bone as OpenSim-JAM's ``use_variable_thickness``; for the target layer, its
    thickness where each casting triangle meets it).

    ``force_direction``: ``"casting"`` (default, OpenSim-JAM's: each loaded triangle pushed along
    its own inward normal) or ``"target"``: along the target's normal, the gradient of its signed
    distance, the forces then minus the gradient of the stored energy: ``conservative``, so an
    equilibrium solve may follow the energy to convergence. A distance grid is then read through
    its cubic B-spline (:class:`~kneeflow.geometry.CubicDistanceField`), whose depth, normal and
    normal's turn belong to one C2 function (the energy's gradient exactly), and every triangle
    is looked up at every pose (the trilinear field's bound that skips distant ones does not hold
    for the spline).
    """

    def __init__(self, casting: trimesh.Trimesh, target: trimesh.Trimesh | SignedDistanceGrid,
                 casting_layer: Layer, target_layer: Layer | None = None, law: str = "linear",
                 grid_spacing_m: float = 0.5e-3, force_direction: str = "casting"):
        if law not in ("linear", "nonlinear"):
            raise ValueError(f"law must be 'linear' or 'nonlinear', got {law!r}")
        if force_direction not in ("casting", "target"):
            raise ValueError(f"force_direction must be 'casting' or 'target', got {force_direction!r}")
        self.force_direction = force_direction
        self.conservative = force_direction == "target"
        self.law = law
        self.casting = casting
        self.centres_m = np.asarray(casting.triangles_center)
        self.normals = np.asarray(casting.face_normals)
        self.areas_m2 = np.asarray(casting.area_faces)
        # a trimesh is sampled once; anything else is used as a signed distance function
        # ``target(points) -> distances`` (a SignedDistanceGrid, or an analytic one in tests)
        self.target = SignedDistanceGrid.cached(target, spacing_m=grid_spacing_m) \
            if isinstance(target, trimesh.Trimesh) else target
        if self.conservative and isinstance(self.target, SignedDistanceGrid):
            self.target = CubicDistanceField(self.target)
        self.layers = [casting_layer] + ([target_layer] if target_layer is not None else [])
        n = len(self.centres_m)
        for layer in self.layers:
            h = np.asarray(layer.thickness_m, dtype=float)
            if h.ndim not in (0, 1) or (h.ndim == 1 and h.shape != (n,)) or np.any(h <= 0):
                raise ValueError(f"layer thickness must be a positive scalar or one value per casting triangle "
                                 f"({n}), got shape {h.shape}")

    def _thickness(self, layer: Layer, triangles) -> np.ndarray | float:
        """The layer's thickness (m) at the given casting triangles (scalar for a uniform layer)."""
        h = np.asarray(layer.thickness_m, dtype=float)
        if h.ndim == 0:
            return float(h)
        return h if triangles is None else h[triangles]

    def compliance(self, triangles=None) -> np.ndarray | float:
        """Sum of h / K over the layers (m/Pa) at the triangles: the linear law's p = d / compliance."""
        return sum(self._thickness(layer, triangles) / layer.modulus_pa for layer in self.layers)

    def pressure(self, depth_m: np.ndarray, triangles=None) -> np.ndarray:
        """Pressure (Pa) for depths (m; positive = overlap, zero or negative = no contact) of the
        casting ``triangles`` (indices; default all: ``depth_m`` then has one value per triangle;
        any shape when every layer is uniform)."""
        d = np.maximum(np.asarray(depth_m, dtype=float), 0.0)
        if self.law == "linear":
            return d / self.compliance(triangles)
        if len(self.layers) == 1:
            layer = self.layers[0]
            ratio = np.minimum(d / self._thickness(layer, triangles), 1 - 1e-9)
            return -layer.modulus_pa * np.log1p(-ratio)
        return self._two_layer_nonlinear(d, triangles)

    def _two_layer_nonlinear(self, d: np.ndarray, triangles=None) -> np.ndarray:
        """Equal pressure in two nonlinear layers in series: solve d1 + d2 = d per triangle (Newton on p)."""
        (k1, h1), (k2, h2) = [(layer.modulus_pa, self._thickness(layer, triangles)) for layer in self.layers]
        # depths at or beyond h1 + h2 cannot be reached: cap them (a very large, finite pressure)
        d = np.minimum(d, (1 - 1e-9) * (h1 + h2))
        # depth of one layer at pressure p: h (1 - exp(-p / K)); total is monotone in p
        p = d / (h1 / k1 + h2 / k2)  # the linear answer: a lower bound, Newton from below converges
        for _ in range(100):
            e1, e2 = np.exp(-p / k1), np.exp(-p / k2)
            residual = h1 * (1 - e1) + h2 * (1 - e2) - d
            slope = h1 * e1 / k1 + h2 * e2 / k2
            step = residual / slope
            p = np.maximum(p - step, 0.0)
            if np.all(np.abs(residual) <= 1e-12 + 1e-10 * d):
                break
        return p

    def evaluate(self, casting_to_target: np.ndarray) -> ContactResult:
        """Contact at the pose ``casting_to_target`` (4x4, casting-frame points -> target frame).

        Each loaded triangle is pushed along its own inward normal (-n, fixed in the casting body,
        as OpenSim-JAM's ``Smith2018ArticularContactForce``): the reported triangle forces. With
        ``force_direction="target"`` the applied forces (``work_forces_n``) follow the target's
        normal (:func:`target_normal`) instead.
        """
        X = np.asarray(casting_to_target, float)
        depth_m = self._depth_bound(X)
        near = np.flatnonzero(depth_m > -self.cull_margin_m)
        depth_m[near] = -self.target(transform_points(X, self.centres_m[near]))
        self._reference = (X.copy(), depth_m.copy())
        pressure = np.zeros(len(self.centres_m))
        force = np.zeros((len(self.centres_m), 3))
        pressure[near] = self.pressure(depth_m[near], near)
        force[near] = -(pressure[near] * self.areas_m2[near])[:, None] * self.normals[near]
        loaded = near[pressure[near] > 0]
        energy = float(self.energy(depth_m[loaded], loaded).sum()) if len(loaded) else 0.0
        result = ContactResult(pressure_pa=pressure, depth_m=depth_m, triangle_force_n=force,
                               triangle_area_m2=self.areas_m2, triangle_centre_m=self.centres_m,
                               extra={"energy_j": energy})
        if self.conservative:
            normal = target_normal(self.target, transform_points(X, self.centres_m[loaded])) if len(loaded) \
                else np.zeros((0, 3))
            result.work_points_m = self.centres_m[loaded]
            result.work_forces_n = ((pressure[loaded] * self.areas_m2[loaded])[:, None] * normal) @ X[:3, :3]
        return result

    #: triangles whose depth is bounded below -``cull_margin_m`` are not looked up (m); a pose
    #: further than ``cull_reference_m`` from the last one evaluated looks every triangle up
    cull_margin_m = 1.0e-4
    cull_reference_m = 5.0e-3

    def _depth_bound(self, X: np.ndarray) -> np.ndarray:
        """An upper bound of every triangle's depth at X (+inf: unknown, look it up), from the
        depths (or bounds) at the last pose evaluated: between two poses a casting point moves by
        at most s = |dR c_mean + dt| + ||dR||_2 r_max, and the trilinear distance field changes by
        at most sqrt(3) s (each partial derivative is a mean of the samples' differences along its
        axis, each at most one spacing). Triangles far out of contact are then skipped until
        their bound says they may touch; those in contact are always looked up exactly. Only for
        a grid read trilinearly: on any other target every triangle is looked up."""
        n = len(self.centres_m)
        reference = getattr(self, "_reference", None)
        if reference is None or not isinstance(self.target, SignedDistanceGrid):
            return np.full(n, np.inf)
        if not hasattr(self, "_centre_m"):
            self._centre_m = self.centres_m.mean(axis=0)
            self._radius_m = float(np.linalg.norm(self.centres_m - self._centre_m, axis=1).max())
        D = X - reference[0]
        shift = float(np.linalg.norm(D[:3, :3] @ self._centre_m + D[:3, 3])
                      + np.linalg.norm(D[:3, :3]) * self._radius_m)       # Frobenius >= spectral norm
        if shift > self.cull_reference_m:
            return np.full(n, np.inf)
        return reference[1] + np.sqrt(3.0) * shift

    def contact_stiffness(self, result: ContactResult, casting_to_target: np.ndarray, dX_dq: np.ndarray,
                          *, geometric: bool = True) -> np.ndarray:
        """Contact tangent K = -dQ/dq (n, n; N/m, N, N m per unit of q) at the pose of ``result``.

        Q_i = sum_k f_k . v_ki with f_k = R F_k (R = X[:3, :3], F_k = result.triangle_force_n[k],
        casting frame) and v_ki = A_i[:3, :3] c_k + A_i[:3, 3] (X = ``casting_to_target``,
        A = ``dX_dq`` (n, 4, 4), c_k = result.triangle_centre_m[k]); dA/dq is neglected.
        With e_k = f_k / |f_k|, g_k = grad phi(X c_k) (target normal) and w_k = (dp/dd)_k a_k:

        * ``geometric=False``: K_ij = sum_k w_k (e_k . v_ki)(e_k . v_kj) (g taken as e: symmetric);
        * ``geometric=True`` (default, the exact derivative):
          K_ij = sum_k w_k (e_k . v_ki)(g_k . v_kj) - sum_k v_ki . (A_j[:3, :3] F_k), i.e. plus
          the rolling of the patch over the curved target and the rotation of the forces (fixed in
          the casting frame) with X; the two O(|F|) terms are each asymmetric, their sum nearly
          symmetric (~4e-4 relative in the tests, as the finite-difference tangent).
        """
        X = np.asarray(casting_to_target, float)
        A = np.asarray(dX_dq, float)
        n = A.shape[0]
        loaded = np.asarray(result.pressure_pa) > 0
        if not loaded.any():
            return np.zeros((n, n))
        centres = np.asarray(result.triangle_centre_m)[loaded]
        c = np.c_[centres, np.ones(len(centres))]
        A12 = A[:, :3, :].reshape(n, 12)

        def along(u):                                                    # (n, n_loaded): u_k . v_ki
            return A12 @ (u[:, :, None] * c[:, None, :]).reshape(-1, 12).T

        if self.conservative:
            # Q_i = sum_k p_k a_k n_k . v_ki (n_k the target's normal field at X c_k):
            # K = sum_k w_k (n_k . v_ki)(grad phi_k . v_kj) - sum_k p_k a_k v_ki . H_k v_kj
            points = transform_points(X, centres)
            normal, hessian = target_normal(self.target, points, derivative=True)
            weight = self.pressure_derivative(result.depth_m[loaded], np.flatnonzero(loaded)) \
                * result.triangle_area_m2[loaded]
            K = (along(normal) * weight) @ along(target_gradient(self.target, points, normal=normal)).T
            if geometric:
                V = np.einsum("iab,kb->kia", A[:, :3, :], c)                  # v_ki (k, n, 3)
                load = result.pressure_pa[loaded] * result.triangle_area_m2[loaded]
                K -= np.einsum("k,kia,kab,kjb->ij", load, V, hessian, V)
            return K

        force = np.asarray(result.triangle_force_n)[loaded]
        f = force @ X[:3, :3].T
        size = np.linalg.norm(f, axis=1, keepdims=True)
        direction = np.divide(f, size, out=np.zeros_like(f), where=size > 0)
        weight = self.pressure_derivative(result.depth_m[loaded], np.flatnonzero(loaded)) \
            * result.triangle_area_m2[loaded]
        ev = along(direction)
        if not geometric:
            return (ev * weight) @ ev.T
        K = (ev * weight) @ along(target_gradient(self.target, transform_points(X, centres))).T
        return K + force_rotation_stiffness(A, centres, force)

    def pressure_derivative(self, depth_m: np.ndarray, triangles=None) -> np.ndarray:
        """dp/dd (Pa/m) at the given depths of the casting ``triangles`` (zero where not in contact)."""
        d = np.maximum(np.asarray(depth_m, dtype=float), 0.0)
        loaded = np.asarray(depth_m) > 0
        if self.law == "linear":
            return np.where(loaded, 1.0 / self.compliance(triangles), 0.0)
        if len(self.layers) == 1:
            layer = self.layers[0]
            h = self._thickness(layer, triangles)
            r = np.minimum(d / h, 1 - 1e-9)
            return np.where(loaded, layer.modulus_pa / (h * (1 - r)), 0.0)
        step = 1e-9
        return np.where(loaded, (self.pressure(d + step, triangles)
                                 - self.pressure(np.maximum(d - step, 0.0), triangles)) / (2 * step), 0.0)

    def energy(self, depth_m: np.ndarray, triangles: np.ndarray | None = None) -> np.ndarray:
        """Stored energy per triangle (J): A times the integral of the pressure over depth.

        One linear layer: A K d^2 / (2 h); one nonlinear layer: A K h ((1 - r) ln(1 - r) + r),
        r = d / h; two nonlinear layers: trapezoidal integration of :meth:`pressure`.
        ``triangles``: the triangles the depths belong to (default: all).
        """
        d = np.maximum(np.asarray(depth_m, dtype=float), 0.0)
        areas = self.areas_m2 if triangles is None else self.areas_m2[triangles]
        if self.law == "linear":
            return areas * d * d / (2 * self.compliance(triangles))
        if len(self.layers) == 1:
            layer = self.layers[0]
            h = self._thickness(layer, triangles)
            r = np.minimum(d / h, 1 - 1e-9)
            return areas * layer.modulus_pa * h * ((1 - r) * np.log1p(-r) + r)
        steps = np.linspace(0.0, 1.0, 65)
        values = np.stack([self.pressure(d * t, triangles) for t in steps])
        return areas * d * np.trapezoid(values, steps, axis=0)
