"""Coordinate springs/dampers (``SpringGeneralizedForce``) in the static-optimisation equations,
as OpenSim's StaticOptimization keeps them (its ID has no model forces)."""

import numpy as np
import pytest

from kneeflow.errors import InputError
from kneeflow.ms.osim import ForceRecord
from kneeflow.ms.static_optimization import coordinate_spring_forces, solve_static_optimization


def _spring(name, coord, k=0.0, rest=0.0, c=0.0, applies=True):
    return ForceRecord(name=name, type="SpringGeneralizedForce",
                       properties={"appliesForce": applies, "coordinate": coord, "stiffness": k,
                                   "rest_length": rest, "viscosity": c})


def test_spring_generalized_forces_match_opensim_formula():
    forces = {
        "damper": _spring("damper", "knee", c=0.1),
        "spring": _spring("spring", "hip", k=20.0, rest=0.1, c=2.0),
        "off": _spring("off", "hip", k=1e6, applies=False),
        "locked": _spring("locked", "pf_ty", c=50.0),            # not an SO coordinate
        "act": ForceRecord("act", "CoordinateActuator", {"coordinate": "knee"}),
    }
    q = np.array([[0.3, -0.5], [0.2, 0.0]])
    qd = np.array([[1.0, 6.0], [-2.0, 0.5]])
    f = coordinate_spring_forces(forces, ["hip", "knee"], q, qd)
    expected = np.array([[-20.0 * 0.2 - 2.0, -0.6], [-20.0 * 0.1 + 4.0, -0.05]])
    np.testing.assert_allclose(f, expected, rtol=1e-14)
    with pytest.raises(InputError):
        coordinate_spring_forces(forces, ["hip"], q, qd)
    with pytest.raises(InputError):
        coordinate_spring_forces({"bad": _spring("bad", "hip", c=float("nan"))}, ["hip", "knee"], q, qd)


def test_damper_moment_is_taken_by_the_muscles():
    # one coordinate, one muscle of gain 100 N and arm 0.05 m; ID demands 2 N m while the joint
    # damper (c = 0.1, qdot = -5 rad/s) already supplies +0.5 N m: the muscle must give 1.5 N m
    arms = np.full((1, 1, 1), 0.05)
    gain = np.array([[100.0]])
    tau_id = np.array([[2.0]])
    damper = coordinate_spring_forces({"d": _spring("d", "knee", c=0.1)}, ["knee"], np.zeros((1, 1)),
                                      np.array([[-5.0]]))
    res = solve_static_optimization(arms, gain, np.zeros_like(gain), tau_id - damper)
    assert res.ok.all()
    np.testing.assert_allclose(res.activations[0, 0] * 100.0 * 0.05, 1.5, atol=1e-6)
