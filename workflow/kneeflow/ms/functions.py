"""OpenSim ``Function`` types evaluated in numpy: value, first and second derivative, vectorised over x.

Every class reproduces the evaluation of the OpenSim 4.x class of the same name (opensim-core
``OpenSim/Common``), including how it extrapolates outside its data:

``Constant``
    ``value``; derivatives 0. Takes no argument (a ``TransformAxis`` without coordinates).
``LinearFunction``
    ``coefficients = [slope, intercept]``: ``slope*x + intercept``.
``PolynomialFunction``
    ``coefficients`` highest power first (as ``SimTK::Function::Polynomial`` stores them).
``SimmSpline`` and ``NaturalCubicSpline``
    The cubic interpolating spline of SIMM (Peter Loan's port of Forsythe, Malcolm & Moler's
    ``spline``/``seval``, *Computer Methods for Mathematical Computations*, 1977). It passes through
    every point and is C2 on ``[x0, xn-1]``. End conditions (n > 3): the third derivative at each
    end equals the third derivative of the cubic through the four points nearest that end (from
    third divided differences), so a cubic polynomial is reproduced exactly and four points give
    their interpolating cubic; with n = 3 the end terms vanish, which makes the second derivative
    constant (the interpolating parabola); n = 2 is the straight line.
    Outside the data both extrapolate *linearly* with the end slope (second derivative 0).
    OpenSim's ``NaturalCubicSpline`` runs the very same code as ``SimmSpline`` (despite its name it
    does not impose zero end curvature), so both share one implementation here.
``PiecewiseLinearFunction``
    Linear interpolation; linear extrapolation with the first/last segment's slope.
``PiecewiseConstantFunction``
    ``y[k]`` on ``[x[k], x[k+1])``; ``y[0]`` below the data and ``y[-1]`` from ``x[-1]`` on.
``MultiplierFunction``
    ``scale * inner(x)`` (OpenSim uses it to scale joint translations).
``Sine``
    ``amplitude*sin(omega*x + phase) + offset``.

Any other type (``GCVSpline``, ``StepFunction``, ``MultivariatePolynomialFunction``, ...) is not
supported: :func:`function_from_xml` raises :class:`UnsupportedFunction`, which the model reader
reports with every other unsupported element.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Function", "Constant", "LinearFunction", "PolynomialFunction", "SimmSpline",
    "NaturalCubicSpline", "PiecewiseLinearFunction", "PiecewiseConstantFunction",
    "MultiplierFunction", "Sine", "UnsupportedFunction", "function_from_xml",
    "SUPPORTED_FUNCTIONS", "parse_numbers",
]

# SimmMacros.h
TINY_NUMBER = 1e-7
ROUNDOFF_ERROR = 2e-13


class UnsupportedFunction(Exception):
    """A function element whose type this module does not evaluate."""

    def __init__(self, type_name: str, name: str = "", where: str = ""):
        self.type_name = type_name
        self.name = name
        self.where = where
        super().__init__(f"{type_name} '{name}'" + (f" in {where}" if where else ""))


def parse_numbers(text: str | None) -> np.ndarray:
    """Whitespace (or comma) separated numbers as a float array; ``Inf``/``NaN`` accepted.

    Raises ``ValueError`` on anything else (the caller turns it into an ``InputError``).
    """
    if text is None:
        return np.zeros(0)
    cleaned = text.replace(",", " ").replace("(", " ").replace(")", " ").replace("~[", " ").replace("[", " ")
    cleaned = cleaned.replace("]", " ")
    return np.array([float(tok) for tok in cleaned.split()], dtype=float)


class Function(ABC):
    """Base class: ``evaluate(x, derivative)`` with derivative 0, 1 or 2, vectorised over ``x``."""

    type_name = "Function"
    n_args = 1

    def evaluate(self, x, derivative: int = 0) -> np.ndarray:
        if derivative not in (0, 1, 2):
            raise ValueError(f"derivative order must be 0, 1 or 2, not {derivative}")
        xa = np.asarray(x, dtype=float)
        out = self._eval(np.atleast_1d(xa).ravel(), derivative)
        return out.reshape(xa.shape) if xa.ndim else out.reshape(())[()]

    def __call__(self, x) -> np.ndarray:
        return self.evaluate(x, 0)

    def derivative(self, x, order: int = 1) -> np.ndarray:
        return self.evaluate(x, order)

    def value_and_derivatives(self, x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.evaluate(x, 0), self.evaluate(x, 1), self.evaluate(x, 2)

    @abstractmethod
    def _eval(self, x: np.ndarray, derivative: int) -> np.ndarray:
        """Value (derivative 0) or derivative 1/2 at the 1-D points ``x``; each function type defines it."""


@dataclass(eq=False)
class Constant(Function):
    value: float = 0.0
    type_name = "Constant"
    n_args = 0

    def _eval(self, x, derivative):
        return np.full(x.shape, float(self.value) if derivative == 0 else 0.0)


@dataclass(eq=False)
class LinearFunction(Function):
    slope: float = 1.0
    intercept: float = 0.0
    type_name = "LinearFunction"

    def _eval(self, x, derivative):
        if derivative == 0:
            return self.slope * x + self.intercept
        if derivative == 1:
            return np.full(x.shape, float(self.slope))
        return np.zeros(x.shape)


@dataclass(eq=False)
class PolynomialFunction(Function):
    """``coefficients`` highest power first: ``c0 x^n + c1 x^(n-1) + ... + cn``."""

    coefficients: np.ndarray = field(default_factory=lambda: np.zeros(1))
    type_name = "PolynomialFunction"

    def _eval(self, x, derivative):
        c = np.asarray(self.coefficients, dtype=float)
        for _ in range(derivative):
            c = np.polyder(c) if c.size > 1 else np.zeros(1)
        return np.polyval(c, x)


def _fmm_coefficients(x: np.ndarray, y: np.ndarray):
    """SimmSpline::calcCoefficients, line by line (b, c, d of y + b dx + c dx^2 + d dx^3)."""
    n = x.size
    b = np.zeros(n)
    c = np.zeros(n)
    d = np.zeros(n)
    if n == 2:
        t = max(TINY_NUMBER, x[1] - x[0])
        b[:] = (y[1] - y[0]) / t
        return b, c, d
    nm1, nm2 = n - 1, n - 2
    # tridiagonal system: b = diagonal, d = off-diagonal, c = right-hand side
    d[0] = max(TINY_NUMBER, x[1] - x[0])
    c[1] = (y[1] - y[0]) / d[0]
    for i in range(1, nm1):
        d[i] = max(TINY_NUMBER, x[i + 1] - x[i])
        b[i] = 2.0 * (d[i - 1] + d[i])
        c[i + 1] = (y[i + 1] - y[i]) / d[i]
        c[i] = c[i + 1] - c[i]
    # end conditions: third derivatives at x[0] and x[n-1] from divided differences
    b[0] = -d[0]
    b[nm1] = -d[nm2]
    c[0] = 0.0
    c[nm1] = 0.0
    if n > 3:
        d31 = max(TINY_NUMBER, x[3] - x[1])
        d20 = max(TINY_NUMBER, x[2] - x[0])
        d1 = max(TINY_NUMBER, x[nm1] - x[n - 3])
        d2 = max(TINY_NUMBER, x[nm2] - x[n - 4])
        d30 = max(TINY_NUMBER, x[3] - x[0])
        d3 = max(TINY_NUMBER, x[nm1] - x[n - 4])
        c[0] = c[2] / d31 - c[1] / d20
        c[nm1] = c[nm2] / d1 - c[n - 3] / d2
        c[0] = c[0] * d[0] * d[0] / d30
        c[nm1] = -c[nm1] * d[nm2] * d[nm2] / d3
    # forward elimination
    for i in range(1, n):
        t = d[i - 1] / b[i - 1]
        b[i] -= t * d[i - 1]
        c[i] -= t * c[i - 1]
    # back substitution
    c[nm1] /= b[nm1]
    for j in range(nm1):
        i = nm2 - j
        c[i] = (c[i] - d[i] * c[i + 1]) / b[i]
    # polynomial coefficients
    b[nm1] = (y[nm1] - y[nm2]) / d[nm2] + d[nm2] * (c[nm2] + 2.0 * c[nm1])
    for i in range(nm1):
        b[i] = (y[i + 1] - y[i]) / d[i] - d[i] * (c[i + 1] + 2.0 * c[i])
        d[i] = (c[i + 1] - c[i]) / d[i]
        c[i] *= 3.0
    c[nm1] *= 3.0
    d[nm1] = d[nm2]
    return b, c, d


def _check_xy(x, y, type_name, min_points):
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.size != y.size:
        raise ValueError(f"{type_name}: x has {x.size} values but y has {y.size}")
    if x.size < min_points:
        raise ValueError(f"{type_name}: needs at least {min_points} points, got {x.size}")
    if not np.all(np.isfinite(x)) or not np.all(np.isfinite(y)):
        raise ValueError(f"{type_name}: x and y must be finite")
    if np.any(np.diff(x) < 0):
        raise ValueError(f"{type_name}: x must be non-decreasing")
    return x, y


def _segment(xk: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Index k of the segment [xk[k], xk[k+1]] holding each x (clipped to the data)."""
    return np.clip(np.searchsorted(xk, x, side="right") - 1, 0, xk.size - 2)


