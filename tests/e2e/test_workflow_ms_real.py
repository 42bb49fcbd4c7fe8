"""End to end on real data: a subject with a motion trial (DM treadmill gait) through the
musculoskeletal rule, configured only by a subject table, a trial table and a config file."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.realdata
SNAKEMAKE = Path(sys.executable).parent / "snakemake"


def test_dm_gait_trial_through_the_workflow(repo, dm_dir, tmp_path):
    motion = dm_dir / "motion"
    (tmp_path / "subjects.tsv").write_text("subject_id\tside\tmass_kg\theight_m\nDM\tright\t70\t1.72\n")
    (tmp_path / "trials.tsv").write_text(
        "subject_id\ttrial\tmodel\tmarkers\tgrf\texternal_loads\treserves\tgeometry\n"
        f"DM\ttmf_slow1\t{dm_dir / 'DM.osim'}\t{motion / 'DM_ngait_tmf_slow1.trc'}\t"
        f"{motion / 'DM_ngait_tmf_slow1_grf.sto'}\t{motion / 'DM_ngait_tmf_slow1_external_loads.xml'}\t"
        f"{dm_dir / 'DM_reserve_actuators.xml'}\t{dm_dir / 'geometry'}\n")
    (tmp_path / "config.yaml").write_text(
        f"subjects: {tmp_path / 'subjects.tsv'}\ntrials: {tmp_path / 'trials.tsv'}\n"
        "ms:\n  time_range_s: [1.0, 2.2]\n")
    run = subprocess.run([str(SNAKEMAKE), "-s", str(repo / "Snakefile"), "-d", str(tmp_path), "--cores", "2",
                          "--configfile", str(tmp_path / "config.yaml")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    out = tmp_path / "results" / "DM" / "ms" / "tmf_slow1"
    qc = json.loads((out / "qc.json").read_text())
    assert qc["frames_failed"] == [] and qc["secondary_coordinates"].startswith("derived")
    assert (tmp_path / "logs" / "DM" / "ms_tmf_slow1.log").is_file()
