"""Recovery of known parameters (kneeflow.calibrate.recovery) and the demo trial's flexion schedule."""
import numpy as np
import pandas as pd
import pytest

from kneeflow.calibrate.recovery import calibration_recovery
from kneeflow.demo.knee_extension import extension_flexion
from kneeflow.errors import InputError
from kneeflow.knee.model import contact_models, named_contact_pairs
from kneeflow.ms.motion_io import write_storage

TRUTH = {"reference_strain": {"PCLal": 0.01, "LCL": 0.09},
         "trial": {"noise": {"translation_mm": 0.3, "rotation_deg": 0.3}, "frames": 18}}


def _calibrated(pcl, lcl, ap, ie):
    return {"parameters": {"PCLal.reference_strain": {"value": pcl, "nominal": -0.02, "sd": 0.02, "lower": -0.08,
                                                      "upper": 0.04},
                           "LCL.reference_strain": {"value": lcl, "nominal": 0.06, "sd": 0.02},
                           "LCL.stiffness": {"value": 2400.0, "nominal": 2400.0, "sd": 500.0}},
            "rms": {"ap_rms_mm": ap, "ie_rms_deg": ie}, "dofs": ["ap", "ie"], "weights": {"ap": 1.0, "ie": 1.0}}


def _sensitivity(rows):
    return pd.DataFrame(rows, columns=["parameter", "step_sd", "value", "status", "delta_objective"])


def _identifiability(rows):
    table = pd.DataFrame(rows, columns=["parameter", "identifiable", "half_width_95", "standard_error",
                                        "standard_error_alone", "strongest_correlation", "correlated_with"])
    table["within_sd"] = 1.0
    return table


def test_recovery_follows_the_calibrations_identifiability_and_reports_the_fit_against_the_noise():
    sens = _sensitivity([["PCLal.reference_strain", -1, -0.005, "ok", 0.5],
                         ["PCLal.reference_strain", 1, 0.025, "ok", 0.2],
                         ["LCL.reference_strain", -1, 0.03, "ok", 0.05],
                         ["LCL.reference_strain", 1, 0.07, "ok", 0.14],
                         ["LCL.stiffness", 1, 2900.0, "failed", np.nan]])
    ident = _identifiability([["PCLal.reference_strain", True, 0.008, 0.004, 0.003, -0.6, "LCL.reference_strain"],
                              ["LCL.reference_strain", False, 0.05, 0.025, 0.004, -0.6, "PCLal.reference_strain"],
                              ["LCL.stiffness", False, np.inf, np.inf, np.inf, np.nan, np.nan]])
    out = calibration_recovery(_calibrated(0.015, 0.05, 0.33, 0.40), sens, ident, TRUTH)
    assert "95 % half-width" in out["identifiability_rule"] and "1.0" in out["identifiability_rule"]
    pcl, lcl = out["parameters"]["PCLal.reference_strain"], out["parameters"]["LCL.reference_strain"]
    assert pcl["identifiable"] and pcl["recovered"] and pcl["error"] == pytest.approx(0.005)
    assert pcl["objective_rise_at_1sd"] == [0.5, 0.2] and pcl["correlated_with"] == "LCL.reference_strain"
    assert not lcl["identifiable"] and not lcl["recovered"] and lcl["error_within_half_width"]   # 0.04 <= 0.05
    assert (pcl["lower"], pcl["upper"]) == (-0.08, 0.04) and lcl["lower"] is None     # bounds, when recorded
    assert out["parameters"]["LCL.stiffness"]["true"] == 2400.0             # the truth keeps the atlas stiffness
    assert not out["parameters"]["LCL.stiffness"]["identifiable"]
    assert out["identifiable"] == ["PCLal.reference_strain"] and out["identifiable_recovered"] is True
    assert out["fit"]["ap"]["ratio_to_noise"] == pytest.approx(1.1) and out["fit"]["ap"]["within_limit"]
    assert out["fit"]["ie"]["ratio_to_noise"] == pytest.approx(4 / 3) and not out["fit_within_limit"]


def test_an_identifiable_parameter_outside_the_tolerance_fails_the_recovery():
    sens = _sensitivity([["PCLal.reference_strain", -1, 0.02, "ok", 0.9]])
    ident = _identifiability([["PCLal.reference_strain", True, 0.01, 0.005, 0.005, np.nan, np.nan],
                              ["LCL.reference_strain", False, 0.1, 0.05, 0.01, np.nan, np.nan],
                              ["LCL.stiffness", False, np.inf, np.inf, np.inf, np.nan, np.nan]])
    out = calibration_recovery(_calibrated(0.04, 0.09, 0.3, 0.3), sens, ident, TRUTH)
    assert out["identifiable_recovered"] is False                            # error 0.03 > 0.02
    with pytest.raises(InputError, match="a row per calibrated parameter"):
        calibration_recovery(_calibrated(0.04, 0.09, 0.3, 0.3), sens, ident.iloc[:1], TRUTH)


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


