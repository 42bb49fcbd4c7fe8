"""Synthetic demo trials (kneeflow.demo.trials): files, determinism, consistent ground reactions."""

import json

import numpy as np
import pytest

from kneeflow.demo.trials import (GRAVITY, LUNGE, generate_demo_trials, ground_reaction_from_motion,
                                  whole_body_wrench)
from kneeflow.ms.generic_model import load_generic_model
from kneeflow.ms.inverse_dynamics import inverse_dynamics, loads_from_external_loads
from kneeflow.ms.kinematics import body_transforms, marker_positions
from kneeflow.ms.motion_io import ground_reactions, read_external_loads, read_storage, read_trc

FILES = ["static.trc", "knee_extension.trc", "knee_extension_truth.sto", "lunge.trc", "lunge_grf.mot",
         "lunge_external_loads.xml", "truth/static_coordinates.sto", "truth/knee_extension_coordinates.sto",
         "truth/lunge_coordinates.sto", "truth/segment_lengths.json", "truth/trials.json"]
BW = 75.0 * -GRAVITY[1]


@pytest.fixture(scope="module")
def trials(tmp_path_factory):
    out = tmp_path_factory.mktemp("trials_a")
    return out, generate_demo_trials(out, seed=0)


@pytest.fixture(scope="module")
def model():
    return load_generic_model()


def test_files_exist_and_reread(trials, model):
    out, summary = trials
    for f in FILES:
        assert (out / f).is_file(), f
    for name, dur in (("static", 2.0), ("knee_extension", 4.0), ("lunge", 3.0)):
        m = read_trc(out / f"{name}.trc")
        assert m.names == list(model.markers)
        assert m.rate_hz == pytest.approx(100.0)
        assert m.time_s[-1] - m.time_s[0] == pytest.approx(dur)
        assert np.isfinite(m.positions_m).all()
        assert summary["trials"][name]["duration_s"] == pytest.approx(dur)
        st = read_storage(out / "truth" / f"{name}_coordinates.sto")
        assert st.columns == model.coordinate_names
        assert st.n_rows == m.n_frames
    forces, datafile = read_external_loads(out / "lunge_external_loads.xml", known_bodies=set(model.bodies))
    assert [(f.name, f.applied_to_body) for f in forces] == [("right_foot", "calcn_r"), ("left_foot", "calcn_l")]
    assert all(f.force_expressed_in_body == "ground" for f in forces) and datafile.name == "lunge_grf.mot"
    grf = ground_reactions(read_storage(datafile), forces)
    for f in forces:
        F, P, M = grf[f.name]
        assert F.shape == (301, 3) and np.allclose(M[:, [0, 2]], 0)     # free moment about the vertical only
    lengths = json.loads((out / "truth/segment_lengths.json").read_text())
    assert 0.35 < lengths["thigh_r_hip_to_knee_m"] < 0.5 and 0.35 < lengths["shank_r_knee_to_ankle_m"] < 0.5
    assert summary["choices"]


def test_deterministic(trials, tmp_path):
    out, _ = trials
    generate_demo_trials(tmp_path, seed=0)
    for f in FILES[:-1]:
        assert (out / f).read_bytes() == (tmp_path / f).read_bytes(), f
    other = tmp_path / "seed1"
    generate_demo_trials(other, seed=1)
    assert (other / "lunge.trc").read_bytes() != (out / "lunge.trc").read_bytes()


