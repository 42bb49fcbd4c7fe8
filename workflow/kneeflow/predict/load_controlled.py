"""Load-controlled knee simulation: knee flexion by forward dynamics under PID-controlled
quadriceps tension, tibial rotation by a PID-controlled internal-external torque (stage 4 core).

Model (the knee model of DESIGN.md: femur fixed, tibia and patella six degrees of freedom):

* knee flexion theta is integrated forward in time, ``I theta'' = Q(theta, q; loads) - c theta'``,
  with Q the generalized force on flexion of every load at the secondary equilibrium
  (:func:`~kneeflow.knee.equilibrium.flexion_generalized_force`: ligaments, contact, muscles,
  gravity, the external tibial wrench, the two actuators), I the flexion inertia of the bodies
  distal to the knee about the flexion axis (:func:`flexion_inertia`, parallel-axis theorem) and
  c an optional joint damping; semi-implicit (symplectic) Euler at the trial's time steps;
* the secondary tibiofemoral and patellofemoral coordinates are solved quasi-statically at every
  step (:func:`~kneeflow.knee.equilibrium.solve_equilibrium`). Choice: their natural
  frequencies under ligament and contact stiffness (~10^5-10^6 N/m against ~1 kg) are two orders
  above the activity's, so their inertia changes nothing measurable while a dynamic treatment
  would need time steps of ~0.1 ms (the published method solves them the same way: Smith et al.
  2016, J Biomech Eng 138:021017);
* the quadriceps PID (reverse acting: more tension, less flexion) sets the tension shared by the
  quadriceps muscles in proportion to their maximum isometric forces. Its output may go below zero
  (``quadriceps_limits_n``, default -1000 N): below :data:`QUADRICEPS_FLOOR_N` the quadriceps
  keep that tone (it holds the patella in its groove) and the shortfall is added to the
  hamstrings' tensions (shared likewise). Reason: the hamstrings' tensions come from the
  musculoskeletal stage, computed with the generic model's moment arms; the knee model's are its
  own, so near extension the trial's loads can leave an extending moment no quadriceps tension
  can hold (set the lower limit to 0 for quadriceps only). The internal-external PID
  applies a torque on the Grood & Suntay internal rotation (the generalized force on that
  coordinate, internal positive), implicitly within each step's solve (the rotation has no
  inertia here: :mod:`.controllers`), so the tibia is held by the controller's stiffness about
  the target rather than left to the joint's own, small, rotational stiffness under load.
  Both saturate at limits from config (:class:`ControllerSettings`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from ..knee.equilibrium import (EquilibriumError, EquilibriumSettings, GSLoad, KneeLoads, KneeState,
                                flexion_generalized_force, solve_equilibrium)
from ..knee.simulate import settle
from .controllers import PIDController, PIDGains

log = logging.getLogger("kneeflow.predict")

QUADRICEPS_PREFIXES = ("vasmed", "vaslat", "vasint", "recfem")
HAMSTRING_PREFIXES = ("semimem", "semiten", "bflh", "bfsh")
#: quadriceps tension kept when the flexion actuator asks for the hamstrings (N, total)
QUADRICEPS_FLOOR_N = 100.0
#: the Grood & Suntay coordinate the rotation controller acts on
IE_COORDINATE = "tf_internal_rotation_rad"
#: stiffness (N m/rad) of the spring holding the measured rotation while the start is settled
#: (its reaction is the controller's initial torque): 1 deg per 17 N m
START_ROTATION_STIFFNESS_NM_RAD = 1000.0


@dataclass
class ControllerSettings:
    """Gains and saturation of the two controllers (N per rad, N per rad s, N s per rad for the
    quadriceps; N m per rad ... for the internal-external torque), the quadriceps sharing and the
    flexion dynamics."""

    quadriceps_gains: PIDGains = field(default_factory=lambda: PIDGains(3000.0, 3000.0, 100.0))
    quadriceps_limits_n: tuple[float, float] = (-1000.0, 6000.0)   # below 0: hamstrings (see module)
    rotation_gains: PIDGains = field(default_factory=lambda: PIDGains(300.0, 1000.0, 1.0))
    rotation_limits_nm: tuple[float, float] = (-15.0, 15.0)
    quadriceps: dict[str, float] | None = None       # muscle -> share (sum 1); None: by max isometric force
    inertia_kgm2: float | None = None                # None: flexion_inertia(knee)
    damping_nm_s: float = 0.0
    derivative_filter_s: float = 0.02
    quadriceps_floor_n: float = QUADRICEPS_FLOOR_N   # quadriceps tone kept when the output asks for hamstrings
    feed_forward: bool = True                        # computed-torque feed-forward of the quadriceps (see loop)
    max_tracking_error_rad: float = np.deg2rad(20.0)  # beyond this flexion error the simulation has diverged


class SimulationDiverged(EquilibriumError):
    """The flexion left its target by more than ``ControllerSettings.max_tracking_error_rad``:
    the simulation stops there. Carries the time (s), the last solved state (``state``: the
    secondary coordinates, residuals, forces) and its residual, as :class:`EquilibriumError`."""

    def __init__(self, message: str, time_s: float, state):
        super().__init__(message, state.residual, state.q)
        self.time_s = time_s
        self.state = state


def quadriceps_shares(knee, prefixes=QUADRICEPS_PREFIXES) -> dict[str, float]:
    """The knee's quadriceps (or the muscles named by ``prefixes``) and their shares of the
    tension, by maximum isometric force."""
    names = [m for m in knee.muscles if m.startswith(tuple(prefixes))]
    if not names:
        raise ValueError(f"the knee model has no muscles named {'/'.join(prefixes)}...")
    fmax = np.array([knee.osim.muscles[m].max_isometric_force for m in names], float)
    return dict(zip(names, fmax / fmax.sum()))


def axis_inertia(bodies, axis: np.ndarray, origin: np.ndarray) -> float:
    """Moment of inertia (kg m^2) about the line through ``origin`` along the unit ``axis``
    (world frame) of ``bodies``: (mass, 3x3 inertia about the mass centre in the body frame,
    mass centre in the body frame, 4x4 body pose); I = sum a' I_b a + m d_perp^2 (parallel axis)."""
    total = 0.0
    for mass, inertia, mass_center, T in bodies:
        a_local = T[:3, :3].T @ axis
        d = T[:3, :3] @ mass_center + T[:3, 3] - origin
        d_perp = d - (d @ axis) * axis
        total += float(a_local @ inertia @ a_local) + mass * float(d_perp @ d_perp)
    return total


