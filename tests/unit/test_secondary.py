"""Secondary-coordinate coupling: the spline table, its CSV file, and the patellofemoral derivation
on a synthetic 2-D knee whose answer is analytic."""
import math

import numpy as np
import pytest
import trimesh

from kneeflow.errors import InputError
from kneeflow.ms.kinematics import body_transforms, path_point_positions
from kneeflow.ms.osim import parse_osim
from kneeflow.ms.secondary import SecondaryCoupling, coupling_from_table, derive_patellofemoral_coupling


def _coupling(n=9):
    x = np.linspace(-0.2, 2.0, n)
    return SecondaryCoupling(
        flexion=x,
        values={"pf_flex_r": 0.8 * x + 0.1 * np.sin(2 * x), "pf_tx_r": 0.05 - 0.02 * x ** 2,
                "knee_add_r": np.full(n, -0.07)},
        source="derived: test", flexion_coordinate="knee_flex_r")


# --------------------------------------------------------------------------------------------
# the table
# --------------------------------------------------------------------------------------------

def test_csv_round_trip(tmp_path):
    c = _coupling()
    path = c.to_csv(tmp_path / "sub" / "coupling.csv")
    lines = path.read_text().splitlines()
    assert lines[0] == "knee_flex_r,pf_flex_r,pf_tx_r,knee_add_r"
    assert len(lines) == 1 + c.flexion.size
    assert not (tmp_path / "sub" / "coupling.csv.tmp").exists()
    back = SecondaryCoupling.from_csv(path)
    assert back.source == f"table: {path}"
    assert back.flexion_coordinate == "knee_flex_r" and back.coordinates == c.coordinates
    assert np.array_equal(back.flexion, c.flexion)
    for k in c.values:
        assert np.array_equal(back.values[k], c.values[k])          # repr() keeps every bit
    t = np.linspace(-0.5, 2.3, 57)
    for k in c.values:
        assert np.array_equal(back.evaluate(t)[k], c.evaluate(t)[k])
    # comments and blank lines are allowed; the same table reads back
    path2 = tmp_path / "commented.csv"
    path2.write_text("# from a knee-model run\n\n" + path.read_text())
    assert np.array_equal(coupling_from_table(path2).values["pf_tx_r"], c.values["pf_tx_r"])


def test_spline_is_the_natural_cubic_spline_and_extrapolates_linearly():
    from scipy.interpolate import CubicSpline

    c = _coupling()
    x = c.flexion
    t = np.linspace(x[0], x[-1], 301)
    for k in ("pf_flex_r", "pf_tx_r"):
        ref = CubicSpline(x, c.values[k], bc_type="natural")
        assert np.allclose(c.evaluate(t)[k], ref(t), atol=1e-13)
        assert np.allclose(c.derivative(t)[k], ref(t, 1), atol=1e-12)
        assert np.allclose(c.derivative(t, 2)[k], ref(t, 2), atol=1e-10)
        assert np.allclose(c.evaluate(x)[k], c.values[k], atol=1e-14)   # passes through the rows
    # beyond the table: the end value plus the end slope times the distance
    lo, hi = x[0] - 0.3, x[-1] + 0.4
    v, s = c.evaluate(x[0])["pf_flex_r"], c.derivative(x[0])["pf_flex_r"]
    assert math.isclose(c.evaluate(lo)["pf_flex_r"], v - 0.3 * s, abs_tol=1e-13)
    v, s = c.evaluate(x[-1])["pf_flex_r"], c.derivative(x[-1])["pf_flex_r"]
    assert math.isclose(c.evaluate(hi)["pf_flex_r"], v + 0.4 * s, abs_tol=1e-13)
    assert c.derivative(hi, 2)["pf_flex_r"] == 0.0
    assert np.allclose(c.evaluate(t)["knee_add_r"], -0.07) and np.allclose(c.derivative(t)["knee_add_r"], 0)


def test_derivative_matches_finite_differences_everywhere():
    c = _coupling(n=7)
    t = np.linspace(-0.6, 2.5, 200)          # inside, across knots, and both extrapolations
    h = 1e-6
    for k in c.values:
        fd = (c.evaluate(t + h)[k] - c.evaluate(t - h)[k]) / (2 * h)
        assert np.allclose(c.derivative(t)[k], fd, atol=1e-7)
        fd2 = (c.derivative(t + h)[k] - c.derivative(t - h)[k]) / (2 * h)
        assert np.allclose(c.derivative(t, 2)[k], fd2, atol=1e-5)


