"""Data-driven: the musculoskeletal-stage readers on the real DM and Lenhart 2015 files."""
import warnings

import numpy as np
import pytest

from kneeflow.errors import InputError
from kneeflow.ms import motion_io as mio
from kneeflow.ms import signal as sig

pytestmark = pytest.mark.realdata

DM_TRIALS = ["ngait_og1", "ngait_og4", "ngait_og5", "ngait_og6", "ngait_og7", "ngait_og9",
             "smooth1", "bouncy5", "ngait_tmf_slow1", "ngait_tmf_slow2", "crouch_tm1"]
TREADMILL = {"ngait_tmf_slow1", "ngait_tmf_slow2"}
WITH_EXTERNAL_LOADS = [t for t in DM_TRIALS if t != "crouch_tm1"]  # crouch has no loads XML

#: Markers of DM_ngait_og1.trc written 0,0,0 in every frame: 14 never-tracked placeholders plus
#: ``Oglobal``, the lab-origin marker, which genuinely sits at 0,0,0 (also missing for IK).
OG1_ALL_ZERO = ["R_ElbowMedial", "R_ShoulderAnterior", "R_ShoulderPosterior", "L_ElbowMedial",
                "L_ShoulderAnterior", "L_ShoulderPosterior", "L_Knee_Lateral", "L_Knee_Medial",
                "L_Ankle_Lateral", "L_Ankle_Medial", "R_Knee_Lateral", "R_Knee_Medial",
                "R_Ankle_Lateral", "RankleMedial", "Oglobal"]

BODY_WEIGHT_N = 70 * 9.81


@pytest.fixture(scope="module")
def lenhart_dir(dm_dir):
    folder = dm_dir.parent / "lenhart2015"
    if not (folder / "motion" / "static1.trc").is_file():
        pytest.skip(f"Lenhart 2015 data not found at {folder}; data-driven test skipped")
    return folder


@pytest.fixture(scope="module")
def dm_markers(dm_dir):
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the all-zero warnings are checked below
        for trial in DM_TRIALS:
            out[trial] = mio.read_trc(dm_dir / "motion" / f"DM_{trial}.trc")
    return out


@pytest.mark.parametrize("trial", DM_TRIALS)
def test_dm_trc(dm_markers, trial):
    traj = dm_markers[trial]
    assert traj.rate_hz == 120.0 and traj.units_in_file == "mm"
    assert len(traj.names) == (72 if trial in TREADMILL else 68)  # + synch_bar1..4 on the treadmill
    assert traj.n_frames == int(traj.header["NumFrames"])
    np.testing.assert_allclose(np.diff(traj.time_s), 1 / 120, atol=1e-9)  # regularised
    # the treadmill files write Time to 1 ms (steps of 8 and 9 ms): up to 0.67 ms corrected
    assert traj.header["time_regularized_max_shift_s"] < (7e-4 if trial in TREADMILL else 2e-6)
    valid = traj.valid()
    live = valid.any(axis=0)
    assert live.sum() >= 50
    # metres: a lab a few metres across, markers from the floor to head height
    assert np.nanmax(np.abs(traj.positions_m)) < 3.0
    body = live & np.array([not n.startswith("synch_bar") for n in traj.names])
    heights = traj.positions_m[:, body, 1]
    # (below the floor: the treadmill synch bars, down to -0.26 m, left out here, and L_Hindfoot
    # of smooth1, frames 12-34, a tracking artefact down to -0.49 m)
    assert 1.2 < np.nanmax(heights) < 1.8 and -0.05 < np.nanpercentile(heights, 1) < 0.2
    assert set(traj.all_zero_markers) >= set(OG1_ALL_ZERO) - {"R_Ankle_Lateral"}
    # every missing sample of a tracked marker is at the start or end of the trial: no interior gap
    assert sig.find_gaps(traj.positions_m) == {}
    filled, report = sig.fill_gaps(traj, max_gap_s=0.1)
    assert report["filled"] == []