def flexion_inertia(knee, flexion_rad: float = 0.0, q: np.ndarray | None = None) -> float:
    """Moment of inertia (kg m^2) about the knee's flexion axis of the bodies the flexion moves
    (the tibia and the bodies distal to it in the model), at ``flexion_rad``: the femoral GS Z
    axis through the tibial GS origin (:func:`axis_inertia`)."""
    q = knee.default_secondary() if q is None else np.asarray(q, float)
    values = {c: np.array([q[j]]) for j, c in enumerate(knee.secondary)}
    values[knee.flexion] = np.array([float(flexion_rad)])
    poses = knee.fast_poses(values, 1)
    femur = poses[knee.femur][0] @ knee.femur_frame
    origin = (poses[knee.tibia][0] @ knee.tibia_frame)[:3, 3]
    bodies = [(knee.osim.bodies[b].mass, knee.osim.bodies[b].inertia, knee.osim.bodies[b].mass_center, poses[b][0])
              for b in knee.gravity_bodies if b != knee.patella and b in knee.osim.bodies]
    total = axis_inertia(bodies, femur[:3, 2], origin)
    if total <= 0:
        raise ValueError("the bodies distal to the knee have no mass: give ControllerSettings.inertia_kgm2")
    return total


@dataclass
class LoadControlledResult:
    """One row per time step: flexion and its rate, targets, actuator outputs and saturation,
    the solved states (secondary coordinates, forces), timings."""

    time_s: np.ndarray
    flexion_rad: np.ndarray
    flexion_rate_rad_s: np.ndarray
    target_flexion_rad: np.ndarray
    internal_rotation_rad: np.ndarray
    target_internal_rotation_rad: np.ndarray
    quadriceps_n: np.ndarray
    quadriceps_saturated: np.ndarray
    rotation_torque_nm: np.ndarray
    rotation_saturated: np.ndarray
    flexion_moment_nm: np.ndarray
    states: list[KneeState]
    seconds: list[float]

    def tracking_rms(self) -> dict[str, float]:
        """RMS tracking errors: flexion and internal rotation (deg)."""
        out = {"flexion_rms_deg": float(np.rad2deg(np.sqrt(np.mean((self.flexion_rad - self.target_flexion_rad) ** 2))))}
        if np.all(np.isfinite(self.target_internal_rotation_rad)):
            out["internal_rotation_rms_deg"] = float(np.rad2deg(np.sqrt(np.mean(
                (self.internal_rotation_rad - self.target_internal_rotation_rad) ** 2))))
        return out