def test_shapes_scalars_and_coordinates_at():
    c = _coupling()
    v = c.evaluate(0.3)
    assert isinstance(v["pf_flex_r"], float)
    grid = np.linspace(0, 1, 6).reshape(2, 3)
    assert c.evaluate(grid)["pf_tx_r"].shape == (2, 3)
    assert c.derivative(grid)["pf_tx_r"].shape == (2, 3)
    q = c.coordinates_at(0.3)
    assert q["knee_flex_r"] == 0.3 and q["pf_flex_r"] == v["pf_flex_r"]
    assert c.range == (-0.2, 2.0)


@pytest.mark.parametrize("text, field", [
    ("", "header"),
    ("pf_flex_r,knee_flex_r\n0,0\n1,1\n", "header"),
    ("knee_flex_r,pf_flex_r,pf_flex_r\n0,0,0\n1,1,1\n", "header"),
    ("knee_flex_r,pf_flex_r\n0,0\n", "rows"),
    ("knee_flex_r,pf_flex_r\n0,0\n1,x\n", "line 3"),
    ("# comment\nknee_flex_r,pf_flex_r\n\n0,0\n1\n", "line 5"),
    ("knee_flex_r,pf_flex_r\n0,0\n0,1\n", "knee_flex_r"),
    ("knee_flex_r,pf_flex_r\n0,0\n1,nan\n", "pf_flex_r"),
])
def test_bad_tables_name_the_field(tmp_path, text, field):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        coupling_from_table(path)
    assert err.value.field == field and err.value.path == str(path)
    with pytest.raises(InputError, match="no such file"):
        coupling_from_table(tmp_path / "absent.csv")


# --------------------------------------------------------------------------------------------
# a synthetic sagittal knee with an analytic patellofemoral answer
# --------------------------------------------------------------------------------------------
#
# Femur: a circular "trochlea" (cylinder about the femoral z axis through the origin, radius R).
# Patella: a flat plate at distance H behind the patella origin P, where both the patellar tendon
# and the quadriceps attach. Tibia: a hinge at A (knee_tx, knee_ty) carrying the tibial tendon
# attachment T. Then (1) |P - T| = L0, (2) the plate is tangent to the circle at the default gap G
# (|P| = R + G + H with the plate facing the centre) and (3) concurrency (the tendon and quadriceps
# meet at P, so the contact normal must pass through P): the plate's normal is radial. So P lies
# on the circle of radius R + G + H about O and on the circle of radius L0 about T(flex), and the
# patella's angle is the angle of P.

R, G, H = 0.020, 0.001, 0.005
A = np.array([0.004, -0.006])
T_LOCAL = np.array([0.030, -0.065])
QUAD_ORIGIN = np.array([0.030, 0.250])


NAMES = {"knee": ["flex", "add", "rot", "tx", "ty", "tz"], "pf": ["flex", "rot", "tilt", "tx", "ty", "tz"]}


def _axes(prefix, slope_flex):
    names = NAMES[prefix]
    axes = ["0 0 1", "1 0 0", "0 1 0", "1 0 0", "0 1 0", "0 0 1"]
    kinds = ["rotation1", "rotation2", "rotation3", "translation1", "translation2", "translation3"]
    out = []
    for i, (n, ax, kind) in enumerate(zip(names, axes, kinds)):
        slope = slope_flex if i == 0 else 1
        out.append(f'<TransformAxis name="{kind}"><coordinates>{prefix}_{n}_r</coordinates><axis>{ax}</axis>'
                   f'<LinearFunction name="function"><coefficients>{slope} 0</coefficients></LinearFunction>'
                   f'</TransformAxis>')
    return "".join(out)


def _coords(prefix, defaults):
    names = NAMES[prefix]
    return "".join(f'<Coordinate name="{prefix}_{n}_r"><default_value>{float(d)!r}</default_value>'
                   f'<range>-3 3</range></Coordinate>' for n, d in zip(names, defaults))


