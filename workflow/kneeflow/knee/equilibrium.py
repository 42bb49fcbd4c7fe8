"""Quasi-static equilibrium of the knee's secondary coordinates at a prescribed flexion.

Unknowns q: the 11 secondary coordinates of :class:`~kneeflow.knee.model.KneeModel` (5 tibiofemoral,
6 patellofemoral, in the model's units: rad and m). Equilibrium is zero net generalized force,

    g(q) = sum_s F_s dL_s/dq + sum_m T_m dL_m/dq - Q_contact - Q_gravity - Q_external = 0,

with F_s the Blankevoort tension of strand s (length L_s), T_m the tension of muscle m (fixed
within an iteration), Q_contact = sum_k f_k . dx_k/dq the virtual work of the contact forces f_k on
the casting triangles (points x_k moving with the casting body relative to the target), Q_gravity
= sum_b m_b g . dc_b/dq (c_b body mass centres) and Q_external the virtual work of a wrench on the
tibia. This is the gradient of the potential when the forces are conservative.

Solver: damped Newton (Levenberg-Marquardt) with the tangent matrix
K = sum_s F'_s dL_s/dq dL_s/dq^T (ligament stiffness; the geometric term F d2L/dq2 is left to the
damping) + the contact stiffness (see :func:`_contact_tangent`); dL/dq = -(OpenSim's virtual-work
moment arms) at the pose, or central differences of the path lengths; the perturbed body poses
(contact point velocities, mass-centre velocities) are evaluated in one vectorised batch.
Steps are limited (``max_step_rad``, ``max_step_m``); a step is accepted when the potential energy
(ligament strain energy, contact energy, muscle tension times length, gravity, external work)
decreases, or stays within round-off while the residual decreases. Muscle tensions from
activations are evaluated at the starting pose (the previous frame when warm-started) and held
during the solve. Convergence: every generalized force below ``force_tol_n`` (N, translations)
and ``moment_tol_nm`` (N m, rotations).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import logging
import os

from ..ms.kinematics import rigid_inverse
from .ligaments import ligament_energy, ligament_force_derivative
from .model import KneeModel

log = logging.getLogger("kneeflow.knee")
_DEBUG = bool(os.environ.get("KNEEFLOW_DEBUG_EQUILIBRIUM"))
GRAVITY_M_S2 = np.array([0.0, -9.80665, 0.0])


class EquilibriumError(RuntimeError):
    """The secondary coordinates did not reach equilibrium; carries the last residual."""

    def __init__(self, message: str, residual: np.ndarray, q: np.ndarray):
        super().__init__(message)
        self.residual = residual
        self.q = q


@dataclass
class KneeLoads:
    """Loads on the knee at one frame.

    ``muscle_tension_n``: muscle name -> tension (N) along its path; ``muscle_activation``:
    muscle name -> activation (0-1) for a rigid-tendon force from the model's curves (both may be
    given; tension wins). ``tibia_force_n``/``tibia_moment_nm``: a wrench on the tibia, in the
    femoral GS frame, the force applied at the tibial GS frame origin. ``gravity``: body weights on.
    ``generalized_n``: extra generalized forces by coordinate name (N or N m).
    """

    muscle_tension_n: dict[str, float] = field(default_factory=dict)
    muscle_activation: dict[str, float] = field(default_factory=dict)
    tibia_force_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tibia_moment_nm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gravity: bool = True
    generalized_n: dict[str, float] = field(default_factory=dict)


@dataclass
class EquilibriumSettings:
    max_iterations: int = 60
    force_tol_n: float = 0.1
    moment_tol_nm: float = 0.005
    step: float = 1e-4              # finite-difference step (rad or m); wrap solvers leave ~1e-9 m of noise in lengths
    max_step_rad: float = np.deg2rad(2.0)
    max_step_m: float = 1.0e-3
    characteristic_length_m: float = 0.03   # converts moments to forces in the residual norm
    path_derivative: str = "central"        # dL/dq: "central" differences or "virtual_work" (OpenSim moment arms)
    energy_tolerance: float = 1e-3          # relative energy rise accepted when the residual falls
    fallback_virtual_work: bool = True      # finish a stalled central-difference solve with moment arms
    geometric_stiffness: bool = False       # add sum T d2L/dq2 of the polyline paths to the tangent
    _retried: bool = False                  # internal: the toggled retry is running


@dataclass
class KneeState:
    """Everything at one solved (or evaluated) pose."""

    q: np.ndarray                     # secondary coordinates
    flexion_rad: float
    residual: np.ndarray              # generalized force residual (N, N m)
    strand_length_m: np.ndarray
    strand_force_n: np.ndarray
    muscle_length_m: np.ndarray
    muscle_force_n: np.ndarray
    contacts: dict                    # pair name -> ContactResult
    poses: dict                       # body -> (4, 4) ground pose
    iterations: int = 0
    converged: bool = False
    energy_j: float = 0.0
    elastic_energy_j: float = 0.0


class _Evaluator:
    """Batched evaluation of the residual and tangent of one knee at one flexion."""

    def __init__(self, knee: KneeModel, flexion_rad: float, loads: KneeLoads, settings: EquilibriumSettings):
        self.knee = knee
        self.flexion = float(flexion_rad)
        self.loads = loads
        self.settings = settings
        names = knee.secondary
        self.rotational = np.array([knee.osim.coordinates[c].motion_type == "rotational" for c in names])
        self.index = {c: i for i, c in enumerate(names)}
        self.masses = {b: knee.osim.bodies[b].mass for b in knee.gravity_bodies if b in knee.osim.bodies}
        self.reference_tibia = None
        self._masks: dict = {}
        self.posture_q = knee.coordinate_matrix(0.0, knee.default_secondary()[None])[0]
        self.muscle_reference_lengths = None
        self.fixed_muscle_forces = None

    def _geometric_stiffness(self, q: np.ndarray, F: np.ndarray, Fm: np.ndarray) -> np.ndarray:
        """sum_p T_p d2L_p/dq2 over the polyline paths (exact lengths, cheap): mixed central
        differences with step ``settings.step`` over all coordinate pairs in one pose batch, its
        positive semi-definite part. This is what holds e.g. a patella pulled by fixed muscle
        tensions; wrapping paths are left to the damping."""
        knee, h = self.knee, self.settings.step
        polys = [(knee.fast_ligaments, F), (knee.fast_muscles, Fm)]
        tension = [(fl.polylines, T[fl.poly]) for fl, T in polys if fl.poly and np.any(T[fl.poly] != 0)]
        n = len(q)
        if not tension:
            return np.zeros((n, n))
        from .fastpaths import secondary_values
        pairs = [(i, j) for i in range(n) for j in range(i, n)]
        rows = []
        for i, j in pairs:
            for si, sj in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                r = q.copy()
                r[i] += si * h
                r[j] += sj * h
                rows.append(r)
        rows = np.array(rows)
        poses = knee.fast_poses(secondary_values(knee.osim, self.posture_q, knee.secondary, knee.flexion,
                                                 self.flexion, rows), len(rows))
        K = np.zeros((n, n))
        for paths, T in tension:
            L = paths.lengths(poses).reshape(len(pairs), 4, -1)
            d2 = (L[:, 0] - L[:, 1] - L[:, 2] + L[:, 3]) / (4 * h * h)     # (pairs, n_paths)
            values = d2 @ T
            for (i, j), v in zip(pairs, values):
                K[i, j] += v
                if i != j:
                    K[j, i] += v
        # keep the positive semi-definite part: the Gauss-Newton matrix stays a descent metric
        w, V = np.linalg.eigh(K)
        return (V * np.maximum(w, 0.0)) @ V.T

    def _lengths_and_arms(self, pathset, Q0: np.ndarray, key: str):
        """Lengths (1, n) and dL/dq (11, n) at one pose: OpenSim's virtual-work moment arms
        (smooth where the wrap solvers switch or iterate; :func:`kneeflow.ms.paths.moment_arms`)."""
        from ..ms.paths import moment_arms
        if not pathset.paths:
            return np.zeros((1, 0)), np.zeros((len(self.knee.secondary), 0))
        L = pathset.lengths(Q0)
        if key not in self._masks:
            _, self._masks[key] = moment_arms(self.knee.osim, Q0, paths=pathset.paths, muscle_names=pathset.names,
                                              coordinate_names=self.knee.secondary)
        arms, _ = moment_arms(self.knee.osim, Q0, paths=pathset.paths, muscle_names=pathset.names,
                              coordinate_names=self.knee.secondary, mask=self._masks[key])
        return L, -arms[0].T

    def muscle_forces(self, lengths: np.ndarray) -> np.ndarray:
        knee, loads = self.knee, self.loads
        if not knee.muscles:
            return np.zeros(0)
        act = np.array([loads.muscle_activation.get(m, 0.0) for m in knee.muscles])
        force = np.zeros(len(knee.muscles))
        if knee.muscle_model is not None and (act > 0).any():
            gain, passive = knee.muscle_model.force_coefficients(lengths[None, :])
            force = act * gain[0] + passive[0] * (act > 0)
        for j, m in enumerate(knee.muscles):
            if m in loads.muscle_tension_n:
                force[j] = float(loads.muscle_tension_n[m])
        return force

    def evaluate(self, q: np.ndarray, tangent: bool = True):
        """Residual g (11,), tangent K (11, 11) or None, and the state at q."""
        knee, h = self.knee, self.settings.step
        n = len(q)
        # the pose and its central-difference neighbours (+h, -h per coordinate): the residual
        # itself needs dL/dq, so they are always evaluated
        steps = np.repeat(np.eye(n), 2, axis=0) * np.tile([h, -h], n)[:, None]
        rows = np.vstack([q[None], q[None] + steps])
        secondary = rows
        from .fastpaths import secondary_values
        poses = knee.fast_poses(secondary_values(knee.osim, self.posture_q, knee.secondary, knee.flexion,
                                                 self.flexion, secondary), len(rows))
        needs_q = knee.fast_ligaments.needs_full_coordinates or knee.fast_muscles.needs_full_coordinates \
            or self.settings.path_derivative == "virtual_work"
        Q = knee.coordinate_matrix(self.flexion, secondary) if needs_q else None
        if self.settings.path_derivative == "virtual_work":
            L, dL = self._lengths_and_arms(knee.ligament_paths, Q[:1], "ligaments")
            Lm, dLm = self._lengths_and_arms(knee.muscle_paths, Q[:1], "muscles")
        else:
            L = knee.fast_ligaments.lengths(poses, Q)
            Lm = knee.fast_muscles.lengths(poses, Q)
            dL = (L[1::2] - L[2::2]) / (2 * h)           # (11, n_strands)
            dLm = (Lm[1::2] - Lm[2::2]) / (2 * h)
        F = knee.strands.forces(L[0])
        Fm = self.muscle_forces(Lm[0]) if self.fixed_muscle_forces is None else self.fixed_muscle_forces
        g = dL @ F + dLm @ Fm
        strain_energy = float(ligament_energy(L[0], knee.strands.slack_length_m, knee.strands.stiffness_n,
                                              knee.strands.transition_strain).sum())
        if self.muscle_reference_lengths is None:
            self.muscle_reference_lengths = Lm[0].copy()
        # muscle work relative to the solve's start (a constant offset would swamp the tolerance)
        energy = strain_energy + float(Fm @ (Lm[0] - self.muscle_reference_lengths))
        elastic_energy = strain_energy
        K = None
        if tangent:
            dF = ligament_force_derivative(L[0], knee.strands.slack_length_m, knee.strands.stiffness_n,
                                           knee.strands.transition_strain)
            K = (dL * dF) @ dL.T
            if self.settings.geometric_stiffness:
                K += self._geometric_stiffness(q, F, Fm)
        # contact: generalized force from the triangle forces at q, tangent from the perturbed poses
        contacts = {}
        for pair in knee.contacts:
            Xc = poses[pair.casting_body] @ pair.casting_in_body
            Xt = poses[pair.target_body] @ pair.target_in_body
            X = np.einsum("nij,njk->nik", rigid_inverse(Xt), Xc)     # casting -> target, per row
            result = pair.model.evaluate(X[0])
            contacts[pair.name] = result
            contact_energy = _contact_energy(pair.model, result)
            energy += contact_energy
            elastic_energy += contact_energy
            A = (X[1::2] - X[2::2]) / (2 * h)                         # dX/dq_i (11, 4, 4)
            Qc, M = _contact_virtual_work(X[0], A, result)
            g -= Qc
            if tangent and M is not None:
                K += _contact_tangent(pair.model, result, X, A, h)
        # gravity: Q_g = sum_b m_b g . dc_b/dq
        if self.loads.gravity and self.masses:
            for b, mass in self.masses.items():
                com = knee.osim.bodies[b].mass_center
                T = poses[b]
                c = np.einsum("nij,j->ni", T[:, :3, :3], com) + T[:, :3, 3]
                dc = (c[1::2] - c[2::2]) / (2 * h)
                g -= mass * dc @ GRAVITY_M_S2
                energy -= mass * float(c[0] @ GRAVITY_M_S2)
        # external wrench on the tibia (femoral GS frame), at the tibial GS origin
        f_ext, m_ext = np.asarray(self.loads.tibia_force_n, float), np.asarray(self.loads.tibia_moment_nm, float)
        if np.any(f_ext) or np.any(m_ext):
            femur = poses[knee.femur] @ knee.femur_frame
            tib = poses[knee.tibia] @ knee.tibia_frame
            rel = np.einsum("nij,njk->nik", rigid_inverse(femur), tib)
            dT = (rel[1::2] - rel[2::2]) / (2 * h)
            v = dT[:, :3, 3]
            # angular velocity w from dR R^T (skew)
            W = np.einsum("nij,kj->nik", dT[:, :3, :3], rel[0, :3, :3])
            w = np.stack([W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]], axis=1) / 2
            g -= v @ f_ext + w @ m_ext
            if self.reference_tibia is None:
                self.reference_tibia = rel[0]
            energy -= float(f_ext @ (rel[0, :3, 3] - self.reference_tibia[:3, 3]))
            energy -= float(m_ext @ _rotation_vector(rel[0, :3, :3] @ self.reference_tibia[:3, :3].T))
        for name, value in self.loads.generalized_n.items():
            g[self.index[name]] -= float(value)
            energy -= float(value) * float(q[self.index[name]])
        state = KneeState(q=q.copy(), flexion_rad=self.flexion, residual=g.copy(), strand_length_m=L[0],
                          strand_force_n=F, muscle_length_m=Lm[0], muscle_force_n=Fm, contacts=contacts,
                          poses={b: np.array(T[0]) for b, T in poses.items()})
        state.energy_j = energy
        state.elastic_energy_j = elastic_energy
        return g, K, state

    def scaled_norm(self, g: np.ndarray) -> float:
        s = np.where(self.rotational, 1.0 / self.settings.characteristic_length_m, 1.0)
        return float(np.linalg.norm(g * s))

    def converged(self, g: np.ndarray) -> bool:
        tol = np.where(self.rotational, self.settings.moment_tol_nm, self.settings.force_tol_n)
        return bool(np.all(np.abs(g) <= tol))


def _contact_energy(model, result) -> float:
    """Stored contact energy (J): the model's own when it has one, else 1/2 sum f . depth (linear)."""
    if "energy_j" in result.extra:
        return float(result.extra["energy_j"])
    if hasattr(model, "energy"):
        return float(model.energy(result.depth_m).sum())
    return 0.5 * float((np.linalg.norm(result.triangle_force_n, axis=1) * np.maximum(result.depth_m, 0)).sum())


