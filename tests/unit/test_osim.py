"""OpenSim import: function types, a hand-written .osim parsed, its kinematics by hand, bad input."""
import math

import numpy as np
import pytest

from kneeflow.errors import InputError
from kneeflow.ms import functions as F
from kneeflow.ms.kinematics import (body_transforms, coordinate_values, default_coordinates,
                                    frame_transform, marker_positions, path_point_positions)
from kneeflow.ms.osim import parse_force_set, parse_marker_set, parse_osim

import xml.etree.ElementTree as ET


# --------------------------------------------------------------------------------------------
# functions
# --------------------------------------------------------------------------------------------

def _fd(func, x, order, h=1e-5):
    if order == 1:
        return (func.evaluate(x + h) - func.evaluate(x - h)) / (2 * h)
    return (func.evaluate(x + h, 1) - func.evaluate(x - h, 1)) / (2 * h)


def test_constant_linear_polynomial_sine_multiplier():
    x = np.linspace(-2, 3, 11)
    c = F.Constant(0.7)
    assert np.allclose(c(x), 0.7) and np.allclose(c.derivative(x), 0) and np.allclose(c.derivative(x, 2), 0)
    lin = F.LinearFunction(-1.5, 0.2)
    assert np.allclose(lin(x), -1.5 * x + 0.2)
    assert np.allclose(lin.derivative(x), -1.5) and np.allclose(lin.derivative(x, 2), 0)
    poly = F.PolynomialFunction(np.array([2.0, -1.0, 0.5, 3.0]))       # highest power first
    assert np.allclose(poly(x), 2 * x**3 - x**2 + 0.5 * x + 3)
    assert np.allclose(poly.derivative(x), 6 * x**2 - 2 * x + 0.5)
    assert np.allclose(poly.derivative(x, 2), 12 * x - 2)
    sine = F.Sine(2.0, 3.0, 0.1, -1.0)
    assert np.allclose(sine(x), 2 * np.sin(3 * x + 0.1) - 1)
    assert np.allclose(sine.derivative(x, 2), -18 * np.sin(3 * x + 0.1))
    mult = F.MultiplierFunction(poly, 1.5)
    assert np.allclose(mult(x), 1.5 * poly(x)) and np.allclose(mult.derivative(x, 2), 1.5 * poly.derivative(x, 2))
    for func in (lin, poly, sine, mult):
        xi = np.array([-0.7, 0.3, 1.9])
        assert np.allclose(func.derivative(xi), _fd(func, xi, 1), atol=1e-6)
        assert np.allclose(func.derivative(xi, 2), _fd(func, xi, 2), atol=1e-5)


def test_scalar_in_scalar_out_and_shapes():
    s = F.SimmSpline([0, 1, 2, 3], [0, 1, 0, 1])
    assert np.ndim(s(0.5)) == 0
    assert s(np.zeros((2, 3))).shape == (2, 3)
    assert np.ndim(F.Constant(1.0)(0.0)) == 0
    with pytest.raises(ValueError):
        s.evaluate(0.5, 3)


@pytest.mark.parametrize("cls", [F.SimmSpline, F.NaturalCubicSpline])
def test_simm_spline_reproduces_cubic_exactly(cls):
    # FMM end conditions match the third derivative of the cubic through the end points,
    # so data from any cubic give that cubic back (value, slope, curvature), on uneven knots.
    xk = np.array([-0.4, 0.0, 0.3, 0.35, 0.9, 1.4, 2.0])
    p = np.array([0.8, -1.3, 0.25, 0.1])
    s = cls(xk, np.polyval(p, xk))
    t = np.linspace(-0.4, 2.0, 97)
    assert np.allclose(s(t), np.polyval(p, t), atol=1e-12)
    assert np.allclose(s.derivative(t), np.polyval(np.polyder(p), t), atol=1e-11)
    assert np.allclose(s.derivative(t, 2), np.polyval(np.polyder(p, 2), t), atol=1e-10)


def test_simm_spline_three_points_is_the_parabola_and_two_points_the_line():
    xk = np.array([0.0, 0.5, 2.0])
    p = np.array([1.5, -0.5, 0.2])
    s = F.SimmSpline(xk, np.polyval(p, xk))
    t = np.linspace(0, 2, 21)
    assert np.allclose(s(t), np.polyval(p, t), atol=1e-12)
    line = F.SimmSpline([1.0, 3.0], [2.0, 3.0])
    assert np.allclose(line([1.0, 2.0, 5.0]), [2.0, 2.5, 4.0])
    assert np.allclose(line.derivative([0.0, 2.0]), 0.5) and np.allclose(line.derivative(2.0, 2), 0)


def test_simm_spline_four_points_is_the_interpolating_cubic():
    xk = np.array([0.0, 0.7, 1.1, 2.5])
    yk = np.array([0.3, -0.2, 0.9, 0.1])
    lagrange = np.polyfit(xk, yk, 3)
    t = np.linspace(0, 2.5, 26)
    assert np.allclose(F.SimmSpline(xk, yk)(t), np.polyval(lagrange, t), atol=1e-12)


