"""Rigid-tendon Hill-type muscle forces from activation, vectorised over frames and muscles (SI).

With a rigid (inextensible) tendon the tendon force of muscle ``m`` in frame ``i`` is affine in
its activation,

    F_T[i, m] = a[i, m] * G[i, m] + P[i, m],
    G = F_max * f_AL(l~) * f_V(v~) * cos(phi)        (active gain, N, along the tendon)
    P = F_max * f_PE(l~) * cos(phi)                  (passive force, N, along the tendon)

which is the muscle model OpenSim's ``StaticOptimization`` uses with ``use_muscle_physiology``
true: ``StaticOptimizationTarget::prepareToOptimize`` takes each muscle's "optimal force" as
``Muscle::calcInextensibleTendonActiveFiberForce(s, 1.0)``, i.e. ``G`` above. (OpenSim's static
optimisation then applies ``a * G`` alone and ignores the passive fibre force; pass ``P = 0`` to
the static optimisation to reproduce that exactly.)

Fibre kinematics (``MuscleFixedWidthPennationModel``, the constant-thickness parallelogram model
shared by OpenSim's Millard and Thelen muscles): the parallelogram height ``h = l_opt sin(phi_opt)``
is constant, the fibre length along the tendon is ``l cos(phi) = l_MT - l_TS`` (rigid tendon), so

    l = sqrt(h^2 + (l_MT - l_TS)^2),   sin(phi) = h / l  (phi <= phi_max),
    dl/dt = v_MT cos(phi)                                  (exact: d(l cos phi)/dt = v_MT)

with ``phi_max`` the ``maximum_pennation_angle`` (default acos(0.1)), the minimum fibre length
``h / sin(phi_max)`` (1 % of ``l_opt`` for a muscle with ``phi_max = 0``) and, for the Millard
muscle, also ``min_norm_active_fiber_length * l_opt`` (``Millard2012EquilibriumMuscle::
extendFinalizeFromProperties``). A fibre at or below its minimum length generates no force (as in
``calcInextensibleTendonActiveFiberForce``). Normalised velocity ``v~ = dl/dt / (l_opt v_max)``
with ``v_max`` = ``max_contraction_velocity`` in optimal fibre lengths per second.

Curves
------
* **Millard 2012** (Millard, Uchida, Seth, Delp 2013, J Biomech Eng 135:021005; OpenSim 4.x
  ``ActiveForceLengthCurve``, ``ForceVelocityCurve``, ``FiberForceLengthCurve``): C2-continuous
  chains of quintic Bezier "corner" segments built from the curve parameters stored in the .osim
  exactly as ``SmoothSegmentedFunctionFactory`` (``createFiberActiveForceLengthCurve``,
  ``createFiberForceVelocityCurve``, ``createFiberForceLengthCurve``) and
  ``SegmentedQuinticBezierToolkit::calcQuinticBezierCornerControlPoints`` build them; linear
  extrapolation outside the Bezier domain with the end values and slopes, as
  ``SmoothSegmentedFunction::calcValue``. Simplification: OpenSim finds the Bezier parameter u(x)
  by Newton iteration from a cubic-spline initial guess; here u(x) is found by a safeguarded
  bisection + Newton iteration to machine precision, so values agree with OpenSim to ~1e-14 (checked
  against OpenSim 4.6 in the unit tests' reference numbers). As
  ``Millard2012EquilibriumMuscle::extendFinalizeFromProperties`` does, the active force-length
  floor and the force-velocity end slopes are adjusted to the muscle's configuration (see
  :func:`_millard_effective_curve_params`); ``Millard2012AccelerationMuscle`` uses the same curves
  unadjusted. Not modelled (OpenSim's static optimisation ignores them too): fibre damping, the
  compressive fibre/pennation curves, tendon elasticity.
  Rigid-tendon gains of Millard and Thelen muscles were checked against OpenSim 4.6's
  ``calcInextensibleTendonActiveFiberForce(s, 1)`` over 210 length/velocity/pennation cases
  (agreement 3e-10 N at F_max = 1000 N), with one documented exception, see
  ``opensim_millard_pennation_quirk`` in :class:`RigidTendonMuscles`.
* **Thelen 2003** (Thelen 2003, J Biomech Eng 125:70; OpenSim ``Thelen2003Muscle``): Gaussian
  active force-length ``exp(-(l~-1)^2 / KshapeActive)``; exponential passive force-length
  ``(exp(KshapePassive (l~-1)/FmaxMuscleStrain) - 1) / (exp(KshapePassive) - 1)`` for ``l~ > 1``
  (0 below); force-velocity from Thelen's eqs. (6)-(7) with ``Af`` and ``Flen`` and OpenSim's
  linear extrapolation beyond ``fv_linear_extrap_threshold * Flen`` (``calcdlceN``), inverted in
  closed form here (OpenSim's ``calcfvInv`` inverts it by Newton iteration to 1e-6). As in
  OpenSim's static optimisation the multiplier is evaluated at activation 1. Simplification:
  beyond the maximum shortening velocity Thelen's extrapolated curve turns negative; it is clamped
  at 0 here (no pushing muscles).

Public API: :func:`force_coefficients`, :class:`RigidTendonMuscles` (precomputed curves, reused
across calls), the curve builders :func:`millard_active_force_length_curve`,
:func:`millard_force_velocity_curve`, :func:`millard_fiber_force_length_curve`, the Thelen curve
functions, :func:`fiber_kinematics` and :func:`muscle_volumes`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from ..errors import InputError
from ..kernels import bezier_locate

__all__ = [
    "SmoothSegmentedCurve", "quintic_corner_control_points", "millard_active_force_length_curve",
    "millard_force_velocity_curve", "millard_fiber_force_length_curve",
    "thelen_active_force_length", "thelen_passive_force_length", "thelen_force_velocity",
    "FiberKinematics", "fiber_kinematics", "RigidTendonMuscles", "force_coefficients",
    "muscle_volumes", "activation_bounds", "lengthening_speeds", "MILLARD_DEFAULTS", "THELEN_DEFAULTS", "SUPPORTED_TYPES",
    "DEFAULT_SPECIFIC_TENSION", "DEFAULT_MIN_CONTROL",
]

_EPS = float(np.finfo(float).eps)
_SIGNIFICANT_REAL = _EPS ** (7.0 / 8.0)     # SimTK::SignificantReal

# OpenSim 4.x defaults of the Millard curve properties (ActiveForceLengthCurve.cpp,
# ForceVelocityCurve.cpp, FiberForceLengthCurve.cpp ``constructProperties``).
MILLARD_DEFAULTS = {
    "ActiveForceLengthCurve": {
        "min_norm_active_fiber_length": 0.47 - 0.0259, "transition_norm_fiber_length": 0.73,
        "max_norm_active_fiber_length": 1.8123, "shallow_ascending_slope": 0.8616,
        "minimum_value": 0.1},
    "ForceVelocityCurve": {
        "concentric_slope_at_vmax": 0.0, "concentric_slope_near_vmax": 0.25,
        "isometric_slope": 5.0, "eccentric_slope_at_vmax": 0.0, "eccentric_slope_near_vmax": 0.15,
        "max_eccentric_velocity_force_multiplier": 1.4, "concentric_curviness": 0.6,
        "eccentric_curviness": 0.9},
    "FiberForceLengthCurve": {"strain_at_zero_force": 0.0, "strain_at_one_norm_force": 0.7},
}
# OpenSim 4.x Thelen2003Muscle ``constructProperties``.
THELEN_DEFAULTS = {"FmaxMuscleStrain": 0.6, "KshapeActive": 0.45, "KshapePassive": 5.0,
                   "Af": 0.25, "Flen": 1.4, "fv_linear_extrap_threshold": 0.95}
_MAX_PENNATION_DEFAULT = math.acos(0.1)
_MIN_NONZERO_DAMPING = 0.001       # Millard2012EquilibriumMuscle MIN_NONZERO_DAMPING_COEFFICIENT
SUPPORTED_TYPES = ("Millard2012EquilibriumMuscle", "Millard2012AccelerationMuscle",
                   "Thelen2003Muscle")
DEFAULT_SPECIFIC_TENSION = 0.6e6   # Pa (60 N/cm^2), as in COMAK's volume-weighted cost
# Default ``min_control`` when the .osim leaves it out: OpenSim 4.6's constructors of
# Millard2012EquilibriumMuscle and Thelen2003Muscle set it to 0.01 (their minimum_activation
# default), every other actuator keeps Actuator's 0 (checked with ``opensim.<Class>().getMinControl()``).
DEFAULT_MIN_CONTROL = {"Millard2012EquilibriumMuscle": 0.01, "Thelen2003Muscle": 0.01}


# ---------------------------------------------------------------------------------------------
# quintic Bezier machinery (SegmentedQuinticBezierToolkit / SmoothSegmentedFunction)
# ---------------------------------------------------------------------------------------------

def _bernstein_to_power() -> np.ndarray:
    """M (6, 6) with power-basis coefficients c = M @ p (ascending powers of u) of a quintic Bezier."""
    M = np.zeros((6, 6))
    for j in range(6):
        for k in range(j + 1):
            M[j, k] = math.comb(5, j) * math.comb(j, k) * (-1) ** (j - k)
    return M


_B2P = _bernstein_to_power()


def _horner(coeffs: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Evaluate polynomials with per-element coefficients ``coeffs`` (..., K) at ``u`` (...)."""
    out = coeffs[..., -1].copy()
    for k in range(coeffs.shape[-1] - 2, -1, -1):
        out = out * u + coeffs[..., k]
    return out


