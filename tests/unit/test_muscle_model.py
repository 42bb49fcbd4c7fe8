"""Rigid-tendon muscle model: Millard 2012 and Thelen 2003 curves, fibre kinematics, force gains.

Reference numbers marked "OpenSim 4.6" were computed with the ``opensim`` 4.6 Python package
(PyPI), not a dependency of this project:

* curve values: ``opensim.ActiveForceLengthCurve().calcValue(x)``, ``ForceVelocityCurve()``,
  ``FiberForceLengthCurve()`` (default parameters);
* gains: a one-muscle model (ground -> slider-jointed body, two path points, F_max = 1000 N,
  v_max = 10 l_opt/s), path length and lengthening speed set through the slider coordinate,
  ``muscle.calcInextensibleTendonActiveFiberForce(state, 1.0)``; the Millard muscle with
  ``ignore_tendon_compliance`` true and ``fiber_damping`` 0.
"""

import math

import numpy as np
import pytest

from kneeflow.errors import InputError
from kneeflow.ms.muscle_model import (RigidTendonMuscles, fiber_kinematics, force_coefficients,
                                      millard_active_force_length_curve, millard_fiber_force_length_curve,
                                      millard_force_velocity_curve, muscle_volumes, thelen_active_force_length,
                                      thelen_force_velocity, thelen_passive_force_length)
from kneeflow.ms.osim import GeometryPath, Muscle

# OpenSim 4.6 default curves
FAL_REF = {0.3: 0.1, 0.4421: 0.1, 0.5: 0.11765335492808801, 0.6: 0.4511018783255816,
           0.73: 0.8063052463472585, 0.8: 0.87067661327986, 0.9: 0.9567598325429589,
           0.95: 0.9950854277615286, 1.0: 1.0, 1.05: 0.996440999578492, 1.2: 0.823680970871459,
           1.5: 0.4033687054999136, 1.8: 0.1000104763637777, 1.8123: 0.1, 2.0: 0.1}
FV_REF = {-1.2: 0.0, -1.0: 0.0, -0.95: 0.0028515625000000164, -0.9: 0.012499999999999997,
          -0.5: 0.15808560444169842, -0.25: 0.38733295421975483, -0.1: 0.6252142843129728, 0.0: 1.0,
          0.1: 1.225153837753858, 0.25: 1.2832108099478385, 0.5: 1.3311315693144758,
          0.9: 1.3924999999999998, 0.95: 1.3991328124999998, 1.0: 1.4, 1.2: 1.4}
FPE_REF = {0.9: 0.0, 1.0: 0.0, 1.01: 9.529054962971643e-05, 1.05: 0.006505492810261267,
           1.1: 0.01704483509737836, 1.2: 0.04969203020562088, 1.3: 0.12611118348262854,
           1.5: 0.4602615047912092, 1.6: 0.7170695270830669, 1.7: 1.0, 1.8: 1.285714285714286}