def test_lunge_grf_on_two_plates_under_the_feet(trials):
    out, summary = trials
    g = read_storage(out / "lunge_grf.mot")
    right, left = g.column("ground_force_vy"), g.column("1_ground_force_vy")
    total = right + left
    assert abs(total.mean() / BW - 1) < 0.02
    assert total.max() > 1.03 * BW and total.min() < 0.97 * BW       # the body accelerates up and down
    assert (right > 0.1 * total - 1e-6).all() and (left > 0.1 * total - 1e-6).all()   # both feet loaded
    share = right / total
    info = summary["trials"]["lunge"]
    assert 0.5 < info["front_foot_share_at_depth"] < 0.75 and share[150] == pytest.approx(
        info["front_foot_share_at_depth"])
    for p in ("", "1_"):
        assert np.allclose(g.column(f"{p}ground_force_py"), 0)
        horizontal = np.hypot(g.column(f"{p}ground_force_vx"), g.column(f"{p}ground_force_vz"))
        assert (horizontal <= 0.6 * np.sqrt(2) * g.column(f"{p}ground_force_vy") + 1e-6).all()
        assert np.abs(g.column(f"{p}ground_torque_y")).max() < 25.0
    # centres of pressure: the right one under the right foot (heel-toe extent, near its midline), the
    # left one under the left forefoot (metatarsal heads, the rear foot stands with its heel raised)
    static = read_trc(out / "static.trc")
    heel, toe = static.marker("R.Heel").mean(axis=0), static.marker("R.Toe").mean(axis=0)
    px, pz = g.column("ground_force_px"), g.column("ground_force_pz")
    assert (px > heel[0]).all() and (px < toe[0]).all()
    assert (abs(pz - 0.5 * (heel[2] + toe[2])) < 0.02).all()
    lunge = read_trc(out / "lunge.trc")
    lheel, ltoe = lunge.marker("L.Heel"), lunge.marker("L.Toe")
    lx, lz = g.column("1_ground_force_px"), g.column("1_ground_force_pz")
    assert (lx > lheel[:, 0]).all() and (lx < ltoe[:, 0] + 0.01).all()
    assert (abs(lz - 0.5 * (lheel[:, 2] + ltoe[:, 2])) < 0.035).all()
    assert lheel[:, 1].min() > 0.05                                   # heel off the floor
    # the stance feet do not slide: heel markers still to the marker noise (< 1.5 mm SD)
    assert lunge.marker("R.Heel").std(axis=0).max() < 1.5e-3
    assert lunge.marker("L.Toe")[:, [0, 2]].std(axis=0).max() < 1.5e-3


def test_lunge_grf_consistent_with_the_model_inverse_dynamics(trials, model):
    """The generated loads and the true motion leave no residual force or moment on the pelvis.

    (The former single-foot generator put the force through the whole-body COM, i.e. ignored the
    rate of change of angular momentum: 7 N m RMS of pelvis-tilt residual on its own true motion.)"""
    out, _ = trials
    truth = read_storage(out / "truth/lunge_coordinates.sto")
    forces, datafile = read_external_loads(out / "lunge_external_loads.xml", known_bodies=set(model.bodies))
    loads = loads_from_external_loads(read_storage(datafile), forces, model)
    result = inverse_dynamics(model, truth.time_s, truth.values, loads, cutoff_hz=None,
                              coordinate_names=truth.columns)
    for name in result.residual_coordinates:
        assert np.abs(result.column(name)).max() < 1e-6, name
    # and with the stage's 6 Hz coordinate filter: still small (the motion starts and ends at rest
    # and has no acceleration or jerk steps)
    filtered = inverse_dynamics(model, truth.time_s, truth.values, loads, cutoff_hz=6.0,
                                coordinate_names=truth.columns)
    for name in filtered.residual_force_names:
        assert np.abs(filtered.column(name)).max() < 2.0, name
    for name in filtered.residual_moment_names:
        assert np.abs(filtered.column(name)).max() < 0.5, name


def test_whole_body_wrench_is_newton_euler_for_a_static_pose(model):
    # quiet standing: the ground carries the weight, through the whole-body COM
    t = np.arange(10) * 0.01
    q = np.tile([model.coordinates[c].default_value for c in model.coordinate_names], (10, 1))
    F, M = whole_body_wrench(model, t, q)
    weight = sum(b.mass for b in model.bodies.values()) * -GRAVITY[1]
    assert np.allclose(F, [0.0, weight, 0.0], atol=1e-6)
    poses = body_transforms(model, q)
    com = sum(b.mass * (poses[n][:, :3, :3] @ b.mass_center + poses[n][:, :3, 3])
              for n, b in model.bodies.items()) / sum(b.mass for b in model.bodies.values())
    assert np.allclose(M, np.cross(com, F), atol=1e-6)


