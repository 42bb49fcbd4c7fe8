"""PyBullet multibody of OpenSim models and inverse dynamics, against hand-derived mechanics.

References used here are independent of kneeflow.ms.multibody: closed-form equations of motion
(pendulum, two-link arm, a coupled spline axis by Lagrange's equations) and, for a general 3-D
model, Kane's equations evaluated by finite differences of kneeflow.ms.kinematics (verified
against OpenSim to 1e-12): tau_j = sum_b m (a_c - g).dc/dq_j + (I alpha + w x I w).dw/dqdot_j
- sum_loads (F.dp/dq_j + T.dw/dqdot_j).
"""
import math

import numpy as np
import pybullet as p
import pytest

from kneeflow.errors import InputError
from kneeflow.ms.inverse_dynamics import AppliedLoad, filter_coordinates, inverse_dynamics
from kneeflow.ms.kinematics import body_transforms
from kneeflow.ms.multibody import MASSLESS_KG, build_multibody
from kneeflow.ms.osim import parse_osim

G = 9.80665
GRAVITY = np.array([0.0, -G, 0.0])


@pytest.fixture
def client():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(cid)


def _model(tmp_path, text, name="m.osim"):
    path = tmp_path / name
    path.write_text(text)
    return parse_osim(path)


def _doc(bodies, joints, name="m"):
    return (f'<?xml version="1.0" encoding="UTF-8" ?><OpenSimDocument Version="40000"><Model name="{name}">'
            f'<Ground name="ground"/><gravity>0 -9.80665 0</gravity>'
            f'<BodySet name="bodyset"><objects>{bodies}</objects></BodySet>'
            f'<JointSet name="jointset"><objects>{joints}</objects></JointSet></Model></OpenSimDocument>')


def _frame(name, parent, translation="0 0 0", orientation="0 0 0"):
    return (f'<PhysicalOffsetFrame name="{name}"><socket_parent>{parent}</socket_parent>'
            f'<translation>{translation}</translation><orientation>{orientation}</orientation></PhysicalOffsetFrame>')


def _pin(name, coord, parent, child, parent_t="0 0 0", parent_o="0 0 0", child_t="0 0 0", child_o="0 0 0"):
    return (f'<PinJoint name="{name}"><socket_parent_frame>{name}_p</socket_parent_frame>'
            f'<socket_child_frame>{name}_c</socket_child_frame>'
            f'<coordinates><Coordinate name="{coord}"><default_value>0</default_value>'
            f'<range>-10 10</range></Coordinate></coordinates>'
            f'<frames>{_frame(name + "_p", parent, parent_t, parent_o)}{_frame(name + "_c", child, child_t, child_o)}'
            f'</frames></PinJoint>')


def _body(name, mass, com, inertia):
    return (f'<Body name="{name}"><mass>{mass}</mass><mass_center>{com}</mass_center>'
            f'<inertia>{inertia}</inertia></Body>')


# ---------------------------------------------------------------------------------------------
# models
# ---------------------------------------------------------------------------------------------

M_BOB, L_BOB, IZZ_BOB = 2.0, 0.4, 0.03
PENDULUM = _doc(_body("bob", M_BOB, f"0 {-L_BOB} 0", f"0.02 0.025 {IZZ_BOB} 0.001 0.002 0.003"),
                _pin("pin", "q", "/ground", "/bodyset/bob", parent_t="0 1 0"), "pendulum")

M1, L1, LC1, I1 = 3.0, 0.5, 0.2, 0.04
M2, LC2, I2 = 1.5, 0.25, 0.02
ARM = _doc(_body("upper", M1, f"{LC1} 0 0", f"0.02 0.05 {I1} 0 0 0")
           + _body("fore", M2, f"{LC2} 0 0", f"0.015 0.012 {I2} 0.001 0 0"),
           _pin("shoulder", "q1", "/ground", "/bodyset/upper")
           + _pin("elbow", "q2", "/bodyset/upper", "/bodyset/fore", parent_t=f"{L1} 0 0"), "arm")