#: the uniform activation the start is settled with before the trial's loads are blended in
SETTLE_ACTIVATION = 0.10


def _blend(knee, loads: KneeLoads, factor: float) -> KneeLoads:
    """``factor`` of ``loads`` (tensions, generalized forces, wrench) on top of (1 - factor) of a
    uniform :data:`SETTLE_ACTIVATION` of the muscles without a tension."""
    activation = {m: (1 - factor) * SETTLE_ACTIVATION + factor * loads.muscle_activation.get(m, 0.0)
                  for m in knee.muscles if m not in loads.muscle_tension_n or factor == 0}
    return replace(loads, muscle_activation=activation,
                   muscle_tension_n={m: factor * v for m, v in loads.muscle_tension_n.items()} if factor else {},
                   generalized_n={c: factor * v for c, v in loads.generalized_n.items()},
                   tibia_force_n=factor * np.asarray(loads.tibia_force_n, float),
                   tibia_moment_nm=factor * np.asarray(loads.tibia_moment_nm, float))


def with_quadriceps(loads: KneeLoads, shares: dict, tension_n: float, flexor_shares: dict | None = None,
                     floor_n: float = QUADRICEPS_FLOOR_N) -> KneeLoads:
    """``loads`` with the flexion actuator's output ``tension_n`` on the quadriceps; below
    ``floor_n`` (with ``flexor_shares``) the quadriceps stay at the floor (muscle tone that holds
    the patella in its groove) and the shortfall ``floor_n - tension_n`` is added to the
    hamstrings' tensions, so that the net flexion moment stays monotonic in the output."""
    tension = dict(loads.muscle_tension_n)
    if tension_n >= floor_n or not flexor_shares:
        tension.update({m: max(tension_n, 0.0) * s for m, s in shares.items()})
    else:
        tension.update({m: floor_n * s for m, s in shares.items()})
        tension.update({m: tension.get(m, 0.0) + (floor_n - tension_n) * s for m, s in flexor_shares.items()})
    return replace(loads, muscle_tension_n=tension)


def with_hip_medial_lateral_load(loads: KneeLoads, knee, force_n: float, shank_length_m: float | None) -> KneeLoads:
    """``loads`` with a medial-lateral load of ``force_n`` (N) at the hip, positive towards the
    body's midline (medial), as a stabiliser of varus-valgus (the published method's small hip
    load; a knee-simulator rig's hip sled). The knee model holds the femur, so the load reaches
    the knee as its reaction at the ankle (statics of the two-link leg, femur and tibia free
    bodies): ``force_n`` laterally on the tibia (the femoral GS medial-lateral axis, lateral for
    this side) at the ankle centre, ``shank_length_m`` below the tibial GS origin along the
    tibia's long axis (its GS Y axis). Near extension that is a valgus moment of
    ``force_n * shank_length_m`` (N m) on the knee for a medial hip load. The trial's other loads
    must have no tibial force of their own (they act through generalized forces)."""
    if not force_n:
        return loads
    if shank_length_m is None or not shank_length_m > 0:
        raise ValueError(f"a hip load needs the shank length (m) as its lever, got {shank_length_m!r}")
    if np.any(np.asarray(loads.tibia_force_n, float)):
        raise ValueError("a hip load on top of another tibial force: give the trial's forces as generalized forces")
    lateral = np.array([0.0, 0.0, 1.0 if knee.side == "right" else -1.0])
    return replace(loads, tibia_force_n=float(force_n) * lateral,
                   tibia_force_point_m=np.array([0.0, -float(shank_length_m), 0.0]))


