"""Prediction errors against a truth (kneeflow.predict.validation) on synthetic tables."""
import numpy as np
import pandas as pd
import pytest

from kneeflow.errors import InputError
from kneeflow.predict.validation import prediction_errors

T = np.linspace(0.0, 1.0, 101)


def _truth():
    kin = pd.DataFrame({"time_s": T, "tf_flexion_deg": 20 + 40 * T, "tf_internal_rotation_deg": np.zeros_like(T),
                        "tf_adduction_deg": np.zeros_like(T), "tf_anterior_translation_mm": 10 + T,
                        "tf_lateral_translation_mm": np.zeros_like(T), "tf_superior_translation_mm": -25 + 0 * T})
    forces = pd.DataFrame({"time_s": T, "knee_contact_total_N": 1000 + 1000 * np.sin(np.pi * T)})
    return kin, forces


def _prediction(ap_offset_mm=0.0, force_scale=1.0):
    kin = pd.DataFrame({"time_s": T[10:90], "tf_flexion_rad": np.deg2rad(20 + 40 * T[10:90]),
                        "tf_internal_rotation_rad": np.full(80, np.deg2rad(0.5)), "tf_adduction_rad": np.zeros(80),
                        "tf_anterior_translation_m": (10 + T[10:90] + ap_offset_mm) / 1e3,
                        "tf_lateral_translation_m": np.zeros(80), "tf_superior_translation_m": np.full(80, -0.025)})
    forces = pd.DataFrame({"time_s": T[10:90],
                           "knee_contact_total_N": force_scale * (1000 + 1000 * np.sin(np.pi * T[10:90]))})
    return kin, forces


def test_rms_per_dof_and_contact_against_the_peak():
    out = prediction_errors(*_prediction(ap_offset_mm=0.5), *_truth())
    assert out["frames"] == 80
    assert out["dofs"]["anterior"]["rms"] == pytest.approx(0.5, abs=1e-9)
    assert out["dofs"]["internal_rotation"]["rms"] == pytest.approx(0.5, abs=1e-9)
    assert out["dofs"]["flexion"]["rms"] == pytest.approx(0.0, abs=1e-9)
    assert out["secondary_within_limits"] and out["tracking_within_limits"]
    assert out["tf_contact"]["rms_of_peak"] == pytest.approx(0.0, abs=1e-12)
    far = prediction_errors(*_prediction(ap_offset_mm=1.5, force_scale=1.1), *_truth())
    assert not far["dofs"]["anterior"]["within_limit"] and not far["secondary_within_limits"]
    assert far["tf_contact"]["rms_of_peak"] > 0.05 and not far["tf_contact"]["within_limit"]


def test_a_prediction_outside_the_truths_time_is_refused():
    kin, forces = _prediction()
    kin["time_s"] += 5.0
    with pytest.raises(InputError, match="times within the truth"):
        prediction_errors(kin, forces, *_truth())
