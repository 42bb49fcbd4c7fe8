"""Wrap surfaces (kneeflow.ms.wrapping) and path lengths / moment arms (kneeflow.ms.paths).

Analytic cases worked by hand: a sphere (tangent segments + great-circle arc), a cylinder (planar
wrap, quadrant choosing the side, the symmetric helix equal to the developed geodesic), an
ellipsoid with three equal radii (the sphere again, for every PathWrap method), and segments
that miss. Then PathWrap semantics on small hand-written models (range, inactive surfaces, two
wraps), and moment arms of a pulley concentric with a pin joint (r = pulley radius) and through
a coordinate coupler. The agreement with OpenSim 4.6 itself is in tests/data/test_paths_real.py
and benchmarks/paths_vs_opensim.py.
"""
import math

import numpy as np
import pytest

from kneeflow.ms import wrapping as W
from kneeflow.ms.osim import parse_osim
from kneeflow.ms.paths import PathSet, moment_arms, path_geometry, path_lengths, spanning_mask


def _rot(seed):
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _total(sol, p1, p2):
    """Path length p1 -> r1 -> (surface) -> r2 -> p2, or straight where no wrap."""
    straight = np.linalg.norm(p1 - p2, axis=1)
    wrapped = (np.linalg.norm(p1 - sol.r1, axis=1) + sol.length + np.linalg.norm(sol.r2 - p2, axis=1))
    return np.where(sol.wraps, wrapped, straight)


def _circle_wrap(D1, a1, D2, a2, R, over_positive=True):
    """Planar wrap by hand: points at distance D and polar angle a (a1 > a2), circle of radius R.

    Going round the side between a2 and a1 (counter-clockwise from a2 to a1): tangent points at
    a1 - acos(R/D1) and a2 + acos(R/D2).
    """
    t1, t2 = math.acos(R / D1), math.acos(R / D2)
    arc = (a1 - a2) - t1 - t2 if over_positive else 2 * math.pi - (a1 - a2) - t1 - t2
    return math.sqrt(D1 ** 2 - R ** 2) + math.sqrt(D2 ** 2 - R ** 2) + R * arc


# ---------------------------------------------------------------------------------------------
# sphere
# ---------------------------------------------------------------------------------------------


def test_sphere_great_circle_by_hand_and_rotation_invariant():
    R, d, h = 0.03, 0.1, 0.01
    p1 = np.array([[-d, h, 0.0]])
    p2 = np.array([[d, h, 0.0]])
    sol = W.wrap_sphere(p1, p2, R)
    D = math.hypot(d, h)
    a1, a2 = math.atan2(h, -d), math.atan2(h, d)
    expected = _circle_wrap(D, a1, D, a2, R)
    assert sol.code[0] == W.WRAPPED              # OpenSim: unconstrained spheres "wrap", not mandatory
    assert _total(sol, p1, p2)[0] == pytest.approx(expected, abs=1e-12)
    # tangent points on the sphere, above the line, symmetric
    assert np.linalg.norm(sol.r1[0]) == pytest.approx(R, abs=1e-12)
    assert sol.r1[0, 1] > h and sol.r1[0, 0] == pytest.approx(-sol.r2[0, 0], abs=1e-12)
    # the same configuration rotated anywhere in space
    for seed in range(5):
        Q = _rot(seed)
        s2 = W.wrap_sphere(p1 @ Q.T, p2 @ Q.T, R)
        assert _total(s2, p1 @ Q.T, p2 @ Q.T)[0] == pytest.approx(expected, abs=1e-12)
        assert np.allclose(s2.r1[0], Q @ sol.r1[0], atol=1e-12)