M_C, R_C, IZZ_C = 1.2, np.array([0.05, -0.3, 0.0]), 0.02
SPLINE_X = np.array([-1.0, -0.3, 0.2, 0.8, 1.5])
SPLINE_Y = np.array([0.02, -0.01, 0.0, 0.03, 0.08])
COUPLED = _doc(_body("slider", M_C, " ".join(map(str, R_C)), f"0.012 0.011 {IZZ_C} 0 0 0"),
               f"""<CustomJoint name="cj"><socket_parent_frame>/ground</socket_parent_frame>
               <socket_child_frame>/bodyset/slider</socket_child_frame>
               <coordinates><Coordinate name="q"><default_value>0</default_value></Coordinate></coordinates>
               <SpatialTransform>
                <TransformAxis name="rotation1"><coordinates>q</coordinates><axis>0 0 1</axis>
                 <LinearFunction name="function"><coefficients>1 0</coefficients></LinearFunction></TransformAxis>
                <TransformAxis name="rotation2"><coordinates></coordinates><axis>1 0 0</axis><Constant name="function"><value>0</value></Constant></TransformAxis>
                <TransformAxis name="rotation3"><coordinates></coordinates><axis>0 1 0</axis><Constant name="function"><value>0</value></Constant></TransformAxis>
                <TransformAxis name="translation1"><coordinates>q</coordinates><axis>1 0 0</axis>
                 <SimmSpline name="function"><x>{" ".join(map(str, SPLINE_X))}</x><y>{" ".join(map(str, SPLINE_Y))}</y></SimmSpline></TransformAxis>
                <TransformAxis name="translation2"><coordinates></coordinates><axis>0 1 0</axis><Constant name="function"><value>0</value></Constant></TransformAxis>
                <TransformAxis name="translation3"><coordinates></coordinates><axis>0 0 1</axis><Constant name="function"><value>0</value></Constant></TransformAxis>
               </SpatialTransform></CustomJoint>""", "coupled")

# a general 3-D model: a six-axis CustomJoint from ground with coupled spline/polynomial axes, a
# constant rotation about a skew axis and offset frames; a PinJoint with offsets; a WeldJoint;
# full inertia tensors.
RICH_JOINTS = """
 <CustomJoint name="hip">
  <socket_parent_frame>ground_offset</socket_parent_frame><socket_child_frame>thigh_offset</socket_child_frame>
  <coordinates>
   <Coordinate name="hip_flex"><default_value>0.3</default_value></Coordinate>
   <Coordinate name="hip_tz"><default_value>0.01</default_value></Coordinate>
   <Coordinate name="hip_tx"><default_value>0</default_value></Coordinate>
  </coordinates>
  <frames>
   <PhysicalOffsetFrame name="ground_offset"><socket_parent>/ground</socket_parent><translation>0 1 0</translation><orientation>0 0.5 0</orientation></PhysicalOffsetFrame>
   <PhysicalOffsetFrame name="thigh_offset"><socket_parent>/bodyset/thigh</socket_parent><translation>0 0.05 0</translation><orientation>0.2 0 0</orientation></PhysicalOffsetFrame>
  </frames>
  <SpatialTransform>
   <TransformAxis name="rotation1"><coordinates>hip_flex</coordinates><axis>0 0 1</axis><LinearFunction name="function"><coefficients>-1 0</coefficients></LinearFunction></TransformAxis>
   <TransformAxis name="rotation2"><coordinates></coordinates><axis>1 1 0</axis><Constant name="function"><value>0.1</value></Constant></TransformAxis>
   <TransformAxis name="rotation3"><coordinates>hip_flex</coordinates><axis>0 1 0</axis><SimmSpline name="function"><x>-1 0 0.3 1 2</x><y>0.2 0 -0.05 -0.1 -0.3</y></SimmSpline></TransformAxis>
   <TransformAxis name="translation1"><coordinates>hip_tx</coordinates><axis>1 0 0</axis><LinearFunction name="function"><coefficients>1 0</coefficients></LinearFunction></TransformAxis>
   <TransformAxis name="translation2"><coordinates>hip_flex</coordinates><axis>0 1 0</axis><PolynomialFunction name="function"><coefficients>0.01 -0.02 0.003</coefficients></PolynomialFunction></TransformAxis>
   <TransformAxis name="translation3"><coordinates>hip_tz</coordinates><axis>0 0 1</axis><MultiplierFunction name="function"><function><LinearFunction name="function"><coefficients>1 0</coefficients></LinearFunction></function><scale>1.5</scale></MultiplierFunction></TransformAxis>
  </SpatialTransform>
 </CustomJoint>
 __KNEE__
 <WeldJoint name="ankle">
  <socket_parent_frame>ankle_in_shank</socket_parent_frame><socket_child_frame>/bodyset/foot</socket_child_frame>
  <frames><PhysicalOffsetFrame name="ankle_in_shank"><socket_parent>/bodyset/shank</socket_parent><translation>0 -0.4 0</translation><orientation>0 0 -0.2</orientation></PhysicalOffsetFrame></frames>
 </WeldJoint>"""
