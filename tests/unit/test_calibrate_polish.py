"""The calibration's Levenberg-Marquardt polish on an analytic least-squares problem."""

import numpy as np
import pytest

from kneeflow.calibrate.design import polish
from kneeflow.calibrate.parameters import Parameter


def _parameters():
    return [Parameter(bundle="a", property="reference_strain", lower=-0.1, upper=0.1,
                      nominal=0.0, sd=0.02),
            Parameter(bundle="b", property="reference_strain", lower=-0.1, upper=0.1,
                      nominal=0.0, sd=0.02)]


def _model(values):
    """Residuals of a mildly nonlinear model against data made at (0.03, -0.05)."""
    a, b = values["a.reference_strain"], values["b.reference_strain"]
    t = np.linspace(0, 1, 20)
    model = a * t + b * t ** 2 + 5 * a * b * t
    data = 0.03 * t - 0.05 * t ** 2 + 5 * 0.03 * -0.05 * t
    r = model - data
    return {"objective": float(np.sqrt(np.mean(r ** 2))), "residuals": r / np.sqrt(len(r))}


def test_polish_converges_from_a_nearby_point_and_records_every_evaluation():
    evaluations = polish(_model, _parameters(), {"a.reference_strain": 0.0, "b.reference_strain": 0.0}, 6)
    assert all(e.phase == "polish" and e.ok for e in evaluations)
    assert all("residuals" not in e.result for e in evaluations)        # rows stay scalar (doe.csv)
    best = min(evaluations, key=lambda e: e.result["objective"])
    assert best.values["a.reference_strain"] == pytest.approx(0.03, abs=1e-4)
    assert best.values["b.reference_strain"] == pytest.approx(-0.05, abs=1e-4)
    # the first evaluation re-runs the start; each step costs its Jacobian (2) and two trial steps
    assert len(evaluations) <= 1 + 6 * 4


def test_polish_stays_within_the_bounds():
    from dataclasses import replace

    parameters = _parameters()
    parameters[0] = replace(parameters[0], upper=0.02)   # the optimum's a = 0.03 is outside
    evaluations = polish(_model, parameters, {"a.reference_strain": 0.0, "b.reference_strain": 0.0}, 6)
    assert all(e.values["a.reference_strain"] <= 0.02 for e in evaluations)
    best = min(evaluations, key=lambda e: e.result["objective"])
    assert best.values["a.reference_strain"] == pytest.approx(0.02, abs=1e-4)


def test_a_failed_polish_point_is_recorded_and_the_polish_goes_on():
    def model(values):
        if values["a.reference_strain"] > 0.025:       # the optimum's a = 0.03 cannot be simulated
            raise RuntimeError("knee equilibrium did not converge")
        return _model(values)

    evaluations = polish(model, _parameters(), {"a.reference_strain": 0.0, "b.reference_strain": 0.0}, 6)
    failed = [e for e in evaluations if not e.ok]
    assert failed and all("did not converge" in e.error for e in failed)
    best = min((e for e in evaluations if e.ok), key=lambda e: e.result["objective"])
    assert best.result["objective"] < _model({"a.reference_strain": 0.0, "b.reference_strain": 0.0})["objective"] / 3


def _two_basins(values):
    """Residuals with a global minimum at a = +0.05 (objective 0) and a secondary one at a = -0.05."""
    a, b = values["a.reference_strain"], values["b.reference_strain"]
    r = np.array([100.0 * (a * a - 0.05 ** 2), 0.3 * (a - 0.05), b - 0.01])
    return {"objective": float(np.sqrt(np.mean(r ** 2))), "residuals": r / np.sqrt(len(r))}


def _evaluated(points):
    from kneeflow.calibrate.design import Evaluation

    out = []
    for a, b in points:
        values = {"a.reference_strain": a, "b.reference_strain": b}
        out.append(Evaluation(values, "design", {"objective": _two_basins(values)["objective"]}, None, 0.0))
    return out


def test_distinct_best_takes_the_best_points_at_least_the_separation_apart():
    from kneeflow.calibrate.design import distinct_best

    # in sd units (0.02): the 2nd point is 0.5 sd from the best, the 3rd 3.25 sd
    design = _evaluated([(-0.045, 0.01), (-0.035, 0.01), (0.02, 0.01), (0.09, -0.09)])
    design.append(design[0].__class__({"a.reference_strain": 0.0, "b.reference_strain": 0.0}, "design", {},
                                      "did not converge", 0.0))                   # failed: never a start
    starts = distinct_best(design, _parameters(), 2)
    assert [s["a.reference_strain"] for s in starts] == [-0.045, 0.02]
    assert len(distinct_best(design, _parameters(), 10)) == 3


def test_a_multi_start_polish_finds_the_lower_basin_a_single_descent_misses():
    from kneeflow.calibrate.design import distinct_best

    design = _evaluated([(-0.045, 0.01), (-0.035, 0.01), (0.02, 0.01)])
    single = polish(_two_basins, _parameters(), distinct_best(design, _parameters(), 1), 6)
    best_single = min((e for e in single if e.ok), key=lambda e: e.result["objective"])
    assert best_single.values["a.reference_strain"] == pytest.approx(-0.05, abs=2e-3)     # the secondary minimum
    multi = polish(_two_basins, _parameters(), distinct_best(design, _parameters(), 2), 6)
    best_multi = min((e for e in multi if e.ok), key=lambda e: e.result["objective"])
    assert best_multi.values["a.reference_strain"] == pytest.approx(0.05, abs=1e-4)
    assert best_multi.values["b.reference_strain"] == pytest.approx(0.01, abs=1e-4)
    assert best_multi.result["objective"] < 0.02 * best_single.result["objective"]


def test_a_polish_step_moves_no_parameter_by_more_than_one_sd():
    from kneeflow.calibrate.design import POLISH_MAX_STEP_SD, POLISH_STEP_SD

    evaluations = polish(_two_basins, _parameters(), {"a.reference_strain": 0.0, "b.reference_strain": -0.08}, 3)
    start = np.array([0.0, -0.08])
    for e in evaluations[1:]:
        moved = np.abs(np.array([e.values["a.reference_strain"], e.values["b.reference_strain"]]) - start) / 0.02
        assert moved.max() <= max(POLISH_MAX_STEP_SD, POLISH_STEP_SD) * 3 + 1e-9
