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
                 "secondary_coordinates.csv", "qc.json"):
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
