"""Data-driven: inverse kinematics on subject DM (knee grand challenge) with DM.osim, and scaling
of the Lenhart 2015 model to its static trial.

What the DM trials show (kneeflow and OpenSim 4.6 agree on this, see benchmarks/ik_vs_opensim.py):
* DM_ngait_tmf_slow1: marker RMS about 15 mm; ``Neck`` (~40 mm) is the farthest marker;
  ``Sternum`` (~30 mm) is near the 30 mm threshold; ``R_Thigh_Lateral`` fits (~8 mm).
* The overground trials (e.g. DM_ngait_og5): ``Sternum`` and ``Neck`` are swapped (each ~150 mm
  from its model marker and ~35 mm from the other's) and ``R_Thigh_Lateral`` sits ~75 mm off.
"""
import time
import warnings

import numpy as np
import pytest

from kneeflow.errors import InputError
from kneeflow.ms.inverse_kinematics import solve_ik
from kneeflow.ms.motion_io import read_trc
from kneeflow.ms.osim import parse_marker_set, parse_osim

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def dm(dm_dir):
    return parse_osim(dm_dir / "DM.osim")


def _trc(dm_dir, trial):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)      # the all-zero markers, tested below
        return read_trc(dm_dir / "motion" / f"DM_{trial}.trc")


def test_dm_treadmill_gait_first_100_frames(dm, dm_dir):
    trial = _trc(dm_dir, "ngait_tmf_slow1")
    t0 = time.perf_counter()
    with pytest.warns(UserWarning, match="no valid sample"):
        res = solve_ik(dm, trial, frames=slice(0, 100))
    elapsed = time.perf_counter() - t0
    assert res.n_frames == 100 and res.success.all()
    # the knee secondary coordinates are locked at their defaults
    for c in ("knee_add_r", "knee_rot_r", "knee_tx_r", "knee_ty_r", "knee_tz_r", "pf_flex_r", "pf_l_tx"):
        assert c not in res.free_coordinates
        assert np.allclose(res.coordinate(c), dm.coordinates[c].default_value)
    assert len(res.free_coordinates) == 38
    # no marker on the head, hands or toes: those coordinates stay at their defaults
    assert {"neck_ext", "wrist_flex_r", "mtp_angle_r"} <= set(res.unobservable_coordinates)
    assert np.allclose(res.coordinate("neck_ext"), 0.0)
    # the markers that are all zeros in the file are left out, with a warning
    assert "R_Knee_Lateral" not in res.marker_names and len(res.marker_names) == 49
    assert np.mean(res.marker_rms) < 0.02 and np.mean(res.marker_rms < 0.02) > 0.9
    # walking: the right knee flexes through a gait cycle's range in 100 frames (0.83 s)
    flex = np.degrees(res.coordinate("knee_flex_r"))
    assert flex.max() - flex.min() > 30
    far = {f["marker"]: f for f in res.flag_far_markers(0.03)}
    assert "Neck" in far and 0.03 < far["Neck"]["mean_error_m"] < 0.05
    assert "R_Thigh_Lateral" not in far
    assert 0.02 < res.per_marker_rms["Sternum"] < 0.04
    assert elapsed < 30.0          # about 1 s on one core; generous for a loaded CI machine


def test_dm_overground_swapped_and_displaced_markers_are_flagged(dm, dm_dir):
    trial = _trc(dm_dir, "ngait_og5")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        res = solve_ik(dm, trial, frames=slice(0, 100))
    far = {f["marker"]: f for f in res.flag_far_markers(0.03)}
    for a, b in (("Sternum", "Neck"), ("Neck", "Sternum")):
        assert 0.12 < far[a]["mean_error_m"] < 0.18
        assert far[a]["nearest_model_marker"] == b and far[a]["nearest_distance_m"] < 0.06
    assert 0.06 < far["R_Thigh_Lateral"]["mean_error_m"] < 0.09
    # leaving the three out brings the fit back to the usual level
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        clean = solve_ik(dm, trial, frames=slice(0, 100),
                         weights={"Sternum": 0, "Neck": 0, "R_Thigh_Lateral": 0})
    assert np.mean(clean.marker_rms) < 0.02 < np.mean(res.marker_rms)


def test_dm_marker_set_file_names_are_matched_and_missing_ones_listed(dm, dm_dir):
    markers = parse_marker_set(dm_dir / "DM_markers.xml", dm)
    trial = _trc(dm_dir, "ngait_tmf_slow1")
    with pytest.raises(InputError) as info:
        solve_ik(dm, trial, model_markers=markers, frames=slice(0, 5))
    for name in ("femur_scale", "tibia_scale", "R_HJC", "L_HJC"):
        assert name in str(info.value)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        res = solve_ik(dm, trial, model_markers=markers, frames=slice(0, 20), allow_missing_markers=True,
                       weights={"Oglobal": 0, "Xglobal": 0, "Yglobal": 0, "Zglobal": 0})
    assert res.marker_mapping["R.Asis"] == "R_Asis"
    assert res.marker_mapping["R.Thigh.Lateral"] == "R_Thigh_Lateral"
    assert np.mean(res.marker_rms) < 0.03


def test_lenhart_static_scaling(dm_dir):
    from kneeflow.ms.scaling import scale_model
    lenhart = dm_dir.parent / "lenhart2015"
    if not (lenhart / "motion" / "static1.trc").is_file():
        pytest.skip(f"{lenhart} not found")
    model = parse_osim(lenhart / "lenhart2015.osim")
    static = read_trc(lenhart / "motion" / "static1.trc")
    scaled, report = scale_model(model, static, frame_window=(0.5, 1.5), mass_kg=62.0)
    # the published model is already scaled to this subject: factors near 1
    for seg, m in report["measurements"].items():
        assert 0.9 < m["scale_factor"] < 1.1, seg
    assert report["mass"]["scaled_total_kg"] == pytest.approx(62.0)
    assert report["rms_after_m"] < report["rms_unscaled_m"] < 0.005
    assert all(abs(v) <= 0.015 + 1e-12 for d in report["marker_offsets_m"].values() for v in d)
