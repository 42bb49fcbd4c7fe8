"""Recovery of known parameters (kneeflow.calibrate.recovery) and the demo trial's flexion schedule."""
import numpy as np
import pandas as pd
import pytest

from kneeflow.calibrate.recovery import calibration_recovery
from kneeflow.demo.knee_extension import extension_flexion
from kneeflow.errors import InputError
from kneeflow.knee.model import contact_models
from kneeflow.ms.motion_io import write_storage

TRUTH = {"reference_strain": {"PCLal": 0.01, "LCL": 0.09},
         "trial": {"noise": {"translation_mm": 0.3, "rotation_deg": 0.3}, "frames": 18}}


def _calibrated(pcl, lcl, ap, ie):
    return {"parameters": {"PCLal.reference_strain": {"value": pcl, "nominal": -0.02, "sd": 0.02},
                           "LCL.reference_strain": {"value": lcl, "nominal": 0.06, "sd": 0.02},
                           "LCL.stiffness": {"value": 2400.0, "nominal": 2400.0, "sd": 500.0}},
            "rms": {"ap_rms_mm": ap, "ie_rms_deg": ie}, "dofs": ["ap", "ie"], "weights": {"ap": 1.0, "ie": 1.0}}


def _sensitivity(rows):
    return pd.DataFrame(rows, columns=["parameter", "step_sd", "value", "status", "delta_objective"])


def test_identifiable_parameters_and_the_fit_against_the_noise():
    # objective scatter: sqrt(2 * 0.3^2 / (2 * 18)) = 0.0707; identifiable above 2x = 0.1414
    sens = _sensitivity([["PCLal.reference_strain", -1, -0.005, "ok", 0.5],
                         ["PCLal.reference_strain", 1, 0.025, "ok", 0.2],
                         ["LCL.reference_strain", -1, 0.03, "ok", 0.05],
                         ["LCL.reference_strain", 1, 0.07, "ok", 0.14],
                         ["LCL.stiffness", 1, 2900.0, "failed", np.nan]])
    out = calibration_recovery(_calibrated(0.015, 0.05, 0.33, 0.40), sens, TRUTH)
    assert out["identifiability_rule"].startswith("a +-1 sd step raises the objective by >= 0.1414")
    pcl, lcl = out["parameters"]["PCLal.reference_strain"], out["parameters"]["LCL.reference_strain"]
    assert pcl["identifiable"] and pcl["recovered"] and pcl["error"] == pytest.approx(0.005)
    assert not lcl["identifiable"] and not lcl["recovered"]                  # 0.05 and 0.14 < 0.1414
    assert out["parameters"]["LCL.stiffness"]["true"] == 2400.0             # the truth keeps the atlas stiffness
    assert not out["parameters"]["LCL.stiffness"]["identifiable"]           # its only step failed
    assert out["identifiable"] == ["PCLal.reference_strain"] and out["identifiable_recovered"] is True
    assert out["fit"]["ap"]["ratio_to_noise"] == pytest.approx(1.1) and out["fit"]["ap"]["within_limit"]
    assert out["fit"]["ie"]["ratio_to_noise"] == pytest.approx(4 / 3) and not out["fit_within_limit"]


def test_a_step_clipped_to_the_calibrated_value_does_not_count():
    sens = _sensitivity([["PCLal.reference_strain", -1, 0.02, "ok", 0.9],
                         ["PCLal.reference_strain", 1, 0.04, "ok", 0.0]])
    out = calibration_recovery(_calibrated(0.04, 0.09, 0.3, 0.3), sens, TRUTH)
    assert out["parameters"]["PCLal.reference_strain"]["objective_rise_at_1sd"] == [0.9]
    assert out["parameters"]["PCLal.reference_strain"]["identifiable"]
    assert out["identifiable_recovered"] is False                            # error 0.03 > 0.02


def test_extension_flexion_resamples_the_movement_from_full_extension(tmp_path):
    t = np.linspace(0, 4, 401)
    q = np.deg2rad(45 + 45 * np.cos(np.pi * t / 2))              # 90 -> 0 (t = 2) -> 90
    path = write_storage(tmp_path / "truth.sto", t, ["knee_flex_r"], q[:, None])
    times, flexion = extension_flexion(path, 10.0)
    np.testing.assert_allclose(np.rad2deg(flexion), np.arange(0, 91, 10), atol=1e-9)
    assert times[0] == pytest.approx(2.0, abs=0.01) and np.all(np.diff(times) > 0)
    expected = 2 + 2 / np.pi * np.arccos(1 - np.arange(0, 91, 10) / 45.0)
    np.testing.assert_allclose(times, expected, atol=0.02)


def test_contact_models_per_pair():
    pairs = ["knee_contact", "pf_contact"]
    assert contact_models("fe", pairs) == {"knee_contact": "fe", "pf_contact": "fe"}
    assert contact_models({"knee_contact": "fe", "default": "ef"}, pairs) == {"knee_contact": "fe", "pf_contact": "ef"}
    with pytest.raises(InputError, match="unknown pair"):
        contact_models({"tf_contact": "fe"}, pairs)
    with pytest.raises(InputError, match="'ef', 'fe' or 'none'"):
        contact_models("abaqus", pairs)