def quintic_corner_control_points(x0, y0, dydx0, x1, y1, dydx1, curviness, where="curve"):
    """Control points (6,), (6,) of a quintic Bezier 'corner' from (x0, y0) with slope dydx0 to
    (x1, y1) with slope dydx1; ``curviness`` is the already-scaled value in [0, 1].

    ``SegmentedQuinticBezierToolkit::calcQuinticBezierCornerControlPoints`` (OpenSim 4.x): the two
    tangent lines meet at (xC, yC); the inner control points sit at x0 + c (xC - x0) and
    x1 + c (xC - x1) (each doubled), which makes the segment C2 with zero curvature at both ends.
    """
    if not 0.0 <= curviness <= 1.0:
        raise InputError(None, where, "a curviness between 0 and 1", repr(curviness))
    if abs(dydx0 - dydx1) > math.sqrt(_EPS):
        xC = (y1 - y0 - x1 * dydx1 + x0 * dydx0) / (dydx0 - dydx1)
    else:
        xC = 0.5 * (x1 + x0)
    yC = (xC - x1) * dydx1 + y1
    a = (xC - x0) ** 2 + (yC - y0) ** 2
    b = (xC - x1) ** 2 + (yC - y1) ** 2
    c = (x1 - x0) ** 2 + (y1 - y0) ** 2
    if not (c > a and c > b):
        raise InputError(None, where, "curve parameters that give a C-shaped Bezier corner "
                         "(OpenSim calcQuinticBezierCornerControlPoints)",
                         f"corner ({x0:g}, {y0:g}, slope {dydx0:g}) -> ({x1:g}, {y1:g}, slope {dydx1:g})")
    x0m, y0m = x0 + curviness * (xC - x0), y0 + curviness * (yC - y0)
    x1m, y1m = x1 + curviness * (xC - x1), y1 + curviness * (yC - y1)
    return (np.array([x0, x0m, x0m, x1m, x1m, x1], float),
            np.array([y0, y0m, y0m, y1m, y1m, y1], float))


def _scale_curviness(curviness: float) -> float:
    """``SmoothSegmentedFunctionFactory::scaleCurviness``."""
    return 0.1 + 0.8 * curviness