# OpenSim 4.6 calcInextensibleTendonActiveFiberForce(s, 1): (type, l_opt, l_TS, phi_opt,
# path length, lengthening speed, gain N)
GAIN_REF = [
    ("millard", 0.1, 0.2, 0.0, 0.26, -0.3, 148.97174998532722),
    ("millard", 0.1, 0.2, 0.0, 0.26, 0.0, 451.1018783255816),
    ("millard", 0.1, 0.2, 0.0, 0.26, 0.7, 614.5730098445224),
    ("millard", 0.1, 0.2, 0.0, 0.30000000000000004, -0.3, 330.23970225592205),
    ("millard", 0.1, 0.2, 0.0, 0.30000000000000004, 0.0, 1000.0),
    ("millard", 0.1, 0.2, 0.0, 0.30000000000000004, 0.7, 1362.3818462599172),
    ("millard", 0.1, 0.2, 0.0, 0.35000000000000003, -0.3, 133.20044253802368),
    ("millard", 0.1, 0.2, 0.0, 0.35000000000000003, 0.0, 403.3447269607786),
    ("millard", 0.1, 0.2, 0.0, 0.35000000000000003, 0.7, 549.5095337960279),
    ("millard", 0.08, 0.25, 0.3, 0.298, -0.24, 250.87276594581886),
    ("millard", 0.08, 0.25, 0.3, 0.298, 0.0, 687.8372704590543),
    ("millard", 0.08, 0.25, 0.3, 0.298, 0.5599999999999999, 929.5149193897885),
    ("millard", 0.08, 0.25, 0.3, 0.33, -0.24, 342.9348728914775),
    ("millard", 0.08, 0.25, 0.3, 0.33, 0.0, 997.7761014642842),
    ("millard", 0.08, 0.25, 0.3, 0.33, 0.5599999999999999, 1354.9898107341176),
    ("millard", 0.08, 0.25, 0.3, 0.37, -0.24, 122.05081225836938),
    ("millard", 0.08, 0.25, 0.3, 0.37, 0.0, 362.82919051377394),
    ("millard", 0.08, 0.25, 0.3, 0.37, 0.5599999999999999, 493.5832096697308),
    ("thelen", 0.1, 0.2, 0.0, 0.26, -0.3, 222.9767306430786),
    ("thelen", 0.1, 0.2, 0.0, 0.26, 0.0, 700.7840105925328),
    ("thelen", 0.1, 0.2, 0.0, 0.26, 0.7, 1041.8030297471244),
    ("thelen", 0.1, 0.2, 0.0, 0.30000000000000004, -0.3, 318.1818181818182),
    ("thelen", 0.1, 0.2, 0.0, 0.30000000000000004, 0.0, 1000.0),
    ("thelen", 0.1, 0.2, 0.0, 0.30000000000000004, 0.7, 1486.6250000000002),
    ("thelen", 0.1, 0.2, 0.0, 0.35000000000000003, -0.3, 182.55790659827395),
    ("thelen", 0.1, 0.2, 0.0, 0.35000000000000003, 0.0, 573.7534207374325),
    ("thelen", 0.1, 0.2, 0.0, 0.35000000000000003, 0.7, 852.9561791037858),
    ("thelen", 0.08, 0.25, 0.3, 0.298, -0.24, 247.45592135713457),
    ("thelen", 0.08, 0.25, 0.3, 0.298, 0.0, 703.0556145034767),
    ("thelen", 0.08, 0.25, 0.3, 0.298, 0.5599999999999999, 1029.6697593146573),
    ("thelen", 0.08, 0.25, 0.3, 0.33, -0.24, 316.3133913783316),
    ("thelen", 0.08, 0.25, 0.3, 0.33, 0.0, 955.1133494544936),
    ("thelen", 0.08, 0.25, 0.3, 0.33, 0.5599999999999999, 1411.5006556581939),
    ("thelen", 0.08, 0.25, 0.3, 0.37, -0.24, 170.8004716044383),
    ("thelen", 0.08, 0.25, 0.3, 0.37, 0.0, 527.0195022681428),
    ("thelen", 0.08, 0.25, 0.3, 0.37, 0.5599999999999999, 781.3495829464806),
]

# OpenSim 4.6, non-pennated Millard muscle (l_opt 0.1, l_TS 0.2): (ignore_tendon_compliance,
# fiber_damping) configurations -> gains at path lengths 0.245 and 0.39 (l~ = 0.45, 1.9) and
# speed -0.97, 0, 0.97 m/s. The default (elastic, damped) and rigid configurations use an active
# force-length floor of 0 (minimum_value reset by Millard2012EquilibriumMuscle), the classic
# elastic undamped one keeps 0.1 and raises the force-velocity end slopes.
CONFIG_REF = {
    (None, None): {0.245: [3.86118745020539e-05, 0.04869372833901841, 0.06816651179993344],
                   0.39: [0.0, 0.0, 0.0]},
    (False, 0.0): {0.245: [0.4146650214816752, 100.0041804084934, 139.7760087944195],
                   0.39: [0.4146476875145287, 100.0, 139.7701658305359]},
    (True, None): {0.245: [3.86118745020539e-05, 0.04869372833901841, 0.06816651179993344],
                   0.39: [0.0, 0.0, 0.0]},
}


def _muscle(kind="millard", lopt=0.1, lts=0.2, penn=0.0, fmax=1000.0, vmax=10.0, props=None,
            curves=None, name="m"):
    typ = {"millard": "Millard2012EquilibriumMuscle", "thelen": "Thelen2003Muscle"}.get(kind, kind)
    if props is None:
        props = {"ignore_tendon_compliance": True, "fiber_damping": 0.0} if kind == "millard" else {}
    return Muscle(name=name, type=typ, max_isometric_force=fmax, optimal_fiber_length=lopt,
                  tendon_slack_length=lts, pennation_angle_at_optimal=penn, max_contraction_velocity=vmax,
                  path=GeometryPath([], []), curves=curves or {}, properties=props)


