"""Design of experiments and Bayesian refinement on analytic objectives."""

import functools

import numpy as np
import pytest

from kneeflow.calibrate.design import (DesignFailed, best, check_failures, doe_table, evaluate_points,
                                       latin_hypercube, refine)
from kneeflow.calibrate.parameters import Parameter

PARAMS = [Parameter("ACLam", "stiffness", 1000.0, 5000.0, 3000.0, 500.0),
          Parameter("ACLam", "reference_strain", -0.1, 0.1, 0.0, 0.03)]
TRUTH = {"ACLam.stiffness": 3700.0, "ACLam.reference_strain": 0.035}


def bowl(values, fail_above=None):
    """A smooth bowl with its minimum at TRUTH (scaled to the bounds)."""
    x = (values["ACLam.stiffness"] - TRUTH["ACLam.stiffness"]) / 4000.0
    y = (values["ACLam.reference_strain"] - TRUTH["ACLam.reference_strain"]) / 0.2
    if fail_above is not None and values["ACLam.stiffness"] > fail_above:
        raise RuntimeError("knee equilibrium did not converge")
    return {"objective": 10 * (x * x + 2 * y * y), "ap_rms_mm": abs(x)}


def test_latin_hypercube_is_stratified_and_seeded():
    points = latin_hypercube(PARAMS, 16, seed=3)
    assert points.shape == (16, 2)
    for j, p in enumerate(PARAMS):
        bins = np.floor((points[:, j] - p.lower) / (p.upper - p.lower) * 16).astype(int)
        assert sorted(bins) == list(range(16))                       # one point per stratum
    np.testing.assert_array_equal(points, latin_hypercube(PARAMS, 16, seed=3))
    assert not np.array_equal(points, latin_hypercube(PARAMS, 16, seed=4))


def test_design_then_refinement_finds_the_minimum():
    design = evaluate_points(bowl, PARAMS, latin_hypercube(PARAMS, 12, seed=0), "design")
    refined = refine(bowl, PARAMS, design, n_calls=12, batch=2, seed=0)
    found = best(design + refined)
    assert found.result["objective"] < best(design).result["objective"]
    assert found.values["ACLam.stiffness"] == pytest.approx(TRUTH["ACLam.stiffness"], abs=300)
    assert found.values["ACLam.reference_strain"] == pytest.approx(TRUTH["ACLam.reference_strain"], abs=0.015)
    table = doe_table(design + refined)
    assert list(table["phase"]).count("refinement") == 12
    assert {"ACLam.stiffness", "objective", "ap_rms_mm", "wall_s", "status"} <= set(table.columns)


def test_failed_points_are_recorded_and_too_many_stop_the_design():
    fails = functools.partial(bowl, fail_above=4000.0)
    evaluations = evaluate_points(fails, PARAMS, latin_hypercube(PARAMS, 8, seed=1), "design", workers=2)
    table = doe_table(evaluations)
    failed = table[table["status"] == "failed"]
    assert len(failed) == 2 and failed["message"].str.contains("did not converge").all()
    check_failures(evaluations, max_failed_fraction=0.5)            # 2 of 8: the design goes on
    with pytest.raises(DesignFailed, match="2 of 8 evaluations failed"):
        check_failures(evaluations, max_failed_fraction=0.2)


@pytest.mark.parametrize("section, message", [
    ({"design_points": 1}, r"calibration\.design_points: expected an integer >= 2"),
    ({"desing_points": 8}, r"calibration config: desing_points"),
    ({"max_failed_fraction": 1.5}, r"calibration\.max_failed_fraction"),
    ({"measurement_noise": {"ap": -0.3}}, r"calibration\.measurement_noise\.ap: expected a number in \[0, 100\]"),
    ({"measurement_noise": {"flexion": 0.3}}, r"calibration\.measurement_noise\.flexion: expected one of ap"),
    ({"measurement_noise": 0.3}, r"calibration\.measurement_noise: expected a mapping"),
])
def test_calibration_settings_are_checked(section, message):
    from kneeflow.calibrate.stage import settings_from_config
    from kneeflow.errors import InputError

    with pytest.raises(InputError, match=message):
        settings_from_config(section)


def test_measurement_noise_reaches_the_settings():
    from kneeflow.calibrate.stage import settings_from_config

    assert settings_from_config({"measurement_noise": {"ap": 0.3, "ie": 1}}).measurement_noise == {"ap": 0.3, "ie": 1.0}
    assert settings_from_config({}).measurement_noise == {}


def test_design_chunks_round_trip_in_design_order_and_reject_stale_tables(tmp_path):
    """The workflow's design jobs: each evaluates every chunks-th point; the calibrate job reads
    them back in design order, and a table from other bounds is refused."""
    from kneeflow.calibrate.calibrate import CalibrationSettings
    from kneeflow.calibrate.stage import read_design_chunks
    from kneeflow.errors import InputError

    settings = CalibrationSettings(design_points=7, seed=2)
    points = latin_hypercube(PARAMS, 7, seed=2)
    fail = functools.partial(bowl, fail_above=4500.0)
    paths = []
    for chunk in range(3):
        table = doe_table(evaluate_points(fail, PARAMS, points[chunk::3], "design"))
        table["evaluation"] = chunk + 3 * np.arange(len(table))
        paths.append(tmp_path / f"chunk_{chunk}.csv")
        table.to_csv(paths[-1], index=False, float_format="%.17g")
    evaluations = read_design_chunks(paths, PARAMS, settings)
    direct = evaluate_points(fail, PARAMS, points, "design")
    assert [e.values for e in evaluations] == [e.values for e in direct]
    assert [e.ok for e in evaluations] == [e.ok for e in direct] and not all(e.ok for e in direct)
    assert [e.result.get("objective") for e in evaluations] == [e.result.get("objective") for e in direct]
    assert all("did not converge" in e.error for e in evaluations if not e.ok)
    with pytest.raises(InputError, match="stale"):
        read_design_chunks(paths, PARAMS, CalibrationSettings(design_points=7, seed=3))
    with pytest.raises(InputError, match="design points"):
        read_design_chunks(paths[:2], PARAMS, settings)