class SmoothSegmentedCurve:
    """A chain of quintic Bezier segments y(x) with linear extrapolation outside [x0, x1]
    (``SmoothSegmentedFunction``). Call it on any array of x; :meth:`derivative` gives dy/dx."""

    def __init__(self, ctrl_x, ctrl_y, x0, x1, y0, y1, dydx0, dydx1, name="curve"):
        self.ctrl_x = np.atleast_2d(np.asarray(ctrl_x, float))     # (S, 6)
        self.ctrl_y = np.atleast_2d(np.asarray(ctrl_y, float))
        self.x0, self.x1, self.y0, self.y1 = float(x0), float(x1), float(y0), float(y1)
        self.dydx0, self.dydx1 = float(dydx0), float(dydx1)
        self.name = name
        self._cx = self.ctrl_x @ _B2P.T                            # (S, 6) power coefficients
        self._cy = self.ctrl_y @ _B2P.T
        k = np.arange(1, 6)
        self._dcx = self._cx[:, 1:] * k                            # (S, 5) d/du coefficients
        self._dcy = self._cy[:, 1:] * k
        self._ends = self.ctrl_x[:, 5]
        self._cx_c, self._dcx_c = np.ascontiguousarray(self._cx), np.ascontiguousarray(self._dcx)
        self._ends_c = np.ascontiguousarray(self._ends)

    @property
    def domain(self) -> tuple[float, float]:
        return self.ctrl_x[0, 0], self.ctrl_x[-1, 5]

    def _locate(self, x: np.ndarray):
        """Section index and Bezier parameter u of each x inside the domain. x(u) is monotone
        non-decreasing on every segment (control points are ordered in x): a few bisection steps
        bracket the root, then safeguarded Newton converges quadratically; a root on a bracket end
        (x on a segment junction, u = 0 or 1) is approached only by bisection, so the best of u and
        the bracket ends is taken (:func:`kneeflow.kernels.bezier_locate`)."""
        flat = np.ascontiguousarray(x, dtype=float).reshape(-1)
        idx, u = bezier_locate(self._cx_c, self._dcx_c, self._ends_c, flat)
        return idx.reshape(np.shape(x)), u.reshape(np.shape(x))

    def __call__(self, x) -> np.ndarray:
        x = np.asarray(x, float)
        out = np.empty_like(x)
        inside = (x >= self.x0) & (x <= self.x1)
        below = x < self.x0
        above = x > self.x1
        out[below] = self.y0 + self.dydx0 * (x[below] - self.x0)
        out[above] = self.y1 + self.dydx1 * (x[above] - self.x1)
        out[np.isnan(x)] = np.nan
        if inside.any():
            xi = x[inside]
            idx, u = self._locate(xi)
            out[inside] = _horner(self._cy[idx], u)
        return out

    def derivative(self, x) -> np.ndarray:
        """dy/dx (the end slopes outside the domain)."""
        x = np.asarray(x, float)
        out = np.where(x < self.x0, self.dydx0, self.dydx1).astype(float)
        out[np.isnan(x)] = np.nan
        inside = (x >= self.x0) & (x <= self.x1)
        if inside.any():
            idx, u = self._locate(x[inside])
            out[inside] = _horner(self._dcy[idx], u) / _horner(self._dcx[idx], u)
        return out


def _params(given: Mapping | None, kind: str, where: str) -> dict:
    p = dict(MILLARD_DEFAULTS[kind])
    for key, val in (given or {}).items():
        if isinstance(val, bool) or not isinstance(val, (int, float, np.floating, np.integer)):
            continue
        p[key] = float(val)
    for key in MILLARD_DEFAULTS[kind]:
        if not math.isfinite(p[key]):
            raise InputError(None, f"{where}/{key}", "a finite number", repr(p[key]))
    return p


def millard_active_force_length_curve(params: Mapping | None = None,
                                      where: str = "ActiveForceLengthCurve") -> SmoothSegmentedCurve:
    """Millard 2012 active force-length curve f_AL(l~) (``createFiberActiveForceLengthCurve`` with
    x0 = min_norm_active_fiber_length, x1 = transition_norm_fiber_length, x2 = 1,
    x3 = max_norm_active_fiber_length, ylow = minimum_value, dydx = shallow_ascending_slope and
    curviness 1, as ``ActiveForceLengthCurve::createSimTKFunction`` calls it)."""
    p = _params(params, "ActiveForceLengthCurve", where)
    x0, x1, x2 = p["min_norm_active_fiber_length"], p["transition_norm_fiber_length"], 1.0
    x3, ylow, dydx = p["max_norm_active_fiber_length"], p["minimum_value"], p["shallow_ascending_slope"]
    root_eps = math.sqrt(_EPS)
    if not (x0 >= 0 and x1 > x0 + root_eps and x2 > x1 + root_eps and x3 > x2 + root_eps):
        raise InputError(None, where, "0 <= min_norm_active_fiber_length < transition_norm_fiber_length"
                         " < 1 < max_norm_active_fiber_length", f"{x0:g}, {x1:g}, {x3:g}")
    if ylow < 0:
        raise InputError(None, f"{where}/minimum_value", "a value >= 0", f"{ylow:g}")
    upper = (1 - ylow) / (x2 - x1)
    if not (0 <= dydx < upper):
        raise InputError(None, f"{where}/shallow_ascending_slope", f"a slope in [0, {upper:g})",
                         f"{dydx:g}")
    c = _scale_curviness(1.0)
    x_delta = 0.05 * x2          # shoulder half-width (OpenSim 4.x; 0.0259 in 3.x)
    xs = x2 - x_delta
    y0, dydx0 = 0.0, 0.0
    y1 = 1 - dydx * (xs - x1)
    dydx01 = 1.25 * (y1 - y0) / (x1 - x0)
    x01 = x0 + 0.5 * (x1 - x0)
    y01 = y0 + 0.5 * (y1 - y0)
    x1s = x1 + 0.5 * (xs - x1)
    y1s = y1 + 0.5 * (1 - y1)
    dydx1s = dydx
    y2, dydx2 = 1.0, 0.0
    y3, dydx3 = 0.0, 0.0
    x23 = (x2 + x_delta) + 0.5 * (x3 - (x2 + x_delta))
    y23 = y2 + 0.5 * (y3 - y2)
    dydx23 = (y3 - y2) / ((x3 - x_delta) - (x2 + x_delta))
    segs = [
        quintic_corner_control_points(x0, ylow, dydx0, x01, y01, dydx01, c, where),
        quintic_corner_control_points(x01, y01, dydx01, x1s, y1s, dydx1s, c, where),
        quintic_corner_control_points(x1s, y1s, dydx1s, x2, y2, dydx2, c, where),
        quintic_corner_control_points(x2, y2, dydx2, x23, y23, dydx23, c, where),
        quintic_corner_control_points(x23, y23, dydx23, x3, ylow, dydx3, c, where),
    ]
    return SmoothSegmentedCurve([s[0] for s in segs], [s[1] for s in segs],
                                x0, x3, ylow, ylow, 0.0, 0.0, name=where)