def test_sphere_misses_inside_and_quadrant():
    R = 0.03
    p1 = np.array([[-0.1, 0.05, 0.0], [-0.02, 0.0, 0.0], [-0.1, 0.01, 0.0]])
    p2 = np.array([[0.1, 0.05, 0.0], [0.1, 0.0, 0.0], [-0.05, 0.01, 0.0]])
    sol = W.wrap_sphere(p1, p2, R)
    assert list(sol.code) == [W.NO_WRAP, W.INSIDE_RADIUS, W.NO_WRAP]   # misses; inside; stops short
    assert np.all(sol.length == 0.0) and np.isnan(sol.r1).all()
    # constrained to +y, a line crossing the sphere above the centre wraps over +y (mandatory)
    s = W.wrap_sphere(np.array([[-0.1, 0.01, 0.0]]), np.array([[0.1, 0.01, 0.0]]), R, quadrant="+y")
    assert s.code[0] == W.MANDATORY_WRAP and s.r1[0, 1] > 0


# ---------------------------------------------------------------------------------------------
# cylinder
# ---------------------------------------------------------------------------------------------


def test_cylinder_planar_wrap_by_hand_and_quadrant_chooses_the_side():
    R = 0.02
    p1 = np.array([[0.01, 0.1, 0.0]])
    p2 = np.array([[0.01, -0.1, 0.0]])
    D = math.hypot(0.01, 0.1)
    a1, a2 = math.atan2(0.1, 0.01), math.atan2(-0.1, 0.01)
    over_plus = _circle_wrap(D, a1, D, a2, R, over_positive=True)      # round the +x side
    over_minus = _circle_wrap(D, a1, D, a2, R, over_positive=False)    # round the -x side
    for quadrant, expected in (("all", over_plus), ("+x", over_plus), ("x", over_plus), ("-x", over_minus)):
        sol = W.wrap_cylinder(p1, p2, R, 1.0, quadrant=quadrant)
        # both points lie on the +x side: with quadrant -x OpenSim reports a (forced) "wrapped"
        assert sol.code[0] == (W.WRAPPED if quadrant == "-x" else W.MANDATORY_WRAP), quadrant
        assert _total(sol, p1, p2)[0] == pytest.approx(expected, abs=1e-12), quadrant
        side = np.sign(sol.r1[0, 0] + sol.r2[0, 0])
        assert side == (-1 if quadrant == "-x" else 1)
    # a line that misses wraps only when a quadrant forces it
    q1, q2 = np.array([[0.03, 0.1, 0.0]]), np.array([[0.03, -0.1, 0.0]])
    assert W.wrap_cylinder(q1, q2, R, 1.0).code[0] == W.NO_WRAP
    forced = W.wrap_cylinder(q1, q2, R, 1.0, quadrant="-x")
    assert forced.code[0] == W.WRAPPED and forced.r1[0, 0] < 0
    # past the end of the (finite) cylinder: no wrap
    e1, e2 = np.array([[0.01, 0.1, 0.7]]), np.array([[0.01, -0.1, 0.7]])
    assert W.wrap_cylinder(e1, e2, R, 1.0).code[0] == W.NO_WRAP
    # an end point inside
    assert W.wrap_cylinder(np.array([[0.0, 0.01, 0.0]]), p2, R, 1.0).code[0] == W.INSIDE_RADIUS


def test_cylinder_symmetric_helix_is_the_developed_geodesic():
    """p1 and p2 symmetric about the x axis: the shortest path unrolls into one straight line of
    length sqrt(H^2 + dz^2), H the planar (projected) wrap length. OpenSim's construction (tangent
    points slid onto the plane of p1, p2 and the apex) lands within a micrometre of it here; the
    surface part is the helix between the tangent points."""
    R = 0.02
    for dz, y, x in ((0.1, 0.1, 0.01), (0.04, 0.06, -0.005), (0.3, 0.2, 0.015)):
        p1 = np.array([[x, y, -dz / 2]])
        p2 = np.array([[x, -y, dz / 2]])
        D = math.hypot(x, y)
        H = min(_circle_wrap(D, math.atan2(y, x), D, math.atan2(-y, x), R, side)
                for side in (True, False))
        sol = W.wrap_cylinder(p1, p2, R, 1.0)
        assert _total(sol, p1, p2)[0] == pytest.approx(math.hypot(H, dz), abs=1e-6)
        assert _total(sol, p1, p2)[0] >= math.hypot(H, dz) - 1e-12
        # the surface part is the helix between the tangent points
        r1, r2 = sol.r1[0], sol.r2[0]
        theta = math.acos(np.dot(r1[:2], r2[:2]) / R ** 2)
        assert sol.length[0] == pytest.approx(math.hypot(R * theta, r2[2] - r1[2]), abs=1e-12)
        assert np.hypot(*r1[:2]) == pytest.approx(R, abs=1e-12)


