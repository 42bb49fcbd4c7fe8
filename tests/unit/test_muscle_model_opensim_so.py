"""Muscle-model helpers that make the static optimisation match OpenSim 4.6's StaticOptimization:
activation bounds with OpenSim's per-type ``min_control`` default, and lengthening speeds from
moment arms (not from finite differences of the lengths).

OpenSim 4.6 facts used below (``opensim`` 4.6 Python package, not a project dependency):
``Millard2012EquilibriumMuscle().getMinControl()`` = 0.01, ``Thelen2003Muscle()`` 0.01,
``Millard2012AccelerationMuscle()`` 0.0; ``initSystem`` throws "Minimum control cannot be less
than minimum activation" for a Millard muscle with min_control 0 and minimum_activation 0.01.
"""

import numpy as np
import pytest

from kneeflow.errors import InputError
from kneeflow.ms.muscle_model import DEFAULT_MIN_CONTROL, activation_bounds, lengthening_speeds
from kneeflow.ms.osim import GeometryPath, Muscle


def _muscle(typ, props=None, name="m"):
    return Muscle(name=name, type=typ, max_isometric_force=1000.0, optimal_fiber_length=0.1,
                  tendon_slack_length=0.2, pennation_angle_at_optimal=0.0, max_contraction_velocity=10.0,
                  path=GeometryPath([], []), curves={}, properties=props or {})


def test_activation_bounds_follow_opensim_type_defaults():
    muscles = [
        _muscle("Millard2012EquilibriumMuscle", {"minimum_activation": 0.01}),   # no min_control
        _muscle("Thelen2003Muscle", {"minimum_activation": 0.01}),
        _muscle("Millard2012AccelerationMuscle"),
        _muscle("Millard2012EquilibriumMuscle", {"min_control": 0.05, "max_control": 0.9,
                                                 "minimum_activation": 0.01}),
    ]
    ab = activation_bounds(muscles)
    np.testing.assert_array_equal(ab, [[0.01, 1.0], [0.01, 1.0], [0.0, 1.0], [0.05, 0.9]])
    assert DEFAULT_MIN_CONTROL["Millard2012EquilibriumMuscle"] == 0.01
    # mapping input (OsimModel.muscles) works too
    assert activation_bounds({m.name + str(i): m for i, m in enumerate(muscles)}).shape == (4, 2)


def test_activation_bounds_reject_what_opensim_rejects():
    with pytest.raises(InputError, match="min_control"):
        activation_bounds([_muscle("Millard2012EquilibriumMuscle", {"min_control": 0.0,
                                                                    "minimum_activation": 0.01})])
    with pytest.raises(InputError, match="min_control"):
        activation_bounds([_muscle("Millard2012AccelerationMuscle", {"min_control": 0.5, "max_control": 0.2})])
    with pytest.raises(InputError):
        activation_bounds([_muscle("Millard2012AccelerationMuscle", {"min_control": "x"})])


def test_lengthening_speeds_equal_the_time_derivative_of_a_smooth_length():
    # l(q) = l0 - r0 q1 - 0.5 c q1^2 + 0.02 q2  ->  r = -dl/dq = (r0 + c q1, -0.02)
    t = np.linspace(0.0, 1.0, 2001)
    q = np.stack([np.sin(3 * t), 0.5 * t ** 2], axis=1)
    qd = np.stack([3 * np.cos(3 * t), t], axis=1)
    r0, c = 0.04, 0.01
    arms = np.zeros((len(t), 1, 2))
    arms[:, 0, 0] = r0 + c * q[:, 0]
    arms[:, 0, 1] = -0.02
    length = 0.3 - r0 * q[:, 0] - 0.5 * c * q[:, 0] ** 2 + 0.02 * q[:, 1]
    v = lengthening_speeds(arms, qd)
    fd = np.gradient(length, t)
    np.testing.assert_allclose(v[1:-1, 0], fd[1:-1], atol=2e-5)
    # a jump in the length (a wrap switching sides) leaves the speed untouched
    jumped = length + np.where(t > 0.5, 0.0125, 0.0)
    assert np.abs(np.gradient(jumped, t) - v[:, 0]).max() > 5.0
    with pytest.raises(InputError):
        lengthening_speeds(arms, qd[:, :1])
    with pytest.raises(InputError):
        lengthening_speeds(arms[:, :, 0], qd)