class SimmSpline(Function):
    """OpenSim ``SimmSpline`` (see the module docstring for the end conditions)."""

    type_name = "SimmSpline"

    def __init__(self, x, y):
        self.x, self.y = _check_xy(x, y, self.type_name, 2)
        self.b, self.c, self.d = _fmm_coefficients(self.x, self.y)

    def __repr__(self):
        return f"{self.type_name}(n={self.x.size}, x=[{self.x[0]:g}..{self.x[-1]:g}])"

    def _eval(self, x, derivative):
        xk, y, b, c, d = self.x, self.y, self.b, self.c, self.d
        k = _segment(xk, x)
        dx = x - xk[k]
        if derivative == 0:
            out = y[k] + dx * (b[k] + dx * (c[k] + dx * d[k]))
        elif derivative == 1:
            out = b[k] + dx * (2.0 * c[k] + 3.0 * dx * d[k])
        else:
            out = 2.0 * c[k] + 6.0 * dx * d[k]
        lo = x < xk[0]
        hi = x > xk[-1]
        if derivative == 0:
            out = np.where(lo, y[0] + (x - xk[0]) * b[0], out)
            out = np.where(hi, y[-1] + (x - xk[-1]) * b[-1], out)
            out = np.where(np.abs(x - xk[0]) <= ROUNDOFF_ERROR, y[0], out)
            out = np.where(np.abs(x - xk[-1]) <= ROUNDOFF_ERROR, y[-1], out)
        elif derivative == 1:
            out = np.where(lo | (np.abs(x - xk[0]) <= ROUNDOFF_ERROR), b[0], out)
            out = np.where(hi | (np.abs(x - xk[-1]) <= ROUNDOFF_ERROR), b[-1], out)
        else:
            out = np.where(np.abs(x - xk[0]) <= ROUNDOFF_ERROR, 2.0 * c[0], out)
            out = np.where(np.abs(x - xk[-1]) <= ROUNDOFF_ERROR, 2.0 * c[-1], out)
            out = np.where(lo | hi, 0.0, out)
        return out