KNEE = _pin("knee", "knee_angle", "/bodyset/thigh", "/bodyset/shank", parent_t="0.01 -0.4 0",
            parent_o="0.1 0.2 0.3", child_t="0 0.02 0", child_o="0 0.1 0")
KNEE_REVERSED = (f'<PinJoint name="knee"><socket_parent_frame>knee_c</socket_parent_frame>'
                 f'<socket_child_frame>knee_p</socket_child_frame>'
                 f'<coordinates><Coordinate name="knee_angle"><default_value>0</default_value></Coordinate></coordinates>'
                 f'<frames>{_frame("knee_p", "/bodyset/thigh", "0.01 -0.4 0", "0.1 0.2 0.3")}'
                 f'{_frame("knee_c", "/bodyset/shank", "0 0.02 0", "0 0.1 0")}</frames></PinJoint>')
RICH_BODIES = (_body("thigh", 8, "0.01 -0.2 0.005", "0.1 0.02 0.11 0.001 0.002 0.003")
               + _body("shank", 3, "0 -0.18 0.01", "0.04 0.004 0.04 0.002 -0.001 0.0005")
               + _body("foot", 1, "0.05 0 0", "0.001 0.004 0.004 0 0.0002 0"))
RICH = _doc(RICH_BODIES, RICH_JOINTS.replace("__KNEE__", KNEE), "rich")
RICH_REV = _doc(RICH_BODIES, RICH_JOINTS.replace("__KNEE__", KNEE_REVERSED), "rich_rev")
# the six-axis hip written the other way round (ground as its child): walked backwards
RICH_REV_HIP = _doc(RICH_BODIES, RICH_JOINTS.replace("__KNEE__", KNEE).replace(
    "<socket_parent_frame>ground_offset</socket_parent_frame><socket_child_frame>thigh_offset</socket_child_frame>",
    "<socket_parent_frame>thigh_offset</socket_parent_frame><socket_child_frame>ground_offset</socket_child_frame>"),
    "rich_rev_hip")


# ---------------------------------------------------------------------------------------------
# references
# ---------------------------------------------------------------------------------------------

def _vee(S):
    return np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]]) / 2.0


def kane_reference(model, q, qd, qdd, loads=(), gravity=GRAVITY):
    """Generalized forces by Kane's equations from finite differences of kinematics.body_transforms.

    ``loads``: (body, force, point, torque), all in ground at this state.
    """
    q, qd, qdd = (np.asarray(a, float) for a in (q, qd, qdd))
    c = q.size
    h = 1e-3
    ts = np.array([-2, -1, 0, 1, 2]) * h
    path = q + np.outer(ts, qd) + 0.5 * np.outer(ts ** 2, qdd)
    P = body_transforms(model, path)
    e = 1e-5
    steps = np.array([-2, -1, 1, 2]) * e
    Qj = np.repeat(q[None], 4 * c, axis=0)
    for j in range(c):
        Qj[4 * j:4 * j + 4, j] += steps
    PJ = body_transforms(model, Qj)
    w1 = np.array([1, -8, 0, 8, -1]) / (12 * h)
    w2 = np.array([-1, 16, -30, 16, -1]) / (12 * h * h)
    wj = np.array([1, -8, 8, -1]) / (12 * e)
    tau = np.zeros(c)
    for name, body in model.bodies.items():
        X = P[name]
        R = X[2, :3, :3]
        com = body.mass_center
        cpath = np.einsum("kij,j->ki", X[:, :3, :3], com) + X[:, :3, 3]
        a_c = w2 @ cpath
        Rd = np.einsum("k,kij->ij", w1, X[:, :3, :3])
        Rdd = np.einsum("k,kij->ij", w2, X[:, :3, :3])
        omega = _vee(Rd @ R.T)
        alpha = _vee(Rdd @ R.T)
        Iw = R @ body.inertia @ R.T
        inertial_moment = Iw @ alpha + np.cross(omega, Iw @ omega)
        XJ = PJ[name].reshape(c, 4, 4, 4)
        for j in range(c):
            dR = np.einsum("k,kij->ij", wj, XJ[j, :, :3, :3])
            do = wj @ XJ[j, :, :3, 3]
            Jc = dR @ com + do
            Jw = _vee(dR @ R.T)
            tau[j] += body.mass * (a_c - gravity) @ Jc + inertial_moment @ Jw
    for bname, force, point, torque in loads:
        X = P[bname][2]
        R = X[:3, :3]
        local = R.T @ (np.asarray(point, float) - X[:3, 3])
        XJ = PJ[bname].reshape(c, 4, 4, 4)
        for j in range(c):
            dR = np.einsum("k,kij->ij", wj, XJ[j, :, :3, :3])
            Jp = dR @ local + wj @ XJ[j, :, :3, 3]
            Jw = _vee(dR @ R.T)
            tau[j] -= np.asarray(force, float) @ Jp + np.asarray(torque, float) @ Jw
    return tau