def test_cylinder_tangent_adjustment_makes_the_ends_tangent():
    rng = np.random.default_rng(7)
    R = 0.02
    p1 = np.column_stack([rng.uniform(0.0, 0.015, 50), np.full(50, 0.08), rng.uniform(-0.05, 0.0, 50)])
    p2 = np.column_stack([rng.uniform(0.0, 0.015, 50), np.full(50, -0.09), rng.uniform(0.0, 0.08, 50)])
    plain = W.wrap_cylinder(p1, p2, R, 1.0)
    adj = W.wrap_cylinder(p1, p2, R, 1.0, adjust_tangents=True, want_points=True)
    assert plain.wraps.all() and adj.wraps.all()
    for k in range(50):
        pts = adj.points[k]
        d_in = (adj.r1[k] - p1[k]) / np.linalg.norm(adj.r1[k] - p1[k])
        d_on = (pts[1] - pts[0]) / np.linalg.norm(pts[1] - pts[0])
        # axial angle of the straight part and of the first surface step agree (OpenSim: 0.1 deg)
        assert abs(math.acos(d_in[2]) - math.acos(d_on[2])) < math.radians(0.25)
        assert np.allclose(pts[0], adj.r1[k]) and np.allclose(pts[-1], adj.r2[k])
    # adjusting shortens the path slightly (it removes the kinks at the tangent points)
    assert np.all(_total(adj, p1, p2) <= _total(plain, p1, p2) + 1e-9)


# ---------------------------------------------------------------------------------------------
# ellipsoid
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["hybrid", "midpoint", "axial"])
def test_ellipsoid_with_equal_radii_is_the_sphere(method):
    R = 0.03
    rng = np.random.default_rng(11)
    p1, p2 = [], []
    while len(p1) < 40:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        mid = rng.normal(size=3) * 0.012
        half = rng.uniform(0.08, 0.15)
        p1.append(mid - d * half)
        p2.append(mid + d * half)
    p1, p2 = np.array(p1), np.array(p2)
    sph = W.wrap_sphere(p1, p2, R)
    ell = W.wrap_ellipsoid(p1, p2, [R, R, R], method=method)
    assert np.array_equal(sph.wraps, ell.wraps) and sph.wraps.sum() > 20
    assert np.all(ell.code[ell.wraps] == W.MANDATORY_WRAP)
    w = ell.wraps
    # same tangent points to the tangent iteration's tolerance, same length to the 1 mm polyline
    assert np.abs(ell.r1[w] - sph.r1[w]).max() < 2e-5
    assert np.abs(_total(ell, p1, p2) - _total(sph, p1, p2)).max() < 2e-6