# --------------------------------------------------------------------------------------------
# Millard curves
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("builder, ref", [(millard_active_force_length_curve, FAL_REF),
                                          (millard_force_velocity_curve, FV_REF),
                                          (millard_fiber_force_length_curve, FPE_REF)])
def test_millard_default_curves_match_opensim(builder, ref):
    curve = builder()
    x = np.array(list(ref))
    assert np.allclose(curve(x), list(ref.values()), rtol=0, atol=1e-12)


def test_millard_anchor_values():
    fal, fv, fpe = (millard_active_force_length_curve(), millard_force_velocity_curve(),
                    millard_fiber_force_length_curve())
    assert fal(np.array([1.0]))[0] == pytest.approx(1.0, abs=1e-14)      # optimal length
    assert fv(np.array([0.0]))[0] == pytest.approx(1.0, abs=1e-14)       # isometric
    assert fv(np.array([-1.0]))[0] == pytest.approx(0.0, abs=1e-14)      # v_max shortening
    assert fv(np.array([1.0]))[0] == pytest.approx(1.4, abs=1e-14)       # eccentric plateau
    assert fpe(np.array([1.7]))[0] == pytest.approx(1.0, abs=1e-14)      # strain_at_one_norm_force
    assert np.all(fpe(np.linspace(0.2, 1.0, 50)) == 0.0)                  # slack below l~ = 1 + e0
    assert fv.derivative(np.array([0.0]))[0] == pytest.approx(5.0, rel=1e-9)   # isometric_slope
    assert fpe.derivative(np.array([1.7]))[0] == pytest.approx(2 / 0.7, rel=1e-9)


def test_millard_curves_monotone_and_smooth():
    fal, fv, fpe = (millard_active_force_length_curve(), millard_force_velocity_curve(),
                    millard_fiber_force_length_curve())
    x = np.linspace(-1.0, 1.0, 20001)
    y = fv(x)
    assert np.all(np.diff(y) >= -1e-14)
    x = np.linspace(0.9, 2.0, 20001)
    assert np.all(np.diff(fpe(x)) >= -1e-14)
    lo, hi = fal.x0, fal.x1
    x1 = np.linspace(lo, 1.0, 20001)
    x2 = np.linspace(1.0, hi, 20001)
    assert np.all(np.diff(fal(x1)) >= -1e-14) and np.all(np.diff(fal(x2)) <= 1e-14)
    # continuity of value and slope across every Bezier junction and the domain ends
    for curve in (fal, fv, fpe):
        knots = np.concatenate([curve.ctrl_x[:, 0], curve.ctrl_x[-1:, 5]])
        h = 1e-7
        left, right = curve(knots - h), curve(knots + h)
        slope = np.maximum(np.abs(curve.derivative(knots)), 1.0)
        assert np.all(np.abs(right - left) <= 3 * h * slope)
        dl, dr = curve.derivative(knots - h), curve.derivative(knots + h)
        assert np.allclose(dl, dr, atol=1e-4)


def test_millard_custom_parameters_and_validation():
    # a steeper passive curve: still 0 at 1 + e0, 1 at 1 + e1, with the given stiffness
    p = {"strain_at_zero_force": 0.1, "strain_at_one_norm_force": 0.5,
         "stiffness_at_low_force": 0.5, "stiffness_at_one_norm_force": 6.0, "curviness": 0.5}
    fpe = millard_fiber_force_length_curve(p)
    assert fpe(np.array([1.1, 1.5]))[0] == 0.0 and fpe(np.array([1.5]))[0] == pytest.approx(1.0)
    assert fpe.derivative(np.array([1.5]))[0] == pytest.approx(6.0)
    with pytest.raises(InputError, match="all given or all absent"):
        millard_fiber_force_length_curve({"stiffness_at_low_force": 0.3})
    with pytest.raises(InputError, match="shallow_ascending_slope"):
        millard_active_force_length_curve({"shallow_ascending_slope": 5.0})
    with pytest.raises(InputError, match="max_eccentric_velocity_force_multiplier"):
        millard_force_velocity_curve({"max_eccentric_velocity_force_multiplier": 0.9})
    fal = millard_active_force_length_curve({"minimum_value": 0.0, "max_norm_active_fiber_length": 1.6})
    assert fal(np.array([1.0]))[0] == pytest.approx(1.0) and fal(np.array([1.7]))[0] == 0.0