def millard_force_velocity_curve(params: Mapping | None = None,
                                 where: str = "ForceVelocityCurve") -> SmoothSegmentedCurve:
    """Millard 2012 force-velocity curve f_V(v~), v~ in [-1, 1] (shortening negative)
    (``createFiberForceVelocityCurve``: four corners through (-1, 0), (-0.9, .), (0, 1), (0.9, .),
    (1, fmaxE))."""
    p = _params(params, "ForceVelocityCurve", where)
    fmaxE = p["max_eccentric_velocity_force_multiplier"]
    dydxC, dydxNearC = p["concentric_slope_at_vmax"], p["concentric_slope_near_vmax"]
    dydxIso = p["isometric_slope"]
    dydxE, dydxNearE = p["eccentric_slope_at_vmax"], p["eccentric_slope_near_vmax"]
    conc, ecc = p["concentric_curviness"], p["eccentric_curviness"]
    checks = [
        (fmaxE > 1.0, "max_eccentric_velocity_force_multiplier", "a value > 1", fmaxE),
        (0.0 <= dydxC < 1, "concentric_slope_at_vmax", "a slope in [0, 1)", dydxC),
        (dydxC < dydxNearC <= 1, "concentric_slope_near_vmax",
         "a slope in (concentric_slope_at_vmax, 1]", dydxNearC),
        (dydxIso > 1, "isometric_slope", "a slope > 1", dydxIso),
        (0.0 <= dydxE < fmaxE - 1, "eccentric_slope_at_vmax",
         "a slope in [0, max_eccentric_velocity_force_multiplier - 1)", dydxE),
        (dydxE <= dydxNearE < fmaxE - 1, "eccentric_slope_near_vmax",
         "a slope in [eccentric_slope_at_vmax, max_eccentric_velocity_force_multiplier - 1)", dydxNearE),
        (0 <= conc <= 1, "concentric_curviness", "a value in [0, 1]", conc),
        (0 <= ecc <= 1, "eccentric_curviness", "a value in [0, 1]", ecc),
    ]
    for ok, key, expected, val in checks:
        if not ok:
            raise InputError(None, f"{where}/{key}", expected, f"{val:g}")
    cC, cE = _scale_curviness(conc), _scale_curviness(ecc)
    xC, yC = -1.0, 0.0
    xNearC = -0.9
    yNearC = yC + 0.5 * dydxNearC * (xNearC - xC) + 0.5 * dydxC * (xNearC - xC)
    xIso, yIso = 0.0, 1.0
    xE, yE = 1.0, fmaxE
    xNearE = 0.9
    yNearE = yE + 0.5 * dydxNearE * (xNearE - xE) + 0.5 * dydxE * (xNearE - xE)
    segs = [
        quintic_corner_control_points(xC, yC, dydxC, xNearC, yNearC, dydxNearC, cC, where),
        quintic_corner_control_points(xNearC, yNearC, dydxNearC, xIso, yIso, dydxIso, cC, where),
        quintic_corner_control_points(xIso, yIso, dydxIso, xNearE, yNearE, dydxNearE, cE, where),
        quintic_corner_control_points(xNearE, yNearE, dydxNearE, xE, yE, dydxE, cE, where),
    ]
    return SmoothSegmentedCurve([s[0] for s in segs], [s[1] for s in segs],
                                xC, xE, yC, yE, dydxC, dydxE, name=where)


def millard_fiber_force_length_curve(params: Mapping | None = None,
                                     where: str = "FiberForceLengthCurve") -> SmoothSegmentedCurve:
    """Millard 2012 passive fibre force-length curve f_PE(l~) (``createFiberForceLengthCurve``:
    two corners from (1 + e0, 0) through a low-stiffness toe to (1 + e1, 1) with slope kIso).

    When the optional ``stiffness_at_low_force``, ``stiffness_at_one_norm_force`` and ``curviness``
    are all absent OpenSim uses kLow = 0.2, kIso = 2 / (e1 - e0), curviness 0.75
    (``FiberForceLengthCurve::ensureCurveUpToDate``); giving only some of them is an error there
    and here."""
    p = _params(params, "FiberForceLengthCurve", where)
    optional = ("stiffness_at_low_force", "stiffness_at_one_norm_force", "curviness")
    have = [k in p for k in optional]
    e0, e1 = p["strain_at_zero_force"], p["strain_at_one_norm_force"]
    if all(have):
        kLow, kIso, curv = p["stiffness_at_low_force"], p["stiffness_at_one_norm_force"], p["curviness"]
    elif not any(have):
        kIso, kLow, curv = 2.0 / (e1 - e0) if e1 != e0 else math.inf, 0.2, 0.75
    else:
        raise InputError(None, where, "stiffness_at_low_force, stiffness_at_one_norm_force and "
                         "curviness all given or all absent",
                         ", ".join(k for k, h in zip(optional, have) if h) + " only")
    if not e1 > e0:
        raise InputError(None, f"{where}/strain_at_one_norm_force", "a strain > strain_at_zero_force",
                         f"{e1:g} <= {e0:g}")
    if not kIso > 1.0 / (e1 - e0):
        raise InputError(None, f"{where}/stiffness_at_one_norm_force",
                         f"a stiffness > 1/(e1 - e0) = {1.0 / (e1 - e0):g}", f"{kIso:g}")
    if not 0.0 < kLow < 1.0 / (e1 - e0):
        raise InputError(None, f"{where}/stiffness_at_low_force",
                         f"a stiffness in (0, {1.0 / (e1 - e0):g})", f"{kLow:g}")
    if not 0 <= curv <= 1:
        raise InputError(None, f"{where}/curviness", "a value in [0, 1]", f"{curv:g}")
    c = _scale_curviness(curv)
    xZero, yZero = 1 + e0, 0.0
    xIso, yIso = 1 + e1, 1.0
    deltaX = min(0.1 * (1.0 / kIso), 0.1 * (xIso - xZero))
    xLow = xZero + deltaX
    xfoot = xZero + 0.5 * (xLow - xZero)
    yLow = kLow * (xLow - xfoot)
    segs = [quintic_corner_control_points(xZero, yZero, 0.0, xLow, yLow, kLow, c, where),
            quintic_corner_control_points(xLow, yLow, kLow, xIso, yIso, kIso, c, where)]
    return SmoothSegmentedCurve([s[0] for s in segs], [s[1] for s in segs],
                                xZero, xIso, yZero, yIso, 0.0, kIso, name=where)