def test_ground_reaction_sharing_respects_the_bounds(model):
    t = np.arange(20) * 0.01
    q = np.tile([model.coordinates[c].default_value for c in model.coordinate_names], (20, 1))
    mk = marker_positions(model, q[0])
    names = list(model.markers)
    feet = []
    for side in "RL":
        heel, toe = mk[names.index(f"{side}.Heel")], mk[names.index(f"{side}.Toe")]
        mid = 0.5 * (heel[2] + toe[2])
        feet.append({"body": f"calcn_{side.lower()}", "cop_x": (heel[0], toe[0]), "cop_z": (mid - 0.01, mid + 0.01)})
    a, b, (F, M) = ground_reaction_from_motion(model, t, q, feet)
    assert np.allclose(a[:, :3] + b[:, :3], F)
    moment = sum(np.cross(x[:, 3:6], x[:, :3]) + x[:, 6:9] for x in (a, b))
    assert np.allclose(moment, M, atol=1e-6)
    for x, foot in zip((a, b), feet):
        assert (x[:, 3] >= foot["cop_x"][0] - 1e-6).all() and (x[:, 3] <= foot["cop_x"][1] + 1e-6).all()
        assert (x[:, 5] >= foot["cop_z"][0] - 1e-6).all() and (x[:, 5] <= foot["cop_z"][1] + 1e-6).all()
    # symmetric standing: the weight is shared about equally
    assert a[:, 1] / F[:, 1] == pytest.approx(0.5, abs=0.05)


def test_knee_truth_ranges(trials, model):
    out, _ = trials
    ke = read_storage(out / "knee_extension_truth.sto").column("knee_flex_r")
    assert np.degrees(ke[0]) == pytest.approx(90) and np.degrees(ke[-1]) == pytest.approx(90)
    assert np.degrees(ke.min()) == pytest.approx(0, abs=1e-9)
    assert np.degrees(ke.max()) == pytest.approx(90)
    ke_q = read_storage(out / "truth/knee_extension_coordinates.sto")
    assert np.degrees(ke_q.column("hip_flex_r")) == pytest.approx(90)
    lu = read_storage(out / "truth/lunge_coordinates.sto")
    k = np.degrees(lu.column("knee_flex_r"))
    assert k[0] == pytest.approx(0, abs=1e-9) and k[-1] == pytest.approx(0, abs=1e-9)
    assert k.max() == pytest.approx(LUNGE["knee_flex_r_deg"], abs=0.5) and 55 <= k.max() <= 100
    assert np.degrees(lu.column("ankle_flex_r")).max() == pytest.approx(LUNGE["ankle_flex_r_deg"][1], abs=0.5)
    assert np.degrees(lu.column("knee_flex_l")).max() > 45                # the rear knee bends too
    # the trial starts and ends at rest (held still for the first and last quarter second)
    assert np.ptp(k[:25]) == pytest.approx(0, abs=1e-9) and np.ptp(k[-25:]) == pytest.approx(0, abs=1e-9)
    for c in model.coordinate_names:                  # inverse kinematics keeps coordinates in range
        coord = model.coordinates[c]
        if coord.motion_type == "rotational" and not coord.locked:
            v = lu.column(c)
            assert coord.range[0] - 1e-9 <= v.min() and v.max() <= coord.range[1] + 1e-9, c
    st = read_storage(out / "truth/static_coordinates.sto")
    for c in ("pelvis_tx", "pelvis_tz"):
        v = st.column(c)
        assert np.ptp(v) < 1e-3 and np.ptp(v) > 0
    assert np.allclose(st.column("knee_flex_r"), 0)
