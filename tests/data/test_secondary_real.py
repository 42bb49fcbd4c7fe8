"""Data-driven: the patellofemoral coupling of DM.osim derived from its geometry, -10 to 120 deg.

Checks are made with the model's own kinematics (``kneeflow.ms.kinematics``) and contact meshes
placed by ``frame_transform``, independently of the derivation's internals. The values are
printed (``pytest -s``) for the record.
"""
import time

import numpy as np
import pytest
import trimesh

from kneeflow.ms.kinematics import body_transforms, frame_transform, path_point_positions
from kneeflow.ms.osim import parse_osim
from kneeflow.ms.secondary import SecondaryCoupling, derive_patellofemoral_coupling
from kneeflow.geometry import SurfaceQuery

pytestmark = pytest.mark.realdata

FLEX_DEG = np.arange(-10, 121, 5)


@pytest.fixture(scope="module")
def dm(dm_dir):
    return parse_osim(dm_dir / "DM.osim")


@pytest.fixture(scope="module")
def coupling(dm, dm_dir):
    started = time.perf_counter()
    c = derive_patellofemoral_coupling(dm, dm_dir / "geometry", flexion_deg=FLEX_DEG)
    c.diagnostics["test_seconds"] = time.perf_counter() - started
    print(f"\nDM coupling derived in {c.diagnostics['test_seconds']:.1f} s")
    return c


def _tendon_resultant_length(model, q):
    pat, tib = [], []
    for name in [n for n in model.ligaments if n.startswith("PT")]:
        pts, _ = path_point_positions(model, model.ligaments[name].path, q)
        pat.append(pts[..., 0, :])
        tib.append(pts[..., -1, :])
    return np.linalg.norm(np.mean(tib, axis=0) - np.mean(pat, axis=0), axis=-1)


def test_residuals_converged_and_table_round_trips(coupling, tmp_path):
    d = coupling.diagnostics
    print("\n deg  pf_flex(deg)  pf_tx(mm)  pf_ty(mm)  |res| tendon/contact/moment (m)  Ft/Fq  Fc/Fq")
    for i, deg in enumerate(d["knee_flex_deg"]):
        print(f"{deg:5.0f} {np.rad2deg(coupling.values['pf_flex_r'][i]):9.2f} "
              f"{coupling.values['pf_tx_r'][i] * 1e3:9.2f} {coupling.values['pf_ty_r'][i] * 1e3:9.2f}   "
              f"{abs(d['residual_tendon_m'][i]):.0e} {abs(d['residual_contact_m'][i]):.0e} "
              f"{abs(d['residual_moment_m'][i]):.0e}   {d['tendon_to_quadriceps_force'][i]:.2f}  "
              f"{d['contact_to_quadriceps_force'][i]:.2f}")
    assert np.array_equal(d["knee_flex_deg"], FLEX_DEG.astype(float))
    for k in ("residual_tendon_m", "residual_contact_m", "residual_moment_m"):
        assert np.max(np.abs(d[k])) < 1e-6
    # a patella in compression between a pulling quadriceps and a pulling tendon
    assert np.all(d["tendon_to_quadriceps_force"] > 0.4) and np.all(d["tendon_to_quadriceps_force"] < 1.1)
    assert np.all(d["contact_to_quadriceps_force"] > 0.2)
    back = SecondaryCoupling.from_csv(coupling.to_csv(tmp_path / "dm_coupling.csv"))
    t = np.deg2rad(np.linspace(-10, 120, 131))
    assert np.allclose(back.evaluate(t)["pf_flex_r"], coupling.evaluate(t)["pf_flex_r"], atol=1e-15)


def test_patellofemoral_coordinates_smooth_and_patella_flexes(dm, coupling):
    flex = coupling.values["pf_flex_r"]
    assert np.all(np.diff(flex) > 0)                                   # pf_flex increases
    total = flex[-1] - flex[0]
    assert np.deg2rad(70) < total < np.deg2rad(130)                    # 130 deg of knee flexion
    for name, step in (("pf_flex_r", np.deg2rad(1.5)), ("pf_tx_r", 1.5e-3), ("pf_ty_r", 1.5e-3)):
        v = coupling.values[name]
        assert np.max(np.abs(np.diff(v, 2))) < step, name              # no kinks between 5-deg rows
    # the spline between rows stays within the rows' neighbourhood (no overshoot)
    t = np.deg2rad(np.linspace(-10, 120, 521))
    dense = coupling.evaluate(t)
    for name in ("pf_flex_r", "pf_tx_r", "pf_ty_r"):
        v = coupling.values[name]
        assert dense[name].min() > v.min() - 0.02 * np.ptp(v)
        assert dense[name].max() < v.max() + 0.02 * np.ptp(v)
    # the fixed coordinates are the model defaults
    for name in ("pf_rot_r", "pf_tilt_r", "pf_tz_r", "knee_add_r", "knee_rot_r", "knee_tx_r",
                 "knee_ty_r", "knee_tz_r"):
        assert np.all(coupling.values[name] == dm.coordinates[name].default_value)


