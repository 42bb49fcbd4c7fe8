"""Data-driven: `kneeflow ms` on DM_ngait_tmf_slow1 (one gait cycle, 1.0-2.2 s)."""
import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

pytestmark = pytest.mark.realdata
KNEEFLOW = Path(sys.executable).parent / "kneeflow"


def _run(dm_dir, out, *extra):
    motion = dm_dir / "motion"
    return subprocess.run([str(KNEEFLOW), "-q", "ms", "--model", str(dm_dir / "DM.osim"),
                           "--markers", str(motion / "DM_ngait_tmf_slow1.trc"),
                           "--grf", str(motion / "DM_ngait_tmf_slow1_grf.sto"),
                           "--external-loads", str(motion / "DM_ngait_tmf_slow1_external_loads.xml"),
                           "--reserves", str(dm_dir / "DM_reserve_actuators.xml"),
                           "--out", str(out), *extra], capture_output=True, text=True)


@pytest.fixture(scope="module")
def dm_gait(dm_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("ms") / "DM_ngait_tmf_slow1"
    run = _run(dm_dir, out, "--time-range", "1.0", "2.2", "--geometry", str(dm_dir / "geometry"))
    assert run.returncode == 0, run.stderr[-3000:]
    return out


def test_outputs_written(dm_gait):
    for name in ("ik.csv", "ik.mot", "id.csv", "id.sto", "muscle_forces.csv", "activations.csv",
                 "joint_reactions.csv", "secondary_coordinates.csv", "qc.json"):
        assert (dm_gait / name).is_file(), name


def test_quadriceps_work_through_the_patellofemoral_coupling(dm_gait):
    qc = json.loads((dm_gait / "qc.json").read_text())
    assert qc["secondary_coordinates"].startswith("derived")
    assert qc["frames_failed"] == []
    forces = pd.read_csv(dm_gait / "muscle_forces.csv")
    vasti = forces[["vasint_r_N", "vaslat_r_N", "vasmed_r_N"]].sum(axis=1)
    assert vasti.max() > 50.0          # locked patella: OpenSim 4.6 gives ~9 N peak
    # the knee moment is carried by muscles, not by the reserve
    assert qc["reserve_use_rms"]["knee_flex_r"] < 1.0


def test_force_file_not_covering_the_trial_is_refused(dm_dir, tmp_path):
    out = tmp_path / "out"
    run = _run(dm_dir, out, "--time-range", "0.0", "2.0")
    assert run.returncode == 2
    assert "DM_ngait_tmf_slow1_grf.sto" in run.stderr and "time" in run.stderr
    assert not out.exists() or not any(out.iterdir())


def test_model_marker_absent_from_the_trial_is_named(dm_dir):
    from kneeflow.errors import InputError
    from kneeflow.ms.motion_io import read_trc
    from kneeflow.ms.osim import parse_osim
    from kneeflow.ms.stage import MSSettings, musculoskeletal_analysis

    model = parse_osim(dm_dir / "DM.osim")
    with pytest.warns(UserWarning, match="no valid sample"):       # the trial's empty markers, named
        markers = read_trc(dm_dir / "motion" / "DM_ngait_tmf_slow1.trc")
    kept = [n for n in markers.names if n != "R_Asis"]
    with pytest.raises(InputError, match="R.Asis|R_Asis"):
        musculoskeletal_analysis(model, markers.select(kept), None, MSSettings(time_range_s=(1.0, 1.1)))


def test_unsupported_model_element_is_listed(dm_dir, tmp_path):
    text = (dm_dir / "DM.osim").read_text()
    text = text.replace("<objects>", "<objects><HuntCrossleyForce name=\"foot_floor\"></HuntCrossleyForce>", 1)
    model = tmp_path / "DM_extra.osim"
    model.write_text(text)
    run = subprocess.run([str(KNEEFLOW), "osim", str(model)], capture_output=True, text=True)
    assert run.returncode == 2 and "HuntCrossleyForce 'foot_floor'" in run.stderr
    assert "--skip-unsupported" in run.stderr


def test_tibiofemoral_reaction_in_a_physiological_range(dm_gait):
    """Musculoskeletal knee contact estimates in gait are 2-4 body weights (e.g. Fregly et al. 2012)."""
    qc = json.loads((dm_gait / "qc.json").read_text())
    assert 1.5 < qc["tibiofemoral_reaction"]["peak_total_body_weights"] < 5.0
    reactions = pd.read_csv(dm_gait / "joint_reactions.csv")
    assert (reactions["tf_compressive_N"].max() > 0) and reactions.notna().all().all()