def _quadratic(q0, v0, a, t):
    return q0 + np.outer(t, v0) + 0.5 * np.outer(t ** 2, a)


def _id_axes(mb, q, qd, qdd, gravity=GRAVITY):
    p.setGravity(*gravity, physicsClientId=mb.client)
    s, sd, sdd = mb.axis_values(q, qd, qdd)
    return mb.coordinate_forces(q, mb.inverse_dynamics_axes(s, sd, sdd))


# ---------------------------------------------------------------------------------------------
# single pendulum
# ---------------------------------------------------------------------------------------------

def _pendulum_tau(q, qdd):
    return (IZZ_BOB + M_BOB * L_BOB ** 2) * qdd + M_BOB * G * L_BOB * np.sin(q)


def test_pendulum_static_equilibrium(tmp_path, client):
    m = _model(tmp_path, PENDULUM)
    mb = build_multibody(m, client)
    assert mb.n_dofs == 1 and mb.dofs[0].coordinate == "q"
    for q in (-1.2, -0.3, 0.0, 0.4, 1.0, 2.5):
        tau = _id_axes(mb, [q], [0.0], [0.0])[0]
        want = _pendulum_tau(q, 0.0)
        assert tau == pytest.approx(want, rel=1e-6, abs=1e-9)
    # the pipeline: a held pose, no filtering: the generalized force holds the pendulum
    t = np.arange(50) / 100.0
    res = inverse_dynamics(m, t, np.full((50, 1), 0.7), cutoff_hz=None)
    assert np.allclose(res.generalized_forces[:, 0], _pendulum_tau(0.7, 0.0), rtol=1e-6)
    assert res.units == ["N m"] and res.labels == ["q_moment"]


def test_pendulum_known_acceleration(tmp_path, client):
    m = _model(tmp_path, PENDULUM)
    t = np.linspace(0.0, 1.0, 101)
    q = _quadratic(np.array([-0.4]), np.array([1.1]), np.array([2.5]), t)   # qddot = 2.5 exactly
    res = inverse_dynamics(m, t, q, cutoff_hz=None)
    assert np.allclose(res.qddot[:, 0], 2.5, rtol=1e-9)
    want = _pendulum_tau(q[:, 0], 2.5)
    assert np.allclose(res.generalized_forces[:, 0], want, rtol=1e-6, atol=1e-9)
    assert np.max(np.abs(res.generalized_forces[:, 0] / want - 1)) < 1e-6
    # and at exact states through the multibody, velocity included (no velocity term here)
    mb = build_multibody(m, client)
    for qv, qdv, qddv in ((0.3, 2.0, -1.5), (1.4, -3.0, 4.0)):
        assert _id_axes(mb, [qv], [qdv], [qddv])[0] == pytest.approx(_pendulum_tau(qv, qddv), rel=1e-9)


