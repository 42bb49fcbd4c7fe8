"""A measured knee-extension trial simulated by the knee model, and its kinematic error.

:func:`simulate_trial` prescribes the measured flexion frame by frame and solves the secondary
coordinates by quasi-static equilibrium (:mod:`kneeflow.knee.equilibrium`) under the trial's loads:
muscle tensions per frame (the musculoskeletal stage's ``muscle_forces.csv``: ``time_s`` and
``<muscle>_N`` columns, interpolated linearly at the kinematics' times), a low activation for the
knee's muscles without a column, gravity in the trial's posture (the model's other coordinates,
e.g. a seated hip at 90 deg), an optional wrench on the tibia. :func:`kinematic_error` compares the
model's Grood & Suntay coordinates with the measured ones: RMS per degree of freedom (mm, deg)
and the weighted objective sum_d w_d RMS_d.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError
from ..knee.equilibrium import EquilibriumSettings, KneeLoads
from ..knee.simulate import SimulationResult, _solve_sequence
from ..knee.validate import check_flexion_range
from ..tables import read_time_table
from .measured import MeasuredKinematics


@dataclass
class TrialLoads:
    """Loads of a trial: muscle tensions (N) over ``time_s``; ``activation`` for the knee's muscles
    without a tension; gravity on or off; ``posture``: the model's other coordinates (rad, m);
    a constant tibial wrench (N, N m, femoral GS frame)."""

    time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    muscle_tension_n: dict[str, np.ndarray] = field(default_factory=dict)
    activation: float = 0.02
    gravity: bool = True
    posture: dict[str, float] = field(default_factory=dict)
    tibia_force_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tibia_moment_nm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    source: str = ""

    def at(self, time_s: float, muscles: list[str]) -> KneeLoads:
        """The knee's loads at one time (tensions interpolated, held beyond the table's ends)."""
        tension = {m: float(np.interp(time_s, self.time_s, v)) for m, v in self.muscle_tension_n.items()
                   if m in muscles}
        activation = {m: self.activation for m in muscles if m not in tension}
        return KneeLoads(muscle_tension_n=tension, muscle_activation=activation, gravity=self.gravity,
                         tibia_force_n=np.asarray(self.tibia_force_n, float),
                         tibia_moment_nm=np.asarray(self.tibia_moment_nm, float))


#: tensions (N) this far below zero are the round-off of a static-optimisation solution (the
#: musculoskeletal stage's own muscle_forces.csv holds values such as -7e-17 N) and read as zero
TENSION_ROUNDOFF_N = 1e-6


def read_muscle_forces(path: str | os.PathLike, **kwargs) -> TrialLoads:
    """Muscle tensions from a ``time_s``, ``<muscle>_N`` CSV (the musculoskeletal stage's
    ``muscle_forces.csv``); ``kwargs`` set the other :class:`TrialLoads` fields. Values within
    :data:`TENSION_ROUNDOFF_N` below zero read as zero. ``path`` may also be the stage's trial
    folder (``results/<subject>/ms/<trial>``, as ``kneeflow predict --loads`` takes): its
    ``muscle_forces.csv`` is read."""
    path = Path(path)
    if path.is_dir():
        path = path / "muscle_forces.csv"
    frame = read_time_table(path, "loads", "an existing muscle_forces.csv (time_s, <muscle>_N columns), "
                            "or the musculoskeletal stage's trial folder holding one")
    time_s = frame["time_s"].to_numpy(float)
    tension = {}
    for column in frame.columns:
        if not column.endswith("_N"):
            continue
        values = pd.to_numeric(frame[column], errors="coerce").to_numpy(float)
        bad = ~np.isfinite(values) | (values < -TENSION_ROUNDOFF_N)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise InputError(path, f"column {column}", "finite, non-negative muscle tensions (N)",
                             f"{frame[column].iloc[row]} at time {time_s[row]:g} s (row {row + 2}), "
                             f"{int(bad.sum())} such value(s)")
        tension[column[:-2]] = np.maximum(values, 0.0)
    if not tension:
        raise InputError(path, "muscle columns", "<muscle>_N columns of tensions (N)", "none")
    return TrialLoads(time_s=time_s, muscle_tension_n=tension, source=str(path), **kwargs)


def knee_in_posture(knee, posture: dict[str, float]):
    """``knee`` with the model's other coordinates (rad, m) set to a trial's ``posture`` (which
    orients gravity and sets the lengths of the muscles crossing other joints); ``knee`` itself
    when ``posture`` is empty. An unknown coordinate is an InputError."""
    if not posture:
        return knee
    unknown = sorted(set(posture) - set(knee.osim.coordinate_names))
    if unknown:
        raise InputError(knee.source, f"posture coordinates {', '.join(unknown)}",
                         "coordinates of the model (e.g. its hip flexion for a seated trial)")
    from dataclasses import replace
    return replace(knee, posture={**knee.posture, **posture}).finalize()


def simulate_trial(knee, measured: MeasuredKinematics, loads: TrialLoads | None = None,
                   settings: EquilibriumSettings | None = None, frames=None) -> SimulationResult:
    """Equilibrium at each measured flexion (``frames``: indices, default all) under ``loads``."""
    loads = loads or TrialLoads()
    frames = np.arange(measured.n_frames) if frames is None else np.asarray(frames, int)
    flexion = measured.flexion_rad[frames]
    try:
        check_flexion_range(knee, flexion)
    except InputError as exc:
        raise InputError(measured.source, "measured flexion", exc.expected, exc.found) from None
    knee = knee_in_posture(knee, loads.posture)
    per_frame = [loads.at(float(measured.time_s[k]), knee.muscles) for k in frames]
    labels = [{"time_s": float(measured.time_s[k]), "flexion_deg": float(np.rad2deg(measured.flexion_rad[k]))}
              for k in frames]
    settings = settings or EquilibriumSettings()
    # reach the first frame from the model's default pose in steps of at most 5 deg (not reported)
    start = float(knee.osim.coordinates[knee.flexion].default_value)
    steps = int(np.ceil(abs(flexion[0] - start) / np.deg2rad(5.0)))
    q_start = None
    if steps > 1:
        ramp = np.linspace(start, flexion[0], steps + 1)[:-1]
        lead = _solve_sequence(knee, "trial_start", ramp, [per_frame[0]] * len(ramp), [{}] * len(ramp), settings)
        q_start = lead.states[-1].q
    return _solve_sequence(knee, "trial", flexion, per_frame, labels, settings, q_start=q_start)


#: DOF name -> (Grood & Suntay column, reporting unit, scale from SI)
DOFS = {"ap": ("anterior_translation_m", "mm", 1e3), "ml": ("lateral_translation_m", "mm", 1e3),
        "si": ("superior_translation_m", "mm", 1e3), "ie": ("internal_rotation_rad", "deg", np.rad2deg(1.0)),
        "vv": ("adduction_rad", "deg", np.rad2deg(1.0))}


def model_kinematics(knee, result: SimulationResult) -> dict[str, np.ndarray]:
    """The model's tibiofemoral Grood & Suntay coordinates at the solved frames."""
    poses = {b: np.stack([s.poses[b] for s in result.states]) for b in result.states[0].poses}
    gs = knee.grood_suntay(poses)
    return {k[3:]: v for k, v in gs.items() if k.startswith("tf_")}