def loaded_start(knee, flexion_rad: float, loads: KneeLoads, shares: dict, flexor_shares, limits: tuple,
                  equilibrium: EquilibriumSettings, probe_n: float = 300.0,
                  floor_n: float = QUADRICEPS_FLOOR_N,
                  rotation_rad: float | None = None) -> tuple[KneeState, float, float, float]:
    """The secondary equilibrium at the first flexion under the first loads, and the quadriceps
    tension that balances the flexion moment there (the controller's feed-forward bias, so that
    the simulation starts at rest rather than with a fall): reached from the default pose under a
    uniform low activation (:data:`SETTLE_ACTIVATION`; at ~2 % a lightly held patella stalls
    Newton), the trial's loads then blended in by quarters with the quadriceps at ``probe_n``
    (a weight-bearing load at once is too far from the unloaded pose), the balancing tension
    estimated linearly from the flexion moments at ``probe_n`` and twice it. With ``rotation_rad``
    the tibial rotation is held there by a stiff spring (:data:`START_ROTATION_STIFFNESS_NM_RAD`)
    whose reaction is returned as the rotation controller's initial torque (else 0). Returns the
    state, the quadriceps bias, that torque and dQ/dT, the flexion moment's change per newton of
    quadriceps tension (N m/N, negative; -0.04 if the probes do not show it)."""
    if rotation_rad is not None:
        loads = replace(loads, gs_loads={**loads.gs_loads, IE_COORDINATE: GSLoad(START_ROTATION_STIFFNESS_NM_RAD,
                                                                                 float(rotation_rad))})
    state = settle(knee, flexion_rad, _blend(knee, loads, 0.0), equilibrium)
    for factor in (0.25, 0.5, 0.75, 1.0):
        state = solve_equilibrium(knee, flexion_rad, state.q,
                                  with_quadriceps(_blend(knee, loads, factor), shares, probe_n),
                                  equilibrium, frozen_paths=state.frozen_paths)
    moments = []
    for tension in (probe_n, 2 * probe_n):
        probe_loads = with_quadriceps(loads, shares, tension, flexor_shares, floor_n)
        probe = solve_equilibrium(knee, flexion_rad, state.q, probe_loads, equilibrium, frozen_paths=state.frozen_paths)
        moments.append(flexion_generalized_force(knee, flexion_rad, probe.q, probe_loads, equilibrium))
    slope = (moments[1] - moments[0]) / probe_n
    bias = float(np.clip(probe_n - moments[0] / slope, *limits)) if slope < 0 else probe_n
    start_loads = with_quadriceps(loads, shares, bias, flexor_shares, floor_n)
    state = solve_equilibrium(knee, flexion_rad, state.q, start_loads, equilibrium, frozen_paths=state.frozen_paths)
    torque = (start_loads.gs_loads[IE_COORDINATE].force(internal_rotation(knee, state))
              if rotation_rad is not None else 0.0)
    return state, bias, torque, (slope if slope < 0 else -0.04)


def _interpolated(a: KneeLoads, b: KneeLoads, w: float) -> KneeLoads:
    """(1 - w) a + w b, key by key (a key missing on one side counts as 0), in a's key order then
    b's new keys; not a set's order, which follows the process's string hashing and would change
    the order the loads are summed in, so the last digits of the prediction."""
    def mix(x: dict, y: dict) -> dict:
        return {k: (1 - w) * x.get(k, 0.0) + w * y.get(k, 0.0) for k in dict.fromkeys([*x, *y])}
    return replace(b, muscle_tension_n=mix(a.muscle_tension_n, b.muscle_tension_n),
                   muscle_activation=mix(a.muscle_activation, b.muscle_activation),
                   generalized_n=mix(a.generalized_n, b.generalized_n),
                   tibia_force_n=(1 - w) * np.asarray(a.tibia_force_n, float) + w * np.asarray(b.tibia_force_n, float),
                   tibia_moment_nm=(1 - w) * np.asarray(a.tibia_moment_nm, float) + w * np.asarray(b.tibia_moment_nm, float))


def step_equilibrium(knee, previous: KneeState, previous_loads: KneeLoads, flexion_rad: float, loads: KneeLoads,
                      equilibrium: EquilibriumSettings) -> KneeState:
    """The secondary equilibrium at this step from the last one; when the direct solve fails,
    by continuation: flexion and loads moved from the last step's in four sub-steps."""
    try:
        return solve_equilibrium(knee, flexion_rad, previous.q, loads, equilibrium, frozen_paths=previous.frozen_paths)
    except EquilibriumError:
        state = previous
        for w in (0.25, 0.5, 0.75, 1.0):
            theta = (1 - w) * previous.flexion_rad + w * flexion_rad
            state = solve_equilibrium(knee, theta, state.q, _interpolated(previous_loads, loads, w), equilibrium,
                                      frozen_paths=state.frozen_paths, raise_on_failure=False)
            if not state.converged and not _within(knee, state.residual, STALL_TOLERANCES):
                raise EquilibriumError(f"knee equilibrium did not converge at flexion {np.rad2deg(theta):.2f} deg "
                                       f"(continuation): largest residual {np.abs(state.residual).max():.4g}",
                                       state.residual, state.q)
        return state


