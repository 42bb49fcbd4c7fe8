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
damping) + the contact stiffness (see :func:`_contact_tangent`). Paths are iterated on *frozen*
(:class:`kneeflow.knee.fastpaths.FrozenPaths`): the current path, wrap tangent points held on
their surface's body, exact at the pose where it was frozen, with OpenSim's virtual-work
derivative there (``MomentArmSolver``). dL/dq are central differences of the frozen lengths
(smooth, cheap: every pose of the batch is a polyline). The paths are refrozen at the solution
of the frozen problem (and when a solve moves far from the freeze pose), and the solve goes on
until the residual at a freshly frozen pose, the true virtual-work residual, is within tolerance.
``path_derivative="central"`` instead differentiates the exact (wrapped) lengths at every
iteration (slower, noisy where a wrap switches). The perturbed body poses (contact point
velocities, mass-centre velocities) are evaluated in one vectorised batch.
Steps are limited (``max_step_rad``, ``max_step_m``); a step is accepted when the potential energy
(ligament strain energy, contact energy, muscle tension times length, gravity, external work)
decreases, or stays within round-off while the residual decreases (within 30 tolerances of
convergence: whenever the residual decreases; elastic-foundation forces along the casting normals
are not exactly the gradient of the contact energy, and near a solution the energy can rise
along a good Newton step); where no damped step is accepted, one Levenberg-Marquardt step on the
residual norm (``residual_fallback``). When every contact is conservative (its forces minus its
energy's gradient: finite-element contact) an energy decrease is taken near convergence too, and a
lower residual excuses no more than round-off of energy rise. Muscle tensions from activations are held fixed while
Newton works and re-evaluated at each refreeze and at each converged pose, until the pose's own
tensions leave it in equilibrium (``max_tension_updates``): the solution is then a property of
the loads, not of the starting guess. (Held at the starting pose instead, the demo knee's
knee-extension frames depended on the warm start's extrapolation error by up to 0.8 mm AP and
0.8 deg IE, alternating from frame to frame.) When every contact is conservative the tensions
instead follow their lengths within the solve (``muscle_potential``: rigid-tendon tension T(l) at
fixed activation, potential int T dl from the lengths at the last freeze, tangent dT/dl), so that
the whole problem is the minimisation of one potential; the held-tension fixed point cycled
there between two poses where a soft mode makes the pose sensitive to the tensions (the demo FE
knee's internal rotation near 75 deg of flexion). Convergence: every generalized force below
``force_tol_n`` (N, translations) and ``moment_tol_nm`` (N m, rotations).
"""

from __future__ import annotations

import functools
import logging
import os
from dataclasses import dataclass, field

import numpy as np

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
    femoral GS frame (constant in it as the tibia moves), the force applied at the point
    ``tibia_force_point_m`` of the tibia (tibial GS frame, m; default its origin). ``gravity``: body weights on.
    ``generalized_n``: extra generalized forces by coordinate name (N or N m). ``gs_loads``: loads
    on Grood & Suntay coordinates (:class:`GSLoad`).
    """

    muscle_tension_n: dict[str, float] = field(default_factory=dict)
    muscle_activation: dict[str, float] = field(default_factory=dict)
    tibia_force_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tibia_moment_nm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tibia_force_point_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gravity: bool = True
    generalized_n: dict[str, float] = field(default_factory=dict)
    gs_loads: dict[str, "GSLoad"] = field(default_factory=dict)


@dataclass(frozen=True)
class GSLoad:
    """A load on one Grood & Suntay coordinate v (a ``KneeModel.grood_suntay`` column, e.g.
    ``tf_internal_rotation_rad``): potential U = k (v - target)^2 / 2 - c v, i.e. the generalized
    force c - k (v - target) on v (N m per rad or N per m). A stiff spring prescribes v (its
    reaction is the force); a controller's proportional term acts through k (implicit in the
    quasi-static solve) and its other terms through c."""

    stiffness: float = 0.0
    target: float = 0.0
    constant: float = 0.0

    def force(self, value: float) -> float:
        """The generalized force on v at ``value``."""
        return self.constant - self.stiffness * (value - self.target)


#: 5-point Gauss-Legendre nodes and weights on [-1, 1] (the muscles' potential)
_GAUSS_LEGENDRE_5 = np.polynomial.legendre.leggauss(5)


@dataclass
class EquilibriumSettings:
    max_iterations: int = 60
    force_tol_n: float = 0.1
    moment_tol_nm: float = 0.005
    step: float = 1e-4              # finite-difference step (rad or m); wrap solvers leave ~1e-9 m of noise in lengths
    max_step_rad: float = np.deg2rad(2.0)
    max_step_m: float = 1.0e-3
    characteristic_length_m: float = 0.03   # converts moments to forces in the residual norm
    path_derivative: str = "frozen"         # dL/dq of "frozen" paths (refrozen to convergence) or "central" of exact
    energy_tolerance: float | None = None   # relative energy rise accepted when the residual falls
    #                                         (None: 1e-9 with frozen paths, 1e-3 with "central": wrap switches)
    residual_energy_rise: float = 1e-4      # relative energy rise accepted for a step that lowers the residual
    refreeze_rad: float = np.deg2rad(1.0)   # refreeze the paths when the solve moves further than this
    refreeze_m: float = 1.0e-3              # ... or this from the freeze pose
    frozen_tolerance_factor: float = 1.0     # solve the frozen problem to this fraction of the tolerances
    slack_margin: float | None = 0.02        # strands below -2 % strain keep their frozen path at a refreeze
    slack_carry_rad: float = np.deg2rad(5.0) # ... for at most this much flexion since their own freeze
    max_path_updates: int = 12              # refreezes for distance per solve (the convergence check always refreezes)
    retry_toggled_geometric: bool = True    # a stalled solve is retried once with geometric_stiffness toggled
    residual_fallback: bool = True          # where no damped Newton step is accepted, a step on |g| alone
    retry_fresh: bool = False               # a failed warm-started solve is retried from paths frozen at q0
    geometric_stiffness: bool = True        # add sum T d2L/dq2 of the paths to the tangent
    hessian_reuse_rad: float = np.deg2rad(3.0)  # reuse the paths' d2L/dq2 over this much flexion
    max_tension_updates: int = 20           # re-evaluations of activation-driven muscle tensions at converged poses
    muscle_potential: bool = True           # with conservative contacts: tensions follow length in the solve
    _retried: bool = False                  # internal: the toggled retry is running


def equilibrium_settings(options: dict | None, field_name: str = "equilibrium", **defaults) -> EquilibriumSettings:
    """:class:`EquilibriumSettings` from a config's ``equilibrium:`` mapping (over ``defaults``):
    an unknown option or a value of the wrong type is one InputError naming ``field_name``."""
    from dataclasses import fields

    from ..errors import InputError

    options = {**defaults, **(options or {})}
    if not isinstance(options, dict):
        raise InputError(None, field_name, "a mapping of equilibrium settings", repr(options))
    known = {f.name: f for f in fields(EquilibriumSettings) if not f.name.startswith("_")}
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise InputError(None, f"{field_name}: {', '.join(unknown)}", f"settings of {', '.join(sorted(known))}",
                         "unknown")
    checked = {}
    for name, value in options.items():
        default = getattr(EquilibriumSettings, name)
        kind = type(default) if default is not None else float
        if value is None and "None" in str(known[name].type):
            checked[name] = None
            continue
        expected = {bool: "true or false", str: "text", int: "a non-negative integer"}.get(kind, "a non-negative number")
        if kind is bool or kind is str:
            if not isinstance(value, kind):
                raise InputError(None, f"{field_name}.{name}", expected, repr(value))
            checked[name] = value
            continue
        try:
            number = float(value)
        except (TypeError, ValueError):
            number = float("nan")
        if isinstance(value, bool) or not np.isfinite(number) or number < 0 or (kind is int and number != int(number)):
            raise InputError(None, f"{field_name}.{name}", expected, repr(value))
        checked[name] = int(number) if kind is int else number
    return EquilibriumSettings(**checked)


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
    path_updates: int = 0             # exact path evaluations of the solve
    path_defect: np.ndarray | None = None  # exact minus inherited-frozen residual at the first check
    frozen_paths: tuple | None = None # (ligaments, muscles FrozenPaths, (flexion, path hessians) or None)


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
        self.muscle_reference_lengths = None
        self.fixed_muscle_forces = None
        self.frozen = settings.path_derivative == "frozen"
        # every contact's forces are minus its energy's gradient (finite-element contact, elastic
        # foundation with force_direction "target"): the energy is then the problem's potential
        # (frozen paths, held tensions), so a step that lowers it is taken also near convergence,
        # and away from convergence a lower residual excuses an energy rise of round-off only
        self.conservative = all(getattr(pair.model, "conservative", False) for pair in knee.contacts)
        # and then activation-driven muscle tensions follow their length within the solve (the
        # potential int T dl, tangent dT/dl): no tension updates, whose fixed point cycles where a
        # soft mode (the demo FE knee's IE near 75 deg) makes the pose sensitive to the tensions
        self.muscle_potential = self.conservative and settings.muscle_potential
        if settings.path_derivative not in ("frozen", "central"):
            raise ValueError(f"path_derivative must be 'frozen' or 'central', got {settings.path_derivative!r}")
        if self.frozen and not (knee.fast_ligaments.freezable(names) and knee.fast_muscles.freezable(names)):
            self.frozen = False          # a moving or conditional point driven by a secondary coordinate
        self.frozen_paths = None         # (ligaments, muscles) FrozenPaths
        self.freeze_q = None
        self.inherited = False           # frozen elsewhere (the previous frame)
        self.path_updates = 0
        self.defect = None               # constant residual correction while the paths are inherited
        self.defect_origin = None
        self.observed_defect = None      # exact-minus-inherited-frozen residual seen at the first check
        self._hessians = None            # d2L/dq2 of the frozen paths (kept for ``hessian_reuse_rad``)
        self._hessian_flexion = None
        self._contact_terms = None       # (q bytes, pair -> contact terms) of the last evaluation

    def _batch(self, q: np.ndarray, steps: np.ndarray):
        """Poses (and full coordinates when needed) of q and q + each row of ``steps``. Only the
        knee's two joints move (their coordinates are independent: checked at finalize), so their
        twelve coordinates are all the joint transforms read."""
        knee = self.knee
        rows = np.vstack([q[None], q[None] + steps])
        values = {c: rows[:, j] for j, c in enumerate(knee.secondary)}
        values[knee.flexion] = np.full(len(rows), self.flexion)
        return rows, knee.fast_poses(values, len(rows))

    def freeze(self, q: np.ndarray) -> None:
        """Evaluate the paths exactly at q and freeze them there."""
        knee = self.knee
        rows, poses = self._batch(q, np.zeros((0, len(q))))
        needs_q = knee.fast_ligaments.freeze_needs_full_coordinates or knee.fast_muscles.freeze_needs_full_coordinates
        Q = knee.coordinate_matrix(self.flexion, rows) if needs_q else None
        keep, previous = None, None
        if self.frozen_paths is not None and self.settings.slack_margin is not None:
            # strands clearly slack on the current frozen paths keep them: they carry no force
            # whatever their exact length, and wrapping is the cost of a freeze
            # (for at most ``slack_carry_rad`` of flexion since their own freeze)
            previous = self.frozen_paths[0]
            strain = previous.lengths({b: T[:1] for b, T in poses.items()})[0] / knee.strands.slack_length_m - 1
            age = np.abs(self.flexion - getattr(previous, "frozen_at_rad", np.full(previous.n, np.inf)))
            keep = (strain < -self.settings.slack_margin) & (age <= self.settings.slack_carry_rad)
        from .fastpaths import freeze_together
        (_, lig), (_, mus) = freeze_together([knee.fast_ligaments, knee.fast_muscles], poses, Q, [keep, None],
                                             [previous, None], knee.fast_wrapping)
        lig.frozen_at_rad = np.where(keep, previous.frozen_at_rad, self.flexion) if keep is not None \
            else np.full(lig.n, self.flexion)
        self.frozen_paths = (lig, mus)
        self.freeze_q = q.copy()
        self.inherited = False
        self.path_updates += 1
        if self.muscle_potential:
            self.muscle_reference_lengths = None   # the potential's reference: this pose's lengths

    def fresh(self, q: np.ndarray) -> bool:
        return not self.frozen or (not self.inherited and self.freeze_q is not None
                                   and np.array_equal(q, self.freeze_q))

    def far_from_freeze(self, q: np.ndarray) -> bool:
        if not self.frozen or self.freeze_q is None:
            return False
        limit = np.where(self.rotational, self.settings.refreeze_rad, self.settings.refreeze_m)
        return bool(np.any(np.abs(q - self.freeze_q) > limit))

    def _path_hessians(self, q: np.ndarray):
        """d2L/dq2 (n_paths, 11, 11) of the frozen ligament and muscle paths at q (or of the
        polylines when not frozen), by finite differences of step h = ``settings.step`` in one pose
        batch of 1 + 2n + n(n-1)/2 poses: the diagonal by central differences
        (L(q + h e_i) - 2 L(q) + L(q - h e_i)) / h^2, the mixed terms by forward ones
        (L(q + h e_i + h e_j) - L(q + h e_i) - L(q + h e_j) + L(q)) / h^2 (first-order accurate:
        a tangent, the residual does not use it). Computed once per freeze (they change slowly)."""
        knee, h = self.knee, self.settings.step
        if self.frozen and self.frozen_paths is not None:
            families = [self.frozen_paths[0], self.frozen_paths[1]]
        else:
            families = [knee.fast_ligaments.polylines, knee.fast_muscles.polylines]
        n = len(q)
        rows, cols = np.triu_indices(n, 1)
        eye = h * np.eye(n)
        steps = np.vstack([eye, -eye, eye[rows] + eye[cols]])      # batch row 0 is q itself
        _, poses = self._batch(q, steps)
        out = []
        for paths in families:
            H = np.zeros((paths.n, n, n))
            if paths.n:
                L = paths.lengths(poses)
                base, plus, minus, mixed = L[0], L[1:n + 1], L[n + 1:2 * n + 1], L[2 * n + 1:]
                diagonal = (plus - 2 * base + minus) / (h * h)                   # (n, n_paths)
                off = (mixed - plus[rows] - plus[cols] + base) / (h * h)          # (pairs, n_paths)
                H[:, np.arange(n), np.arange(n)] = diagonal.T
                H[:, rows, cols] = off.T
                H[:, cols, rows] = off.T
            out.append(H)
        return out

    def _geometric_stiffness(self, q: np.ndarray, F: np.ndarray, Fm: np.ndarray):
        """sum_p T_p d2L_p/dq2 over the paths (d2L/dq2 from :meth:`_path_hessians`, kept within
        ``settings.hessian_reuse_rad`` of flexion: they change slowly), with the tensions at q,
        as a function computing it (the path hessians are taken now, the sum when called). This
        is what holds e.g. a patella pulled by fixed muscle tensions (a tension turning with the
        body it pulls)."""
        if self._hessians is None or not self.frozen:
            self._hessians = self._path_hessians(q)
            self._hessian_flexion = self.flexion
        return functools.partial(self._tension_hessian_sum, self._hessians, F, Fm)

    def _tension_hessian_sum(self, hessians, F: np.ndarray, Fm: np.ndarray) -> np.ndarray:
        H_lig, H_mus = hessians
        if self.frozen:
            return np.einsum("p,pij->ij", F, H_lig) + np.einsum("p,pij->ij", Fm, H_mus)
        knee = self.knee
        return (np.einsum("p,pij->ij", F[knee.fast_ligaments.poly], H_lig)
                + np.einsum("p,pij->ij", Fm[knee.fast_muscles.poly], H_mus))

    def muscle_forces(self, lengths: np.ndarray) -> np.ndarray:
        """Muscle tensions (N) at muscle-tendon lengths (..., n_muscles) (m): activation-driven
        (rigid tendon, :meth:`~kneeflow.ms.muscle_model.RigidTendonMuscles.force_coefficients`),
        or the loads' prescribed tensions."""
        knee, loads = self.knee, self.loads
        lengths = np.asarray(lengths, float)
        if not knee.muscles:
            return np.zeros(lengths.shape)
        act = np.array([loads.muscle_activation.get(m, 0.0) for m in knee.muscles])
        rows = lengths.reshape(-1, len(knee.muscles))
        force = np.zeros(rows.shape)
        if knee.muscle_model is not None and (act > 0).any():
            gain, passive = knee.muscle_model.force_coefficients(rows)
            force = act * gain + passive * (act > 0)
        for j, m in enumerate(knee.muscles):
            if m in loads.muscle_tension_n:
                force[:, j] = float(loads.muscle_tension_n[m])
        return force.reshape(lengths.shape)

    def muscle_potential_terms(self, lengths: np.ndarray, delta_m: float = 1e-6) -> tuple[float, np.ndarray]:
        """The muscles' potential with tensions that follow their length, sum_m int_{L0_m}^{L_m}
        T_m(l) dl (J; L0: ``muscle_reference_lengths``), by 5-point Gauss-Legendre quadrature
        (exact for a polynomial of degree 9; the solve's lengths stay within about a millimetre of
        the reference, reset at each freeze), and the stiffnesses dT/dl (N/m, central differences
        over ``delta_m``): one evaluation of the muscle curves for both."""
        nodes, weights = _GAUSS_LEGENDRE_5
        lengths = np.asarray(lengths, float)
        start = self.muscle_reference_lengths
        half = 0.5 * (lengths - start)
        samples = np.vstack([start + half * (1.0 + nodes[:, None]), lengths + delta_m, lengths - delta_m])
        tension = self.muscle_forces(samples)                              # (7, n_muscles)
        work = float(((weights @ tension[:5]) * half).sum())
        return work, (tension[5] - tension[6]) / (2 * delta_m)

    def evaluate(self, q: np.ndarray, tangent: bool = True):
        """Residual g (11,), tangent (a :class:`_Tangent`: K (11, 11) when called, computed then;
        None without ``tangent``), and the state at q."""
        knee, h = self.knee, self.settings.step
        n = len(q)
        # the pose and its central-difference neighbours (+h, -h per coordinate): the residual
        # itself needs dL/dq, so they are always evaluated
        steps = np.repeat(np.eye(n), 2, axis=0) * np.tile([h, -h], n)[:, None]
        rows, poses = self._batch(q, steps)
        if self.frozen:
            if self.frozen_paths is None:
                self.freeze(q)
            L = self.frozen_paths[0].lengths(poses)
            Lm = self.frozen_paths[1].lengths(poses)
        else:
            needs_q = knee.fast_ligaments.needs_full_coordinates or knee.fast_muscles.needs_full_coordinates
            Q = knee.coordinate_matrix(self.flexion, rows) if needs_q else None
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
        # muscle work relative to a reference pose (a constant offset would swamp the tolerance):
        # of tensions held fixed, or with the potential, of tensions that follow the length
        if self.muscle_potential:
            muscle_work, dFm = self.muscle_potential_terms(Lm[0])
        else:
            muscle_work, dFm = float(Fm @ (Lm[0] - self.muscle_reference_lengths)), None
        energy = strain_energy + muscle_work
        elastic_energy = strain_energy
        K = _Tangent() if tangent else None
        if tangent:
            dF = ligament_force_derivative(L[0], knee.strands.slack_length_m, knee.strands.stiffness_n,
                                           knee.strands.transition_strain)
            K.add(lambda: (dL * dF) @ dL.T)
            if dFm is not None and len(dFm):
                K.add(lambda: (dLm * dFm) @ dLm.T)
            if self.settings.geometric_stiffness:
                K.add(self._geometric_stiffness(q, F, Fm))
        # contact: generalized force from the triangle forces at q, tangent from the perturbed poses
        contacts = {}
        # the contact terms depend on q only: a refreeze re-evaluates the same q with new paths,
        # and reuses them (the same numbers as evaluating again)
        key = q.tobytes()
        cached = self._contact_terms if self._contact_terms is not None and self._contact_terms[0] == key else None
        terms = {}
        for pair in knee.contacts:
            entry = cached[1].get(pair.name) if cached is not None else None
            if entry is None:
                Xc = poses[pair.casting_body] @ pair.casting_in_body
                Xt = poses[pair.target_body] @ pair.target_in_body
                X = np.einsum("nij,njk->nik", rigid_inverse(Xt), Xc)     # casting -> target, per row
                result = pair.model.evaluate(X[0])
                A = (X[1::2] - X[2::2]) / (2 * h)                         # dX/dq_i (11, 4, 4)
                Qc, M = _contact_virtual_work(X[0], A, result)
                # result, energy, Q, moment matrix, tangent (made when first asked for), X, dX/dq
                entry = [result, _contact_energy(pair.model, result), Qc, M, None, X, A]
            result, contact_energy, Qc, M = entry[:4]
            terms[pair.name] = entry
            contacts[pair.name] = result
            energy += contact_energy
            elastic_energy += contact_energy
            g -= Qc
            if tangent and M is not None:
                K.add(functools.partial(_cached_contact_tangent, pair.model, entry, h))
        self._contact_terms = (key, terms)
        # gravity: Q_g = sum_b m_b g . dc_b/dq
        if self.loads.gravity and self.masses:
            for b, mass in self.masses.items():
                com = knee.osim.bodies[b].mass_center
                T = poses[b]
                c = np.einsum("nij,j->ni", T[:, :3, :3], com) + T[:, :3, 3]
                dc = (c[1::2] - c[2::2]) / (2 * h)
                g -= mass * dc @ GRAVITY_M_S2
                energy -= mass * float(c[0] @ GRAVITY_M_S2)
        # external wrench on the tibia (femoral GS frame), the force at a tibial point
        f_ext, m_ext = np.asarray(self.loads.tibia_force_n, float), np.asarray(self.loads.tibia_moment_nm, float)
        if np.any(f_ext) or np.any(m_ext):
            point = np.asarray(self.loads.tibia_force_point_m, float)
            femur = poses[knee.femur] @ knee.femur_frame
            tib = poses[knee.tibia] @ knee.tibia_frame
            rel = np.einsum("nij,njk->nik", rigid_inverse(femur), tib)
            dT = (rel[1::2] - rel[2::2]) / (2 * h)
            v = np.einsum("nij,j->ni", dT[:, :3, :3], point) + dT[:, :3, 3]     # the point's velocity
            # angular velocity w from dR R^T (skew)
            W = np.einsum("nij,kj->nik", dT[:, :3, :3], rel[0, :3, :3])
            w = np.stack([W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]], axis=1) / 2
            g -= v @ f_ext + w @ m_ext
            if self.reference_tibia is None:
                self.reference_tibia = rel[0]
            energy -= float(f_ext @ (rel[0, :3, :3] @ point + rel[0, :3, 3]
                                     - self.reference_tibia[:3, :3] @ point - self.reference_tibia[:3, 3]))
            energy -= float(m_ext @ _rotation_vector(rel[0, :3, :3] @ self.reference_tibia[:3, :3].T))
        if self.loads.gs_loads:
            gs = knee.grood_suntay(poses)
            for name, load in self.loads.gs_loads.items():
                v = gs[name]
                dv = (v[1::2] - v[2::2]) / (2 * h)
                g -= load.force(float(v[0])) * dv
                energy += 0.5 * load.stiffness * float(v[0] - load.target) ** 2 - load.constant * float(v[0])
                if tangent and load.stiffness:
                    K.add(load.stiffness * np.outer(dv, dv))
        for name, value in self.loads.generalized_n.items():
            if name not in self.index:       # the prescribed flexion's: see flexion_generalized_force
                continue
            g[self.index[name]] -= float(value)
            energy -= float(value) * float(q[self.index[name]])
        if self.defect is not None:        # predicted exact-minus-frozen residual of inherited paths
            g += self.defect
            energy += float(self.defect @ (q - self.defect_origin))
        state = KneeState(q=q.copy(), flexion_rad=self.flexion, residual=g.copy(), strand_length_m=L[0],
                          strand_force_n=F, muscle_length_m=Lm[0], muscle_force_n=Fm, contacts=contacts,
                          poses={b: np.array(T[0]) for b, T in poses.items()})
        state.energy_j = energy
        state.elastic_energy_j = elastic_energy
        return g, K, state

    def near(self, g: np.ndarray) -> bool:
        """Within 30 tolerances: the residual norm alone decides which steps are taken."""
        tol = np.where(self.rotational, self.settings.moment_tol_nm, self.settings.force_tol_n)
        return bool(np.all(np.abs(g) <= 30 * tol))

    def scaled_norm(self, g: np.ndarray) -> float:
        s = np.where(self.rotational, 1.0 / self.settings.characteristic_length_m, 1.0)
        return float(np.linalg.norm(g * s))

    def converged(self, g: np.ndarray, factor: float = 1.0) -> bool:
        tol = np.where(self.rotational, self.settings.moment_tol_nm, self.settings.force_tol_n)
        return bool(np.all(np.abs(g) <= factor * tol))


class _Tangent:
    """The tangent K of one evaluation, computed when first called: the sum, in the order added,
    of its terms (arrays, or functions returning them). A solve's last evaluation, whose residual
    is within tolerance, never needs it."""

    def __init__(self):
        self.terms: list = []
        self.value: np.ndarray | None = None

    def add(self, term) -> None:
        self.terms.append(term)

    def __call__(self) -> np.ndarray:
        if self.value is None:
            K = None
            for term in self.terms:
                part = term() if callable(term) else term
                K = part.copy() if K is None else K + part
            self.value = K
        return self.value


def _cached_contact_tangent(model, entry: list, h: float) -> np.ndarray:
    """The contact tangent of a cached contact evaluation (``entry`` of ``_Evaluator.evaluate``),
    computed once."""
    if entry[4] is None:
        entry[4] = _contact_tangent(model, entry[0], entry[5], entry[6], h)
    return entry[4]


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
    """dQ_contact/dq (11, 11) with the sign of the residual (K_c = -dQ_c/dq): the model's own
    analytic tangent (``contact_stiffness``: pressure change, rolling over the target and rotation
    of the forces), else central differences of the triangle forces at the perturbed poses."""
    if hasattr(model, "contact_stiffness"):
        return model.contact_stiffness(result, X[0], A)
    n = A.shape[0]
    loaded = result.pressure_pa > 0
    c = np.c_[result.triangle_centre_m[loaded], np.ones(int(loaded.sum()))]
    v = np.einsum("iab,kb->ika", A[:, :3, :], c)                       # (11, n_loaded, 3) target frame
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
    """Q_i = sum_k f_k . (A_i [c_k; 1]) over the result's applied forces f_k (target frame) at
    their points c_k (:meth:`ContactResult.applied_forces`); returns (Q, moment matrix)."""
    points, forces = result.applied_forces()
    if not len(forces):
        return np.zeros(A.shape[0]), None
    f = forces @ X0[:3, :3].T
    c = np.c_[points, np.ones(len(points))]
    M = f.T @ c                                            # (3, 4)
    return np.einsum("iab,ab->i", A[:, :3, :], M), M


def flexion_generalized_force(knee: KneeModel, flexion_rad: float, q: np.ndarray, loads: KneeLoads,
                               settings: EquilibriumSettings | None = None) -> float:
    """The generalized force (N m) on knee flexion at the pose (``flexion_rad``, secondary ``q``)
    under ``loads``: ligaments, muscles, contact, gravity, the tibial wrench and ``generalized_n``
    of the flexion coordinate, by virtual work along flexion (exact paths, central differences of
    step ``settings.step``). Positive: the loads flex the knee. At a secondary equilibrium this is
    the net flexion moment a forward-dynamics flexion integrates (stage 4)."""
    settings = settings or EquilibriumSettings()
    h = float(settings.step)
    ev = _Evaluator(knee, flexion_rad, loads, settings)
    q = np.asarray(q, float)
    rows = np.repeat(q[None], 3, axis=0)
    flexions = float(flexion_rad) + np.array([0.0, h, -h])
    values = {c: rows[:, j] for j, c in enumerate(knee.secondary)}
    values[knee.flexion] = flexions
    poses = knee.fast_poses(values, 3)
    needs_q = knee.fast_ligaments.needs_full_coordinates or knee.fast_muscles.needs_full_coordinates
    Q = knee.coordinate_matrix(flexions, rows) if needs_q else None
    L = knee.fast_ligaments.lengths(poses, Q)
    Lm = knee.fast_muscles.lengths(poses, Q)
    force = -float((L[1] - L[2]) / (2 * h) @ knee.strands.forces(L[0]))
    force -= float((Lm[1] - Lm[2]) / (2 * h) @ ev.muscle_forces(Lm[0]))
    for pair in knee.contacts:
        Xc = poses[pair.casting_body] @ pair.casting_in_body
        Xt = poses[pair.target_body] @ pair.target_in_body
        X = np.einsum("nij,njk->nik", rigid_inverse(Xt), Xc)
        result = pair.model.evaluate(X[0])
        Qc, _ = _contact_virtual_work(X[0], ((X[1] - X[2]) / (2 * h))[None], result)
        force += float(Qc[0])
    if loads.gravity and ev.masses:
        for b, mass in ev.masses.items():
            com = knee.osim.bodies[b].mass_center
            c = np.einsum("nij,j->ni", poses[b][:, :3, :3], com) + poses[b][:, :3, 3]
            force += mass * float((c[1] - c[2]) / (2 * h) @ GRAVITY_M_S2)
    f_ext, m_ext = np.asarray(loads.tibia_force_n, float), np.asarray(loads.tibia_moment_nm, float)
    if np.any(f_ext) or np.any(m_ext):
        femur = poses[knee.femur] @ knee.femur_frame
        tib = poses[knee.tibia] @ knee.tibia_frame
        rel = np.einsum("nij,njk->nik", rigid_inverse(femur), tib)
        dT = (rel[1] - rel[2]) / (2 * h)
        W = dT[:3, :3] @ rel[0, :3, :3].T
        w = np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]]) / 2
        velocity = dT[:3, :3] @ np.asarray(loads.tibia_force_point_m, float) + dT[:3, 3]
        force += float(velocity @ f_ext + w @ m_ext)
    gs = knee.grood_suntay(poses) if loads.gs_loads else {}
    for name, load in loads.gs_loads.items():
        v = gs[name]
        force += load.force(float(v[0])) * float(v[1] - v[2]) / (2 * h)
    force += float(loads.generalized_n.get(knee.flexion, 0.0))
    return force