def kinematic_error(knee, result: SimulationResult, measured: MeasuredKinematics, frames=None,
                    dofs=("ap", "ie"), weights: dict | None = None, residuals: bool = False) -> dict:
    """RMS (mm, deg) per DOF of model minus measured over the frames, and the objective
    sum_d w_d RMS_d (weights per DOF, default 1 per mm and per deg). Offsets are not removed:
    the model and the measurement share the bone frames. With ``residuals``, also the vector
    [w_d (model - measured)_d / sqrt(n_frames)] over the DOFs (its squared norm is
    sum_d w_d^2 RMS_d^2: the least-squares form of the objective)."""
    frames = np.arange(measured.n_frames) if frames is None else np.asarray(frames, int)
    model = model_kinematics(knee, result)
    weights = {d: 1.0 for d in dofs} if weights is None else dict(weights)
    rms, parts = {}, []
    for d in dofs:
        if d not in DOFS:
            raise InputError(None, f"calibration.dofs: {d}", f"one of {', '.join(DOFS)}")
        column, unit, scale = DOFS[d]
        if column not in measured.tibiofemoral:
            raise InputError(measured.source, f"measured {column}", f"the measured {d.upper()} for the objective",
                             "not in the trial")
        diff = (model[column] - measured.tibiofemoral[column][frames]) * scale
        rms[f"{d}_rms_{unit}"] = float(np.sqrt(np.mean(diff ** 2)))
        parts.append(weights.get(d, 1.0) * diff / np.sqrt(len(diff)))
    objective = float(sum(weights.get(d, 1.0) * rms[f"{d}_rms_{DOFS[d][1]}"] for d in dofs))
    out = {"objective": objective, **rms}
    if residuals:
        out["residuals"] = np.concatenate(parts)
    return out