# ---------------------------------------------------------------------------------------------
# Thelen 2003 curves
# ---------------------------------------------------------------------------------------------

def thelen_active_force_length(norm_fiber_length, kshape_active=THELEN_DEFAULTS["KshapeActive"]):
    """Thelen 2003 eq. (3) as in OpenSim ``Thelen2003Muscle::calcfal``: exp(-(l~-1)^2 / gamma)."""
    x = np.asarray(norm_fiber_length, float) - 1.0
    return np.exp(-x * x / kshape_active)


def thelen_passive_force_length(norm_fiber_length, kshape_passive=THELEN_DEFAULTS["KshapePassive"],
                                fmax_muscle_strain=THELEN_DEFAULTS["FmaxMuscleStrain"]):
    """Thelen 2003 eq. (2) as in OpenSim ``Thelen2003Muscle::calcfpe``:
    (exp(kPE (l~-1)/e0) - 1) / (exp(kPE) - 1) for l~ > 1, else 0."""
    l = np.asarray(norm_fiber_length, float)
    with np.errstate(over="ignore"):
        f = np.expm1(kshape_passive * (l - 1.0) / fmax_muscle_strain) / np.expm1(kshape_passive)
    return np.where(l > 1.0, f, 0.0)


def thelen_force_velocity(norm_fiber_velocity, af=THELEN_DEFAULTS["Af"], flen=THELEN_DEFAULTS["Flen"],
                          activation=1.0, extrap_threshold=THELEN_DEFAULTS["fv_linear_extrap_threshold"]):
    """Force-velocity multiplier f_V(v~) of Thelen 2003 eqs. (6)-(7) (v~ = fibre velocity /
    (l_opt v_max), lengthening positive), the closed-form inverse of OpenSim's
    ``Thelen2003Muscle::calcdlceN`` including its linear extrapolation (beyond zero force when
    shortening, beyond ``extrap_threshold * Flen`` when lengthening); clamped at 0 (see module doc).

    With k = 0.25 + 0.75 a: shortening f = (k + v)/(k - v/Af); lengthening
    f = (k + v c Flen)/(k + v c) with c = (2 + 2/Af)/(Flen - 1). f_V does not depend on f_AL."""
    v = np.asarray(norm_fiber_velocity, float)
    k = 0.25 + 0.75 * float(activation)
    c = (2.0 + 2.0 / af) / (flen - 1.0)
    # concentric (v <= 0): Fm/afl in [0, 1]; beyond v = -k linear extrapolation about Fm = 0
    slope0 = k * (1.0 + 1.0 / af)                 # d v / d f at f = 0
    with np.errstate(divide="ignore", invalid="ignore"):
        f_conc = np.where(v > -k, (k + v) / (k - v / af), (v + k) / slope0)
        # eccentric (v > 0) up to f0 = threshold * Flen, then linear
        f0 = extrap_threshold * flen
        b0 = c * (flen - f0)
        v0 = k * (f0 - 1.0) / b0
        dv_df = k / b0 + k * (f0 - 1.0) / (b0 * b0) * c
        f_ecc = np.where(v < v0, (k + v * c * flen) / (k + v * c), f0 + (v - v0) / dv_df)
    f = np.where(v <= 0.0, f_conc, f_ecc)
    return np.maximum(f, 0.0)


# ---------------------------------------------------------------------------------------------
# rigid-tendon fibre kinematics
# ---------------------------------------------------------------------------------------------

@dataclass
class FiberKinematics:
    """Rigid-tendon fibre state, arrays (n_frames, n_muscles)."""
    fiber_length: np.ndarray          # m (clamped at the minimum fibre length)
    norm_fiber_length: np.ndarray
    pennation_angle: np.ndarray       # rad
    cos_pennation: np.ndarray
    fiber_velocity: np.ndarray        # m/s, lengthening positive
    norm_fiber_velocity: np.ndarray   # in l_opt * v_max
    at_minimum: np.ndarray            # bool: fibre at/below its minimum length (no force)


def fiber_kinematics(mtu_length, mtu_velocity, optimal_fiber_length, tendon_slack_length,
                     pennation_angle_at_optimal, max_contraction_velocity,
                     maximum_pennation_angle=None, minimum_fiber_length=None) -> FiberKinematics:
    """Fibre length, pennation and velocity of rigid-tendon muscles (parallelogram model).

    ``mtu_length``/``mtu_velocity`` are (n, m) (or broadcastable); the muscle parameters are (m,).
    ``minimum_fiber_length`` (m,) overrides the pennation model's minimum (h / sin(phi_max), or
    1 % of l_opt when phi_max = 0)."""
    lmt = np.atleast_2d(np.asarray(mtu_length, float))
    vmt = np.broadcast_to(np.asarray(mtu_velocity, float), lmt.shape)
    lopt = np.asarray(optimal_fiber_length, float)
    lts = np.asarray(tendon_slack_length, float)
    phi0 = np.asarray(pennation_angle_at_optimal, float)
    vmax = np.asarray(max_contraction_velocity, float)
    phimax = (np.full_like(lopt, _MAX_PENNATION_DEFAULT) if maximum_pennation_angle is None
              else np.asarray(maximum_pennation_angle, float))
    h = lopt * np.sin(phi0)
    sin_max = np.sin(phimax)
    with np.errstate(divide="ignore", invalid="ignore"):
        lmin_pen = np.where(phimax > _SIGNIFICANT_REAL, h / sin_max, 0.01 * lopt)
    lmin = lmin_pen if minimum_fiber_length is None else np.maximum(lmin_pen, minimum_fiber_length)
    lmin_at = lmin_pen * np.cos(phimax)
    l_at = lmt - lts
    l = np.where(l_at >= lmin_at, np.sqrt(h * h + l_at * l_at), lmin_pen)
    at_min = l <= lmin
    l = np.maximum(l, lmin)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = h / l
    phi = np.where(phi0 > _EPS,
                   np.where((l > lmin_pen) & (s < sin_max), np.arcsin(np.minimum(s, 1.0)), phimax),
                   0.0)
    cphi = np.cos(phi)
    tendon_length = lmt - l * cphi
    buckled = tendon_length < lts - _SIGNIFICANT_REAL
    v = np.where(buckled, 0.0, vmt * cphi)
    clamped = at_min & (v <= 0.0)
    v = np.where(clamped, 0.0, v)
    return FiberKinematics(fiber_length=l, norm_fiber_length=l / lopt, pennation_angle=phi,
                           cos_pennation=cphi, fiber_velocity=v, norm_fiber_velocity=v / (lopt * vmax),
                           at_minimum=at_min)


