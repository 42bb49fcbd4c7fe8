"""PID controllers of the load-controlled simulation (stage 4; DESIGN.md "Prediction").

Two controllers act on the knee: one sets the quadriceps tension (N) so that knee flexion
follows the measured flexion, one applies an internal-external torque (N m) so that the tibial
rotation follows the measured one (the published method: Smith et al. 2016, J Biomech Eng
138:021017, a PID on each tracked coordinate). Textbook parallel PID (Astrom & Murray 2008,
"Feedback Systems", ch. 10) with

* output limits (saturation, from config);
* anti-windup by conditional integration: the integral does not grow while the output is
  saturated in the direction the error pushes (Astrom & Murray sec. 10.4);
* the derivative on the measurement (no kick when the target steps) or, for a smooth moving
  target (a measured trajectory), on the error (``derivative_on="error"``: on the measurement,
  the derivative term brakes the very motion to be followed and the output lags it), low-passed
  with time constant ``derivative_filter_s`` (first order, backward Euler).

Units are the caller's: error in rad (or m), output in N (or N m); gains accordingly.

For a coordinate solved quasi-statically (no inertia: the tibial rotation), the controller acts
*implicitly* (:meth:`PIDController.implicit` then :meth:`PIDController.commit`): within the step
its output is the line ``constant + stiffness (target - measurement)`` of this step's
measurement, with stiffness kp + ki dt (backward Euler of the proportional and integral terms),
so that the solve sees the controller as a spring about the target instead of a torque computed
from the last step (which, against a compliant joint, is a fixed-point iteration that diverges
once kp exceeds the joint's own stiffness).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class PIDGains:
    """Proportional (output per unit error), integral (per unit error and second) and derivative
    (per unit error per second) gains."""

    kp: float
    ki: float = 0.0
    kd: float = 0.0

    def __post_init__(self):
        for name in ("kp", "ki", "kd"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"PID gain {name} must be finite and >= 0, got {value}")


@dataclass
class PIDController:
    """A PID (``reverse``: for an output that lowers the measurement, as quadriceps tension lowers
    knee flexion) with saturation ``[lower, upper]``, an offset ``bias`` (the output at zero error,
    e.g. a feed-forward estimate), conditional integration and a filtered derivative."""

    gains: PIDGains
    reverse: bool = False            # reverse acting: error = measurement - target (more output lowers it)
    lower: float = -np.inf
    upper: float = np.inf
    bias: float = 0.0
    derivative_filter_s: float = 0.0
    derivative_on: str = "measurement"   # or "error" (a smooth moving target)
    integral: float = 0.0
    _previous_measurement: float | None = field(default=None, repr=False)
    _previous_target: float | None = field(default=None, repr=False)
    _derivative: float = field(default=0.0, repr=False)

    def __post_init__(self):
        if not self.lower < self.upper:
            raise ValueError(f"PID limits need lower < upper, got [{self.lower}, {self.upper}]")
        if self.derivative_filter_s < 0:
            raise ValueError(f"derivative_filter_s must be >= 0, got {self.derivative_filter_s}")
        if self.derivative_on not in ("measurement", "error"):
            raise ValueError(f"derivative_on must be 'measurement' or 'error', got {self.derivative_on!r}")

    def reset(self) -> None:
        self.integral, self._previous_measurement, self._derivative = 0.0, None, 0.0
        self._previous_target = None

    def _advance_derivative(self, target: float, measurement: float, dt_s: float, sign: float) -> float:
        """The filtered d(error)/dt after this sample (the target held fixed unless on the error)."""
        rate = self._derivative
        if self._previous_measurement is not None:
            change = -(float(measurement) - self._previous_measurement)
            if self.derivative_on == "error" and self._previous_target is not None:
                change += float(target) - self._previous_target
            raw = sign * change / dt_s
            a = dt_s / (self.derivative_filter_s + dt_s)
            rate = self._derivative + a * (raw - self._derivative)
        self._previous_measurement, self._previous_target, self._derivative = float(measurement), float(target), rate
        return rate

    def update(self, target: float, measurement: float, dt_s: float) -> tuple[float, bool]:
        """The output for this step and whether it is saturated."""
        if not dt_s > 0:
            raise ValueError(f"PID time step must be > 0, got {dt_s}")
        sign = -1.0 if self.reverse else 1.0
        error = sign * (float(target) - float(measurement))
        rate = self._advance_derivative(target, measurement, dt_s, sign)
        g = self.gains
        trial_integral = self.integral + error * dt_s
        unclamped = self.bias + g.kp * error + g.ki * trial_integral + g.kd * rate
        output = float(np.clip(unclamped, self.lower, self.upper))
        saturated = output != unclamped
        # conditional integration: keep the integral unless saturation and error agree in sign
        if not (saturated and np.sign(unclamped - output) == np.sign(error)):
            self.integral = trial_integral
        return output, bool(saturated)

    def implicit(self, dt_s: float) -> tuple[float, float]:
        """(stiffness, constant) of this step's output as a function of its measurement m:
        output(m) = constant + stiffness * e(m), e = target - m (reversed: m - target); the
        derivative term from the measurements so far."""
        if not dt_s > 0:
            raise ValueError(f"PID time step must be > 0, got {dt_s}")
        g = self.gains
        return g.kp + g.ki * dt_s, self.bias + g.ki * self.integral + g.kd * self._derivative

    def commit(self, target: float, measurement: float, dt_s: float) -> tuple[float, bool]:
        """Close the implicit step at the solved ``measurement``: the output (clipped) and its
        saturation; the integral (conditional) and the filtered derivative advance."""
        sign = -1.0 if self.reverse else 1.0
        error = sign * (float(target) - float(measurement))
        stiffness, constant = self.implicit(dt_s)
        unclamped = constant + stiffness * error
        output = float(np.clip(unclamped, self.lower, self.upper))
        saturated = output != unclamped
        if not (saturated and np.sign(unclamped - output) == np.sign(error)):
            self.integral += error * dt_s
        self._advance_derivative(target, measurement, dt_s, sign)
        return output, bool(saturated)