def _rotation_vector(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return Rotation.from_matrix(R).as_rotvec()


def _contact_tangent(model, result, X: np.ndarray, A: np.ndarray, h: float) -> np.ndarray:
    """dQ_contact/dq (11, 11) with the sign of the residual (K_c = -dQ_c/dq).

    Elastic foundation: K_c = sum_k (dp/dd)_k A_k (n_k . v_k,i)(n_k . v_k,j), n_k the force
    direction and v_k,i = dx_k/dq_i (the change of the force directions neglected). Other models:
    central differences of the triangle forces at the perturbed poses X[1::2], X[2::2].
    """
    n = A.shape[0]
    loaded = result.pressure_pa > 0
    c = np.c_[result.triangle_centre_m[loaded], np.ones(int(loaded.sum()))]
    v = np.einsum("iab,kb->ika", A[:, :3, :], c)                       # (11, n_loaded, 3) target frame
    if hasattr(model, "pressure_derivative"):
        f = _target_forces(X[0], result)[loaded]
        direction = f / np.linalg.norm(f, axis=1, keepdims=True)
        weight = model.pressure_derivative(result.depth_m[loaded]) * result.triangle_area_m2[loaded]
        nv = np.einsum("ika,ka->ik", v, direction)                      # (11, n_loaded)
        return (nv * weight) @ nv.T
    K = np.zeros((n, n))
    for j in range(n):
        if not np.any(np.abs(A[j]) > 0):
            continue
        fp = model.evaluate(X[1 + 2 * j])
        fm = model.evaluate(X[2 + 2 * j])
        dfj = (_target_forces(X[1 + 2 * j], fp) - _target_forces(X[2 + 2 * j], fm))[loaded] / (2 * h)
        K[:, j] -= np.einsum("ika,ka->i", v, dfj)
    return K


def _target_forces(X: np.ndarray, result) -> np.ndarray:
    """Triangle forces of a ContactResult rotated into the target frame."""
    return result.triangle_force_n @ X[:3, :3].T


def _contact_virtual_work(X0: np.ndarray, A: np.ndarray, result):
    """Q_i = sum_k f_k . (A_i [c_k; 1]) with f_k in the target frame; returns (Q, moment matrix)."""
    f = _target_forces(X0, result)
    loaded = np.any(f != 0, axis=1)
    if not loaded.any():
        return np.zeros(A.shape[0]), None
    c = np.c_[result.triangle_centre_m[loaded], np.ones(int(loaded.sum()))]
    M = f[loaded].T @ c                                    # (3, 4)
    return np.einsum("iab,ab->i", A[:, :3, :], M), M


def solve_equilibrium(knee: KneeModel, flexion_rad: float, q0: np.ndarray | None = None,
                      loads: KneeLoads | None = None, settings: EquilibriumSettings | None = None,
                      raise_on_failure: bool = True) -> KneeState:
    """Secondary coordinates in equilibrium at ``flexion_rad``, starting from ``q0`` (default pose).

    Raises :class:`EquilibriumError` with the residual when it does not converge (unless
    ``raise_on_failure`` is False: the last state is returned with ``converged=False``).
    """
    loads = loads or KneeLoads()
    settings = settings or EquilibriumSettings()
    ev = _Evaluator(knee, flexion_rad, loads, settings)
    q = knee.default_secondary() if q0 is None else np.asarray(q0, dtype=float).copy()
    g, K, state = ev.evaluate(q)
    # muscle tensions from the activations at the starting pose (the previous frame's solution
    # when warm-started), held within the solve: a conservative field of fixed tensions
    ev.fixed_muscle_forces = state.muscle_force_n.copy()
    mu = 1e-4
    limit = np.where(ev.rotational, settings.max_step_rad, settings.max_step_m)
    done = 0
    for iteration in range(1, settings.max_iterations + 1):
        done = iteration
        if ev.converged(g):
            state.iterations, state.converged = iteration - 1, True
            return state
        diag = np.abs(np.diag(K))
        floor = np.zeros_like(diag)
        for kind in (True, False):
            sel = ev.rotational == kind
            if sel.any():
                floor[sel] = 1e-3 * max(diag[sel].max(), 1e-9)
        D = np.diag(np.maximum(diag, floor))
        accepted = False
        for _ in range(16):
            try:
                dq = -np.linalg.solve(K + mu * D, g)
            except np.linalg.LinAlgError:
                mu = max(mu * 10, 1e-6)
                continue
            scale = np.max(np.abs(dq) / limit)
            if scale > 1:
                dq /= scale
            g_new, K_new, state_new = ev.evaluate(q + dq)
            if _DEBUG:
                print(f"it {iteration} mu {mu:.1e} E {state.energy_j:.9g} -> {state_new.energy_j:.9g} "
                      f"|g| {ev.scaled_norm(g):.4g} -> {ev.scaled_norm(g_new):.4g} step {np.abs(dq).max():.2e}")
            decrease = state_new.energy_j - state.energy_j
            # wrap surfaces make path lengths (so the energy) jump by ~1e-5 m where a path
            # switches: accept a step that lowers the residual within a small energy tolerance
            roundoff = settings.energy_tolerance * max(abs(state.elastic_energy_j), 1.0)
            if decrease < -roundoff or (decrease <= roundoff and ev.scaled_norm(g_new) < ev.scaled_norm(g)):
                q, g, K, state = q + dq, g_new, K_new, state_new
                mu = max(mu / 4, 1e-9)
                accepted = True
                break
            mu = max(mu * 8, 1e-6)
        if not accepted:
            break
    state.iterations = done
    state.converged = ev.converged(g)
    if not state.converged and settings.path_derivative == "central" and settings.fallback_virtual_work:
        # central differences of wrapping paths are noisy where a wrap switches: finish with
        # OpenSim's virtual-work moment arms (smooth, slower) from where the solve stopped
        from dataclasses import replace
        log.info("equilibrium at %.2f deg stalled at residual %.3g: continuing with virtual-work moment arms",
                 np.rad2deg(flexion_rad), float(np.max(np.abs(g))))
        state = solve_equilibrium(knee, flexion_rad, q, loads, replace(settings, path_derivative="virtual_work"),
                                  raise_on_failure=False)
        g = state.residual
    if not state.converged and settings.fallback_virtual_work and not settings._retried:
        # the geometric term holds a patella pulled by straight muscles but can slow a solve where
        # wrapping paths dominate: retry once with it toggled
        from dataclasses import replace
        retry = solve_equilibrium(knee, flexion_rad, q0, loads,
                                  replace(settings, geometric_stiffness=not settings.geometric_stiffness,
                                          _retried=True), raise_on_failure=False)
        if retry.converged or np.max(np.abs(retry.residual)) < np.max(np.abs(state.residual)):
            state = retry
            g = state.residual
    if not state.converged and raise_on_failure:
        worst = int(np.argmax(np.abs(g) / np.where(ev.rotational, settings.moment_tol_nm, settings.force_tol_n)))
        raise EquilibriumError(
            f"knee equilibrium did not converge at flexion {np.rad2deg(flexion_rad):.2f} deg: largest "
            f"residual {g[worst]:.4g} {'N m' if ev.rotational[worst] else 'N'} on {knee.secondary[worst]} "
            f"(tolerances {settings.force_tol_n} N, {settings.moment_tol_nm} N m)", g, q)
    return state