def test_ellipsoid_tangent_points_are_tangent_and_on_the_surface():
    radii = np.array([0.03, 0.05, 0.04])
    rng = np.random.default_rng(3)
    p1 = rng.normal(size=(200, 3)) * 0.02 + np.array([-0.12, 0.0, 0.0])
    p2 = rng.normal(size=(200, 3)) * 0.02 + np.array([0.12, 0.0, 0.0])
    sol = W.wrap_ellipsoid(p1, p2, radii, want_points=True)
    w = sol.wraps
    assert w.sum() > 50
    for r, p in ((sol.r1[w], p1[w]), (sol.r2[w], p2[w])):
        assert np.abs(((r / radii) ** 2).sum(axis=1) - 1.0).max() < 1e-3
        normal = r / radii ** 2
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        d = (p - r) / np.linalg.norm(p - r, axis=1, keepdims=True)
        assert np.abs((normal * d).sum(axis=1)).max() < 0.02        # tangent to within ~1 deg
    # the drawn surface path runs from r1 to r2 and its length is the wrap length
    for k in np.nonzero(w)[0][:20]:
        pts = sol.points[k]
        assert np.allclose(pts[0], sol.r1[k]) and np.allclose(pts[-1], sol.r2[k])
        assert np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() == pytest.approx(sol.length[k], rel=1e-12)


def test_ellipsoid_no_wrap_cases():
    radii = [0.03, 0.05, 0.04]
    p1 = np.array([[-0.2, 0.1, 0.0], [-0.01, 0.0, 0.0], [0.1, 0.001, 0.0], [-0.2, 0.0, 0.001]])
    p2 = np.array([[0.2, 0.1, 0.0], [0.2, 0.0, 0.0], [0.3, 0.003, 0.0], [-0.1, 0.0, 0.001]])
    sol = W.wrap_ellipsoid(p1, p2, radii)
    # misses; p1 inside; both on one ray from the centre; line stops before the surface
    assert list(sol.code) == [W.NO_WRAP, W.INSIDE_RADIUS, W.NO_WRAP, W.NO_WRAP]


def test_ellipsoid_closest_point_matches_brute_force():
    radii = np.array([0.7, 1.0, 1.3])
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(30, 3)) * 1.5
    got = W.ellipsoid_closest_point(radii, pts)
    u, v = np.meshgrid(np.linspace(0, np.pi, 721), np.linspace(-np.pi, np.pi, 1441), indexing="ij")
    surf = np.stack([radii[0] * np.sin(u) * np.cos(v), radii[1] * np.sin(u) * np.sin(v),
                     radii[2] * np.cos(u)], -1).reshape(-1, 3)
    for p, g in zip(pts, got):
        best = np.linalg.norm(surf - p, axis=1).min()
        assert np.linalg.norm(g - p) == pytest.approx(best, abs=3e-3)
        assert ((g / radii) ** 2).sum() == pytest.approx(1.0, abs=1e-8)


def test_torus_wraps_inside_the_ring():
    # paths through the hole of a ring (centre circle radius 0.05, tube radius 0.01) that would
    # cut the tube are bent round the tube's inner side
    p1 = np.array([[0.045, 0.0, 0.1], [0.043, 0.01, 0.1]])
    p2 = np.array([[0.045, 0.0, -0.1], [0.046, -0.01, -0.1]])
    sol = W.wrap_torus(p1, p2, 0.01, 0.05)
    assert np.all(sol.code == W.WRAPPED)
    for r in (sol.r1, sol.r2):
        rho = np.hypot(r[:, 0], r[:, 1])
        # on the tube (exactly on the local cylinder OpenSim uses, which touches it there)
        assert np.allclose(np.hypot(rho - 0.05, r[:, 2]), 0.01, atol=1e-6)
        assert np.all(rho < 0.0401)                                           # its inner side
    assert np.all(_total(sol, p1, p2) > np.linalg.norm(p1 - p2, axis=1))
    # symmetric case: by symmetry the tangent points mirror each other in z = 0
    assert sol.r1[0, 2] == pytest.approx(-sol.r2[0, 2], abs=1e-9)


def test_quadrant_and_method_parsing():
    assert W.parse_quadrant("-y") == (1, -1) and W.parse_quadrant("+Z") == (2, 1)
    assert W.parse_quadrant("all")[1] == 0 and W.parse_quadrant("Unassigned")[1] == 0
    assert W.method_id("Midpoint") == 1 and W.method_id("") == 0
    with pytest.raises(ValueError):
        W.parse_quadrant("up")
    with pytest.raises(ValueError):
        W.method_id("fastest")