# ---------------------------------------------------------------------------------------------
# muscle sets
# ---------------------------------------------------------------------------------------------

def _number(muscle, key, default, where):
    val = muscle.properties.get(key, default) if hasattr(muscle, "properties") else default
    if isinstance(val, bool) or not isinstance(val, (int, float, np.floating, np.integer)):
        raise InputError(None, f"{where}/{key}", "a number", repr(val))
    return float(val)


def _millard_effective_curve_params(muscle, curves, where):
    """Active force-length and force-velocity parameters as a Millard muscle uses them.

    ``Millard2012EquilibriumMuscle::extendFinalizeFromProperties`` (OpenSim 4.x) adjusts them to
    the muscle's configuration: the classic Hill model (elastic tendon, fibre damping below
    0.001) raises the active force-length ``minimum_value`` to at least 0.1 and the force-velocity
    slopes at vmax to at least half the slopes near vmax; every other configuration (rigid
    tendon, or damping) sets ``minimum_value`` and both slopes at vmax to 0."""
    pa = dict(MILLARD_DEFAULTS["ActiveForceLengthCurve"])
    pa.update(curves.get("ActiveForceLengthCurve") or {})
    pv = dict(MILLARD_DEFAULTS["ForceVelocityCurve"])
    pv.update(curves.get("ForceVelocityCurve") or {})
    props = getattr(muscle, "properties", {}) or {}
    if muscle.type == "Millard2012EquilibriumMuscle":
        rigid = props.get("ignore_tendon_compliance", False)
        if not isinstance(rigid, bool):
            raise InputError(None, f"{where}/ignore_tendon_compliance", "true or false", repr(rigid))
        damping = _number(muscle, "fiber_damping", 0.1, where)
        classic = (not rigid) and damping < _MIN_NONZERO_DAMPING
        try:
            mv, cs, cn = float(pa["minimum_value"]), float(pv["concentric_slope_at_vmax"]), \
                float(pv["concentric_slope_near_vmax"])
            es, en = float(pv["eccentric_slope_at_vmax"]), float(pv["eccentric_slope_near_vmax"])
        except (TypeError, ValueError):
            raise InputError(None, where, "numeric curve parameters", "a non-numeric value") from None
        if classic:
            pa["minimum_value"] = max(mv, 0.1)
            pv["concentric_slope_at_vmax"] = max(cs, 0.5 * cn)
            pv["eccentric_slope_at_vmax"] = max(es, 0.5 * en)
        else:
            pa["minimum_value"] = min(mv, 0.0) if mv < 0 else 0.0
            pv["concentric_slope_at_vmax"] = min(cs, 0.0) if cs < 0 else 0.0
            pv["eccentric_slope_at_vmax"] = min(es, 0.0) if es < 0 else 0.0
    return pa, pv


def _curve_key(params: Mapping | None) -> tuple:
    if not params:
        return ()
    return tuple(sorted((k, float(v)) for k, v in params.items()
                        if isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)))