def test_massless_links_do_not_change_the_result(tmp_path, client):
    """The pendulum on a six-axis CustomJoint: five massless links before the bob."""
    text = _doc(_body("bob", M_BOB, f"0 {-L_BOB} 0", f"0.02 0.025 {IZZ_BOB} 0 0 0"), """
      <CustomJoint name="free"><socket_parent_frame>/ground</socket_parent_frame><socket_child_frame>/bodyset/bob</socket_child_frame>
       <coordinates><Coordinate name="rx"/><Coordinate name="ry"/><Coordinate name="rz"/>
        <Coordinate name="tx"/><Coordinate name="ty"/><Coordinate name="tz"/></coordinates>
       <SpatialTransform>
        <TransformAxis name="rotation1"><coordinates>rx</coordinates><axis>1 0 0</axis></TransformAxis>
        <TransformAxis name="rotation2"><coordinates>ry</coordinates><axis>0 1 0</axis></TransformAxis>
        <TransformAxis name="rotation3"><coordinates>rz</coordinates><axis>0 0 1</axis></TransformAxis>
        <TransformAxis name="translation1"><coordinates>tx</coordinates><axis>1 0 0</axis></TransformAxis>
        <TransformAxis name="translation2"><coordinates>ty</coordinates><axis>0 1 0</axis></TransformAxis>
        <TransformAxis name="translation3"><coordinates>tz</coordinates><axis>0 0 1</axis></TransformAxis>
       </SpatialTransform></CustomJoint>""")
    m = _model(tmp_path, text)
    mb = build_multibody(m, client)
    assert mb.n_dofs == 6
    masses = [p.getDynamicsInfo(mb.body_id, i, physicsClientId=client)[0] for i in range(6)]
    assert masses[:5] == pytest.approx([MASSLESS_KG] * 5) and masses[5] == pytest.approx(M_BOB)
    names = m.coordinate_names
    rz, qdd = 0.6, 1.7
    q = np.zeros(6)
    q[names.index("rz")] = rz
    acc = np.zeros(6)
    acc[names.index("rz")] = qdd
    tau = _id_axes(mb, q, np.zeros(6), acc)
    # the body's frame origin is at the joint: rz is the pendulum angle
    assert tau[names.index("rz")] == pytest.approx(_pendulum_tau(rz, qdd), rel=1e-9)
    # the weight of the massless links carried by ty (ty, tz, rx, ry: 4 x 1e-9 kg) is all that differs
    ty_want = M_BOB * G + M_BOB * L_BOB * qdd * math.sin(rz)
    assert tau[names.index("ty")] - ty_want == pytest.approx(4 * MASSLESS_KG * G, rel=1e-3)
    assert abs(tau[names.index("ty")] / ty_want - 1) < 1e-8
    assert np.allclose(tau, kane_reference(m, q, np.zeros(6), acc), rtol=1e-7, atol=1e-7)


# ---------------------------------------------------------------------------------------------
# two-link planar arm
# ---------------------------------------------------------------------------------------------

def _arm_tau(q, qd, qdd):
    q1, q2 = q
    d1, d2 = qd
    a1, a2 = qdd
    c2 = math.cos(q2)
    m11 = I1 + I2 + M1 * LC1 ** 2 + M2 * (L1 ** 2 + LC2 ** 2 + 2 * L1 * LC2 * c2)
    m12 = I2 + M2 * (LC2 ** 2 + L1 * LC2 * c2)
    m22 = I2 + M2 * LC2 ** 2
    h = -M2 * L1 * LC2 * math.sin(q2)
    g1 = (M1 * LC1 + M2 * L1) * G * math.cos(q1) + M2 * LC2 * G * math.cos(q1 + q2)
    g2 = M2 * LC2 * G * math.cos(q1 + q2)
    tau1 = m11 * a1 + m12 * a2 + h * d2 * d2 + 2 * h * d1 * d2 + g1
    tau2 = m12 * a1 + m22 * a2 - h * d1 * d1 + g2
    return np.array([tau1, tau2])


def test_two_link_arm_against_equation_of_motion(tmp_path, client):
    m = _model(tmp_path, ARM)
    mb = build_multibody(m, client)
    rng = np.random.default_rng(3)
    for _ in range(10):
        q, qd, qdd = rng.uniform(-2, 2, 2), rng.uniform(-3, 3, 2), rng.uniform(-5, 5, 2)
        assert np.allclose(_id_axes(mb, q, qd, qdd), _arm_tau(q, qd, qdd), rtol=1e-6, atol=1e-9)
    # the pipeline along a trajectory with constant accelerations (exact spline derivatives)
    t = np.linspace(0, 0.8, 81)
    v0, a = np.array([0.5, -1.0]), np.array([3.0, 2.0])
    q = _quadratic(np.array([0.2, 0.9]), v0, a, t)
    res = inverse_dynamics(m, t, q, cutoff_hz=None)
    want = np.array([_arm_tau(q[i], v0 + a * t[i], a) for i in range(t.size)])
    assert np.allclose(res.generalized_forces, want, rtol=1e-6, atol=1e-8)
    assert res.residual_coordinates == ["q1"]          # the joint to ground