# ---------------------------------------------------------------------------------------------
# paths on small hand-written models
# ---------------------------------------------------------------------------------------------


def _model(tmp_path, wraps_xml, points_xml, pathwraps_xml, extra_bodies="", joints="", constraints="",
           name="w"):
    text = f"""<OpenSimDocument Version="40000"><Model name="{name}"><Ground name="ground">
      <WrapObjectSet><objects>{wraps_xml}</objects></WrapObjectSet></Ground>
      <BodySet><objects>{extra_bodies}</objects></BodySet>
      <JointSet><objects>{joints}</objects></JointSet>
      <ConstraintSet><objects>{constraints}</objects></ConstraintSet>
      <ForceSet><objects>
       <Thelen2003Muscle name="m"><max_isometric_force>100</max_isometric_force>
        <optimal_fiber_length>0.1</optimal_fiber_length><tendon_slack_length>0.1</tendon_slack_length>
        <GeometryPath><PathPointSet><objects>{points_xml}</objects></PathPointSet>
        <PathWrapSet><objects>{pathwraps_xml}</objects></PathWrapSet></GeometryPath>
       </Thelen2003Muscle></objects></ForceSet></Model></OpenSimDocument>"""
    path = tmp_path / f"{name}.osim"
    path.write_text(text)
    return parse_osim(path)


def _pt(name, loc, frame="/ground"):
    return (f"<PathPoint name='{name}'><socket_parent_frame>{frame}</socket_parent_frame>"
            f"<location>{loc[0]} {loc[1]} {loc[2]}</location></PathPoint>")


def _pw(obj, rng="-1 -1", method="hybrid"):
    return f"<PathWrap><wrap_object>{obj}</wrap_object><method>{method}</method><range>{rng}</range></PathWrap>"


SPHERES = ("<WrapSphere name='s1'><translation>-0.1 0 0</translation><radius>0.03</radius></WrapSphere>"
           "<WrapSphere name='s2'><translation>0.1 0 0</translation><radius>0.03</radius></WrapSphere>"
           "<WrapSphere name='off'><active>false</active><translation>0 0 0</translation><radius>0.05</radius>"
           "</WrapSphere>")
POINTS = _pt("a", (-0.25, 0.01, 0)) + _pt("b", (0.0, 0.01, 0)) + _pt("c", (0.25, 0.01, 0))


def test_pathwrap_range_inactive_and_two_wraps(tmp_path):
    seg_ab = W.wrap_sphere(np.array([[-0.15, 0.01, 0.0]]), np.array([[0.1, 0.01, 0.0]]), 0.03)
    wl_ab = _total(seg_ab, np.array([[-0.15, 0.01, 0.0]]), np.array([[0.1, 0.01, 0.0]]))[0]   # a-b, s1 at 0
    straight = 0.5
    m_none = _model(tmp_path, SPHERES, POINTS, "", name="none")
    m_off = _model(tmp_path, SPHERES, POINTS, _pw("off"), name="off")
    m_s1 = _model(tmp_path, SPHERES, POINTS, _pw("s1"), name="s1")
    m_s1_bc = _model(tmp_path, SPHERES, POINTS, _pw("s1", "2 3"), name="s1bc")
    m_both = _model(tmp_path, SPHERES, POINTS, _pw("s1") + _pw("s2"), name="both")
    L = {k: path_lengths(m, [m.muscles["m"].path])[0] for k, m in
         (("none", m_none), ("off", m_off), ("s1", m_s1), ("s1bc", m_s1_bc), ("both", m_both))}
    assert L["none"] == pytest.approx(straight, abs=1e-15)
    assert L["off"] == pytest.approx(straight, abs=1e-15)               # inactive surface skipped
    assert L["s1"] == pytest.approx(wl_ab + 0.25, abs=1e-12)            # a-b wraps over s1
    assert L["s1bc"] == pytest.approx(straight, abs=1e-15)              # range 2-3 excludes a-b
    assert L["both"] == pytest.approx(2 * wl_ab, abs=1e-12)             # s1 on a-b, s2 on b-c
    poly = path_geometry(m_both, m_both.muscles["m"].path)
    assert np.linalg.norm(np.diff(poly, axis=0), axis=1).sum() == pytest.approx(L["both"], abs=1e-4)
    assert poly.shape[0] > 7 and np.allclose(poly[0], (-0.25, 0.01, 0)) and np.allclose(poly[-1], (0.25, 0.01, 0))


