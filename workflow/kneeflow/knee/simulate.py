"""Knee simulations on a :class:`~kneeflow.knee.model.KneeModel`: passive flexion and laxity tests.

Each simulation is a sequence of quasi-static equilibria (:func:`~kneeflow.knee.equilibrium.solve_equilibrium`)
at prescribed flexion angles, warm-started from the previous frames (Lagrange extrapolation in
flexion through the last three), and returns a :class:`SimulationResult` with one row per frame.
A frame that converged far from the last one (:data:`PLAUSIBLE_SLOPE_ROTATION` and neighbours) is
re-approached from it in sub-steps, and the quasi-static path kept where the two differ (logged).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from .equilibrium import EquilibriumError, EquilibriumSettings, KneeLoads, KneeState, solve_equilibrium
from .model import KneeModel
from .validate import check_flexion_range

log = logging.getLogger("kneeflow.knee")


@dataclass
class SimulationResult:
    """Frames of a knee simulation: the states, labels (what was applied) and timings."""

    name: str
    states: list[KneeState] = field(default_factory=list)
    labels: list[dict] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)


def _solve_sequence(knee: KneeModel, name: str, flexions_rad, loads_per_frame, labels,
                    settings: EquilibriumSettings, q_start=None) -> SimulationResult:
    result = SimulationResult(name)
    previous: list[np.ndarray] = []
    n = len(flexions_rad)
    rotational = np.array([knee.osim.coordinates[c].motion_type == "rotational" for c in knee.secondary])
    jump_slope = np.where(rotational, JUMP_SLOPE_ROTATION, JUMP_SLOPE_TRANSLATION_M)
    plausible_slope = np.where(rotational, PLAUSIBLE_SLOPE_ROTATION, PLAUSIBLE_SLOPE_TRANSLATION_M)
    plausible_floor = np.where(rotational, PLAUSIBLE_FLOOR_RAD, PLAUSIBLE_FLOOR_M)
    for k, (flexion, loads, label) in enumerate(zip(flexions_rad, loads_per_frame, labels)):
        guess = _extrapolate([st.flexion_rad for st in result.states[-3:]], previous[-3:], flexion, jump_slope) \
            if previous else q_start
        start = time.perf_counter()
        frozen = result.states[-1].frozen_paths if result.states else None
        defects = [st.path_defect for st in result.states[-2:] if st.path_defect is not None]
        # the inherited paths' residual defect, extrapolated linearly over the last two frames
        defect = (2 * defects[1] - defects[0]) if len(defects) == 2 else (defects[0] if defects else None)
        try:
            state = solve_equilibrium(knee, flexion, guess, loads, settings, frozen_paths=frozen, path_defect=defect)
            if result.states and _implausible_step(state.q, result.states[-1].q,
                                                   flexion - result.states[-1].flexion_rad, plausible_slope,
                                                   plausible_floor):
                state = _continued(knee, name, k, result.states[-1], state, flexion, loads, settings, plausible_floor)
        except EquilibriumError:
            if guess is None or not previous:
                raise
            # extrapolation can overshoot at a contact or wrap change: continue from the last
            # solution in sub-steps of flexion, halved again where one fails (already the
            # quasi-static path: not checked again)
            state = _approach(knee, result.states[-1], flexion, loads, settings, depth=0)
        elapsed = time.perf_counter() - start
        previous.append(state.q)
        result.states.append(state)
        result.labels.append(label)
        result.seconds.append(elapsed)
        log.info("%s frame %d/%d (%s): %d iterations, %d path updates, %.3f s, max residual %.3g", name, k + 1,
                 n, ", ".join(f"{a}={b:g}" for a, b in label.items()), state.iterations, state.path_updates,
                 elapsed, float(np.max(np.abs(state.residual))))
    return result


def settle(knee: KneeModel, flexion_rad: float, loads: KneeLoads, settings: EquilibriumSettings | None = None,
           max_step_deg: float = 5.0) -> KneeState:
    """The equilibrium at ``flexion_rad`` reached from the model's default pose in flexion steps
    of at most ``max_step_deg`` under ``loads`` (the start of a trial; the steps are not reported)."""
    start = float(knee.osim.coordinates[knee.flexion].default_value)
    steps = max(int(np.ceil(abs(flexion_rad - start) / np.deg2rad(max_step_deg))), 1)
    ramp = np.linspace(start, flexion_rad, steps + 1)[1:]
    lead = _solve_sequence(knee, "settle", ramp, [loads] * len(ramp), [{}] * len(ramp),
                           settings or EquilibriumSettings())
    return lead.states[-1]


#: a solution path whose slope over flexion changes between the last two steps by more than three
#: times and by more than this (rad per rad of flexion: 3 deg per deg; m per rad: 2 mm per deg)
#: has jumped (e.g. DM's patella tilting by 6 deg within one degree of flexion at 87 deg): it is
#: not extrapolated through. Slopes below these are smooth motion.
JUMP_SLOPE_ROTATION = 3.0
JUMP_SLOPE_TRANSLATION_M = 0.002 / np.deg2rad(1.0)


def _extrapolate(flexions: list[float], solutions: list[np.ndarray], flexion: float,
                 jump_slope: np.ndarray | None = None) -> np.ndarray:
    """The secondary coordinates at ``flexion`` from the last solutions: Lagrange polynomial in
    flexion through the last (up to three) frames of distinct flexion (quadratic, linear, or the
    last solution), so that uneven steps and reversals of a measured trial extrapolate sensibly.

    ``jump_slope`` (per coordinate): where the slopes dq/dflexion of the last two steps differ by
    a factor above 3 and by more than this in some coordinate, the path jumped in one of those
    steps and a polynomial through it would overshoot (quadratically: twice the jump); the last
    solution is returned instead."""
    points: list[tuple[float, np.ndarray]] = []
    for f, q in zip(reversed(flexions), reversed(solutions)):
        if all(abs(f - g) > 1e-4 for g, _ in points):
            points.append((f, q))
    points = points[:3]
    if len(points) == 1 or all(abs(flexion - f) < 1e-9 for f, _ in points[:1]):
        return points[0][1].copy()
    if jump_slope is not None and len(points) == 3:
        (f0, q0), (f1, q1), (f2, q2) = points
        s1, s2 = np.abs((q0 - q1) / (f0 - f1)), np.abs((q1 - q2) / (f1 - f2))
        if np.any(np.maximum(s1, s2) > 3 * np.minimum(s1, s2) + jump_slope):
            return q0.copy()
    guess = np.zeros_like(points[0][1])
    for i, (fi, qi) in enumerate(points):
        weight = 1.0
        for j, (fj, _) in enumerate(points):
            if j != i:
                weight *= (flexion - fj) / (fi - fj)
        guess += weight * qi
    return guess


#: a converged frame whose secondary coordinates moved from the last frame's by more than this
#: slope times the flexion step plus this floor is re-approached from the last frame in sub-steps
#: (:func:`_continued`): 1 deg per deg of flexion + 1 deg, 1 mm per deg + 1 mm. Newton from the
#: last solution can land in a neighbouring well of a soft coordinate (the demo FE knee's internal
#: rotation: +9.7 deg at 5 deg of flexion, then back to -0.7 deg at 15 deg, with every frame
#: converged), which the quasi-static path, following its own well, does not visit.
PLAUSIBLE_SLOPE_ROTATION = 1.0
PLAUSIBLE_SLOPE_TRANSLATION_M = 0.001 / np.deg2rad(1.0)
PLAUSIBLE_FLOOR_RAD = np.deg2rad(1.0)
PLAUSIBLE_FLOOR_M = 0.001


def _implausible_step(q: np.ndarray, q_last: np.ndarray, step_rad: float, slope: np.ndarray,
                      floor: np.ndarray) -> bool:
    """Whether any secondary coordinate moved by more than ``slope |step| + floor``."""
    return bool(np.any(np.abs(q - q_last) > slope * abs(step_rad) + floor))


def _continued(knee: KneeModel, name: str, k: int, last: KneeState, direct: KneeState, flexion: float,
               loads: KneeLoads, settings: EquilibriumSettings, floor: np.ndarray) -> KneeState:
    """The frame reached from ``last`` in sub-steps (:func:`_approach`) instead of the ``direct``
    solve's far state, when the two differ (the quasi-static path stays in its well); ``direct``
    when they agree (a real snap: the sub-steps jump too) or the sub-steps fail."""
    try:
        stepped = _approach(knee, last, flexion, loads, settings, depth=0)
    except EquilibriumError:
        return direct
    moved = np.abs(direct.q - stepped.q)
    if not np.any(moved > floor):
        return direct
    worst = int(np.argmax(moved / floor))
    log.warning("%s frame %d: the direct solve jumped (%s %+.3g from the last frame); the sub-stepped path from "
                "the last frame stays %.3g from it: kept", name, k + 1, knee.secondary[worst],
                float(direct.q[worst] - last.q[worst]), float(stepped.q[worst] - last.q[worst]))
    return stepped


def _approach(knee: KneeModel, start: KneeState, flexion: float, loads: KneeLoads,
              settings: EquilibriumSettings, depth: int) -> KneeState:
    """Equilibrium at ``flexion`` reached from the solved ``start`` in four sub-steps, each split
    in two again (up to three levels) when it fails; the last failure is raised."""
    state = start
    for sub in np.linspace(start.flexion_rad, flexion, 5)[1:]:
        try:
            state = solve_equilibrium(knee, sub, state.q, loads, settings, frozen_paths=state.frozen_paths)
        except EquilibriumError:
            if depth >= 3:
                raise
            middle = solve_equilibrium(knee, 0.5 * (state.flexion_rad + sub), state.q, loads, settings,
                                       raise_on_failure=False, frozen_paths=state.frozen_paths)
            base = middle if middle.converged else state
            state = _approach(knee, base, sub, loads, settings, depth + 1)
    return state


def passive_flexion(knee: KneeModel, max_flexion_deg: float, step_deg: float = 2.0,
                    activation: float = 0.02, gravity: bool = True, min_flexion_deg: float = 0.0,
                    settings: EquilibriumSettings | None = None) -> SimulationResult:
    """Passive flexion from ``min_flexion_deg`` to ``max_flexion_deg`` in steps of ``step_deg``:
    every muscle of the knee at constant ``activation`` (rigid tendon), gravity on the tibia,
    patella and foot in the model's posture."""
    if not (0 < step_deg <= 30):
        raise ValueError(f"step_deg must be in (0, 30], got {step_deg}")
    if not (-20 <= min_flexion_deg < max_flexion_deg <= 160):
        raise ValueError(f"flexion range must lie within -20..160 deg, got {min_flexion_deg}..{max_flexion_deg}")
    angles = np.arange(min_flexion_deg, max_flexion_deg + 1e-9, step_deg)
    check_flexion_range(knee, np.deg2rad(angles))
    loads = KneeLoads(muscle_activation={m: activation for m in knee.muscles}, gravity=gravity)
    return _solve_sequence(knee, "passive_flexion", np.deg2rad(angles), [loads] * len(angles),
                           [{"flexion_deg": float(a)} for a in angles], settings or EquilibriumSettings())