#: a stalled secondary solve (Newton at a kink of the contact force: a casting triangle entering
#: contact) is accepted when its residual is within these, ~0.3 % of weight-bearing loads; such
#: steps are counted in the result (``stalled``) and their residuals reported, never hidden
STALL_TOLERANCES = {"force_n": 5.0, "moment_nm": 0.5}


def _within(knee, residual: np.ndarray, tolerances: dict) -> bool:
    rotational = np.array([knee.osim.coordinates[c].motion_type == "rotational" for c in knee.secondary])
    return bool(np.all(np.abs(residual) <= np.where(rotational, tolerances["moment_nm"], tolerances["force_n"])))


def internal_rotation(knee, state: KneeState) -> float:
    return float(knee.grood_suntay({b: T[None] for b, T in state.poses.items()})["tf_internal_rotation_rad"][0])


def simulate_load_controlled(knee, time_s, target_flexion_rad, loads_at: Callable[[float], KneeLoads],
                             target_internal_rotation_rad=None, settings: ControllerSettings | None = None,
                             equilibrium: EquilibriumSettings | None = None,
                             initial_flexion_rate_rad_s: float = 0.0) -> LoadControlledResult:
    """Track ``target_flexion_rad`` (n,) (and ``target_internal_rotation_rad``, GS, when given)
    over ``time_s`` (n,) by the two PIDs; ``loads_at(t)``: the other loads at time t (external
    tibial wrench, gravity, the non-controlled muscles). Starts at the first target flexion, at rest
    unless ``initial_flexion_rate_rad_s``. Raises :class:`EquilibriumError` with the time when a
    secondary equilibrium fails."""
    settings = settings or ControllerSettings()
    equilibrium = equilibrium or EquilibriumSettings()
    time_s = np.asarray(time_s, float)
    target = np.asarray(target_flexion_rad, float)
    n = len(time_s)
    if n < 2 or target.shape != (n,) or np.any(np.diff(time_s) <= 0):
        raise ValueError("time_s must increase and target_flexion_rad match it (at least two samples)")
    track_ie = target_internal_rotation_rad is not None
    target_ie = np.asarray(target_internal_rotation_rad, float) if track_ie else np.full(n, np.nan)
    shares = settings.quadriceps or quadriceps_shares(knee)
    flexor_shares = quadriceps_shares(knee, HAMSTRING_PREFIXES) if settings.quadriceps_limits_n[0] < 0 else None
    inertia = settings.inertia_kgm2 or flexion_inertia(knee, target[0])
    # the targets are smooth measured trajectories: derivatives on the error (controllers module)
    quad_pid = PIDController(settings.quadriceps_gains, reverse=True, lower=settings.quadriceps_limits_n[0],
                             upper=settings.quadriceps_limits_n[1], derivative_filter_s=settings.derivative_filter_s,
                             derivative_on="error")
    ie_pid = PIDController(settings.rotation_gains, lower=settings.rotation_limits_nm[0],
                           upper=settings.rotation_limits_nm[1], derivative_filter_s=settings.derivative_filter_s,
                           derivative_on="error")
    rows = {k: np.zeros(n) for k in ("flexion", "rate", "ie", "quad", "quad_sat", "torque", "torque_sat", "moment")}
    states, seconds = [], []
    theta, omega = float(target[0]), float(initial_flexion_rate_rad_s)
    target_acceleration = np.gradient(np.gradient(target, time_s), time_s)
    miss = 0.0                                     # the feed-forward's last miss (N m)
    # start at rest: the loaded equilibrium at the first flexion and the balancing quadriceps tension
    first, quad_pid.bias, ie_pid.bias, moment_per_newton = loaded_start(
        knee, theta, loads_at(float(time_s[0])), shares, flexor_shares, settings.quadriceps_limits_n, equilibrium,
        floor_n=settings.quadriceps_floor_n, rotation_rad=float(target_ie[0]) if track_ie else None)
    ie_pid.bias = float(np.clip(ie_pid.bias, *settings.rotation_limits_nm))
    previous, previous_loads, ie_now = first, None, internal_rotation(knee, first)
    for k, t in enumerate(time_s):
        start = time.perf_counter()
        dt = time_s[1] - time_s[0] if k == 0 else t - time_s[k - 1]
        base = loads_at(float(t))
        if settings.feed_forward and k > 0:
            # the tension that gives the target's acceleration, linearised about the last step:
            # the flexion moment of its (solved) state under this step's loads at the last
            # tension, plus dQ/dT times the change (computed torque; the PID corrects what the
            # linearisation misses). The moment's change with flexion over the step (passive
            # stiffness) is not in it: the last step's miss of the linearised moment is added
            # (a one-step disturbance estimate), else the knee lags steadily behind a moving target
            last = with_quadriceps(base, shares, rows["quad"][k - 1], flexor_shares, settings.quadriceps_floor_n)
            linear = flexion_generalized_force(knee, previous.flexion_rad, previous.q, last, equilibrium)
            wanted = inertia * target_acceleration[k] + settings.damping_nm_s * omega
            quad_pid.bias = rows["quad"][k - 1] + (wanted - linear - miss) / moment_per_newton
        quad, quad_sat = quad_pid.update(target[k], theta, dt)
        loads = with_quadriceps(base, shares, quad, flexor_shares, settings.quadriceps_floor_n)
        if track_ie:                                 # the rotation controller as a spring in this step's solve
            stiffness, constant = ie_pid.implicit(dt)
            loads = replace(loads, gs_loads={**loads.gs_loads, IE_COORDINATE: GSLoad(stiffness, target_ie[k], constant)})
        try:
            state = step_equilibrium(knee, previous, previous_loads or loads, theta, loads, equilibrium)
            torque, torque_sat = 0.0, False
            if track_ie:
                torque, torque_sat = ie_pid.commit(target_ie[k], internal_rotation(knee, state), dt)
                if torque_sat:                       # at its limit: a constant torque, solved again
                    loads = replace(loads, gs_loads={**loads.gs_loads, IE_COORDINATE: GSLoad(constant=torque)})
                    state = step_equilibrium(knee, state, loads, theta, loads, equilibrium)
        except EquilibriumError as exc:
            raise EquilibriumError(f"load-controlled step at t = {t:.3f} s (flexion {np.rad2deg(theta):.1f} deg, "
                                   f"quadriceps {quad:.0f} N): {exc}", exc.residual, exc.q) from None
        moment = flexion_generalized_force(knee, theta, state.q, loads, equilibrium)
        if settings.feed_forward and k > 0:
            miss = moment - (linear + moment_per_newton * (quad - rows["quad"][k - 1]))
        ie_now = internal_rotation(knee, state)
        for key, value in (("flexion", theta), ("rate", omega), ("ie", ie_now), ("quad", quad),
                           ("quad_sat", quad_sat), ("torque", torque), ("torque_sat", torque_sat), ("moment", moment)):
            rows[key][k] = value
        states.append(state)
        previous, previous_loads = state, loads
        if abs(theta - target[k]) > settings.max_tracking_error_rad:
            worst = int(np.argmax(np.abs(state.residual)))
            secondary = ", ".join(f"{c} {v:.4g}" for c, v in zip(knee.secondary, state.q))
            raise SimulationDiverged(
                f"the load-controlled simulation diverged at t = {t:.3f} s: flexion {np.rad2deg(theta):.1f} deg, "
                f"target {np.rad2deg(target[k]):.1f} deg (more than {np.rad2deg(settings.max_tracking_error_rad):g} "
                f"deg apart; quadriceps {quad:.0f} N{' at its limit' if quad_sat else ''}); last state: {secondary}; "
                f"largest residual {state.residual[worst]:.3g} on {knee.secondary[worst]}", float(t), state)
        if k + 1 < n:                                      # semi-implicit Euler to the next time
            h = time_s[k + 1] - t
            omega += h * (moment - settings.damping_nm_s * omega) / inertia
            theta += h * omega
        seconds.append(time.perf_counter() - start)
        log.debug("t %.3f s: flexion %.2f deg (target %.2f), quadriceps %.0f N, IE torque %.2f N m", t,
                  np.rad2deg(rows["flexion"][k]), np.rad2deg(target[k]), quad, torque)
    return LoadControlledResult(time_s, rows["flexion"], rows["rate"], target, rows["ie"], target_ie, rows["quad"],
                                rows["quad_sat"].astype(bool), rows["torque"], rows["torque_sat"].astype(bool),
                                rows["moment"], states, seconds)
