"""Passive joint moments: a model's passive fibre forces about its joints, and measured ones.

``passive_muscle_moments(model, q, coordinates)`` sums, over the model's muscles, the rigid-tendon
passive fibre force ``P`` (:meth:`~kneeflow.ms.muscle_model.RigidTendonMuscles.force_coefficients`,
N, along the tendon) times its moment arm ``r = -dL/dq`` (:func:`~kneeflow.ms.paths.moment_arms`,
m; about an independent coordinate it includes the motion of the coordinates coupled to it):
``M_c = sum_m r_mc P_m`` (N m), the generalized force the relaxed muscles apply. It is what the
static optimisation adds to the muscles' active forces.

``riener_edrich_passive_moments(hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg)``:
the passive elastic joint moments measured in ten healthy subjects, relaxed, by Riener & Edrich
(1999, J Biomech 32:539-544: their double-exponential model of hip, knee and ankle), with the
sign convention of this model (flexion and dorsiflexion positive, moments positive in the
direction of positive angle). Those moments include every passive structure (muscles, capsule,
ligaments, skin), so they bound the muscles' share from above. The knee's extension-limit term
``exp(2.220 - 1.50 K)`` (the capsule at full extension, gone by 3 deg) is returned separately and
not counted in ``knee_flexion_Nm``: no muscle model has a capsule to compare it with.

``passive_moment_qc(...)``: a trial's passive muscle moments against those measured at its angles
(the musculoskeletal stage's ``qc.json``, ``passive_muscle_moments``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .muscle_model import RigidTendonMuscles
from .paths import moment_arms, muscle_tendon_lengths

__all__ = ["RienerEdrichMoments", "riener_edrich_passive_moments", "passive_muscle_moments", "passive_moment_qc"]


@dataclass(frozen=True)
class RienerEdrichMoments:
    """Passive moments (N m) of Riener & Edrich (1999), flexion / dorsiflexion positive."""
    hip_flexion_Nm: np.ndarray
    knee_flexion_Nm: np.ndarray
    ankle_dorsiflexion_Nm: np.ndarray
    knee_extension_limit_Nm: np.ndarray


def riener_edrich_passive_moments(hip_flexion_deg, knee_flexion_deg, ankle_dorsiflexion_deg=0.0):
    """Riener & Edrich (1999) eqs. 3-5 (angles in degrees, moments in N m).

    Hip:   M_H = exp(1.4655 - 0.0034 K - 0.0750 H) - exp(1.3403 - 0.0226 K + 0.0305 H) + 8.072
    Knee:  M_K = exp(1.800 - 0.0352 K + 0.0217 H + 0.0460 A)
                 - exp(-3.971 + 0.0495 K - 0.0128 H + 0.0004 A) - 4.820   (+ exp(2.220 - 1.50 K))
    Ankle: M_A = exp(-7.9763 - 0.1949 A + 0.0008 K) - exp(2.1016 + 0.0843 A - 0.0176 K) + 1.792

    H hip flexion, K knee flexion, A ankle dorsiflexion (the paper gives the ankle as
    plantarflexion positive; its sign is turned here, as Miller et al. 2012, J Biomech 45:1433,
    used the model). Valid within the angles they measured; beyond them the exponentials
    extrapolate without data."""
    H = np.asarray(hip_flexion_deg, float)
    K = np.asarray(knee_flexion_deg, float)
    A = np.asarray(ankle_dorsiflexion_deg, float)
    hip = np.exp(1.4655 - 0.0034 * K - 0.0750 * H) - np.exp(1.3403 - 0.0226 * K + 0.0305 * H) + 8.072
    knee = (np.exp(1.800 - 0.0352 * K + 0.0217 * H + 0.0460 * A)
            - np.exp(-3.971 + 0.0495 * K - 0.0128 * H + 0.0004 * A) - 4.820)
    ankle = np.exp(-7.9763 - 0.1949 * A + 0.0008 * K) - np.exp(2.1016 + 0.0843 * A - 0.0176 * K) + 1.792
    return RienerEdrichMoments(hip, knee, ankle, np.exp(2.220 - 1.50 * K))


def passive_muscle_moments(model, q, coordinates, muscles=None) -> np.ndarray:
    """Passive muscle moments (n_frames, n_coordinates), N m (N for translations), at poses ``q``.

    ``q``: a dict of coordinate arrays (n_frames,) or scalars (missing coordinates at their
    defaults; couplers applied); ``coordinates``: the coordinate names to sum about;
    ``muscles``: a :class:`RigidTendonMuscles` of ``model.muscles`` to reuse (built if None).
    Zero fibre velocity (relaxed, static poses)."""
    lengths = np.atleast_2d(muscle_tendon_lengths(model, q))
    if muscles is None:
        muscles = RigidTendonMuscles(model.muscles, source=model.path)
    _, passive = muscles.force_coefficients(lengths, np.zeros_like(lengths))
    arms, _ = moment_arms(model, q, coordinate_names=list(coordinates))
    arms = np.asarray(arms).reshape(passive.shape[0], passive.shape[1], len(coordinates))
    return np.einsum("nm,nmc->nc", passive, arms)


#: the coordinates :func:`passive_moment_qc` compares, per side (OpenSim-JAM / this project's
#: names; flexion and dorsiflexion positive, as Riener & Edrich's angles here)
RIENER_EDRICH_COORDINATES = ("hip_flex", "knee_flex", "ankle_flex")


def passive_moment_qc(coordinate_names, q_rad, so_coordinates, passive_moments_Nm) -> dict:
    """The trial's passive muscle moments against Riener & Edrich (1999) at the same angles.

    ``coordinate_names`` / ``q_rad`` (n, len(coordinate_names)): the trial's coordinates;
    ``so_coordinates`` / ``passive_moments_Nm`` (n, len(so_coordinates)): the passive fibre
    forces' generalized forces about them. For each side whose ``hip_flex_<s>``, ``knee_flex_<s>``
    and ``ankle_flex_<s>`` are all among both: per joint the model's RMS and largest passive moment,
    the measured model's RMS at the trial's angles and the RMS difference (N m). Relaxed subjects'
    moments of every passive structure, so the comparison says whether the model's passive fibre
    forces are of the measured size, not what the muscles do in the trial. Empty when no side has
    the three coordinates."""
    out = {}
    for side in ("r", "l"):
        names = [f"{c}_{side}" for c in RIENER_EDRICH_COORDINATES]
        if not all(n in coordinate_names and n in so_coordinates for n in names):
            continue
        angles = [np.degrees(np.asarray(q_rad)[:, list(coordinate_names).index(n)]) for n in names]
        ref = riener_edrich_passive_moments(*angles)
        measured = (ref.hip_flexion_Nm, ref.knee_flexion_Nm, ref.ankle_dorsiflexion_Nm)
        for name, reference in zip(names, measured):
            model = np.asarray(passive_moments_Nm)[:, list(so_coordinates).index(name)]
            k = int(np.nanargmax(np.abs(model)))
            out[name] = {"model_rms_Nm": float(np.sqrt(np.nanmean(model ** 2))), "model_largest_Nm": float(model[k]),
                         "riener_edrich_rms_Nm": float(np.sqrt(np.nanmean(reference ** 2))),
                         "difference_rms_Nm": float(np.sqrt(np.nanmean((model - reference) ** 2)))}
    return out