class RigidTendonMuscles:
    """Rigid-tendon force model of a set of OpenSim muscles (``Muscle`` records from
    :mod:`kneeflow.ms.osim`), curves built once; columns follow the order of ``muscles``.

    ``source`` names the file the muscles came from in error messages.

    ``opensim_millard_pennation_quirk=True`` reproduces OpenSim 4.x exactly for Millard muscles:
    its ``Millard2012EquilibriumMuscle::calcActiveFiberForceAlongTendon`` evaluates the pennation
    angle of the along-tendon projection at the *normalised* fibre length
    (``calcPennationAngle(lceN)``), which overestimates cos(phi) for pennated muscles (checked
    against OpenSim 4.6). Off by default: the physically consistent cos(phi) is used."""

    def __init__(self, muscles, source=None, opensim_millard_pennation_quirk: bool = False):
        self.opensim_millard_pennation_quirk = bool(opensim_millard_pennation_quirk)
        if isinstance(muscles, Mapping):
            muscles = list(muscles.values())
        muscles = list(muscles)
        self.source = source
        self.names = [m.name for m in muscles]
        self.types = [m.type for m in muscles]
        n = len(muscles)
        self.max_isometric_force = np.empty(n)
        self.optimal_fiber_length = np.empty(n)
        self.tendon_slack_length = np.empty(n)
        self.pennation_angle_at_optimal = np.empty(n)
        self.max_contraction_velocity = np.empty(n)
        self.maximum_pennation_angle = np.empty(n)
        self.minimum_fiber_length = np.zeros(n)
        self._millard: dict[tuple, dict] = {}      # curve-parameter key -> {curves, columns}
        self._thelen: dict[tuple, dict] = {}
        for j, m in enumerate(muscles):
            where = f"muscle '{m.name}'"
            if m.type not in SUPPORTED_TYPES:
                raise InputError(source, f"{where} type", "one of " + ", ".join(SUPPORTED_TYPES), m.type)
            vals = (m.max_isometric_force, m.optimal_fiber_length, m.tendon_slack_length,
                    m.pennation_angle_at_optimal, m.max_contraction_velocity)
            names = ("max_isometric_force", "optimal_fiber_length", "tendon_slack_length",
                     "pennation_angle_at_optimal", "max_contraction_velocity")
            for key, val in zip(names, vals):
                if not (isinstance(val, (int, float, np.floating)) and math.isfinite(val)):
                    raise InputError(source, f"{where}/{key}", "a finite number", repr(val))
            for key, val in zip(("max_isometric_force", "optimal_fiber_length", "max_contraction_velocity"),
                                (vals[0], vals[1], vals[4])):
                if val <= 0:
                    raise InputError(source, f"{where}/{key}", "a positive value", f"{val:g}")
            if vals[2] < 0:
                raise InputError(source, f"{where}/tendon_slack_length", "a value >= 0", f"{vals[2]:g}")
            if not 0 <= vals[3] < math.pi / 2:
                raise InputError(source, f"{where}/pennation_angle_at_optimal", "an angle in [0, pi/2) rad",
                                 f"{vals[3]:g}")
            (self.max_isometric_force[j], self.optimal_fiber_length[j], self.tendon_slack_length[j],
             self.pennation_angle_at_optimal[j], self.max_contraction_velocity[j]) = vals
            try:
                phimax = _number(m, "maximum_pennation_angle", _MAX_PENNATION_DEFAULT, where)
                if not 0 <= phimax <= math.pi / 2:
                    raise InputError(None, f"{where}/maximum_pennation_angle", "an angle in [0, pi/2] rad",
                                     f"{phimax:g}")
                self.maximum_pennation_angle[j] = phimax
                if m.type.startswith("Millard"):
                    curves = getattr(m, "curves", {}) or {}
                    pa, pv = _millard_effective_curve_params(m, curves, where)
                    pp = curves.get("FiberForceLengthCurve")
                    key = (_curve_key(pa), _curve_key(pv), _curve_key(pp))
                    if key not in self._millard:
                        self._millard[key] = {
                            "fal": millard_active_force_length_curve(pa, f"{where}/ActiveForceLengthCurve"),
                            "fv": millard_force_velocity_curve(pv, f"{where}/ForceVelocityCurve"),
                            "fpe": millard_fiber_force_length_curve(pp, f"{where}/FiberForceLengthCurve"),
                            "columns": []}
                    grp = self._millard[key]
                    grp["columns"].append(j)
                    x0 = grp["fal"].x0
                    self.minimum_fiber_length[j] = max(_SIGNIFICANT_REAL, x0 * vals[1])
                else:
                    p = {k: _number(m, k, d, where) for k, d in THELEN_DEFAULTS.items()}
                    for k in ("FmaxMuscleStrain", "KshapeActive", "KshapePassive", "Af"):
                        if p[k] <= 0:
                            raise InputError(None, f"{where}/{k}", "a positive value", f"{p[k]:g}")
                    if p["Flen"] <= 1:
                        raise InputError(None, f"{where}/Flen", "a value > 1", f"{p['Flen']:g}")
                    if p["fv_linear_extrap_threshold"] <= 1.0 / p["Flen"]:
                        raise InputError(None, f"{where}/fv_linear_extrap_threshold", "a value > 1/Flen",
                                         f"{p['fv_linear_extrap_threshold']:g}")
                    key = tuple(sorted(p.items()))
                    self._thelen.setdefault(key, {"params": p, "columns": []})["columns"].append(j)
            except InputError as exc:
                if exc.path is None and source is not None:
                    raise InputError(source, exc.field, exc.expected, exc.found) from None
                raise
        for grp in list(self._millard.values()) + list(self._thelen.values()):
            grp["columns"] = np.asarray(grp["columns"], dtype=int)

    def __len__(self):
        return len(self.names)

    def _check(self, mtu_length, mtu_velocity):
        lmt = np.asarray(mtu_length, float)
        if lmt.ndim == 1:
            lmt = lmt[None, :]
        vmt = np.zeros_like(lmt) if mtu_velocity is None else np.asarray(mtu_velocity, float)
        if vmt.ndim == 1:
            vmt = vmt[None, :]
        for name, arr in (("mtu_length", lmt), ("mtu_velocity", vmt)):
            if arr.ndim != 2 or arr.shape[1] != len(self):
                raise InputError(self.source, name, f"an array (n_frames, {len(self)})", str(arr.shape))
            if not np.all(np.isfinite(arr)):
                raise InputError(self.source, name, "finite values", "NaN or inf")
        if vmt.shape != lmt.shape:
            raise InputError(self.source, "mtu_velocity", f"shape {lmt.shape}", str(vmt.shape))
        return lmt, vmt

    def fiber_kinematics(self, mtu_length, mtu_velocity=None) -> FiberKinematics:
        lmt, vmt = self._check(mtu_length, mtu_velocity)
        return fiber_kinematics(lmt, vmt, self.optimal_fiber_length, self.tendon_slack_length,
                                self.pennation_angle_at_optimal, self.max_contraction_velocity,
                                self.maximum_pennation_angle, self.minimum_fiber_length)

    def multipliers(self, mtu_length, mtu_velocity=None):
        """(f_AL, f_V, f_PE, FiberKinematics), each multiplier (n, m)."""
        k = self.fiber_kinematics(mtu_length, mtu_velocity)
        fal = np.empty_like(k.fiber_length)
        fv = np.empty_like(fal)
        fpe = np.empty_like(fal)
        for grp in self._millard.values():
            c = grp["columns"]
            fal[:, c] = grp["fal"](k.norm_fiber_length[:, c])
            fv[:, c] = grp["fv"](k.norm_fiber_velocity[:, c])
            fpe[:, c] = grp["fpe"](k.norm_fiber_length[:, c])
        for grp in self._thelen.values():
            c, p = grp["columns"], grp["params"]
            fal[:, c] = thelen_active_force_length(k.norm_fiber_length[:, c], p["KshapeActive"])
            fv[:, c] = thelen_force_velocity(k.norm_fiber_velocity[:, c], p["Af"], p["Flen"], 1.0,
                                             p["fv_linear_extrap_threshold"])
            fpe[:, c] = thelen_passive_force_length(k.norm_fiber_length[:, c], p["KshapePassive"],
                                                    p["FmaxMuscleStrain"])
        return fal, fv, fpe, k

    def force_coefficients(self, mtu_length, mtu_velocity=None):
        """(active_gain_N, passive_N), each (n, m): tendon force = a * gain + passive."""
        fal, fv, fpe, k = self.multipliers(mtu_length, mtu_velocity)
        scale = self.max_isometric_force * k.cos_pennation
        gain_scale = scale
        if self.opensim_millard_pennation_quirk and self._millard:
            cols = np.concatenate([g["columns"] for g in self._millard.values()])
            lopt = self.optimal_fiber_length[cols]
            phi0 = self.pennation_angle_at_optimal[cols]
            phimax = self.maximum_pennation_angle[cols]
            h = lopt * np.sin(phi0)
            lmin_pen = np.where(phimax > _SIGNIFICANT_REAL, h / np.sin(phimax), 0.01 * lopt)
            ln = k.norm_fiber_length[:, cols]
            s = h / ln
            phi_q = np.where(phi0 > _EPS, np.where((ln > lmin_pen) & (s < np.sin(phimax)),
                                                   np.arcsin(np.minimum(s, 1.0)), phimax), 0.0)
            gain_scale = scale.copy()
            gain_scale[:, cols] = self.max_isometric_force[cols] * np.cos(phi_q)
        gain = np.where(k.at_minimum, 0.0, gain_scale * fal * fv)
        passive = np.where(k.at_minimum, 0.0, scale * fpe)
        return gain, passive