def _body(name):
    return (f'<Body name="{name}"><mass>1</mass><mass_center>0 0 0</mass_center>'
            f'<inertia>0.01 0.01 0.01 0 0 0</inertia></Body>')


def synthetic_osim(patella_x0=R + G + H):
    knee = [0.0, 0.0, 0.0, A[0], A[1], 0.0]
    pf = [0.0, 0.0, 0.0, patella_x0, 0.0, 0.0]
    return f"""<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000"><Model name="synthetic_knee">
 <Ground name="ground"/><gravity>0 -9.81 0</gravity>
 <BodySet name="bodyset"><objects>{_body("femur_r")}{_body("tibia_r")}{_body("patella_r")}</objects></BodySet>
 <JointSet name="jointset"><objects>
  <WeldJoint name="ground_femur"><socket_parent_frame>/ground</socket_parent_frame>
   <socket_child_frame>/bodyset/femur_r</socket_child_frame></WeldJoint>
  <CustomJoint name="knee_r"><socket_parent_frame>/bodyset/femur_r</socket_parent_frame>
   <socket_child_frame>/bodyset/tibia_r</socket_child_frame>
   <coordinates>{_coords("knee", knee)}</coordinates>
   <SpatialTransform>{_axes("knee", -1)}</SpatialTransform></CustomJoint>
  <CustomJoint name="pf_r"><socket_parent_frame>/bodyset/femur_r</socket_parent_frame>
   <socket_child_frame>/bodyset/patella_r</socket_child_frame>
   <coordinates>{_coords("pf", pf)}</coordinates>
   <SpatialTransform>{_axes("pf", -1)}</SpatialTransform></CustomJoint>
 </objects></JointSet>
 <ForceSet name="forceset"><objects>
  <Thelen2003Muscle name="vasint_r"><max_isometric_force>1000</max_isometric_force>
   <optimal_fiber_length>0.09</optimal_fiber_length><tendon_slack_length>0.2</tendon_slack_length>
   <GeometryPath name="path"><PathPointSet><objects>
    <PathPoint name="origin"><socket_parent_frame>/bodyset/femur_r</socket_parent_frame>
     <location>{QUAD_ORIGIN[0]} {QUAD_ORIGIN[1]} 0</location></PathPoint>
    <PathPoint name="insertion"><socket_parent_frame>/bodyset/patella_r</socket_parent_frame>
     <location>0 0 0</location></PathPoint>
   </objects></PathPointSet></GeometryPath></Thelen2003Muscle>
  <Blankevoort1991Ligament name="PT1"><GeometryPath><PathPointSet><objects>
    <PathPoint name="p"><socket_parent_frame>/bodyset/patella_r</socket_parent_frame><location>0 0 0</location></PathPoint>
    <PathPoint name="t"><socket_parent_frame>/bodyset/tibia_r</socket_parent_frame>
     <location>{T_LOCAL[0]} {T_LOCAL[1]} 0</location></PathPoint>
   </objects></PathPointSet></GeometryPath>
   <linear_stiffness>2000</linear_stiffness><slack_length>0.07</slack_length><transition_strain>0.06</transition_strain>
  </Blankevoort1991Ligament>
  <Smith2018ArticularContactForce name="pf_contact">
   <socket_target_mesh>/contactgeometryset/femur_cart</socket_target_mesh>
   <socket_casting_mesh>/contactgeometryset/patella_cart</socket_casting_mesh>
   <min_proximity>0</min_proximity><max_proximity>0.01</max_proximity>
  </Smith2018ArticularContactForce>
 </objects></ForceSet>
 <ContactGeometrySet name="contactgeometryset"><objects>
  <Smith2018ContactMesh name="femur_cart"><socket_frame>/bodyset/femur_r</socket_frame><mesh_file>trochlea.stl</mesh_file>
   <elastic_modulus>5e6</elastic_modulus><poissons_ratio>0.45</poissons_ratio><thickness>0.003</thickness></Smith2018ContactMesh>
  <Smith2018ContactMesh name="patella_cart"><socket_frame>/bodyset/patella_r</socket_frame><mesh_file>plate.stl</mesh_file>
   <elastic_modulus>5e6</elastic_modulus><poissons_ratio>0.45</poissons_ratio><thickness>0.003</thickness></Smith2018ContactMesh>
 </objects></ContactGeometrySet>
</Model></OpenSimDocument>
"""


