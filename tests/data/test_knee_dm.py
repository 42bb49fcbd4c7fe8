"""The knee model from DM.osim: passive flexion by quasi-static equilibrium (elastic foundation)."""

import json

import numpy as np
import pandas as pd
import pytest

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def dm_passive(dm_dir, tmp_path_factory):
    from kneeflow.knee.stage import run_simulation

    out = tmp_path_factory.mktemp("dm_knee")
    qc = run_simulation(dm_dir / "DM.osim", out, "passive-flexion", config_section={"step_deg": 15.0},
                        max_flexion_deg=30.0)
    return out, qc


def test_passive_flexion_converges_and_writes_every_file(dm_passive):
    out, qc = dm_passive
    assert qc["frames"] == 3 and all(qc["converged"])
    assert max(qc["max_abs_residual"]) < 0.1
    assert json.loads((out / "qc.json").read_text())["secondary_coordinates"][:2] == ["knee_add_r", "knee_rot_r"]
    assert (out / "pressure").is_dir() and qc["pressure_maps"]
    import trimesh
    mesh = trimesh.load(out / "pressure" / qc["pressure_maps"][0], process=False)
    assert len(mesh.faces) > 1000


def test_grood_suntay_matches_the_osim_rotations(dm_passive):
    """knee_r rotates Rz(-flex) Rx(add) Ry(rot) between its parent and child frames: the GS angles
    of those frames are the .osim coordinates themselves."""
    out, _ = dm_passive
    kin = pd.read_csv(out / "kinematics.csv")
    np.testing.assert_allclose(kin["tf_flexion_rad"], kin["knee_flex_r"], atol=1e-9)
    np.testing.assert_allclose(kin["tf_adduction_rad"], kin["knee_add_r"], atol=1e-9)
    np.testing.assert_allclose(kin["tf_internal_rotation_rad"], kin["knee_rot_r"], atol=1e-9)


def test_forces_are_physical(dm_passive):
    out, _ = dm_passive
    forces = pd.read_csv(out / "forces.csv")
    tf = forces["knee_contact_total_N"]
    assert (tf > 20).all() and (tf < 2000).all()
    np.testing.assert_allclose(forces["knee_contact_medial_N"] + forces["knee_contact_lateral_N"], tf, rtol=0.05)
    # the patella is pressed harder onto the trochlea as the knee flexes
    assert forces["pf_contact_total_N"].is_monotonic_increasing
    bundles = [c for c in forces.columns if c.endswith("_N") and not c.startswith(("knee_contact", "pf_contact"))]
    assert (forces[bundles] >= 0).all().all()


def test_finite_element_passive_flexion_writes_stress(dm_dir, tmp_path):
    """FE contact through the stage: converged frames, pressure maps and the insert's von Mises
    stress as ParaView files and a table; TF force within 10 % of the elastic foundation's."""
    from kneeflow.knee.stage import run_simulation

    qc = run_simulation(dm_dir / "DM.osim", tmp_path, "passive-flexion", contact="fe",
                        config_section={"step_deg": 15.0}, max_flexion_deg=15.0)
    assert qc["frames"] == 2 and all(qc["converged"])
    stress = pd.read_csv(tmp_path / "stress.csv")
    assert set(stress["contact"]) == {"knee_contact", "pf_contact"}
    insert = stress[stress["contact"] == "knee_contact"]
    assert (insert["von_mises_max_pa"] > 0).all() and (insert["von_mises_max_pa"] < 100e6).all()
    vtu = (tmp_path / "stress" / insert["file"].iloc[0]).read_text()
    assert "<UnstructuredGrid>" in vtu and 'Name="von_mises_pa"' in vtu
    forces = pd.read_csv(tmp_path / "forces.csv")
    assert forces["knee_contact_total_N"].iloc[0] == pytest.approx(397.0, rel=0.1)   # EF: 397 N at 0 deg
    # the insert's medial and lateral compartments, as with elastic foundation
    np.testing.assert_allclose(forces["knee_contact_medial_N"] + forces["knee_contact_lateral_N"],
                               forces["knee_contact_total_N"], rtol=0.05)
    assert (forces["knee_contact_medial_N"] > 0).all() and (forces["knee_contact_lateral_N"] > 0).all()


def test_anterior_drawer_moves_the_tibia_forward_monotonically(dm_dir):
    """Laxity: an anterior drawer at 30 deg translates the tibia anteriorly (knee_tx_r) the more
    the larger the force, a few millimetres at 100 N (TKR with PCL and collaterals)."""
    from kneeflow.knee.model import knee_from_osim
    from kneeflow.knee.simulate import laxity_test

    knee = knee_from_osim(dm_dir / "DM.osim", contact="ef")
    result = laxity_test(knee, "anterior_drawer", 30.0, [-100.0, 0.0, 100.0])
    assert all(s.converged for s in result.states)
    tx = np.array([s.q[knee.secondary.index("knee_tx_r")] for s in result.states])
    assert tx[0] < tx[1] < tx[2]
    assert 0.5e-3 < tx[2] - tx[1] < 10e-3 and 0.5e-3 < tx[1] - tx[0] < 10e-3
