"""End to end on real data: the Lenhart knee calibrated to its passive dynamic-MRI trial by the
workflow (a subject with knee_model and calibration_trial) at the default contact (a native knee:
its tibial cartilage on bone is elastic foundation, not the insert's finite elements), and editing
one bound in the config reruns the calibration and nothing else."""
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

pytestmark = pytest.mark.realdata
SNAKEMAKE = Path(sys.executable).parent / "snakemake"


def _config(tmp_path, upper):
    return {"subjects": str(tmp_path / "subjects.tsv"), "trials": str(tmp_path / "trials.tsv"),
            "segment": {},
            "calibration": {
                "derived_meshes": {"lenhart2015-R-femur-cartilage.stl": {
                    "offset_of": "lenhart2015-R-femur-subchondral-bone.stl", "offset_m": 0.002}},
                "parameters": [{"bundle": "ACLam", "property": "reference_strain", "lower": -0.05, "upper": upper}],
                "design_points": 2, "refinement_calls": 0, "polish_iterations": 0, "frame_stride": 30,
                "gravity": False}}


def _snakemake(repo, tmp_path, *extra):
    return subprocess.run([str(SNAKEMAKE), "-s", str(repo / "Snakefile"), "-d", str(tmp_path), "--cores", "2",
                           "--configfile", str(tmp_path / "config.yaml"), *extra], capture_output=True, text=True)


def test_calibration_rule_and_rerun_on_a_bound_change(repo, dm_dir, tmp_path):
    lenhart = dm_dir.parent / "lenhart2015"
    if not (lenhart / "lenhart2015.osim").is_file():
        pytest.skip(f"{lenhart} not found; data-driven test skipped")
    (tmp_path / "subjects.tsv").write_text(
        "subject_id\tside\tmass_kg\theight_m\tknee_model\tcalibration_trial\tcalibration_loads\n"
        f"lenhart\tright\t60\t1.65\t{lenhart / 'lenhart2015.osim'}\t"
        f"{lenhart / 'dynamic_mri' / 'passive_body_transformations.sto'}\tnone\n")
    (tmp_path / "trials.tsv").write_text("subject_id\ttrial\tmodel\tmarkers\n")
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(_config(tmp_path, 0.05)))
    run = _snakemake(repo, tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    out = tmp_path / "results" / "lenhart" / "calibration"
    assert all((out / name).is_file() for name in ("doe.csv", "calibrated.yaml", "sensitivity.csv",
                                                   "identifiability.csv", "kinematics.csv", "qc.json"))
    assert (tmp_path / "logs" / "lenhart" / "calibrate.log").is_file()
    assert (out / "figures" / "calibration_space.png").is_file()       # ACL- and PCL-deficient runs drawn too
    calibrated = yaml.safe_load((out / "calibrated.yaml").read_text())
    assert calibrated["contact"] == {"tf_contact": "ef", "pf_contact": "ef"}
    fallback = "tf_contact: elastic foundation, not the finite elements its role's (or the default) entry asks for"
    assert any(a.startswith(fallback) for a in calibrated["knee_assumptions"])
    unchanged = _snakemake(repo, tmp_path, "-n")
    assert "Nothing to be done" in unchanged.stdout + unchanged.stderr
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(_config(tmp_path, 0.04)))
    edited = _snakemake(repo, tmp_path, "-n")
    text = edited.stdout + edited.stderr
    stats = text.split("Job stats:")[1].split("total")[0]
    jobs = {line.split()[0] for line in stats.splitlines()[3:] if line.strip()}
    assert jobs == {"calibration_design", "calibrate", "calibration_figures", "all"}, text[-2000:]   # what depends on it