def _fmm_reference(xk, yk, t):
    """Independent FMM spline: second derivatives M from the interior C2 equations plus
    s'''(x0) = 6 f[x0..x3] and s'''(xn-1) = 6 f[xn-4..xn-1] (third divided differences)."""
    n = xk.size
    h = np.diff(xk)
    A = np.zeros((n, n))
    rhs = np.zeros(n)
    for i in range(1, n - 1):
        A[i, i - 1:i + 2] = h[i - 1], 2 * (h[i - 1] + h[i]), h[i]
        rhs[i] = 6 * ((yk[i + 1] - yk[i]) / h[i] - (yk[i] - yk[i - 1]) / h[i - 1])

    def dd3(x, y):
        d1 = np.diff(y) / np.diff(x)
        d2 = np.diff(d1) / (x[2:] - x[:-2])
        return (d2[1] - d2[0]) / (x[3] - x[0])

    A[0, :2] = -1 / h[0], 1 / h[0]
    rhs[0] = 6 * dd3(xk[:4], yk[:4])
    A[-1, -2:] = -1 / h[-1], 1 / h[-1]
    rhs[-1] = 6 * dd3(xk[-4:], yk[-4:])
    M = np.linalg.solve(A, rhs)
    k = np.clip(np.searchsorted(xk, t, side="right") - 1, 0, n - 2)
    a, b, hk = xk[k + 1] - t, t - xk[k], h[k]
    return (M[k] * a**3 / (6 * hk) + M[k + 1] * b**3 / (6 * hk)
            + (yk[k] / hk - M[k] * hk / 6) * a + (yk[k + 1] / hk - M[k + 1] * hk / 6) * b)


def test_simm_spline_matches_an_independent_fmm_solution():
    rng = np.random.default_rng(3)
    xk = np.cumsum(rng.uniform(0.1, 0.6, 9))
    yk = rng.normal(size=9)
    t = np.linspace(xk[0], xk[-1], 200)
    assert np.allclose(F.SimmSpline(xk, yk)(t), _fmm_reference(xk, yk, t), atol=1e-12)


def test_simm_spline_interpolates_is_c2_and_extrapolates_linearly():
    # The knee_l tibial translation spline of DM.osim (irregular data).
    xk = np.array([-0.174533, 0, 0.174533, 0.349066, 0.523599, 0.698132, 0.872665, 1.0472, 1.22173,
                   1.39626, 1.5708, 1.74533, 1.91986, 2.0944])
    yk = np.array([-0.001741, 0, 0.001623, 0.002957, 0.003863, 0.00424, 0.004023, 0.003197, 0.001786,
                   -0.00014, -0.002486, -0.005122, -0.00791, -0.01071])
    s = F.SimmSpline(xk, yk)
    assert np.allclose(s(xk), yk, atol=1e-15)
    eps = 1e-9
    inner = xk[1:-1]
    for order in (0, 1, 2):                     # continuity of value, slope, curvature at knots
        left, right = s.evaluate(inner - eps, order), s.evaluate(inner + eps, order)
        assert np.allclose(left, right, atol=1e-6)
    t = np.linspace(xk[0] + 1e-3, xk[-1] - 1e-3, 40)
    assert np.allclose(s.derivative(t), _fd(s, t, 1), atol=1e-7)
    assert np.allclose(s.derivative(t, 2), _fd(s, t, 2), atol=1e-6)
    # outside: straight lines with the end slopes, zero curvature
    lo, hi = xk[0] - 0.3, xk[-1] + 0.2
    assert math.isclose(s(lo), yk[0] - 0.3 * s.derivative(xk[0]), abs_tol=1e-15)
    assert math.isclose(s(hi), yk[-1] + 0.2 * s.derivative(xk[-1]), abs_tol=1e-15)
    assert s.derivative(lo, 2) == 0 and s.derivative(hi, 2) == 0
    # NaturalCubicSpline runs OpenSim's same code
    assert np.allclose(F.NaturalCubicSpline(xk, yk)(t), s(t))


def test_piecewise_linear_and_constant():
    pl = F.PiecewiseLinearFunction([0, 1, 3], [0, 2, 1])
    assert np.allclose(pl([-1, 0, 0.5, 1, 2, 3, 4]), [-2, 0, 1, 2, 1.5, 1, 0.5])
    assert np.allclose(pl.derivative([-1, 0.5, 2, 4]), [2, 2, -0.5, -0.5])
    assert np.allclose(pl.derivative([0.5, 2], 2), 0)
    pc = F.PiecewiseConstantFunction([0, 1, 3], [5, 6, 7])
    assert np.allclose(pc([-1, 0, 0.5, 1, 2, 3, 9]), [5, 5, 5, 6, 6, 7, 7])
    assert np.allclose(pc.derivative([0.5, 2]), 0)


def test_function_from_xml_and_unsupported():
    e = ET.fromstring("<MultiplierFunction name='function'><function><SimmSpline><x>0 1 2</x>"
                      "<y>0 1 4</y></SimmSpline></function><scale>2</scale></MultiplierFunction>")
    f = F.function_from_xml(e)
    assert isinstance(f, F.MultiplierFunction) and math.isclose(f(1.0), 2.0)
    poly = F.function_from_xml(ET.fromstring("<PolynomialFunction><coefficients>1 0 -2</coefficients>"
                                             "</PolynomialFunction>"))
    assert math.isclose(poly(3.0), 7.0)
    with pytest.raises(F.UnsupportedFunction):
        F.function_from_xml(ET.fromstring("<GCVSpline name='function'><x>0 1</x></GCVSpline>"))
    with pytest.raises(ValueError):
        F.function_from_xml(ET.fromstring("<SimmSpline><x>0 1 2</x><y>0 1</y></SimmSpline>"))


# --------------------------------------------------------------------------------------------
# a hand-written model: ground, thigh (CustomJoint), shank (PinJoint), foot (WeldJoint)
# --------------------------------------------------------------------------------------------

