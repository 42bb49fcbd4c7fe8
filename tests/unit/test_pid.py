"""PID controllers (kneeflow.predict.controllers) against analytic plants."""
import numpy as np
import pytest

from kneeflow.predict.controllers import PIDController, PIDGains


def _first_order(controller, target, tau=0.5, gain=2.0, dt=0.001, t_end=5.0):
    """x' = (gain u - x) / tau, integrated by explicit Euler; returns x(t) and u(t)."""
    x, xs, us = 0.0, [], []
    for _ in range(int(t_end / dt)):
        u, _ = controller.update(target, x, dt)
        x += dt * (gain * u - x) / tau
        xs.append(x)
        us.append(u)
    return np.array(xs), np.array(us)


def test_proportional_only_leaves_the_analytic_steady_state_error():
    # closed loop x_ss = K kp / (1 + K kp) r
    xs, _ = _first_order(PIDController(PIDGains(kp=4.0)), target=1.0)
    assert xs[-1] == pytest.approx(8.0 / 9.0, rel=1e-4)


def test_integral_action_removes_the_steady_state_error():
    xs, _ = _first_order(PIDController(PIDGains(kp=4.0, ki=8.0)), target=1.0, t_end=10.0)
    assert xs[-1] == pytest.approx(1.0, abs=1e-4)


def test_saturation_and_anti_windup():
    # the output cannot exceed 0.3, so x can reach at most 0.6: no integral windup while saturated
    pid = PIDController(PIDGains(kp=4.0, ki=8.0), lower=0.0, upper=0.3)
    xs, us = _first_order(pid, target=1.0, t_end=5.0)
    assert us.max() == pytest.approx(0.3) and xs[-1] == pytest.approx(0.6, rel=1e-3)
    assert pid.integral < 1.0                      # frozen once saturated (windup would be ~5)
    # on a target it can reach, the unwound controller leaves saturation at once
    xs2, us2 = _first_order(pid, target=0.2, t_end=3.0)
    assert xs2[-1] == pytest.approx(0.2, abs=1e-3) and us2[-1] < 0.3


def test_derivative_acts_on_the_measurement_only():
    pid = PIDController(PIDGains(kp=0.0, kd=1.0))
    pid.update(0.0, 0.0, 0.01)
    out, _ = pid.update(5.0, 0.0, 0.01)           # target step, measurement still: no kick
    assert out == 0.0
    out, _ = pid.update(5.0, 0.1, 0.01)           # measurement rises 10 /s: derivative -10
    assert out == pytest.approx(-10.0)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="kp"):
        PIDGains(kp=-1.0)
    with pytest.raises(ValueError, match="lower < upper"):
        PIDController(PIDGains(1.0), lower=1.0, upper=0.0)
    with pytest.raises(ValueError, match="time step"):
        PIDController(PIDGains(1.0)).update(0.0, 0.0, 0.0)


def test_reverse_acting_output_lowers_the_measurement():
    # plant x' = -u (more output, lower x): a reverse-acting PI drives x to the target from above
    pid, x, dt = PIDController(PIDGains(kp=5.0, ki=5.0), reverse=True, lower=0.0), 1.0, 0.001
    for _ in range(10000):
        u, _ = pid.update(0.4, x, dt)
        x += dt * (-u + 0.5)             # a constant disturbance the integral must cancel
    assert x == pytest.approx(0.4, abs=1e-4) and u == pytest.approx(0.5, abs=1e-3)


def test_implicit_step_against_a_compliant_plant():
    # plant: m = c u (a rotational compliance, no dynamics); the implicit output line
    # u(m) = constant + s (r - m) meets it at m = c (constant + s r) / (1 + c s)
    pid = PIDController(PIDGains(kp=300.0, ki=1000.0), lower=-50.0, upper=50.0, bias=2.0)
    c, r, dt = 0.01, 0.1, 0.01
    s, constant = pid.implicit(dt)
    assert s == pytest.approx(300.0 + 1000.0 * dt) and constant == pytest.approx(2.0)
    m = c * (constant + s * r) / (1 + c * s)
    u, saturated = pid.commit(r, m, dt)
    assert u == pytest.approx(m / c) and not saturated
    assert pid.integral == pytest.approx((r - m) * dt)
    # repeated steps converge on the target (integral action), even with c s >> 1
    pid = PIDController(PIDGains(kp=3000.0, ki=30000.0), lower=-50.0, upper=50.0)
    m = 0.0
    for _ in range(200):
        s, constant = pid.implicit(dt)
        m = c * (constant + s * r) / (1 + c * s)
        pid.commit(r, m, dt)
    assert m == pytest.approx(r, abs=1e-6)


def test_implicit_step_saturates_and_holds_the_integral():
    pid = PIDController(PIDGains(kp=1000.0, ki=1000.0), lower=-5.0, upper=5.0)
    u, saturated = pid.commit(1.0, 0.0, 0.01)        # wants 1000 + 10: clipped
    assert u == 5.0 and saturated and pid.integral == 0.0


def test_derivative_on_the_error_ignores_a_followed_ramp():
    on_error = PIDController(PIDGains(kp=0.0, kd=1.0), derivative_on="error")
    on_measurement = PIDController(PIDGains(kp=0.0, kd=1.0))
    for k in range(5):                               # the measurement follows a ramp target exactly
        u_error, _ = on_error.update(0.1 * k, 0.1 * k, 0.1)
        u_measurement, _ = on_measurement.update(0.1 * k, 0.1 * k, 0.1)
    assert u_error == pytest.approx(0.0) and u_measurement == pytest.approx(-1.0)
    with pytest.raises(ValueError, match="derivative_on"):
        PIDController(PIDGains(1.0), derivative_on="target")