def test_external_force_at_a_point_equals_the_hand_moment(tmp_path, client):
    m = _model(tmp_path, ARM)
    t = np.linspace(0, 0.5, 26)
    q = np.tile([0.4, -0.7], (t.size, 1))
    # force on the forearm at its tip plus a free torque
    q1, q2 = 0.4, -0.7
    elbow = np.array([L1 * math.cos(q1), L1 * math.sin(q1), 0.0])
    tip = elbow + 0.3 * np.array([math.cos(q1 + q2), math.sin(q1 + q2), 0.0])
    F = np.array([5.0, 40.0, 3.0])
    T = np.array([0.2, -0.1, 1.5])
    n = t.size
    load = {"fore": (np.tile(F, (n, 1)), np.tile(tip, (n, 1)), np.tile(T, (n, 1)))}
    with_load = inverse_dynamics(m, t, q, load, cutoff_hz=None)
    without = inverse_dynamics(m, t, q, None, cutoff_hz=None)
    diff = without.generalized_forces - with_load.generalized_forces     # = J^T F
    hand1 = np.cross(tip, F)[2] + T[2]
    hand2 = np.cross(tip - elbow, F)[2] + T[2]
    assert np.allclose(diff[:, 0], hand1, rtol=1e-9, atol=1e-9)
    assert np.allclose(diff[:, 1], hand2, rtol=1e-9, atol=1e-9)
    # the same load given with its own (finer) time base is interpolated to the frames
    tf = np.linspace(0, 0.5, 501)
    fine = AppliedLoad("fore", np.tile(F, (501, 1)), np.tile(tip, (501, 1)), np.tile(T, (501, 1)), tf, "plate")
    res = inverse_dynamics(m, t, q, [fine], cutoff_hz=None)
    assert np.allclose(res.generalized_forces, with_load.generalized_forces, rtol=1e-9, atol=1e-9)
    assert res.processing["loads"][0]["interpolation"] == "natural cubic spline"


# ---------------------------------------------------------------------------------------------
# coupled spline axis: Lagrange's equations with the chain rule
# ---------------------------------------------------------------------------------------------