def test_contact_models_by_role_any_pair_names():
    """The default {tibiofemoral: fe, patellofemoral: ef} applies to DM's knee_contact and to
    Lenhart's tf_contact alike; a pair's own entry wins over its role's, the role's over default."""
    roles = {"tf_contact": "tibiofemoral", "pf_contact": "patellofemoral"}
    by_role = {"tibiofemoral": "fe", "patellofemoral": "ef"}
    assert contact_models(by_role, ["tf_contact", "pf_contact"], roles=roles) == {"tf_contact": "fe", "pf_contact": "ef"}
    assert contact_models({**by_role, "tf_contact": "none"}, ["tf_contact", "pf_contact"], roles=roles)["tf_contact"] == "none"
    assert contact_models({"tibiofemoral": "fe", "default": "none"}, ["tf_contact", "other"],
                          roles={"tf_contact": "tibiofemoral"}) == {"tf_contact": "fe", "other": "none"}


def test_named_contact_pairs_are_the_strict_ones():
    """A pair named for itself, or one model for all, is the caller's choice; a role's or the
    default entry is a preference (finite elements fall back where no solid carries the surface)."""
    pairs = ["tf_contact", "pf_contact"]
    assert named_contact_pairs("fe", pairs) == set(pairs)
    assert named_contact_pairs({"tibiofemoral": "fe", "patellofemoral": "ef"}, pairs) == set()
    assert named_contact_pairs({"tf_contact": "fe", "default": "ef"}, pairs) == {"tf_contact"}
    assert named_contact_pairs((("default", "fe"), ("pf_contact", "ef")), pairs) == {"pf_contact"}  # a KneeSpec's


def test_identifiable_combinations_are_recovered_against_the_truth_in_sd():
    """Combination 1 = 0.6 PCLal/sd + 0.8 LCL/sd: errors +0.005 and -0.005 give -0.05 sd, i.e.
    -0.001 in reference strain (x the largest sd it weighs, 0.02): recovered. Combination 2 is not
    identifiable and does not count; a combination naming an unknown parameter is an error."""
    sens = _sensitivity([["PCLal.reference_strain", 1, 0.035, "ok", 0.5]])
    ident = _identifiability([["PCLal.reference_strain", False, 0.03, 0.015, 0.003, -0.9, "LCL.reference_strain"],
                              ["LCL.reference_strain", False, 0.05, 0.025, 0.004, -0.9, "PCLal.reference_strain"],
                              ["LCL.stiffness", False, np.inf, np.inf, np.inf, np.nan, np.nan]])
    combos = pd.DataFrame([[1, 0.5, True, "", 0.6, 0.8, 0.0], [2, 3.0, False, "", 0.8, -0.6, 0.0],
                           [3, 0.2, False, "weighs LCL.stiffness (at its bound)", 0.0, 0.0, 1.0]],
                          columns=["combination", "half_width_95_sd", "identifiable", "note",
                                   "PCLal.reference_strain", "LCL.reference_strain", "LCL.stiffness"])
    out = calibration_recovery(_calibrated(0.015, 0.085, 0.3, 0.3), sens, ident, TRUTH, combinations=combos)
    assert out["identifiable"] == [] and out["identifiable_recovered"] is None
    first, second, third = out["combinations"]
    assert first["error_sd"] == pytest.approx(-0.05) and first["error"] == pytest.approx(-0.001)
    assert first["recovered"] and first["error_within_half_width"]
    assert second["error_sd"] == pytest.approx(0.35) and not second["identifiable"]
    assert third["error_sd"] == pytest.approx(0.0) and "at its bound" in third["note"]
    assert out["identifiable_combinations"] == [1] and out["identifiable_combinations_recovered"] is True
    far = calibration_recovery(_calibrated(0.015, 0.05, 0.3, 0.3), sens, ident, TRUTH, combinations=combos)
    assert far["combinations"][0]["error"] == pytest.approx(-0.029) and far["identifiable_combinations_recovered"] is False
    assert calibration_recovery(_calibrated(0.015, 0.085, 0.3, 0.3), sens, ident, TRUTH)["combinations"] == []
    with pytest.raises(InputError, match="MCLs"):
        calibration_recovery(_calibrated(0.015, 0.085, 0.3, 0.3), sens, ident, TRUTH,
                             combinations=combos.rename(columns={"LCL.stiffness": "MCLs.stiffness"}))
