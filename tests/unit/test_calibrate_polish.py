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