def test_dm_og1_all_zero_markers_warned(dm_dir):
    with pytest.warns(UserWarning, match="15 marker") as caught:
        traj = mio.read_trc(dm_dir / "motion" / "DM_ngait_og1.trc")
    assert traj.all_zero_markers == OG1_ALL_ZERO
    assert "Oglobal" in str(caught[0].message)
    assert np.isnan(traj.marker("R_Knee_Lateral")).all()
    partial = {n for n, v in zip(traj.names, traj.valid().T) if v.any() and not v.all()}
    assert partial == {"L_Thigh_Superior", "L_Thigh_Lateral", "L_Hindfoot"}


def test_dm_treadmill_windows_nan_cells(dm_markers):
    traj = dm_markers["ngait_tmf_slow1"]  # the file writes synch-bar gaps as -nan(ind) and nan
    for name in ("synch_bar1", "synch_bar2", "synch_bar3", "synch_bar4"):
        valid = traj.valid()[:, traj.index(name)]
        assert (~valid).sum() == 1249 and valid.any()


def test_dm_filtering_runs_on_real_markers(dm_markers):
    traj = dm_markers["ngait_og1"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        filtered, report = sig.lowpass_markers(traj, cutoff_hz=6.0)
    np.testing.assert_array_equal(np.isnan(filtered.positions_m), np.isnan(traj.positions_m))
    change = np.abs(filtered.positions_m - traj.positions_m)
    assert 0 < np.nanmedian(change) < 5e-4  # marker noise is sub-millimetre ...
    assert np.nanmax(change) < 0.05  # ... larger only where a marker appears or vanishes


@pytest.mark.parametrize("trial", WITH_EXTERNAL_LOADS)
def test_dm_grf_and_external_loads(dm_dir, dm_markers, trial):
    motion = dm_dir / "motion"
    storage = mio.read_storage(motion / f"DM_{trial}_grf.sto")
    assert storage.in_degrees is False and abs(storage.rate_hz - 1200) < 1
    forces, datafile = mio.read_external_loads(motion / f"DM_{trial}_external_loads.xml",
                                               known_bodies={"calcn_r", "calcn_l", "tibia_r"})
    assert {f.applied_to_body for f in forces} == {"calcn_r", "calcn_l"}
    assert len(forces) == (2 if trial in TREADMILL else 3)
    assert all(f.force_expressed_in_body == f.point_expressed_in_body == "ground" for f in forces)
    # the <datafile> names a variant of the file (og5: *_grf.sto.sto; treadmill: *_grf_filt.sto)
    assert datafile.name.startswith(f"DM_{trial}_grf")
    grf = mio.ground_reactions(storage, forces)
    vertical_peak = max(f[:, 1].max() for f, _, _ in grf.values())
    assert 0.9 * BODY_WEIGHT_N < vertical_peak < 1.4 * BODY_WEIGHT_N
    for force, point, torque in grf.values():
        loaded = np.linalg.norm(force, axis=1) > 50
        assert loaded.any()
        assert np.abs(point[loaded]).max() < 1.3  # metres: centre of pressure on a plate
        np.testing.assert_array_equal(point[:, 1], 0.0)  # on the floor
        assert np.abs(torque).max() < 20  # free moment, N m
    markers = dm_markers[trial]
    if trial in TREADMILL:
        # the treadmill forces start 10.8 ms (13 force samples) after the first marker frame
        with pytest.raises(InputError, match="covering the trial"):
            mio.check_time_coverage(markers.time_s, storage.time_s, storage.source)
        inside = markers.time_s[markers.time_s >= storage.time_s[0]]
        mio.check_time_coverage(inside, storage.time_s, storage.source)
    else:
        mio.check_time_coverage(markers.time_s, storage.time_s, storage.source)


def test_dm_crouch_grf(dm_dir, dm_markers):
    storage = mio.read_storage(dm_dir / "motion" / "DM_crouch_tm1_grf.sto")
    assert storage.n_rows > 10000 and "ground_force_1_vy" in storage
    mio.check_time_coverage(dm_markers["crouch_tm1"].time_s, storage.time_s, storage.source)


def test_dm_fluoroscopy(dm_dir):
    storage = mio.read_storage(dm_dir / "fluoroscopy" / "Fluoroscopic_Gait_Data.sto")
    assert storage.columns == ["knee_ant_r", "knee_sup_r", "knee_lat_r",
                               "knee_flex_r", "knee_add_r", "knee_rot_r"]
    np.testing.assert_array_equal(storage.time_s, np.arange(101))  # percent of the gait cycle
    assert storage.in_degrees is False
    assert np.abs(storage.values[:, :3]).max() < 0.06  # metres
    assert np.abs(storage.values[:, 3:]).max() < 1.2  # radians (flexion up to ~53 deg)


def test_lenhart_trc(lenhart_dir):
    static = mio.read_trc(lenhart_dir / "motion" / "static1.trc")
    walk = mio.read_trc(lenhart_dir / "motion" / "overground_17.trc")
    for traj, frames, markers in ((static, 1204, 50), (walk, 515, 40)):
        assert traj.rate_hz == 200.0 and traj.units_in_file == "mm"
        assert traj.positions_m.shape == (frames, markers, 3)
        assert traj.all_zero_markers == [] and traj.valid().all()
        assert np.abs(traj.positions_m).max() < 3.0
        assert 1.2 < traj.positions_m[:, :, 1].max() < 1.9
    assert "R.Knee" in walk.names


def test_lenhart_grf_and_external_loads(lenhart_dir):
    motion = lenhart_dir / "motion"
    storage = mio.read_storage(motion / "overground_17_grf.mot")  # "nRows 5150" header variant
    assert storage.name == "overground_17_grf.mot" and storage.in_degrees is False
    assert storage.n_rows == 5150 and len(storage.columns) == 27
    forces, datafile = mio.read_external_loads(motion / "overground_17_ext_loads.xml",
                                               known_bodies={"calcn_r", "calcn_l"})
    assert datafile == motion / "overground_17_grf.mot" and datafile.is_file()
    assert [f.applied_to_body for f in forces] == ["calcn_l", "calcn_r", "calcn_l"]
    grf = mio.ground_reactions(storage, forces)
    assert 0.9 * 600 < max(f[:, 1].max() for f, _, _ in grf.values()) < 1200
    for force, point, _ in grf.values():
        loaded = np.linalg.norm(force, axis=1) > 50
        assert np.abs(point[loaded]).max() < 1.3
    walk = mio.read_trc(motion / "overground_17.trc")
    mio.check_time_coverage(walk.time_s, storage.time_s, storage.source)


@pytest.mark.parametrize("name", ["passive", "elastic"])
def test_lenhart_dynamic_mri_transforms(lenhart_dir, name):
    with pytest.warns(UserWarning, match="nRows=48 but the table has 60"):
        storage = mio.read_storage(lenhart_dir / "dynamic_mri" / f"{name}_body_transformations.sto")
    assert len(storage.columns) == 48 and storage.n_rows == 60
    np.testing.assert_array_equal(storage.time_s, np.arange(1, 61))  # frame numbers, not seconds
    bodies = sorted({c.rsplit("_T", 1)[0] for c in storage.columns})
    assert bodies == ["femur_distal_r", "patella_r", "tibia_proximal_r"]
    for body in bodies:
        cols = [storage.index(f"{body}_T{i}{j}") for i in range(1, 5) for j in range(1, 5)]
        transforms = storage.values[:, cols].reshape(-1, 4, 4)
        np.testing.assert_allclose(transforms[:, 3], [[0, 0, 0, 1]] * 60, atol=1e-12)
        rotation = transforms[:, :3, :3]
        np.testing.assert_allclose(rotation @ rotation.transpose(0, 2, 1),
                                   np.broadcast_to(np.eye(3), rotation.shape), atol=1e-5)
        assert np.abs(transforms[:, :3, 3]).max() < 0.5  # metres