# --------------------------------------------------------------------------------------------
# Thelen curves
# --------------------------------------------------------------------------------------------

def test_thelen_curves_hand_computed():
    # f_AL = exp(-(l-1)^2 / 0.45)
    assert thelen_active_force_length(1.0) == 1.0
    assert thelen_active_force_length(1.2) == pytest.approx(math.exp(-0.04 / 0.45), rel=1e-14)
    assert thelen_active_force_length(0.7) == pytest.approx(0.818730753, rel=1e-9)
    # f_PE = (exp(5 (l-1)/0.6) - 1) / (exp(5) - 1), 0 below l = 1
    assert thelen_passive_force_length(1.3) == pytest.approx((math.exp(2.5) - 1) / (math.exp(5) - 1), rel=1e-12)
    assert thelen_passive_force_length(1.3) == pytest.approx(0.0758586, rel=1e-5)
    assert thelen_passive_force_length(1.6) == pytest.approx(1.0, rel=1e-12)
    assert np.all(thelen_passive_force_length(np.linspace(0.3, 1.0, 20)) == 0.0)
    # f_V (a = 1, Af = 0.25, Flen = 1.4, threshold 0.95):
    #   shortening (1 + v)/(1 - 4v): v = -0.3 -> 0.7/2.2; v = -0.5 -> 1/6
    #   lengthening c = (2 + 8)/0.4 = 25: (1 + 35 v)/(1 + 25 v): v = 0.1 -> 4.5/3.5
    #   beyond f0 = 1.33 (v0 = 0.33/1.75) linear with dv/df = 1/1.75 + 0.33*25/1.75^2
    assert thelen_force_velocity(0.0) == pytest.approx(1.0, abs=1e-15)
    assert thelen_force_velocity(-0.3) == pytest.approx(0.7 / 2.2, rel=1e-14)
    assert thelen_force_velocity(-0.5) == pytest.approx(1 / 6, rel=1e-14)
    assert thelen_force_velocity(0.1) == pytest.approx(4.5 / 3.5, rel=1e-14)
    v0, dvdf = 0.33 / 1.75, 1 / 1.75 + 0.33 * 25 / 1.75 ** 2
    assert thelen_force_velocity(0.7) == pytest.approx(1.33 + (0.7 - v0) / dvdf, rel=1e-14)
    assert thelen_force_velocity(0.7) == pytest.approx(1.486625, rel=1e-12)
    assert thelen_force_velocity(-1.0) == 0.0 and thelen_force_velocity(-1.5) == 0.0   # clamped
    v = np.linspace(-1.2, 1.5, 5001)
    assert np.all(np.diff(thelen_force_velocity(v)) >= -1e-14)
    # continuity at the extrapolation threshold
    assert thelen_force_velocity(v0 - 1e-9) == pytest.approx(thelen_force_velocity(v0 + 1e-9), abs=1e-8)


# --------------------------------------------------------------------------------------------
# rigid tendon and gains
# --------------------------------------------------------------------------------------------

def test_fiber_kinematics_parallelogram():
    lopt, lts, phi0 = 0.08, 0.25, 0.3
    h = lopt * math.sin(phi0)
    lmt = np.array([[0.31, 0.33]])
    vmt = np.array([[0.2, -0.1]])
    k = fiber_kinematics(lmt, vmt, [lopt] * 2, [lts] * 2, [phi0] * 2, [10.0] * 2)
    l = np.sqrt(h ** 2 + (lmt - lts) ** 2)
    assert np.allclose(k.fiber_length, l)
    assert np.allclose(np.sin(k.pennation_angle), h / l)
    assert np.allclose(k.fiber_length * np.cos(k.pennation_angle), lmt - lts)   # rigid tendon
    assert np.allclose(k.fiber_velocity, vmt * (lmt - lts) / l)               # v cos(phi)
    assert np.allclose(k.norm_fiber_velocity, k.fiber_velocity / (lopt * 10.0))
    # at l_MT = l_TS + l_opt cos(phi0) the fibre is at its optimal length and angle
    k = fiber_kinematics([[lts + lopt * math.cos(phi0)]], [[0.0]], [lopt], [lts], [phi0], [10.0])
    assert k.norm_fiber_length[0, 0] == pytest.approx(1.0) and k.pennation_angle[0, 0] == pytest.approx(phi0)


