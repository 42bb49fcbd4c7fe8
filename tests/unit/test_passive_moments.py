"""Passive joint moments: Riener & Edrich (1999) values, the moment sum, and the generic model."""
import math

import numpy as np
import pytest

from kneeflow.ms.generic_model import load_generic_model
from kneeflow.ms.muscle_model import RigidTendonMuscles
from kneeflow.ms.passive_moments import passive_moment_qc, passive_muscle_moments, riener_edrich_passive_moments
from kneeflow.ms.paths import muscle_tendon_lengths

COORDS = ["hip_flex_r", "knee_flex_r", "ankle_flex_r"]


@pytest.fixture(scope="module")
def model():
    return load_generic_model()


def _pose(h, k, a=0.0):
    h, k, a = np.broadcast_arrays(*(np.atleast_1d(np.asarray(x, float)) for x in (h, k, a)))
    return {"hip_flex_r": np.radians(h), "knee_flex_r": np.radians(k), "ankle_flex_r": np.radians(a)}


def test_riener_edrich_by_hand():
    # seated, hip and knee 90 deg, ankle neutral; the exponents worked out by hand
    m = riener_edrich_passive_moments(90.0, 90.0, 0.0)
    assert float(m.knee_flexion_Nm) == pytest.approx(math.exp(0.585) - math.exp(-0.668) - 4.820, abs=1e-9)
    assert float(m.hip_flexion_Nm) == pytest.approx(math.exp(-5.5905) - math.exp(2.0513) + 8.072, abs=1e-9)
    assert float(m.ankle_dorsiflexion_Nm) == pytest.approx(math.exp(-7.9043) - math.exp(0.5176) + 1.792, abs=1e-9)
    # long sitting: the hamstrings flex the knee and extend the hip, tens of N m
    m = riener_edrich_passive_moments(90.0, 0.0, 0.0)
    assert float(m.knee_flexion_Nm) == pytest.approx(math.exp(3.753) - math.exp(-5.123) - 4.820, abs=1e-9)
    assert float(m.hip_flexion_Nm) < -40.0
    assert float(m.knee_extension_limit_Nm) == pytest.approx(math.exp(2.220))
    assert float(riener_edrich_passive_moments(0, 10, 0).knee_extension_limit_Nm) < 1e-5


def test_passive_moment_is_minus_passive_force_times_length_change(model):
    # virtual work by central differences of the path lengths, independent of the moment-arm solver
    h, k, a = 40.0, 70.0, 5.0
    M = passive_muscle_moments(model, _pose(h, k, a), COORDS)[0]
    muscles = RigidTendonMuscles(model.muscles)
    L = muscle_tendon_lengths(model, _pose(h, k, a))
    _, P = muscles.force_coefficients(L, np.zeros_like(L))
    step = 1e-6
    for j, c in enumerate(COORDS):
        plus, minus = _pose(h, k, a), _pose(h, k, a)
        plus[c] = plus[c] + step
        minus[c] = minus[c] - step
        dL = (muscle_tendon_lengths(model, plus) - muscle_tendon_lengths(model, minus)) / (2 * step)
        assert M[j] == pytest.approx(-float(np.sum(P * dL)), rel=1e-4, abs=1e-3), c


def test_generic_model_passive_moments_near_riener_edrich(model):
    """The fitted passive curves (generic_lower_limb.yaml): Rajagopal's gave knee -100 N m at hip 0,
    knee 90 (measured -6) and +234 N m in long sitting (measured +38)."""
    H, K = np.meshgrid([0.0, 30.0, 60.0, 90.0], [0.0, 30.0, 60.0, 90.0, 110.0], indexing="ij")
    H, K = H.ravel(), K.ravel()
    M = passive_muscle_moments(model, _pose(H, K), COORDS)
    ref = riener_edrich_passive_moments(H, K, 0.0)
    for j, measured in enumerate([ref.hip_flexion_Nm, ref.knee_flexion_Nm, ref.ankle_dorsiflexion_Nm]):
        assert float(np.sqrt(np.mean((M[:, j] - measured) ** 2))) < 8.0, COORDS[j]
    seated = passive_muscle_moments(model, _pose(90.0, 90.0), COORDS)[0]
    assert abs(seated[0]) < 10.0 and abs(seated[1]) < 10.0
    long_sitting = passive_muscle_moments(model, _pose(90.0, 0.0), COORDS)[0]
    assert 20.0 < long_sitting[1] < 70.0 and -80.0 < long_sitting[0] < -30.0


def test_passive_moment_qc_compares_at_the_trial_angles():
    names = ["pelvis_tx", "hip_flex_r", "knee_flex_r", "ankle_flex_r"]
    angles = np.array([[0.0, 10.0, 20.0, 0.0], [0.0, 60.0, 90.0, 5.0]])
    q = np.radians(angles)
    ref = riener_edrich_passive_moments(angles[:, 1], angles[:, 2], angles[:, 3])
    so = ["hip_flex_r", "knee_flex_r", "ankle_flex_r"]
    measured = np.stack([ref.hip_flexion_Nm, ref.knee_flexion_Nm, ref.ankle_dorsiflexion_Nm], axis=1)
    qc = passive_moment_qc(names, q, so, measured + np.array([0.0, 3.0, 0.0]))
    assert set(qc) == {"hip_flex_r", "knee_flex_r", "ankle_flex_r"}           # no left side in the trial
    assert qc["hip_flex_r"]["difference_rms_Nm"] == pytest.approx(0.0, abs=1e-12)
    assert qc["knee_flex_r"]["difference_rms_Nm"] == pytest.approx(3.0)
    assert qc["knee_flex_r"]["riener_edrich_rms_Nm"] == pytest.approx(float(np.sqrt(np.mean(ref.knee_flexion_Nm ** 2))))
    assert passive_moment_qc(["hip_flexion_r", "knee_angle_r"], q[:, :2], so[:2], measured[:, :2]) == {}