def _grid_mesh(u, v, point):
    """A triangulated (u x v) grid surface; ``point(U, V)`` gives the vertices."""
    U, V = np.meshgrid(u, v, indexing="ij")
    verts = point(U.ravel(), V.ravel())
    nu, nv = len(u), len(v)
    idx = np.arange(nu * nv).reshape(nu, nv)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return trimesh.Trimesh(verts, faces, process=False)


def _write_geometry(folder):
    # the trochlea: an open cylinder, angles from -170 deg (posterior-distal) to +80 deg, normals out
    theta = np.deg2rad(np.linspace(-170, 80, 501))
    cyl = _grid_mesh(theta, np.linspace(-0.015, 0.015, 16),
                     lambda t, z: np.column_stack([R * np.cos(t), R * np.sin(t), z]))
    if np.mean(np.einsum("ij,ij->i", cyl.face_normals, cyl.triangles_center * [1, 1, 0])) < 0:
        cyl.invert()
    cyl.export(folder / "trochlea.stl")
    plate = _grid_mesh(np.linspace(-0.008, 0.008, 33), np.linspace(-0.005, 0.005, 21),
                       lambda y, z: np.column_stack([np.full_like(y, -H), y, z]))
    plate.export(folder / "plate.stl")


def analytic_patella(flex, gap=G):
    """(pf_flex, pf_tx, pf_ty) of the synthetic knee: P on both circles, the branch through P0."""
    P0 = np.array([R + G + H, 0.0])                      # the default pose
    L0 = np.linalg.norm(P0 - (A + T_LOCAL))
    rho = R + gap + H
    out = []
    prev = P0
    for th in np.atleast_1d(flex):
        c, s = math.cos(-th), math.sin(-th)
        T = A + np.array([c * T_LOCAL[0] - s * T_LOCAL[1], s * T_LOCAL[0] + c * T_LOCAL[1]])
        d = np.linalg.norm(T)
        a = (rho ** 2 - L0 ** 2 + d ** 2) / (2 * d)           # along O->T from O
        h = math.sqrt(rho ** 2 - a ** 2)
        e = T / d
        perp = np.array([-e[1], e[0]])
        cands = [a * e + h * perp, a * e - h * perp]
        P = min(cands, key=lambda p: np.linalg.norm(p - prev))
        prev = P
        out.append((-math.atan2(P[1], P[0]), P[0], P[1]))   # rotation1 has slope -1
    return np.array(out)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    folder = tmp_path_factory.mktemp("synthetic_knee")
    path = folder / "synthetic.osim"
    path.write_text(synthetic_osim())
    _write_geometry(folder)
    return parse_osim(path), folder


@pytest.fixture(scope="module")
def synthetic_coupling(synthetic):
    model, folder = synthetic
    return derive_patellofemoral_coupling(model, folder, flexion_deg=np.arange(-10, 91, 10))


def test_synthetic_knee_follows_the_analytic_answer(synthetic_coupling):
    c = synthetic_coupling
    expected = analytic_patella(c.flexion)
    got = np.column_stack([c.values["pf_flex_r"], c.values["pf_tx_r"], c.values["pf_ty_r"]])
    assert np.max(np.abs(got[:, 0] - expected[:, 0])) < 3e-4            # rad (0.5 mm plate sampling)
    assert np.max(np.abs(got[:, 1:] - expected[:, 1:])) < 5e-6          # m
    d = c.diagnostics
    for k in ("residual_tendon_m", "residual_contact_m", "residual_moment_m"):
        assert np.max(np.abs(d[k])) < 1e-6
    assert np.allclose(d["min_signed_distance_m"], G, atol=5e-6)        # the plate stays tangent at G
    assert np.all(d["tendon_to_quadriceps_force"] > 0)
    # the coordinates held fixed, and the source says how the table was made
    for k in ("pf_rot_r", "pf_tilt_r", "pf_tz_r", "knee_add_r", "knee_rot_r", "knee_tz_r"):
        assert np.all(c.values[k] == 0.0)
    assert np.all(c.values["knee_tx_r"] == A[0]) and np.all(c.values["knee_ty_r"] == A[1])
    assert c.source.startswith("derived: ") and "model defaults" in c.source