def test_gains_match_opensim_calcInextensibleTendonActiveFiberForce():
    muscles = [_muscle(kind, lopt, lts, penn, name=f"m{i}")
               for i, (kind, lopt, lts, penn, *_rest) in enumerate(GAIN_REF)]
    L = np.array([[row[4] for row in GAIN_REF]])
    V = np.array([[row[5] for row in GAIN_REF]])
    ref = np.array([row[6] for row in GAIN_REF])
    quirk = RigidTendonMuscles(muscles, opensim_millard_pennation_quirk=True)
    g, _ = quirk.force_coefficients(L, V)
    assert np.allclose(g[0], ref, rtol=0, atol=1e-8)
    # the physically consistent default differs only for pennated Millard muscles, by the cosine
    # of the true versus OpenSim's pennation angle
    g2, _ = force_coefficients(muscles, L, V)
    k = quirk.fiber_kinematics(L, V)
    same = np.array([not (row[0] == "millard" and row[3] > 0) for row in GAIN_REF])
    assert np.allclose(g2[0, same], ref[same], atol=1e-8)
    assert np.all(g2[0, ~same] < ref[~same])
    h = np.array([row[1] * math.sin(row[3]) for row in GAIN_REF])[~same]
    cos_quirk = np.cos(np.arcsin(h / k.norm_fiber_length[0, ~same]))
    assert np.allclose(g2[0, ~same] / ref[~same], k.cos_pennation[0, ~same] / cos_quirk, rtol=1e-10)


@pytest.mark.parametrize("config", list(CONFIG_REF))
def test_millard_configuration_adjusts_curves_like_opensim(config):
    rigid, damping = config
    props = {}
    if rigid is not None:
        props["ignore_tendon_compliance"] = rigid
    if damping is not None:
        props["fiber_damping"] = damping
    m = _muscle("millard", props=props)
    for L, ref in CONFIG_REF[config].items():
        g, _ = force_coefficients([m], np.full((3, 1), L), np.array([[-0.97], [0.0], [0.97]]))
        assert np.allclose(g[:, 0], ref, rtol=0, atol=1e-9)


def test_force_coefficients_passive_and_shapes():
    ms = [_muscle("millard", name="a"), _muscle("thelen", lopt=0.08, lts=0.25, penn=0.3, name="b")]
    n = 7
    L = np.column_stack([np.linspace(0.25, 0.38, n), np.linspace(0.29, 0.36, n)])
    G, P = force_coefficients({m.name: m for m in ms}, L, np.zeros_like(L))
    assert G.shape == P.shape == (n, 2)
    M = RigidTendonMuscles(ms)
    fal, fv, fpe, k = M.multipliers(L)
    assert np.allclose(fv, 1.0)                                             # isometric
    assert np.allclose(P, 1000.0 * fpe * k.cos_pennation)
    assert np.all(P[k.norm_fiber_length <= 1.0] == 0.0)                      # slack fibres
    assert np.all(P[k.norm_fiber_length > 1.01] > 0.0)
    # Millard passive at l~ = 1.6 (OpenSim 4.6 default curve value)
    G1, P1 = force_coefficients([ms[0]], [[0.2 + 0.16]])
    assert P1[0, 0] == pytest.approx(1000.0 * FPE_REF[1.6], rel=1e-12)
    # fibre shorter than its minimum length: no force at all
    G2, P2 = force_coefficients([ms[0]], [[0.2 + 0.03]])
    assert G2[0, 0] == 0.0 and P2[0, 0] == 0.0


def test_muscle_volumes_and_bad_input():
    v = muscle_volumes([600.0, 1200.0], [0.1, 0.05])
    assert np.allclose(v, [600 * 0.1 / 0.6e6, 1200 * 0.05 / 0.6e6])
    with pytest.raises(InputError, match="type"):
        RigidTendonMuscles([_muscle("DeGrooteFregly2016Muscle", props={})], source="model.osim")
    with pytest.raises(InputError, match="optimal_fiber_length"):
        RigidTendonMuscles([_muscle("thelen", lopt=-0.1)])
    with pytest.raises(InputError, match="mtu_length") as exc:
        force_coefficients([_muscle("thelen")], np.zeros((3, 2)), source="x.osim")
    assert exc.value.path == "x.osim"
    with pytest.raises(InputError, match="Flen"):
        RigidTendonMuscles([_muscle("thelen", props={"Flen": 0.9})])
    with pytest.raises(InputError, match="FiberForceLengthCurve"):
        RigidTendonMuscles([_muscle("millard", curves={"FiberForceLengthCurve": {"curviness": 0.5}})])