#: Laxity tests: name -> (which load, unit). Forces in N on the tibia along the femoral GS axes
#: (anterior +X); torques in N m about them (varus +X for the right knee, internal +Y).
LAXITY_TESTS = {"anterior_drawer": ("force", 0, "N"), "varus_valgus": ("moment", 0, "N m"),
                "internal_external": ("moment", 1, "N m")}


def laxity_test(knee: KneeModel, test: str, flexion_deg: float, loads_sweep, activation: float = 0.02,
                gravity: bool = False, settings: EquilibriumSettings | None = None) -> SimulationResult:
    """A laxity test at ``flexion_deg``: the tibia loaded by each value of ``loads_sweep`` in turn
    (anterior drawer force in N, positive anterior; varus-valgus moment in N m, positive varus;
    internal-external moment in N m, positive internal), muscles at ``activation``."""
    if test not in LAXITY_TESTS:
        raise ValueError(f"unknown laxity test {test!r}; expected one of {', '.join(LAXITY_TESTS)}")
    kind, axis, unit = LAXITY_TESTS[test]
    check_flexion_range(knee, np.deg2rad(flexion_deg))
    sign = 1.0 if knee.side == "right" or test == "anterior_drawer" else -1.0
    frames, labels = [], []
    for value in loads_sweep:
        vec = np.zeros(3)
        vec[axis] = sign * float(value)
        frames.append(KneeLoads(muscle_activation={m: activation for m in knee.muscles}, gravity=gravity,
                                tibia_force_n=vec if kind == "force" else np.zeros(3),
                                tibia_moment_nm=vec if kind == "moment" else np.zeros(3)))
        labels.append({"flexion_deg": float(flexion_deg), f"{test}_{unit.replace(' ', '')}": float(value)})
    # solve the unloaded knee first, then sweep outward from it in both directions
    order = np.argsort(np.abs(np.asarray(loads_sweep, dtype=float)), kind="stable")
    settings = settings or EquilibriumSettings()
    base = solve_equilibrium(knee, np.deg2rad(flexion_deg), None,
                             KneeLoads(muscle_activation={m: activation for m in knee.muscles}, gravity=gravity),
                             settings)
    result = SimulationResult(f"{test}_{flexion_deg:g}deg")
    solved: dict[int, KneeState] = {}
    timings: dict[int, float] = {}
    for i in order:
        value = float(loads_sweep[i])
        # warm start from the solved load nearest to this one on the same side
        same = [j for j in solved if np.sign(float(loads_sweep[j])) == np.sign(value)]
        start_q = solved[min(same, key=lambda j: abs(float(loads_sweep[j]) - value))].q if same else base.q
        t0 = time.perf_counter()
        solved[i] = solve_equilibrium(knee, np.deg2rad(flexion_deg), start_q, frames[i], settings)
        timings[i] = time.perf_counter() - t0
    for i in range(len(frames)):
        result.states.append(solved[i])
        result.labels.append(labels[i])
        result.seconds.append(timings[i])
    return result
