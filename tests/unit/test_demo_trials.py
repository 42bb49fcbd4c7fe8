"""Synthetic demo trials (kneeflow.demo.trials): files, determinism, consistent ground reaction."""

import json

import numpy as np
import pytest

from kneeflow.demo.trials import GRAVITY, generate_demo_trials
from kneeflow.ms.generic_model import load_generic_model
from kneeflow.ms.motion_io import ground_reactions, read_external_loads, read_storage, read_trc

FILES = ["static.trc", "knee_extension.trc", "knee_extension_truth.sto", "lunge.trc", "lunge_grf.mot",
         "lunge_external_loads.xml", "truth/static_coordinates.sto", "truth/knee_extension_coordinates.sto",
         "truth/lunge_coordinates.sto", "truth/segment_lengths.json", "truth/trials.json"]


@pytest.fixture(scope="module")
def trials(tmp_path_factory):
    out = tmp_path_factory.mktemp("trials_a")
    return out, generate_demo_trials(out, seed=0)


def test_files_exist_and_reread(trials):
    out, summary = trials
    for f in FILES:
        assert (out / f).is_file(), f
    model = load_generic_model()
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
    assert len(forces) == 1 and forces[0].applied_to_body == "calcn_r"
    assert forces[0].force_expressed_in_body == "ground" and datafile.name == "lunge_grf.mot"
    grf = ground_reactions(read_storage(datafile), forces)
    F, P, M = grf[forces[0].name]
    assert F.shape == (301, 3) and np.allclose(M, 0)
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


def test_lunge_grf_consistent(trials):
    out, _ = trials
    g = read_storage(out / "lunge_grf.mot")
    bw = 75.0 * -GRAVITY[1]
    fy = g.column("ground_force_vy")
    assert abs(fy.mean() / bw - 1) < 0.02
    assert fy.max() > 1.03 * bw and fy.min() < 0.97 * bw
    assert np.allclose(g.column("ground_torque_y"), 0)
    # centre of pressure on the floor, under the right foot (heel-toe extent)
    model_markers = read_trc(out / "static.trc")
    heel = model_markers.marker("R.Heel").mean(axis=0)
    toe = model_markers.marker("R.Toe").mean(axis=0)
    px, pz = g.column("ground_force_px"), g.column("ground_force_pz")
    assert np.allclose(g.column("ground_force_py"), 0)
    assert (px > heel[0]).all() and (px < toe[0]).all()
    assert (abs(pz - 0.5 * (heel[2] + toe[2])) < 0.02).all()
    # stance foot does not move: heel marker truth-free check on the noisy data (< 3 mm SD)
    lunge = read_trc(out / "lunge.trc")
    assert lunge.marker("R.Heel").std(axis=0).max() < 1.5e-3


def test_knee_truth_ranges(trials):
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
    assert k.max() == pytest.approx(70, abs=0.5)
    assert np.degrees(lu.column("ankle_flex_r")).max() == pytest.approx(25, abs=0.5)
    st = read_storage(out / "truth/static_coordinates.sto")
    for c in ("pelvis_tx", "pelvis_tz"):
        v = st.column(c)
        assert np.ptp(v) < 1e-3 and np.ptp(v) > 0
    assert np.allclose(st.column("knee_flex_r"), 0)