class NaturalCubicSpline(SimmSpline):
    """OpenSim ``NaturalCubicSpline``: the same algorithm as ``SimmSpline`` in opensim-core."""

    type_name = "NaturalCubicSpline"


class PiecewiseLinearFunction(Function):
    type_name = "PiecewiseLinearFunction"

    def __init__(self, x, y):
        self.x, self.y = _check_xy(x, y, self.type_name, 2)
        dx = np.maximum(TINY_NUMBER, np.diff(self.x))
        slopes = np.diff(self.y) / dx
        self.b = np.append(slopes, slopes[-1])

    def __repr__(self):
        return f"{self.type_name}(n={self.x.size})"

    def _eval(self, x, derivative):
        xk, y, b = self.x, self.y, self.b
        if derivative == 2:
            return np.zeros(x.shape)
        k = _segment(xk, x)
        lo = x < xk[0]
        hi = x > xk[-1]
        if derivative == 1:
            return np.where(lo, b[0], np.where(hi, b[-1], b[k]))
        out = y[k] + (x - xk[k]) * b[k]
        out = np.where(lo, y[0] + (x - xk[0]) * b[0], out)
        return np.where(hi, y[-1] + (x - xk[-1]) * b[-1], out)


class PiecewiseConstantFunction(Function):
    type_name = "PiecewiseConstantFunction"

    def __init__(self, x, y):
        self.x, self.y = _check_xy(x, y, self.type_name, 1)

    def __repr__(self):
        return f"{self.type_name}(n={self.x.size})"

    def _eval(self, x, derivative):
        if derivative:
            return np.zeros(x.shape)
        k = np.clip(np.searchsorted(self.x, x, side="right") - 1, 0, self.x.size - 1)
        out = self.y[k]
        out = np.where(x <= self.x[0] + ROUNDOFF_ERROR, self.y[0], out)
        return np.where(x >= self.x[-1] - ROUNDOFF_ERROR, self.y[-1], out)


@dataclass(eq=False)
class MultiplierFunction(Function):
    function: Function = field(default_factory=Constant)
    scale: float = 1.0
    type_name = "MultiplierFunction"

    @property
    def n_args(self):  # type: ignore[override]
        return self.function.n_args

    def _eval(self, x, derivative):
        return self.scale * self.function._eval(x, derivative)