MINI = """<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000">
 <Model name="mini">
  <defaults>
   <Thelen2003Muscle name="default">
    <max_contraction_velocity>7</max_contraction_velocity>
    <pennation_angle_at_optimal>0.05</pennation_angle_at_optimal>
   </Thelen2003Muscle>
  </defaults>
  <Ground name="ground"/>
  <gravity>0 -9.81 0</gravity>
  <length_units>meters</length_units>
  <BodySet name="bodyset"><objects>
   <Body name="thigh">
    <mass>8</mass><mass_center>0 -0.2 0</mass_center>
    <inertia>0.1 0.02 0.11 0.001 0.002 0.003</inertia>
    <components>
     <PhysicalOffsetFrame name="knee_site">
      <socket_parent>..</socket_parent>
      <translation>0.01 -0.4 0</translation>
      <orientation>0.1 0.2 0.3</orientation>
      <components>
       <PhysicalOffsetFrame name="implant">
        <socket_parent>..</socket_parent>
        <translation>0 0.02 0.005</translation>
        <orientation>0 0 1.5707963267948966</orientation>
        <components><Mesh name="implant_mesh"><socket_frame>..</socket_frame><mesh_file>implant.stl</mesh_file></Mesh></components>
       </PhysicalOffsetFrame>
      </components>
     </PhysicalOffsetFrame>
    </components>
    <attached_geometry>
     <Mesh name="thigh_mesh"><socket_frame>..</socket_frame><scale_factors>1 1 1.1</scale_factors><mesh_file>thigh.stl</mesh_file></Mesh>
    </attached_geometry>
    <WrapObjectSet name="wrapobjectset"><objects>
     <WrapCylinder name="cyl"><active>true</active><xyz_body_rotation>0 0 0.5</xyz_body_rotation>
      <translation>0 -0.38 0</translation><quadrant>-x</quadrant><radius>0.03</radius><length>0.1</length></WrapCylinder>
     <WrapEllipsoid name="ell"><dimensions>0.01 0.02 0.03</dimensions></WrapEllipsoid>
    </objects></WrapObjectSet>
   </Body>
   <Body name="shank"><mass>3</mass><mass_center>0 -0.18 0</mass_center><inertia>0.04 0.004 0.04 0 0 0</inertia>
    <WrapObjectSet><objects><WrapSphere name="sph"><radius>0.02</radius></WrapSphere>
     <WrapTorus name="tor"><inner_radius>0.01</inner_radius><outer_radius>0.05</outer_radius><active>false</active></WrapTorus>
    </objects></WrapObjectSet>
   </Body>
   <Body name="foot"><mass>1</mass><mass_center>0.05 0 0</mass_center><inertia>0.001 0.004 0.004 0 0 0</inertia></Body>
  </objects></BodySet>
  <JointSet name="jointset"><objects>
   <CustomJoint name="hip">
    <socket_parent_frame>ground_offset</socket_parent_frame>
    <socket_child_frame>thigh_offset</socket_child_frame>
    <coordinates>
     <Coordinate name="hip_flex"><default_value>0.3</default_value><range>-1 2</range><clamped>true</clamped><locked>false</locked></Coordinate>
     <Coordinate name="hip_tz"><default_value>0.01</default_value><range>-0.1 0.1</range></Coordinate>
     <Coordinate name="hip_tx"><default_value>0</default_value><range>-1 1</range><locked>true</locked></Coordinate>
    </coordinates>
    <frames>
     <PhysicalOffsetFrame name="ground_offset"><socket_parent>/ground</socket_parent>
      <translation>0 1 0</translation><orientation>0 0.5 0</orientation></PhysicalOffsetFrame>
     <PhysicalOffsetFrame name="thigh_offset"><socket_parent>/bodyset/thigh</socket_parent>
      <translation>0 0.05 0</translation><orientation>0.2 0 0</orientation></PhysicalOffsetFrame>
    </frames>
    <SpatialTransform>
     <TransformAxis name="rotation1"><coordinates>hip_flex</coordinates><axis>0 0 1</axis>
      <LinearFunction name="function"><coefficients>-1 0</coefficients></LinearFunction></TransformAxis>
     <TransformAxis name="rotation2"><coordinates></coordinates><axis>1 1 0</axis>
      <Constant name="function"><value>0.1</value></Constant></TransformAxis>
     <TransformAxis name="rotation3"><coordinates>hip_flex</coordinates><axis>0 1 0</axis>
      <SimmSpline name="function"><x>-1 0 0.3 1 2</x><y>0.2 0 -0.05 -0.1 -0.3</y></SimmSpline></TransformAxis>
     <TransformAxis name="translation1"><coordinates>hip_tx</coordinates><axis>1 0 0</axis>
      <LinearFunction name="function"><coefficients>1 0</coefficients></LinearFunction></TransformAxis>
     <TransformAxis name="translation2"><coordinates>hip_flex</coordinates><axis>0 1 0</axis>
      <PolynomialFunction name="function"><coefficients>0.01 -0.02 0.003</coefficients></PolynomialFunction></TransformAxis>
     <TransformAxis name="translation3"><coordinates>hip_tz</coordinates><axis>0 0 1</axis>
      <MultiplierFunction name="function"><function><LinearFunction name="function"><coefficients>1 0</coefficients></LinearFunction></function><scale>1.5</scale></MultiplierFunction></TransformAxis>
    </SpatialTransform>
   </CustomJoint>
   <PinJoint name="knee">
    <socket_parent_frame>/bodyset/thigh/knee_site</socket_parent_frame>
    <socket_child_frame>shank_offset</socket_child_frame>
    <coordinates><Coordinate name="knee_angle"><default_value>0.5</default_value><range>0 2</range></Coordinate></coordinates>
    <frames>
     <PhysicalOffsetFrame name="shank_offset"><socket_parent>../../../bodyset/shank</socket_parent>
      <translation>0 0.02 0</translation><orientation>0 0 0</orientation></PhysicalOffsetFrame>
    </frames>
   </PinJoint>
   <WeldJoint name="ankle">
    <socket_parent_frame>ankle_in_shank</socket_parent_frame>
    <socket_child_frame>/bodyset/foot</socket_child_frame>
    <frames>
     <PhysicalOffsetFrame name="ankle_in_shank"><socket_parent>/bodyset/shank</socket_parent>
      <translation>0 -0.4 0</translation><orientation>0 0 -0.2</orientation></PhysicalOffsetFrame>
    </frames>
   </WeldJoint>
  </objects></JointSet>
  <ConstraintSet name="constraintset"><objects>
   <CoordinateCouplerConstraint name="tx_follows_knee">
    <isEnforced>true</isEnforced>
    <coupled_coordinates_function><LinearFunction name="function"><coefficients>0.02 0.001</coefficients></LinearFunction></coupled_coordinates_function>
    <independent_coordinate_names>knee_angle</independent_coordinate_names>
    <dependent_coordinate_name>hip_tx</dependent_coordinate_name>
    <scale_factor>2</scale_factor>
   </CoordinateCouplerConstraint>
  </objects></ConstraintSet>
  <ForceSet name="forceset"><objects>
   <Thelen2003Muscle name="vasti">
    <max_isometric_force>1000</max_isometric_force><optimal_fiber_length>0.09</optimal_fiber_length>
    <tendon_slack_length>0.2</tendon_slack_length><FmaxTendonStrain>0.033</FmaxTendonStrain>
    <GeometryPath name="geometrypath">
     <PathPointSet><objects>
      <PathPoint name="origin"><socket_parent_frame>/bodyset/thigh</socket_parent_frame><location>0.03 -0.2 0</location></PathPoint>
      <ConditionalPathPoint name="via"><socket_parent_frame>/bodyset/thigh/knee_site</socket_parent_frame><location>0.04 0 0</location>
       <socket_coordinate>/jointset/knee/knee_angle</socket_coordinate><range>0.5 2</range></ConditionalPathPoint>
      <PathPoint name="insertion"><socket_parent_frame>/bodyset/shank</socket_parent_frame><location>0.04 -0.05 0</location></PathPoint>
     </objects></PathPointSet>
     <PathWrapSet><objects><PathWrap name="pw"><wrap_object>cyl</wrap_object><method>midpoint</method><range>1 2</range></PathWrap></objects></PathWrapSet>
    </GeometryPath>
   </Thelen2003Muscle>
   <Blankevoort1991Ligament name="lig">
    <GeometryPath>
     <PathPointSet><objects>
      <PathPoint name="a"><socket_parent_frame>/bodyset/thigh/knee_site</socket_parent_frame><location>0 0 0.02</location></PathPoint>
      <MovingPathPoint name="b"><socket_parent_frame>/bodyset/shank</socket_parent_frame>
       <socket_x_coordinate>/jointset/knee/knee_angle</socket_x_coordinate>
       <socket_y_coordinate>/jointset/knee/knee_angle</socket_y_coordinate>
       <x_location><SimmSpline name="function"><x>0 1 2</x><y>0.0 0.01 0.04</y></SimmSpline></x_location>
       <y_location><LinearFunction><coefficients>-0.01 -0.03</coefficients></LinearFunction></y_location>
       <z_location><Constant><value>0.02</value></Constant></z_location>
      </MovingPathPoint>
     </objects></PathPointSet>
    </GeometryPath>
    <linear_stiffness>2000</linear_stiffness><slack_length>0.04</slack_length><transition_strain>0.05</transition_strain>
   </Blankevoort1991Ligament>
   <CoordinateActuator name="knee_reserve"><coordinate>knee_angle</coordinate><optimal_force>10</optimal_force>
    <min_control>-Inf</min_control><max_control>Inf</max_control></CoordinateActuator>
   <SpringGeneralizedForce name="knee_spring"><coordinate>knee_angle</coordinate><stiffness>1</stiffness><viscosity>0.5</viscosity></SpringGeneralizedForce>
   <Smith2018ArticularContactForce name="tf_contact">
    <socket_target_mesh>/contactgeometryset/femur_cart</socket_target_mesh>
    <socket_casting_mesh>/contactgeometryset/tibia_cart</socket_casting_mesh>
    <min_proximity>0</min_proximity><max_proximity>0.01</max_proximity>
    <elastic_foundation_formulation>nonlinear</elastic_foundation_formulation>
   </Smith2018ArticularContactForce>
   __EXTRA_FORCES__
  </objects></ForceSet>
  <MarkerSet name="markerset"><objects>
   <Marker name="heel"><socket_parent_frame>/bodyset/foot</socket_parent_frame><location>-0.05 -0.02 0</location><fixed>false</fixed></Marker>
   <Marker name="knee_lat"><socket_parent_frame>/bodyset/thigh/knee_site</socket_parent_frame><location>0 0 0.05</location></Marker>
  </objects></MarkerSet>
  <ContactGeometrySet name="contactgeometryset"><objects>
   <Smith2018ContactMesh name="femur_cart"><socket_frame>/bodyset/thigh/knee_site/implant</socket_frame>
    <mesh_file>femur_cart.stl</mesh_file><elastic_modulus>5000000</elastic_modulus><poissons_ratio>0.45</poissons_ratio><thickness>0.003</thickness></Smith2018ContactMesh>
   <Smith2018ContactMesh name="tibia_cart"><socket_frame>/bodyset/shank</socket_frame><location>0 0.01 0</location><orientation>0 0 0</orientation>
    <mesh_file>tibia_cart.stl</mesh_file><elastic_modulus>5000000</elastic_modulus><poissons_ratio>0.45</poissons_ratio><thickness>0.003</thickness>
    <use_variable_thickness>true</use_variable_thickness><mesh_back_file>tibia_bone.stl</mesh_back_file></Smith2018ContactMesh>
  </objects></ContactGeometrySet>
 </Model>
</OpenSimDocument>
"""