def _residual_step(ev: "_Evaluator", q: np.ndarray, g: np.ndarray, K: np.ndarray, limit: np.ndarray):
    """A step lowering the scaled residual norm |S g| (Levenberg-Marquardt on the linearised
    residual g + K dq, damping from small to large; Nielsen's diagonal scaling), or None."""
    S = np.where(ev.rotational, 1.0 / ev.settings.characteristic_length_m, 1.0)
    J = K * S[:, None]
    JTJ = J.T @ J
    rhs = J.T @ (S * g)
    D = np.diag(np.maximum(np.diag(JTJ), 1e-12 * max(np.diag(JTJ).max(), 1e-30)))
    norm = ev.scaled_norm(g)
    for mu in 10.0 ** np.arange(-8, 5, 2):
        try:
            step = -np.linalg.solve(JTJ + mu * D, rhs)
        except np.linalg.LinAlgError:
            continue
        scale = np.max(np.abs(step) / limit)
        if scale > 1:
            step /= scale
        for fraction in (1.0, 0.3):
            g_new, K_new, state_new = ev.evaluate(q + fraction * step)
            if ev.scaled_norm(g_new) < norm:
                return fraction * step, g_new, K_new, state_new
    return None


def solve_equilibrium(knee: KneeModel, flexion_rad: float, q0: np.ndarray | None = None,
                      loads: KneeLoads | None = None, settings: EquilibriumSettings | None = None,
                      raise_on_failure: bool = True, frozen_paths: tuple | None = None,
                      path_defect: np.ndarray | None = None) -> KneeState:
    """Secondary coordinates in equilibrium at ``flexion_rad``, starting from ``q0`` (default pose).

    ``frozen_paths``: the frozen paths of a nearby solve (``KneeState.frozen_paths`` of the
    previous frame) to start from instead of an exact path evaluation at ``q0``; ``path_defect``
    (``KneeState.path_defect`` of that solve): how the residual of such inherited paths differed
    from the exact one there, used as a constant correction until the first refreeze (a defect
    correction; the converged residual is always that of freshly frozen, exact paths).
    Raises :class:`EquilibriumError` with the residual when it does not converge (unless
    ``raise_on_failure`` is False: the last state is returned with ``converged=False``).
    """
    loads = loads or KneeLoads()
    settings = settings or EquilibriumSettings()
    ev = _Evaluator(knee, flexion_rad, loads, settings)
    q = knee.default_secondary() if q0 is None else np.asarray(q0, dtype=float).copy()
    if ev.frozen:
        if frozen_paths is not None:
            ev.frozen_paths, ev.freeze_q, ev.inherited = frozen_paths[:2], q.copy(), True
            if path_defect is not None:
                # the paths frozen at the last frame err at this flexion about as they did between
                # the last two frames: a constant correction, so the first check usually passes
                ev.defect, ev.defect_origin = np.asarray(path_defect, float).copy(), q.copy()
            if len(frozen_paths) > 2 and frozen_paths[2] is not None:
                flexion, hessians = frozen_paths[2]
                if abs(flexion - flexion_rad) <= settings.hessian_reuse_rad:
                    ev._hessians, ev._hessian_flexion = hessians, flexion
        else:
            ev.freeze(q)
    g, K, state = ev.evaluate(q)
    # muscle tensions from the activations, held fixed while Newton works (a conservative field of
    # fixed tensions, the energy is its merit function), first those at the starting pose, then
    # re-evaluated at each converged pose until the pose's own tensions leave it in equilibrium
    # (a fixed point: the solution then does not depend on the starting guess)
    if not ev.muscle_potential:
        ev.fixed_muscle_forces = state.muscle_force_n.copy()
    tension_updates = 0
    mu, nu = 1e-4, 2.0
    tolerance = settings.energy_tolerance if settings.energy_tolerance is not None else (1e-9 if ev.frozen else 1e-3)
    limit = np.where(ev.rotational, settings.max_step_rad, settings.max_step_m)
    done = 0

    def tensions_consistent() -> bool:
        """At a converged pose: are the held muscle tensions those of this pose? If not (and
        updates are left), hold this pose's tensions and evaluate again."""
        nonlocal g, K, state, tension_updates
        if ev.muscle_potential or tension_updates >= settings.max_tension_updates:
            return True
        current = ev.muscle_forces(state.muscle_length_m)
        if np.array_equal(current, ev.fixed_muscle_forces):
            return True
        tension_updates += 1
        ev.fixed_muscle_forces = current
        g, K, state = ev.evaluate(q)
        return ev.converged(g)

    def refreeze():
        nonlocal g, K, state
        inherited, before, offset = ev.inherited, g.copy(), ev.defect
        ev.freeze(q)
        ev.defect = None                 # the paths are exact at q now
        held = settings.max_tension_updates and not ev.muscle_potential
        if held:
            ev.fixed_muscle_forces = None    # and the tensions those of q (held from here on)
        g, K, state = ev.evaluate(q)
        if held:
            ev.fixed_muscle_forces = state.muscle_force_n.copy()
        if inherited and ev.observed_defect is None:
            ev.observed_defect = g - (before - (offset if offset is not None else 0.0))
    residual_mode = False               # after a residual fallback step: steps judged by |g| only

    for iteration in range(1, settings.max_iterations + 1):
        done = iteration
        if ev.fresh(q) and ev.converged(g) and tensions_consistent():
            break
        if not ev.fresh(q) and ev.converged(g, settings.frozen_tolerance_factor):
            refreeze()               # the frozen problem is solved: check the true residual
            if ev.converged(g) and tensions_consistent():
                break
        Kq = K()                       # the tangent at q
        diag = np.abs(np.diag(Kq))
        floor = np.zeros_like(diag)
        for kind in (True, False):
            sel = ev.rotational == kind
            if sel.any():
                floor[sel] = 1e-3 * max(diag[sel].max(), 1e-9)
        D = np.diag(np.maximum(diag, floor))
        accepted = False
        for _ in range(0 if residual_mode else 16):
            try:
                step = -np.linalg.solve(Kq + mu * D, g)
            except np.linalg.LinAlgError:
                mu = max(mu * 10, 1e-6)
                continue
            scale = np.max(np.abs(step) / limit)
            if scale > 1:
                step /= scale
            # the damped step, then (soft modes: a good direction that overshoots) 0.4 of it; at
            # large damping (a stall) backtrack further along the same direction
            fractions = (1.0, 0.4) if mu < 1e-2 else (1.0, 0.4, 0.16, 0.064, 0.0256)
            for fraction in fractions:
                dq = fraction * step
                g_new, K_new, state_new = ev.evaluate(q + dq)
                if _DEBUG:
                    print(f"it {iteration} mu {mu:.1e} t {fraction} E {state.energy_j:.9g} -> {state_new.energy_j:.9g} "
                          f"|g| {ev.scaled_norm(g):.4g} -> {ev.scaled_norm(g_new):.4g} step {np.abs(dq).max():.2e} "
                          f"updates {ev.path_updates}")
                decrease = state_new.energy_j - state.energy_j
                # accept an energy decrease, or a lower residual with at most a small energy rise
                # (exact wrapped lengths jump by ~1e-5 m where a wrap switches; the contact force
                # along the casting normal is not exactly the gradient of the contact energy);
                # with conservative contacts only round-off (a lower residual with the energy
                # rising made such a solve cycle between two poses)
                roundoff = tolerance * max(abs(state.elastic_energy_j), 1.0)
                rise = roundoff if ev.conservative else \
                    max(settings.residual_energy_rise * max(abs(state.elastic_energy_j), 1.0), roundoff)
                lower = ev.scaled_norm(g_new) < ev.scaled_norm(g)
                if (lower and (decrease <= rise or ev.near(g))) or \
                        (decrease < -roundoff and (ev.conservative or not ev.near(g))):
                    accepted = True
                    break
            if accepted:
                # damping from the gain ratio (Nielsen 1999, IMM-REP-1999-05) of the energy, or of
                # the residual norm where the energy is flat to round-off
                predicted = -(g @ dq + 0.5 * dq @ Kq @ dq)
                if decrease < -roundoff and predicted > 0:
                    rho = -decrease / predicted
                else:
                    n0, n1 = ev.scaled_norm(g) ** 2, ev.scaled_norm(g_new) ** 2
                    model = n0 - ev.scaled_norm(g + Kq @ dq) ** 2
                    rho = (n0 - n1) / model if model > 0 else 0.5
                if rho > 0 and fraction == 1.0:
                    mu = max(mu * max(1 / 3, 1 - (2 * min(rho, 1.0) - 1) ** 3), 1e-9)
                nu = 2.0
                q, g, K, state = q + dq, g_new, K_new, state_new
                break
            mu = max(mu * nu, 1e-6)
            nu *= 2
            if mu > 1e12:
                break
        if not accepted and settings.residual_fallback:
            # no damped Newton step lowers the potential or the residual: where the forces are
            # not the potential's gradient (elastic-foundation forces along the casting normals
            # on a faceted target) the potential can be stationary with a residual left; then a
            # Levenberg-Marquardt step on the residual norm itself (Gauss-Newton on g, scaled)
            # (and from then on in this solve: the potential is no guide here)
            found = _residual_step(ev, q, g, K(), limit)
            if found is not None:
                dq, g, K, state = found
                q = q + dq
                accepted = residual_mode = True
        if not accepted:
            if ev.fresh(q):
                break
            refreeze()
            continue
        if ev.far_from_freeze(q) and ev.path_updates < settings.max_path_updates:
            refreeze()
    state.iterations = done
    state.converged = ev.converged(g) and ev.fresh(q)
    state.path_updates = ev.path_updates
    state.path_defect = ev.observed_defect if ev.observed_defect is not None else path_defect
    state.frozen_paths = ev.frozen_paths + (((ev._hessian_flexion, ev._hessians),) if ev._hessians is not None
                                            else (None,)) if ev.frozen_paths is not None else None
    if not state.converged and frozen_paths is not None and settings.retry_fresh:
        # inherited paths (and their defect correction) can lead a solve along a soft mode to a
        # far point: retry from q0 with paths frozen there
        retry = solve_equilibrium(knee, flexion_rad, q0, loads, settings, raise_on_failure=False)
        retry.path_updates += state.path_updates
        if retry.converged or np.max(np.abs(retry.residual)) < np.max(np.abs(state.residual)):
            state = retry
            g = state.residual
        if state.converged:
            return state
    if not state.converged and settings.retry_toggled_geometric and not settings._retried:
        # the geometric term holds a patella pulled by straight muscles but can slow a solve where
        # wrapping paths dominate: retry once with it toggled
        from dataclasses import replace
        retry = solve_equilibrium(knee, flexion_rad, q0, loads,
                                  replace(settings, geometric_stiffness=not settings.geometric_stiffness,
                                          _retried=True), raise_on_failure=False)
        if retry.converged or np.max(np.abs(retry.residual)) < np.max(np.abs(state.residual)):
            retry.path_updates += state.path_updates
            state = retry
            g = state.residual
    if not state.converged and raise_on_failure:
        worst = int(np.argmax(np.abs(g) / np.where(ev.rotational, settings.moment_tol_nm, settings.force_tol_n)))
        raise EquilibriumError(
            f"knee equilibrium did not converge at flexion {np.rad2deg(flexion_rad):.2f} deg: largest "
            f"residual {g[worst]:.4g} {'N m' if ev.rotational[worst] else 'N'} on {knee.secondary[worst]} "
            f"(tolerances {settings.force_tol_n} N, {settings.moment_tol_nm} N m)", g, q)
    return state