def test_synthetic_knee_with_a_given_gap_and_penetration(synthetic):
    """``gap_m`` replaces the default-pose distance; a negative one is a penetration depth."""
    model, folder = synthetic
    for gap in (0.0, -0.0005):
        c = derive_patellofemoral_coupling(model, folder, flexion_deg=[0, 30, 60], gap_m=gap)
        expected = analytic_patella(c.flexion, gap=gap)
        got = np.column_stack([c.values["pf_flex_r"], c.values["pf_tx_r"], c.values["pf_ty_r"]])
        assert np.max(np.abs(got[:, 0] - expected[:, 0])) < 3e-4
        assert np.max(np.abs(got[:, 1:] - expected[:, 1:])) < 5e-6
        assert np.allclose(c.diagnostics["min_signed_distance_m"], gap, atol=5e-6)


def test_synthetic_coupling_in_the_kinematics(synthetic, synthetic_coupling):
    """Placed by the coupling, the patella keeps the tendon length; the quadriceps gains a moment arm."""
    model, _ = synthetic
    c = synthetic_coupling
    flex = np.deg2rad(np.linspace(0, 80, 9))
    q = c.coordinates_at(flex)
    tendon = path_point_positions(model, model.ligaments["PT1"].path, q)[0]
    L = np.linalg.norm(tendon[:, 1] - tendon[:, 0], axis=1)
    L0 = np.linalg.norm(np.array([R + G + H, 0]) - (A + T_LOCAL))
    assert np.allclose(L, L0, atol=2e-6)
    path = model.muscles["vasint_r"].path
    h = 1e-6

    def quad_length(t):
        pts = path_point_positions(model, path, c.coordinates_at(t))[0]
        return np.linalg.norm(pts[:, 1] - pts[:, 0], axis=1)

    arm = -(quad_length(flex + h) - quad_length(flex - h)) / (2 * h)

    def analytic_length(t):
        P = analytic_patella(t)[:, 1:]
        return np.linalg.norm(QUAD_ORIGIN - P, axis=1)

    expected = -(analytic_length(flex + h) - analytic_length(flex - h)) / (2 * h)
    assert np.all(expected < -0.009)                 # an extensor: longer as the knee flexes
    assert np.allclose(arm, expected, atol=2e-4)     # the spline's derivative (10-degree rows)
    locked = body_transforms(model, {"knee_flex_r": flex})["patella_r"]
    assert np.allclose(locked[:, :3, 3], locked[0, :3, 3])   # without the coupling the patella stays put


def test_derivation_errors(synthetic, tmp_path):
    model, folder = synthetic
    with pytest.raises(InputError, match="patellofemoral coupling at knee_flex_r") as err:
        derive_patellofemoral_coupling(model, folder, flexion_deg=[0, 10], tol_m=1e-30)
    assert "residuals" in err.value.expected
    with pytest.raises(InputError, match="mesh_file"):
        derive_patellofemoral_coupling(model, tmp_path, flexion_deg=[0, 10])
    with pytest.raises(InputError, match="flexion_deg"):
        derive_patellofemoral_coupling(model, folder, flexion_deg=[10, 0])
    with pytest.raises(InputError, match="ligaments"):
        derive_patellofemoral_coupling(model, folder, flexion_deg=[0, 10], tendon=["nope"])
    with pytest.raises(InputError, match="jointset"):
        derive_patellofemoral_coupling(model, folder, side="l")


def test_table_checked_against_the_model(synthetic, synthetic_coupling, tmp_path):
    model, _ = synthetic
    path = synthetic_coupling.to_csv(tmp_path / "c.csv")
    back = coupling_from_table(path, model)
    assert np.allclose(back.evaluate(0.5)["pf_flex_r"], synthetic_coupling.evaluate(0.5)["pf_flex_r"])
    bad = tmp_path / "bad.csv"
    bad.write_text("knee_flex_r,pf_bend_r\n0,0\n1,1\n")
    with pytest.raises(InputError, match="pf_bend_r"):
        coupling_from_table(bad, model)