def _write(tmp_path, text, name="mini.osim"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.fixture
def mini(tmp_path):
    return parse_osim(_write(tmp_path, MINI.replace("__EXTRA_FORCES__", "")))


# independent helpers for the hand computation
def _Rx(a):
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def _Ry(a):
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _Rz(a):
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def _rod(axis, a):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _T(R=np.eye(3), p=(0, 0, 0)):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def _expected(hip_flex, spline_value, hip_tz, knee):
    hip_tx = 2 * (0.02 * knee + 0.001)
    ground_offset = _T(_Ry(0.5), (0, 1, 0))
    thigh_offset = _T(_Rx(0.2), (0, 0.05, 0))
    R = _Rz(-hip_flex) @ _rod((1, 1, 0), 0.1) @ _Ry(spline_value)
    p = (hip_tx, 0.01 * hip_flex**2 - 0.02 * hip_flex + 0.003, 1.5 * hip_tz)
    thigh = ground_offset @ _T(R, p) @ np.linalg.inv(thigh_offset)
    knee_site = _T(_Rx(0.1) @ _Ry(0.2) @ _Rz(0.3), (0.01, -0.4, 0))
    shank = thigh @ knee_site @ _T(_Rz(knee)) @ np.linalg.inv(_T(p=(0, 0.02, 0)))
    foot = shank @ _T(_Rz(-0.2), (0, -0.4, 0))
    implant = thigh @ knee_site @ _T(_Rz(np.pi / 2), (0, 0.02, 0.005))
    return {"thigh": thigh, "shank": shank, "foot": foot, "knee_site": thigh @ knee_site,
            "implant": implant, "hip_tx": hip_tx}


def test_mini_parses_everything(mini):
    m = mini
    assert list(m.bodies) == ["thigh", "shank", "foot"]
    thigh = m.bodies["thigh"]
    assert thigh.mass == 8 and np.allclose(thigh.mass_center, [0, -0.2, 0])
    assert np.allclose(thigh.inertia, [[0.1, 0.001, 0.002], [0.001, 0.02, 0.003], [0.002, 0.003, 0.11]])
    meshes = {g.mesh_file: g for g in thigh.geometry}
    assert meshes["thigh.stl"].frame == "/bodyset/thigh" and np.allclose(meshes["thigh.stl"].scale_factors, [1, 1, 1.1])
    assert meshes["implant.stl"].frame == "/bodyset/thigh/knee_site/implant"
    # nested offset frames, '..' and '../../../' socket paths
    implant = m.frames["/bodyset/thigh/knee_site/implant"]
    assert implant.body == "thigh" and implant.parent == "/bodyset/thigh/knee_site"
    assert m.frames["/jointset/knee/shank_offset"].body == "shank"
    # joints and coordinates
    assert [j.type for j in m.joints.values()] == ["CustomJoint", "PinJoint", "WeldJoint"]
    assert m.joint_order == ["hip", "knee", "ankle"]
    hip = m.joints["hip"]
    assert hip.parent_body == "ground" and hip.child_body == "thigh"
    assert np.allclose(hip.axes[1].axis, np.array([1, 1, 0]) / np.sqrt(2))
    assert m.coordinate_names == ["hip_flex", "hip_tx", "hip_tz", "knee_angle"]   # transform order
    c = m.coordinates
    assert c["hip_flex"].clamped and not c["hip_flex"].locked and np.allclose(c["hip_flex"].range, [-1, 2])
    assert c["hip_tx"].locked
    # OpenSim's rule: a slope +-1 linear axis makes it rotational/translational; else coupled
    assert (c["hip_flex"].motion_type, c["hip_tx"].motion_type, c["hip_tz"].motion_type,
            c["knee_angle"].motion_type) == ("rotational", "translational", "coupled", "rotational")
    (coupler,) = m.constraints
    assert coupler.independent == ["knee_angle"] and coupler.dependent == "hip_tx" and coupler.scale_factor == 2
    # muscle: defaults block fills pennation and max_contraction_velocity
    vasti = m.muscles["vasti"]
    assert vasti.type == "Thelen2003Muscle" and vasti.max_isometric_force == 1000
    assert vasti.pennation_angle_at_optimal == 0.05 and vasti.max_contraction_velocity == 7
    assert vasti.properties["FmaxTendonStrain"] == 0.033 and vasti.properties["KshapeActive"] == 0.45
    via = vasti.path.points[1]
    assert via.type == "ConditionalPathPoint" and via.coordinate == "knee_angle" and np.allclose(via.range, [0.5, 2])
    assert via.frame == "/bodyset/thigh/knee_site" and via.body == "thigh"
    (wrap,) = vasti.path.wraps
    assert (wrap.wrap_object, wrap.method, wrap.range) == ("cyl", "midpoint", (1, 2))
    lig = m.ligaments["lig"]
    assert (lig.linear_stiffness, lig.slack_length, lig.transition_strain, lig.damping) == (2000, 0.04, 0.05, 0.003)
    moving = lig.path.points[1]
    assert moving.type == "MovingPathPoint" and moving.moving_coordinates == ("knee_angle", "knee_angle", None)
    # wrap objects
    w = m.wrap_objects
    assert w["cyl"].dimensions == {"radius": 0.03, "length": 0.1} and w["cyl"].quadrant == "-x"
    assert np.allclose(w["ell"].dimensions["radii"], [0.01, 0.02, 0.03])
    assert w["tor"].dimensions == {"inner_radius": 0.01, "outer_radius": 0.05} and not w["tor"].active
    assert np.allclose(w["cyl"].transform, _T(_Rz(0.5), (0, -0.38, 0)))
    # contact metadata and simple forces
    tib = m.contact_meshes["tibia_cart"]
    assert tib.use_variable_thickness and tib.mesh_back_file == "tibia_bone.stl"
    assert np.allclose(tib.transform, _T(p=(0, 0.01, 0)))
    tf = m.contact_forces["tf_contact"]
    assert (tf.casting_mesh, tf.target_mesh, tf.elastic_foundation_formulation) == ("tibia_cart", "femur_cart", "nonlinear")
    assert m.forces["knee_reserve"].properties == {"coordinate": "knee_angle", "optimal_force": 10.0,
                                                   "min_control": -np.inf, "max_control": np.inf}
    s = m.summary()
    assert (s["bodies"], s["coordinates"], s["muscles"], s["ligaments"], s["markers"], s["contact_meshes"]) == (3, 4, 1, 1, 2, 2)
    assert s["wrap_objects"] == 4 and s["wrap_objects_by_type"]["WrapCylinder"] == 1
    assert m.skipped == []


def test_mini_kinematics_by_hand(mini):
    m = mini
    q = {"hip_flex": 1.0, "hip_tz": 0.02, "knee_angle": 1.2}     # hip_flex at a spline knot: -0.1
    exp = _expected(1.0, -0.1, 0.02, 1.2)
    values, single = coordinate_values(m, q)
    assert single and math.isclose(values["hip_tx"][0], exp["hip_tx"])
    poses = body_transforms(m, q)
    assert np.allclose(poses["ground"], np.eye(4))
    for body in ("thigh", "shank", "foot"):
        assert np.allclose(poses[body], exp[body], atol=1e-12), body
    assert np.allclose(frame_transform(m, "/bodyset/thigh/knee_site/implant", q), exp["implant"], atol=1e-12)
    assert np.allclose(frame_transform(m, "knee_site", q), exp["knee_site"], atol=1e-12)
    markers = marker_positions(m, q)
    assert markers.shape == (2, 3)
    assert np.allclose(markers[0], (exp["foot"] @ [-0.05, -0.02, 0, 1])[:3], atol=1e-12)
    assert np.allclose(markers[1], (exp["knee_site"] @ [0, 0, 0.05, 1])[:3], atol=1e-12)
    # default pose: spline value at 0.3 is the knot value -0.05
    d = default_coordinates(m)
    assert math.isclose(d["hip_tx"], 2 * (0.02 * 0.5 + 0.001))
    exp0 = _expected(0.3, -0.05, 0.01, 0.5)
    poses0 = body_transforms(m)
    for body in ("thigh", "shank", "foot"):
        assert np.allclose(poses0[body], exp0[body], atol=1e-12), body


def test_mini_kinematics_vectorised(mini):
    m = mini
    n = 7
    rng = np.random.default_rng(0)
    qs = np.column_stack([rng.uniform(-1, 2, n), np.zeros(n), rng.uniform(-0.1, 0.1, n), rng.uniform(0, 2, n)])
    batch = body_transforms(m, qs)
    assert batch["shank"].shape == (n, 4, 4)
    pts = marker_positions(m, qs)
    assert pts.shape == (n, 2, 3)
    for i in range(n):
        one = body_transforms(m, dict(zip(m.coordinate_names, qs[i])))
        for body in ("thigh", "shank", "foot"):
            assert np.allclose(batch[body][i], one[body], atol=1e-12)
        assert np.allclose(pts[i], marker_positions(m, qs[i]))
    as_dict = body_transforms(m, {"knee_angle": qs[:, 3]})
    assert as_dict["shank"].shape == (n, 4, 4)
    with pytest.raises(ValueError):
        body_transforms(m, {"no_such": 1.0})
    with pytest.raises(ValueError):
        body_transforms(m, np.zeros(3))


def test_conditional_and_moving_path_points(mini):
    m = mini
    q_bent = {"knee_angle": 1.0}
    pts, active = path_point_positions(m, m.muscles["vasti"].path, q_bent)
    assert active.tolist() == [True, True, True]
    poses = body_transforms(m, q_bent)
    site = frame_transform(m, "/bodyset/thigh/knee_site", poses=poses)
    assert np.allclose(pts[1], (site @ [0.04, 0, 0, 1])[:3])
    _, active = path_point_positions(m, m.muscles["vasti"].path, {"knee_angle": 0.2})
    assert active.tolist() == [True, False, True]
    _, active = path_point_positions(m, m.muscles["vasti"].path, {"knee_angle": 0.5 - 5e-6})
    assert active[1]                                        # OpenSim's 1e-5 tolerance
    lig_pts, _ = path_point_positions(m, m.ligaments["lig"].path, {"knee_angle": 1.0})
    local = np.array([0.01, -0.01 * 1.0 - 0.03, 0.02])
    assert np.allclose(lig_pts[1], (poses["shank"] @ np.append(local, 1))[:3])
    batch, act = path_point_positions(m, m.muscles["vasti"].path, {"knee_angle": np.array([0.2, 1.0])})
    assert batch.shape == (2, 3, 3) and act.tolist() == [[True, False, True], [True, True, True]]


def test_reversed_joint_gives_the_same_pose(tmp_path, mini):
    text = MINI.replace("__EXTRA_FORCES__", "")
    text = text.replace("<socket_parent_frame>ankle_in_shank</socket_parent_frame>\n    <socket_child_frame>/bodyset/foot</socket_child_frame>",
                        "<socket_parent_frame>/bodyset/foot</socket_parent_frame>\n    <socket_child_frame>ankle_in_shank</socket_child_frame>")
    m = parse_osim(_write(tmp_path, text, "rev.osim"))
    assert m.joints["ankle"].reversed
    q = {"hip_flex": 0.4, "knee_angle": 0.9}
    assert np.allclose(body_transforms(m, q)["foot"], body_transforms(mini, q)["foot"], atol=1e-12)


_JOINT_CASES = {
    # type: (coordinate values, hand-computed X_FM)
    "FreeJoint": ([0.3, -0.2, 0.5, 0.1, 0.2, -0.3], lambda q: _T(_Rx(q[0]) @ _Ry(q[1]) @ _Rz(q[2]), q[3:])),
    "BallJoint": ([0.3, -0.2, 0.5], lambda q: _T(_Rx(q[0]) @ _Ry(q[1]) @ _Rz(q[2]))),
    "GimbalJoint": ([0.1, 0.7, -0.4], lambda q: _T(_Rx(q[0]) @ _Ry(q[1]) @ _Rz(q[2]))),
    "UniversalJoint": ([0.4, -0.6], lambda q: _T(_Rx(q[0]) @ _Ry(q[1]))),
    "PinJoint": ([0.8], lambda q: _T(_Rz(q[0]))),
    "SliderJoint": ([0.05], lambda q: _T(p=(q[0], 0, 0))),
    "PlanarJoint": ([0.3, 0.1, -0.2], lambda q: _T(_Rz(q[0]), (q[1], q[2], 0))),
    "WeldJoint": ([], lambda q: np.eye(4)),
}


@pytest.mark.parametrize("jtype", sorted(_JOINT_CASES))
def test_standard_joint_types(tmp_path, jtype):
    values, expected = _JOINT_CASES[jtype]
    coords = "".join(f"<Coordinate name='q{i}'><default_value>{v}</default_value></Coordinate>"
                     for i, v in enumerate(values))
    text = f"""<OpenSimDocument Version="40000"><Model name="j"><Ground name="ground"/>
      <BodySet><objects><Body name="b"><mass>1</mass></Body></objects></BodySet>
      <JointSet><objects><{jtype} name="j">
        <socket_parent_frame>p</socket_parent_frame><socket_child_frame>c</socket_child_frame>
        <coordinates>{coords}</coordinates>
        <frames>
          <PhysicalOffsetFrame name="p"><socket_parent>/ground</socket_parent><translation>0.1 0.2 0.3</translation><orientation>0.3 0 0</orientation></PhysicalOffsetFrame>
          <PhysicalOffsetFrame name="c"><socket_parent>/bodyset/b</socket_parent><translation>0 -0.1 0</translation><orientation>0 0 0.2</orientation></PhysicalOffsetFrame>
        </frames>
      </{jtype}></objects></JointSet></Model></OpenSimDocument>"""
    m = parse_osim(_write(tmp_path, text, f"{jtype}.osim"))
    assert m.joints["j"].type == jtype and m.coordinate_names == [f"q{i}" for i in range(len(values))]
    want = (_T(_Rx(0.3), (0.1, 0.2, 0.3)) @ expected(np.array(values, float))
            @ np.linalg.inv(_T(_Rz(0.2), (0, -0.1, 0))))
    assert np.allclose(body_transforms(m)["b"], want, atol=1e-12)


UNSUPPORTED = """
   <HuntCrossleyForce name="foot_floor"><appliesForce>true</appliesForce></HuntCrossleyForce>
   <Ligament name="old_style"><resting_length>0.1</resting_length></Ligament>
"""


def test_unsupported_elements_one_error_then_skip(tmp_path):
    text = MINI.replace("__EXTRA_FORCES__", UNSUPPORTED)
    text = text.replace("<ConstraintSet name=\"constraintset\"><objects>",
                        "<ConstraintSet name=\"constraintset\"><objects><WeldConstraint name=\"w1\"/>")
    text = text.replace("<SimmSpline name=\"function\"><x>-1 0 0.3 1 2</x><y>0.2 0 -0.05 -0.1 -0.3</y></SimmSpline>",
                        "<GCVSpline name=\"function\"><half_order>3</half_order><x>-1 0 1</x><y>0 0 0</y></GCVSpline>")
    path = _write(tmp_path, text, "unsup.osim")
    with pytest.raises(InputError) as info:
        parse_osim(path)
    msg = str(info.value)
    for label in ("HuntCrossleyForce 'foot_floor'", "Ligament 'old_style'", "WeldConstraint 'w1'",
                  "GCVSpline 'function'"):
        assert label in msg, label
    assert "skip_unsupported=True" in msg and "--skip-unsupported" in msg
    assert str(path) in msg
    m = parse_osim(path, skip_unsupported=True)
    assert len(m.skipped) == 4 and any("HuntCrossleyForce 'foot_floor'" in s for s in m.skipped)
    assert "foot_floor" not in m.forces and m.summary()["skipped"] == m.skipped
    with pytest.raises(InputError, match="GCVSpline"):      # a skipped function cannot be evaluated
        body_transforms(m)


def test_jam_and_simple_records_are_not_unsupported(mini):
    assert set(mini.forces) == {"knee_reserve", "knee_spring"}
    assert set(mini.contact_forces) == {"tf_contact"} and set(mini.contact_meshes) == {"femur_cart", "tibia_cart"}


@pytest.mark.parametrize("text, field", [
    ("<OpenSimDocument Version=\"40000\"><Model name=\"x\">", "XML"),
    ("<Model name=\"x\"/>", "root element"),
    ("<OpenSimDocument Version=\"30000\"><Model name=\"x\"/></OpenSimDocument>", "Version"),
    ("<OpenSimDocument Version=\"40000\"></OpenSimDocument>", "Model"),
])
def test_bad_files(tmp_path, text, field):
    with pytest.raises(InputError) as info:
        parse_osim(_write(tmp_path, text, "bad.osim"))
    assert field in info.value.field


def test_missing_file(tmp_path):
    with pytest.raises(InputError) as info:
        parse_osim(tmp_path / "nope.osim")
    assert info.value.field == "file" and "nope.osim" in str(info.value)


def test_bad_values_name_the_field(tmp_path):
    text = MINI.replace("__EXTRA_FORCES__", "")
    bad_number = text.replace("<mass>8</mass>", "<mass>eight</mass>")
    with pytest.raises(InputError, match=r"/bodyset/thigh/mass"):
        parse_osim(_write(tmp_path, bad_number, "b1.osim"))
    bad_socket = text.replace("<socket_parent_frame>/bodyset/shank</socket_parent_frame><location>0.04 -0.05 0</location>",
                              "<socket_parent_frame>/bodyset/shin</socket_parent_frame><location>0.04 -0.05 0</location>")
    with pytest.raises(InputError, match=r"insertion/socket_parent_frame"):
        parse_osim(_write(tmp_path, bad_socket, "b2.osim"))
    bad_default = text.replace("<default_value>0.3</default_value>", "<default_value>3</default_value>")
    with pytest.raises(InputError, match="hip_flex/default_value"):
        parse_osim(_write(tmp_path, bad_default, "b3.osim"))
    bad_axis = text.replace("<axis>1 1 0</axis>", "<axis>0 0 2</axis>")
    with pytest.raises(InputError, match="collinear"):
        parse_osim(_write(tmp_path, bad_axis, "b4.osim"))


def test_stand_alone_marker_and_force_sets(tmp_path, mini):
    markers = tmp_path / "markers.xml"
    markers.write_text("<OpenSimDocument Version=\"40000\"><MarkerSet><objects>"
                       "<Marker name=\"toe\"><socket_parent_frame>/bodyset/foot</socket_parent_frame><location>0.1 0 0</location></Marker>"
                       "<Marker name=\"old\"><body>shank</body><location>0 -0.1 0</location></Marker>"
                       "</objects></MarkerSet></OpenSimDocument>")
    got = parse_marker_set(markers, mini)
    assert got["toe"].body == "foot" and got["old"].body == "shank"
    forces = tmp_path / "reserves.xml"
    forces.write_text("<OpenSimDocument Version=\"40000\"><ForceSet><objects>"
                      "<CoordinateActuator name=\"r\"><coordinate>knee_angle</coordinate><optimal_force>5</optimal_force></CoordinateActuator>"
                      "</objects></ForceSet></OpenSimDocument>")
    assert parse_force_set(forces, mini)["r"].properties["optimal_force"] == 5


def test_cli_summary_and_skip_flag(tmp_path, capsys):
    from kneeflow.cli import main

    path = _write(tmp_path, MINI.replace("__EXTRA_FORCES__", UNSUPPORTED), "cli.osim")
    assert main(["osim", str(path)]) == 2
    err = capsys.readouterr().err
    assert "HuntCrossleyForce 'foot_floor'" in err and "--skip-unsupported" in err
    assert main(["osim", str(path), "--skip-unsupported"]) == 0
    import json
    summary = json.loads(capsys.readouterr().out)
    assert summary["bodies"] == 3 and len(summary["skipped"]) == 2


@pytest.mark.parametrize("mass, message", [
    ("-3", r"/bodyset/thigh/mass: expected a body mass in kg, finite and >= 0 \(found -3\.0\)"),
    ("8000", r"body masses: expected masses in kg \(a whole model at most 1000 kg\) \(found 8004 kg in all, "
             r"8000 kg of it in thigh: grams\?\)"),
])
def test_body_masses_in_kg(tmp_path, mass, message):
    text = MINI.replace("__EXTRA_FORCES__", "").replace("<mass>8</mass>", f"<mass>{mass}</mass>", 1)
    assert text != MINI.replace("__EXTRA_FORCES__", "")
    with pytest.raises(InputError, match=message):
        parse_osim(_write(tmp_path, text))