PIN = """<PinJoint name="pin"><socket_parent_frame>/ground</socket_parent_frame>
   <socket_child_frame>/bodyset/arm</socket_child_frame>
   <coordinates><Coordinate name="q"><default_value>0.5</default_value></Coordinate></coordinates></PinJoint>"""
ARM = "<Body name='arm'><mass>1</mass></Body>"


def test_moment_arm_of_a_pulley_concentric_with_the_joint(tmp_path):
    R = 0.04
    wraps = (f"<WrapCylinder name='pulley'><quadrant>-y</quadrant><radius>{R}</radius><length>0.2</length>"
             "</WrapCylinder>")
    pts = _pt("o", (-0.2, -0.02, 0)) + _pt("i", (0.2, 0.0, 0), frame="/bodyset/arm")
    m = _model(tmp_path, wraps, pts, _pw("pulley"), extra_bodies=ARM, joints=PIN, name="pulley")
    q = np.linspace(-0.25, 0.45, 8)[:, None]
    L = path_lengths(m, [m.muscles["m"].path], q)[:, 0]
    # wrapping under the pulley: L = const + R q (each radian of rotation lays R of path on it)
    assert np.allclose(np.diff(L) / np.diff(q[:, 0]), R, atol=1e-9)
    for method in ("central", "opensim"):
        arms, mask = moment_arms(m, q, ["m"], ["q"], method=method)
        assert mask.all()
        assert np.allclose(arms[:, 0, 0], -R, atol=1e-6), method
    # no wrap (straight line), analytic: r = -d|I - O|/dq
    m2 = _model(tmp_path, "", pts, "", extra_bodies=ARM, joints=PIN, name="straight")
    qq = np.array([0.3, 0.9])
    O = np.array([-0.2, -0.02, 0])
    I = np.stack([0.2 * np.cos(qq), 0.2 * np.sin(qq), 0 * qq], 1)
    dI = np.stack([-0.2 * np.sin(qq), 0.2 * np.cos(qq), 0 * qq], 1)
    want = -((I - O) * dI).sum(1) / np.linalg.norm(I - O, axis=1)
    for method in ("central", "opensim"):
        arms, _ = moment_arms(m2, qq[:, None], ["m"], ["q"], method=method)
        assert np.allclose(arms[:, 0, 0], want, atol=1e-8), method