@dataclass(eq=False)
class Sine(Function):
    amplitude: float = 1.0
    omega: float = 1.0
    phase: float = 0.0
    offset: float = 0.0
    type_name = "Sine"

    def _eval(self, x, derivative):
        arg = self.omega * x + self.phase
        if derivative == 0:
            return self.amplitude * np.sin(arg) + self.offset
        if derivative == 1:
            return self.amplitude * self.omega * np.cos(arg)
        return -self.amplitude * self.omega**2 * np.sin(arg)


SUPPORTED_FUNCTIONS = (
    "Constant", "LinearFunction", "PolynomialFunction", "SimmSpline", "NaturalCubicSpline",
    "PiecewiseLinearFunction", "PiecewiseConstantFunction", "MultiplierFunction", "Sine",
)


def _child_text(elem: ET.Element, tag: str) -> str | None:
    child = elem.find(tag)
    return None if child is None else (child.text or "")


def _numbers(elem: ET.Element, tag: str, where: str) -> np.ndarray:
    text = _child_text(elem, tag)
    if text is None:
        raise ValueError(f"{where}/{elem.tag}: missing <{tag}>")
    try:
        return parse_numbers(text)
    except ValueError:
        raise ValueError(f"{where}/{elem.tag}/{tag}: expected numbers, found {text.strip()[:60]!r}") from None


def _scalar(elem: ET.Element, tag: str, where: str, default: float) -> float:
    if elem.find(tag) is None:
        return default
    values = _numbers(elem, tag, where)
    if values.size != 1:
        raise ValueError(f"{where}/{elem.tag}/{tag}: expected one number, found {values.size}")
    return float(values[0])


def _inner_function_element(elem: ET.Element) -> ET.Element | None:
    """The function element wrapped by ``elem`` (``<function><T/></function>`` or a direct child)."""
    holder = elem.find("function")
    if holder is not None:
        kids = list(holder)
        if kids:
            return kids[0]
        return None
    for child in elem:
        if child.tag not in ("scale",) and isinstance(child.tag, str):
            return child
    return None


def function_from_xml(elem: ET.Element, where: str = "") -> Function:
    """Build a :class:`Function` from an OpenSim function element (``<SimmSpline>``, ...).

    Raises :class:`UnsupportedFunction` for an unknown type and ``ValueError`` for a malformed one.
    """
    tag = elem.tag
    name = elem.get("name", "")
    if tag == "Constant":
        return Constant(_scalar(elem, "value", where, 0.0))
    if tag == "LinearFunction":
        coeffs = _numbers(elem, "coefficients", where) if elem.find("coefficients") is not None else np.array([1.0, 0.0])
        if coeffs.size != 2:
            raise ValueError(f"{where}/LinearFunction/coefficients: expected 2 numbers (slope intercept), found {coeffs.size}")
        return LinearFunction(float(coeffs[0]), float(coeffs[1]))
    if tag == "PolynomialFunction":
        coeffs = _numbers(elem, "coefficients", where)
        if coeffs.size < 1:
            raise ValueError(f"{where}/PolynomialFunction/coefficients: expected at least one number")
        return PolynomialFunction(coeffs)
    if tag in ("SimmSpline", "NaturalCubicSpline", "PiecewiseLinearFunction", "PiecewiseConstantFunction"):
        x = _numbers(elem, "x", where)
        y = _numbers(elem, "y", where)
        cls = {"SimmSpline": SimmSpline, "NaturalCubicSpline": NaturalCubicSpline,
               "PiecewiseLinearFunction": PiecewiseLinearFunction,
               "PiecewiseConstantFunction": PiecewiseConstantFunction}[tag]
        try:
            return cls(x, y)
        except ValueError as exc:
            raise ValueError(f"{where}/{tag}: {exc}") from None
    if tag == "MultiplierFunction":
        inner = _inner_function_element(elem)
        if inner is None:
            raise ValueError(f"{where}/MultiplierFunction: missing the inner <function>")
        return MultiplierFunction(function_from_xml(inner, where + "/MultiplierFunction"),
                                  _scalar(elem, "scale", where, 1.0))
    if tag == "Sine":
        return Sine(_scalar(elem, "amplitude", where, 1.0), _scalar(elem, "omega", where, 1.0),
                    _scalar(elem, "phase", where, 0.0), _scalar(elem, "offset", where, 0.0))
    raise UnsupportedFunction(tag, name, where)


def is_identity_linear(func: Function) -> bool:
    return isinstance(func, LinearFunction) and func.slope == 1.0 and func.intercept == 0.0


def unit_slope(func: Function) -> bool:
    """True for a ``LinearFunction`` of slope +-1 (OpenSim's test for a 'pure' coordinate axis)."""
    return isinstance(func, LinearFunction) and func.slope in (1.0, -1.0)