def force_coefficients(muscles, mtu_length, mtu_velocity=None, source=None,
                       opensim_millard_pennation_quirk: bool = False):
    """Rigid-tendon force coefficients of ``muscles`` (``OsimModel.muscles`` or a list of
    ``Muscle`` records) at muscle-tendon lengths ``mtu_length`` (n, m) [m] and lengthening
    velocities ``mtu_velocity`` (n, m) [m/s] (zero if None): ``(active_gain_N, passive_N)`` with
    tendon force = activation * active_gain_N + passive_N, both along the tendon.

    For repeated calls build a :class:`RigidTendonMuscles` once and call its method."""
    model = (muscles if isinstance(muscles, RigidTendonMuscles)
             else RigidTendonMuscles(muscles, source, opensim_millard_pennation_quirk))
    return model.force_coefficients(mtu_length, mtu_velocity)


def muscle_volumes(max_isometric_force, optimal_fiber_length,
                   specific_tension: float = DEFAULT_SPECIFIC_TENSION) -> np.ndarray:
    """Muscle volumes [m^3] = F_max * l_opt / sigma (physiological cross-section F_max/sigma times
    optimal fibre length), the weights of COMAK's volume-weighted activation cost; sigma defaults
    to 0.6 MPa (60 N/cm^2)."""
    if not specific_tension > 0:
        raise InputError(None, "specific_tension", "a positive stress in Pa", repr(specific_tension))
    return np.asarray(max_isometric_force, float) * np.asarray(optimal_fiber_length, float) / specific_tension


def activation_bounds(muscles, source=None) -> np.ndarray:
    """(m, 2) activation bounds [min_control, max_control] of ``muscles`` as OpenSim 4.6 uses them
    (``StaticOptimizationTarget`` bounds each activation by the actuator's min/max control).

    A ``min_control`` missing from the .osim is NOT 0 for every muscle: the constructors of
    ``Millard2012EquilibriumMuscle`` and ``Thelen2003Muscle`` set it to 0.01
    (:data:`DEFAULT_MIN_CONTROL`), other types keep 0; ``max_control`` defaults to 1. OpenSim
    rejects (``initSystem`` throws) a Millard or Thelen muscle whose ``min_control`` is below its
    ``minimum_activation``; that is reported here as an :class:`InputError` too."""
    if isinstance(muscles, Mapping):
        muscles = list(muscles.values())
    out = []
    for m in muscles:
        props = getattr(m, "properties", {}) or {}
        where = f"muscle '{m.name}'"
        lo = _number(m, "min_control", DEFAULT_MIN_CONTROL.get(m.type, 0.0), where)
        hi = _number(m, "max_control", 1.0, where)
        if m.type in DEFAULT_MIN_CONTROL and "minimum_activation" in props:
            amin = _number(m, "minimum_activation", 0.01, where)
            if lo < amin:
                raise InputError(source, f"{where}/min_control", f"a value >= minimum_activation ({amin:g}) "
                                 "(OpenSim: 'Minimum control cannot be less than minimum activation')", f"{lo:g}")
        if not lo <= hi:
            raise InputError(source, f"{where}/min_control", f"a value <= max_control ({hi:g})", f"{lo:g}")
        out.append((lo, hi))
    return np.array(out, dtype=float).reshape(-1, 2)


def lengthening_speeds(moment_arms, qdot, source=None) -> np.ndarray:
    """(n, m) muscle-tendon lengthening speeds dl/dt = -sum_c r_mc qdot_c [m/s] from moment arms
    ``moment_arms`` (n, m, c) (OpenSim's sign, r = -dl/dq) and generalised speeds ``qdot`` (n, c)
    of the same c coordinates, which must include every unlocked coordinate the muscles span.

    This is what OpenSim's ``GeometryPath::getLengtheningSpeed`` gives (the path length's time
    derivative at the state) and what ``StaticOptimization`` feeds the force-velocity curve.
    Prefer it to finite differences of the lengths over frames: a path whose wrapping or
    conditional path points switch between frames has a length jump (e.g. DM's gracilis, 12.5 mm
    in one 1/120 s frame), which a finite difference turns into a spurious 0.8 m/s speed."""
    r = np.asarray(moment_arms, float)
    qd = np.asarray(qdot, float)
    if r.ndim != 3:
        raise InputError(source, "moment_arms", "an array (n_frames, n_muscles, n_coordinates)", str(r.shape))
    if qd.shape != (r.shape[0], r.shape[2]):
        raise InputError(source, "qdot", f"an array {(r.shape[0], r.shape[2])}", str(qd.shape))
    return -np.einsum("nmc,nc->nm", r, qd)