def test_moment_arm_through_a_coordinate_coupler(tmp_path):
    bodies = ARM + "<Body name='hand'><mass>1</mass></Body>"
    joints = PIN + """<PinJoint name="pin2"><socket_parent_frame>p2</socket_parent_frame>
      <socket_child_frame>/bodyset/hand</socket_child_frame>
      <coordinates><Coordinate name="q2"><default_value>0</default_value></Coordinate></coordinates>
      <frames><PhysicalOffsetFrame name="p2"><socket_parent>/bodyset/arm</socket_parent>
      <translation>0.2 0 0</translation></PhysicalOffsetFrame></frames></PinJoint>"""
    coupler = """<CoordinateCouplerConstraint name="c"><isEnforced>true</isEnforced>
      <coupled_coordinates_function><LinearFunction><coefficients>0.5 0</coefficients></LinearFunction>
      </coupled_coordinates_function><independent_coordinate_names>q</independent_coordinate_names>
      <dependent_coordinate_name>q2</dependent_coordinate_name></CoordinateCouplerConstraint>"""
    pts = _pt("o", (-0.1, 0.05, 0)) + _pt("i", (0.1, 0.02, 0), frame="/bodyset/hand")
    coupled = _model(tmp_path, "", pts, "", extra_bodies=bodies, joints=joints, constraints=coupler, name="cpl")
    free = _model(tmp_path, "", pts, "", extra_bodies=bodies, joints=joints, name="free")
    qs = np.array([[0.2, 0.1], [0.8, 0.4]])                     # q2 = 0.5 q (consistent)
    names = coupled.coordinate_names
    assert names == ["q", "q2"]
    r_c, mask = moment_arms(coupled, qs, ["m"], ["q", "q2"], method="central")
    r_f, _ = moment_arms(free, qs, ["m"], ["q", "q2"], method="central")
    assert mask.all()
    # total derivative through the coupling: dL/dq + 0.5 dL/dq2
    assert np.allclose(r_c[:, 0, 0], r_f[:, 0, 0] + 0.5 * r_f[:, 0, 1], atol=1e-7)
    # the dependent coordinate alone: its partial derivative (coupler released)
    assert np.allclose(r_c[:, 0, 1], r_f[:, 0, 1], atol=1e-7)
    r_os, _ = moment_arms(coupled, qs, ["m"], ["q", "q2"])               # default: virtual work
    assert np.allclose(r_os[:, 0], r_c[:, 0], atol=1e-7)


def test_vectorised_single_wrap_equals_the_per_pose_algorithm(tmp_path):
    wraps = ("<WrapEllipsoid name='e'><dimensions>0.03 0.05 0.04</dimensions></WrapEllipsoid>"
             "<WrapCylinder name='c'><quadrant>-y</quadrant><radius>0.02</radius><length>0.3</length></WrapCylinder>")
    pts = _pt("o", (-0.15, 0.02, 0.01)) + _pt("v", (-0.05, 0.06, 0.0)) + _pt("i", (0.1, 0.0, 0), "/bodyset/arm")
    for wrap in ("e", "c"):
        m = _model(tmp_path, wraps, pts, _pw(wrap), extra_bodies=ARM, joints=PIN, name=f"vec{wrap}")
        q = np.linspace(-1.5, 1.5, 25)[:, None]
        ps = PathSet(m, [m.muscles["m"].path])
        batch = ps.lengths(q)[:, 0]
        for k in range(0, 25, 4):
            poly = ps.geometry(q[k])[0]
            assert np.linalg.norm(np.diff(poly, axis=0), axis=1).sum() == pytest.approx(batch[k], abs=2e-4)
            assert ps.lengths(q[k])[0] == pytest.approx(batch[k], abs=1e-12)
    assert spanning_mask(m, [m.muscles["m"].path], ["q"]).all()


def test_path_errors(tmp_path):
    m = _model(tmp_path, SPHERES, POINTS, _pw("nosuch"), name="bad")
    with pytest.raises(ValueError, match="nosuch"):
        path_lengths(m, [m.muscles["m"].path])
    with pytest.raises(ValueError, match="method"):
        moment_arms(m, None, method="exact")


def test_edited_point_locations_take_effect(tmp_path):
    m = _model(tmp_path, SPHERES, POINTS, _pw("s1"), name="edit")
    path = m.muscles["m"].path
    before = path_lengths(m, [path])[0]
    path.points[2].location = np.array([0.35, 0.01, 0.0])           # e.g. a calibrated attachment
    assert path_lengths(m, [path])[0] == pytest.approx(before + 0.1, abs=1e-12)
    path.wraps.clear()                                             # structure changed: recompiled
    assert path_lengths(m, [path])[0] == pytest.approx(0.6, abs=1e-12)