def test_tendon_inextensible_and_no_penetration(dm, dm_dir, coupling):
    t = np.deg2rad(FLEX_DEG.astype(float))
    q = coupling.coordinates_at(t)
    L = _tendon_resultant_length(dm, q)
    L0 = _tendon_resultant_length(dm, {})
    print(f"\npatellar tendon resultant {L0 * 1e3:.2f} mm; max change {np.max(np.abs(L - L0)) * 1e3:.2e} mm")
    assert np.max(np.abs(L - L0)) < 0.5e-3
    # the patellar button against the femoral component, placed by the model's frames
    geometry = dm_dir / "geometry"
    fem_cm, pat_cm = dm.contact_meshes["femur_implant"], dm.contact_meshes["patella_implant"]
    fem = trimesh.load(geometry / fem_cm.mesh_file)
    pat = trimesh.load(geometry / pat_cm.mesh_file)
    poses = body_transforms(dm, q)
    X_f = frame_transform(dm, fem_cm.frame, poses=poses)
    X_p = frame_transform(dm, pat_cm.frame, poses=poses)
    query = SurfaceQuery(fem)
    gaps = []
    for i in range(len(t)):
        X = np.linalg.inv(X_f[i]) @ X_p[i]                              # button in the component frame
        pts = pat.vertices @ X[:3, :3].T + X[:3, 3]
        dist = query.distance(pts)                                      # exact, unsigned
        # no point on the surface, so the button is wholly on one side: the nearest point's side
        assert dist.min() > 0
        nearest = pts[[int(dist.argmin())]]
        closest, _, tri = trimesh.proximity.closest_point(fem, nearest)
        side = np.sign(np.dot(nearest[0] - closest[0], fem.face_normals[tri[0]]))
        gaps.append(float(side * dist.min()))
    gaps = np.asarray(gaps)
    default_gap = coupling.diagnostics["contact_distance_default_m"]
    print("minimum signed distance (mm):", np.array2string(gaps * 1e3, precision=3))
    assert np.all(gaps > -0.5e-3)                                       # no penetration beyond 0.5 mm
    assert np.max(np.abs(gaps - default_gap)) < 0.15e-3                 # and the default-pose gap kept
    assert np.allclose(gaps, coupling.diagnostics["min_signed_distance_m"], atol=1e-6)


def test_quadriceps_gains_a_physiological_extension_moment_arm(dm, coupling):
    """Moment arm of vastus intermedius: -dL/dflex of its last (femur -> patella) segment.

    dL/dflex = dL/dq_flex + sum_i dL/dq_i dq_i/dflex, the partials by central differences at the
    coupled pose and dq_i/dflex from the coupling's derivative. With ``knee_flex_r`` positive in
    flexion an extensor has a negative moment arm (it lengthens as the knee flexes).
    """
    path = dm.muscles["vasint_r"].path
    t = np.deg2rad(FLEX_DEG.astype(float))

    def length(q):
        pts, _ = path_point_positions(dm, path, q)
        return np.linalg.norm(pts[:, -1] - pts[:, -2], axis=1)

    q = coupling.coordinates_at(t)
    slope = coupling.derivative(t)
    h = 1e-6
    dL = np.zeros_like(t)
    for name in ["knee_flex_r", *coupling.coordinates]:
        rate = np.ones_like(t) if name == "knee_flex_r" else slope[name]
        if np.all(rate == 0):
            continue
        qp, qm = dict(q), dict(q)
        qp[name] = q[name] + h
        qm[name] = q[name] - h
        dL += (length(qp) - length(qm)) / (2 * h) * rate
    arm = -dL
    # the same from the total derivative of the length along the coupled motion
    total = -(length(coupling.coordinates_at(t + h)) - length(coupling.coordinates_at(t - h))) / (2 * h)
    assert np.allclose(arm, total, atol=1e-6)
    # with the patella locked at its default pose there is no moment arm at all
    locked = -(length({"knee_flex_r": t + h}) - length({"knee_flex_r": t - h})) / (2 * h)
    assert np.max(np.abs(locked)) < 1e-9
    print("\nvasint_r moment arm -dL/dflex (cm):")
    for deg, a in zip(FLEX_DEG, arm):
        print(f"  {deg:4d} deg  {a * 100:6.2f}")
    band = (FLEX_DEG >= 20) & (FLEX_DEG <= 60)
    extension_arm = -arm[band]
    assert np.all(extension_arm > 0.03) and np.all(extension_arm < 0.06)   # 3-6 cm over 20-60 deg
    assert 0.03 < extension_arm.mean() < 0.05                              # 3-5 cm on average
    assert np.all(-arm[FLEX_DEG <= 90] > 0.01)                             # an extensor up to 90 deg


def test_derivation_time(coupling):
    assert coupling.diagnostics["seconds"] < 60
