"""Data-driven: DM.osim as a PyBullet multibody, and inverse dynamics with DM's treadmill GRF.

PyBullet's ``getLinkState`` reports link frames in single precision (about 1e-7 relative), so
poses are checked three ways: the multibody's own chain (the very origins and axes given to
PyBullet) against kinematics.body_transforms to 1e-9; PyBullet's double-precision geometry
through its Jacobians against the chain to 1e-9; ``getLinkState`` itself to 1e-5.
"""
import numpy as np
import pybullet as p
import pytest

from kneeflow.ms.inverse_dynamics import inverse_dynamics, loads_from_external_loads
from kneeflow.ms.kinematics import body_transforms, default_coordinates
from kneeflow.ms.motion_io import read_external_loads, read_storage
from kneeflow.ms.multibody import build_multibody
from kneeflow.ms.osim import parse_osim

pytestmark = pytest.mark.realdata

KNEE_SECONDARY = ("knee_add_r", "knee_rot_r", "knee_tx_r", "knee_ty_r", "knee_tz_r")
PF_R = ("pf_flex_r", "pf_rot_r", "pf_tilt_r", "pf_tx_r", "pf_ty_r", "pf_tz_r")


@pytest.fixture(scope="module")
def dm(dm_dir):
    return parse_osim(dm_dir / "DM.osim")


@pytest.fixture
def client():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(cid)


def _random_poses(model, n, seed):
    rng = np.random.default_rng(seed)
    out = np.empty((n, len(model.coordinates)))
    for j, c in enumerate(model.coordinates.values()):
        lo, hi = c.range
        lo, hi = max(lo, -1.5), min(hi, 1.5)
        out[:, j] = rng.uniform(lo, hi, n)
    return out


def test_dm_builds_with_every_axis_a_joint(dm, client):
    mb = build_multibody(dm, client)
    assert len(dm.coordinate_names) == 52
    assert mb.n_dofs == 57                       # knee_l's flexion drives six axes
    per_coord = {c: [d for d in mb.dofs if d.coordinate == c] for c in dm.coordinate_names}
    assert all(per_coord.values())
    assert len(per_coord["knee_flex_l"]) == 6
    for c in KNEE_SECONDARY + PF_R + ("knee_flex_r",):
        (dof,) = per_coord[c]
        jtype = p.getJointInfo(mb.body_id, dof.link, physicsClientId=client)[2]
        want = p.JOINT_REVOLUTE if dm.coordinates[c].motion_type == "rotational" else p.JOINT_PRISMATIC
        assert jtype == want, c
    # the pelvis: six joints on the fixed base, translations first
    pelvis = [d for d in mb.dofs if d.joint == "gnd_pelvis"]
    assert [d.axis for d in pelvis] == ["translation1", "translation2", "translation3",
                                       "rotation1", "rotation2", "rotation3"]
    assert mb.links[pelvis[0].link].parent == -1
    masses = sum(p.getDynamicsInfo(mb.body_id, i, physicsClientId=client)[0] for i in range(len(mb.links)))
    assert masses == pytest.approx(sum(b.mass for b in dm.bodies.values()), abs=1e-6)


def test_dm_poses_match_kinematics(dm, client):
    mb = build_multibody(dm, client)
    Q = _random_poses(dm, 8, 5)
    K = body_transforms(dm, Q)
    s, _, _ = mb.axis_values(Q)
    N = mb.body_transforms(s)
    worst_chain = max(np.abs(N[b] - K[b]).max() for b in dm.bodies)
    assert worst_chain < 1e-9
    for i in range(Q.shape[0]):
        mb.set_state(Q[i])
        B = mb.body_poses()
        assert max(np.abs(B[b] - K[b][i]).max() for b in dm.bodies) < 1e-5
        for body in ("pelvis", "femur_r", "tibia_r", "patella_r", "calcn_r", "calcn_l", "hand_l"):
            Jv, Jw = mb.frame_jacobian(body, s[i])
            Jv2, Jw2 = mb.jacobian_numpy(body, s[i])
            assert np.abs(Jv - Jv2).max() < 1e-9 and np.abs(Jw - Jw2).max() < 1e-9


def test_dm_inverse_dynamics_with_grf(dm, dm_dir, client):
    motion = dm_dir / "motion"
    forces, _ = read_external_loads(motion / "DM_ngait_tmf_slow1_external_loads.xml", set(dm.bodies))
    storage = read_storage(motion / "DM_ngait_tmf_slow1_grf.sto")
    loads = loads_from_external_loads(storage, forces, dm)
    assert {ld.body for ld in loads} == {"calcn_l", "calcn_r"}
    n = 40
    t = 1.0 + np.arange(n) / 120.0                     # both feet loaded around 1 s
    default = np.array([default_coordinates(dm)[c] for c in dm.coordinate_names])
    # a held pose first: the vertical pelvis residual is then body weight minus the vertical GRF
    Q = np.tile(default, (n, 1))
    res = inverse_dynamics(dm, t, Q, loads, cutoff_hz=6.0)
    assert res.generalized_forces.shape == (n, 52) and np.isfinite(res.generalized_forces).all()
    weight = 9.80665 * sum(b.mass for b in dm.bodies.values())
    fy = sum(np.interp(t, ld.time_s, ld.force[:, 1]) for ld in loads)
    assert np.allclose(res.column("pelvis_ty"), weight - fy, rtol=1e-4, atol=0.05)
    assert res.residual_force_names == ["pelvis_tx", "pelvis_ty", "pelvis_tz"]
    assert res.residual_moment_names == ["pelvis_tilt", "pelvis_list", "pelvis_rot"]
    # and moving: small swings of every coordinate
    w = 2 * np.pi * 1.5
    rng = np.random.default_rng(2)
    amp = rng.uniform(0.0, 0.1, 52)
    Qm = default + np.sin(w * (t - 1.0))[:, None] * amp
    res = inverse_dynamics(dm, t, Qm, loads, cutoff_hz=6.0)
    assert np.isfinite(res.generalized_forces).all() and np.isfinite(res.residual_moments).all()
    assert res.timing["per_frame_ms"] < 20