def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_coupled_spline_axis_matches_the_lagrangian(tmp_path, client):
    m = _model(tmp_path, COUPLED)
    f = m.joints["cj"].axes[3].function            # x translation = f(q), a SimmSpline
    assert type(f).__name__ == "SimmSpline"
    mb = build_multibody(m, client)
    assert [d.axis for d in mb.dofs] == ["translation1", "rotation1"]

    def lagrangian_tau(q, qd, qdd):
        f1, f2 = float(f.evaluate(q, 1)), float(f.evaluate(q, 2))
        dR = np.array([[-math.sin(q), -math.cos(q), 0], [math.cos(q), -math.sin(q), 0], [0, 0, 0]])
        c_q = np.array([f1, 0, 0]) + dR @ R_C
        c_qq = np.array([f2, 0, 0]) - _rz(q) @ np.array([R_C[0], R_C[1], 0.0])
        return ((M_C * c_q @ c_q + IZZ_C) * qdd + M_C * (c_q @ c_qq) * qd * qd
                + M_C * G * c_q[1])

    for q, qd, qdd in ((-0.5, 1.0, 2.0), (0.1, -2.0, 0.5), (0.9, 3.0, -4.0), (1.3, 0.0, 0.0)):
        tau = _id_axes(mb, [q], [qd], [qdd])[0]
        assert tau == pytest.approx(lagrangian_tau(q, qd, qdd), rel=1e-6)
    # the chain rule for the axis state
    s, sd, sdd = mb.axis_values([0.5], [2.0], [-1.0])
    assert s[0] == pytest.approx(float(f.evaluate(0.5)))
    assert sd[0] == pytest.approx(float(f.evaluate(0.5, 1)) * 2.0)
    assert sdd[0] == pytest.approx(float(f.evaluate(0.5, 2)) * 4.0 - float(f.evaluate(0.5, 1)))
    # the pipeline along a constant-acceleration trajectory
    t = np.linspace(0, 0.6, 61)
    q = _quadratic(np.array([-0.6]), np.array([1.5]), np.array([2.0]), t)
    res = inverse_dynamics(m, t, q, cutoff_hz=None)
    want = [lagrangian_tau(q[i, 0], 1.5 + 2.0 * t[i], 2.0) for i in range(t.size)]
    assert np.allclose(res.generalized_forces[:, 0], want, rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# a general 3-D model: poses and dynamics against kinematics / Kane
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("text", [RICH, RICH_REV, RICH_REV_HIP], ids=["forward", "reversed_knee", "reversed_hip"])
def test_general_model_poses_and_jacobians(tmp_path, client, text):
    m = _model(tmp_path, text)
    assert m.joints["knee"].reversed == (text is RICH_REV)
    assert m.joints["hip"].reversed == (text is RICH_REV_HIP)
    mb = build_multibody(m, client)
    assert mb.n_dofs == 6 and {d.coordinate for d in mb.dofs} == set(m.coordinate_names)
    assert p.getJointInfo(mb.body_id, mb.body_link["foot"], physicsClientId=client)[2] == p.JOINT_FIXED
    rng = np.random.default_rng(7)
    for _ in range(10):
        q = rng.uniform(-1, 1, len(m.coordinate_names))
        K = body_transforms(m, q)
        s, _, _ = mb.axis_values(q)
        N = mb.body_transforms(s)
        mb.set_state(q)
        B = mb.body_poses()
        for body in m.bodies:
            # the multibody's chain reproduces the OpenSim kinematics in double precision
            assert np.abs(N[body] - K[body]).max() < 1e-12
            # PyBullet's getLinkState reports link frames in single precision
            assert np.abs(B[body] - K[body]).max() < 1e-6
            # PyBullet's own (double-precision) geometry, through its Jacobians
            Jv, Jw = mb.frame_jacobian(body, s)
            Jv2, Jw2 = mb.jacobian_numpy(body, s)
            assert np.abs(Jv - Jv2).max() < 1e-12 and np.abs(Jw - Jw2).max() < 1e-12


@pytest.mark.parametrize("text", [RICH, RICH_REV, RICH_REV_HIP], ids=["forward", "reversed_knee", "reversed_hip"])
def test_general_model_dynamics_against_kane(tmp_path, client, text):
    m = _model(tmp_path, text)
    mb = build_multibody(m, client)
    rng = np.random.default_rng(11)
    c = len(m.coordinate_names)
    for _ in range(4):
        q, qd, qdd = rng.uniform(-1, 1, c), rng.uniform(-2, 2, c), rng.uniform(-3, 3, c)
        tau = _id_axes(mb, q, qd, qdd)
        ref = kane_reference(m, q, qd, qdd)
        assert np.allclose(tau, ref, rtol=1e-6, atol=1e-6 * np.abs(ref).max())
    # with an external load on the welded foot, through the full pipeline (exact derivatives)
    t = np.linspace(0, 0.4, 41)
    q0, v0, a = rng.uniform(-0.5, 0.5, c), rng.uniform(-1, 1, c), rng.uniform(-2, 2, c)
    Q = _quadratic(q0, v0, a, t)
    F = np.array([20.0, 300.0, -15.0])
    P = np.array([0.3, 0.05, 0.1])
    T = np.array([0.5, 2.0, -1.0])
    n = t.size
    res = inverse_dynamics(m, t, Q, {"foot": (np.tile(F, (n, 1)), np.tile(P, (n, 1)), np.tile(T, (n, 1)))},
                           cutoff_hz=None)
    for i in (0, 17, 40):
        ref = kane_reference(m, Q[i], v0 + a * t[i], a, loads=[("foot", F, P, T)])
        assert np.allclose(res.generalized_forces[i], ref, rtol=1e-6, atol=1e-6 * np.abs(ref).max())


# ---------------------------------------------------------------------------------------------
# coordinate processing
# ---------------------------------------------------------------------------------------------

def test_filter_and_derivatives_of_a_slow_signal():
    rate = 100.0
    t = np.arange(400) / rate
    w = 2 * math.pi * 0.7
    q = np.stack([np.sin(w * t), 0.3 * np.cos(w * t) + 0.1 * t], axis=1)
    q0, q1, q2, rep = filter_coordinates(t, q, cutoff_hz=6.0)
    core = slice(40, -40)
    assert np.allclose(q0[core], q[core], atol=1e-4)
    assert np.allclose(q1[core, 0], w * np.cos(w * t[core]), atol=2e-3 * w)
    assert np.allclose(q2[core, 0], -w * w * np.sin(w * t[core]), atol=5e-3 * w * w)
    assert rep["filter"]["order"] == 3 and rep["filter"]["cutoff_hz"] == 6.0
    assert rep["padding"]["samples_each_end"] == 200 and rep["resampled"] is None
    # central differences agree in the interior
    c0, c1, c2, rep_c = filter_coordinates(t, q, cutoff_hz=6.0, derivative="central")
    assert np.allclose(c1[core], q1[core], atol=1e-3 * w) and np.allclose(c2[core], q2[core], atol=1e-3 * w * w)
    assert rep_c["derivative"] == "central"


def test_nonuniform_times_are_resampled():
    rate = 120.0
    n = 240
    true_t = np.arange(n) / rate
    t = np.round(true_t, 3)                                   # TRC-style rounding
    q = np.sin(2 * math.pi * 0.5 * true_t)[:, None]
    q0, q1, _, rep = filter_coordinates(t, q, cutoff_hz=6.0)
    assert rep["resampled"] is not None and rep["resampled"]["max_step_deviation_s"] > 1e-4
    assert q0.shape == (n, 1)
    assert np.allclose(q0[30:-30, 0], np.sin(2 * math.pi * 0.5 * t[30:-30]), atol=2e-3)


def test_result_records_processing_and_residuals(tmp_path):
    m = _model(tmp_path, RICH)
    t = np.arange(60) / 60.0
    Q = np.tile([0.3, 0.01, 0.0, 0.5], (60, 1)) + 0.05 * np.sin(2 * math.pi * t)[:, None]
    res = inverse_dynamics(m, t, Q, cutoff_hz=6.0, filter_order=4)
    assert res.processing["filter"]["order"] == 4 and res.processing["cutoff_hz"] == 6.0
    assert res.processing["gravity_m_s2"] == pytest.approx([0, -G, 0])
    assert res.residual_coordinates == ["hip_flex", "hip_tx", "hip_tz"]
    assert res.residual_force_names == ["hip_tx", "hip_tz"] and res.residual_moment_names == ["hip_flex"]
    assert res.residual_forces.shape == (60, 2) and res.residual_moments.shape == (60, 1)
    assert np.isfinite(res.generalized_forces).all() and res.time_s.shape == (60,)
    assert set(res.timing) >= {"total_s", "dynamics_s", "per_frame_ms"}
    # columns in another order give the same result
    order = m.coordinate_names[::-1]
    res2 = inverse_dynamics(m, t, Q[:, ::-1], cutoff_hz=6.0, filter_order=4, coordinate_names=order)
    assert np.allclose(res2.generalized_forces, res.generalized_forces, rtol=1e-12, atol=1e-12)


def test_gravity_of_the_client_is_restored(tmp_path, client):
    m = _model(tmp_path, PENDULUM)
    mb = build_multibody(m, client)
    p.setGravity(0, 0, -1.0, physicsClientId=client)
    t = np.arange(20) / 100.0
    inverse_dynamics(m, t, np.zeros((20, 1)), multibody=mb, cutoff_hz=None)
    par = p.getPhysicsEngineParameters(physicsClientId=client)
    assert (par["gravityAccelerationX"], par["gravityAccelerationY"], par["gravityAccelerationZ"]) == (0, 0, -1.0)


def test_bad_input(tmp_path):
    m = _model(tmp_path, ARM)
    t = np.arange(20) / 100.0
    q = np.zeros((20, 2))
    with pytest.raises(InputError, match="q"):
        inverse_dynamics(m, t, np.zeros((20, 3)))
    with pytest.raises(InputError, match="time_s"):
        inverse_dynamics(m, t[::-1], q)
    bad = q.copy()
    bad[5, 1] = np.nan
    with pytest.raises(InputError, match="finite"):
        inverse_dynamics(m, t, bad)
    with pytest.raises(InputError, match="body"):
        inverse_dynamics(m, t, q, {"femur": (np.zeros((20, 3)),) * 3})
    with pytest.raises(InputError, match="rows"):
        inverse_dynamics(m, t, q, {"fore": (np.zeros((7, 3)),) * 3})
    with pytest.raises(InputError, match="coordinate_names"):
        inverse_dynamics(m, t, q, coordinate_names=["q1", "x"])
    with pytest.raises(InputError, match="derivative"):
        inverse_dynamics(m, t, q, derivative="gcv")
    with pytest.raises(InputError, match="cutoff_hz"):
        inverse_dynamics(m, t, q, cutoff_hz=80.0)
