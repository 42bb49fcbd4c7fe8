"""Knee assembly (path (a)): segmented meshes + landmarks + ligament atlas -> OpenSim-JAM .osim."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from kneeflow.errors import InputError


@pytest.fixture(scope="module")
def demo(demo_outputs):
    """(meshes folder, landmarks.json) of the demo's segmentation (conftest.demo_outputs)."""
    return demo_outputs / "results" / "demo" / "meshes", demo_outputs / "results" / "demo" / "segmentation" / "landmarks.json"


@pytest.fixture(scope="module")
def assembled(tmp_path_factory, demo):
    from kneeflow.knee.assemble import run_assemble
    out = tmp_path_factory.mktemp("assemble") / "knee"
    summary = run_assemble(*demo, out)
    return out, summary


@pytest.fixture(scope="module")
def knee(assembled):
    from kneeflow.knee.model import knee_from_osim
    return knee_from_osim(assembled[0] / "knee.osim", contact="ef")


def test_osim_parses_and_reproduces_ct_pose(assembled, demo):
    from kneeflow.ms.kinematics import body_transforms
    from kneeflow.ms.osim import parse_osim
    out, summary = assembled
    model = parse_osim(out / "knee.osim", skip_unsupported=False)
    assert {"femur_r", "tibia_r", "patella_r"} <= set(model.bodies)
    assert model.joints["knee_r"].coordinates == ["knee_flex_r", "knee_add_r", "knee_rot_r", "knee_tx_r",
                                                  "knee_ty_r", "knee_tz_r"]
    assert len(model.joints["pf_r"].coordinates) == 6
    assert "knee_contact" in model.contact_forces
    assert {m for m in model.muscles} >= {"vasmed_r", "vaslat_r", "vasint_r", "recfem_r", "semimem_r", "gasmed_r"}
    bundles = set(summary["bundles"])
    assert {"MCLs", "MCLd", "LCL", "PCLal", "PCLpm", "PT", "mPFL", "lPFL"} <= bundles
    assert not bundles & {"ACLam", "ACLpl"}          # TKR: ACL dropped
    # default pose = CT pose: tibia frame in the femur frame as in the landmarks
    lm = json.loads(demo[1].read_text())
    F, T = np.array(lm["femur_frame"]["matrix"]), np.array(lm["tibia_frame"]["matrix"])
    q = np.array([[c.default_value for c in model.coordinates.values()]])
    poses = {b: X[0] for b, X in body_transforms(model, q).items()}
    rel = np.linalg.inv(poses["femur_r"]) @ poses["tibia_r"]
    assert np.allclose(rel, np.linalg.inv(F) @ T, atol=1e-9)
    assert json.loads((out / "assembly.json").read_text())["provenance"]["inputs"]["landmarks"]["sha256"]


def test_knee_loads_and_reference_strains(knee):
    assert [c.name for c in knee.contacts] == ["knee_contact", "pf_contact"]
    q = knee.coordinate_matrix(knee.osim.coordinates[knee.flexion].default_value, knee.default_secondary()[None])
    lengths = knee.ligament_paths.lengths(q)[0]
    import yaml
    from kneeflow.knee.assemble import ATLAS_PATH
    atlas = yaml.safe_load(ATLAS_PATH.read_text())
    for bundle, e in knee.strands.reference_strains(lengths).items():
        assert e == pytest.approx(atlas["bundles"][bundle]["reference_strain"], abs=1e-9)
    # GS angles of the default pose equal the coordinates
    poses = knee.poses(q)
    gs = knee.grood_suntay(poses)
    for col, coord in (("tf_flexion_rad", "knee_flex_r"), ("tf_adduction_rad", "knee_add_r"),
                       ("tf_internal_rotation_rad", "knee_rot_r")):
        assert gs[col][0] == pytest.approx(knee.osim.coordinates[coord].default_value, abs=1e-9)


def test_equilibrium_at_ct_pose(knee):
    from kneeflow.knee.equilibrium import EquilibriumSettings, KneeLoads, solve_equilibrium
    loads = KneeLoads(muscle_activation={m: 0.02 for m in knee.muscles})
    state = solve_equilibrium(knee, 0.0, None, loads, EquilibriumSettings(max_iterations=300))
    assert state.converged
    assert np.linalg.norm(state.contacts["knee_contact"].force_n) > 0


def test_passive_flexion_0_30(knee):
    from kneeflow.knee.equilibrium import EquilibriumSettings
    from kneeflow.knee.simulate import passive_flexion
    result = passive_flexion(knee, 30.0, step_deg=15.0, settings=EquilibriumSettings(max_iterations=300))
    assert all(s.converged for s in result.states)
    assert all(np.linalg.norm(s.contacts["knee_contact"].force_n) > 0 for s in result.states)


def test_strands_crossing_the_tibia_wrap_over_a_cylinder(assembled, knee):
    """The superficial MCL's straight path crosses the medial tibial flare: its strands wrap over
    a fitted cylinder on the tibia, are never shorter than straight, and at the CT pose the path
    evaluator's wrapped length is the reference length the slack length was set from."""
    from kneeflow.ms.osim import parse_osim
    from kneeflow.ms.paths import ligament_lengths
    out, summary = assembled
    wrapped = summary["wrapped_strands"]
    mcl = {n: w for n, w in wrapped.items() if n.startswith("MCLs")}
    assert mcl and all(w["bone"] == "tibia" and w["wrap"] == "MCLs_over_tibia" for w in mcl.values())
    assert all(w["wrapped_length_m"] >= w["straight_length_m"] - 1e-12 for w in wrapped.values())
    assert max(w["wrapped_length_m"] - w["straight_length_m"] for w in mcl.values()) > 1e-3
    model = parse_osim(out / "knee.osim")
    assert model.wrap_objects["MCLs_over_tibia"].type == "WrapCylinder"
    names = list(mcl)
    lengths = ligament_lengths(model, None, names)
    np.testing.assert_allclose(lengths, [mcl[n]["wrapped_length_m"] for n in names], atol=1e-9)
    assert len(knee.fast_ligaments.wrap) >= len(mcl)          # the knee model wraps them too


def test_passive_flexion_to_90_deg(knee):
    from kneeflow.knee.simulate import passive_flexion
    result = passive_flexion(knee, 90.0, step_deg=5.0)           # the workflow rule's setting
    assert all(s.converged for s in result.states)
    forces = [np.linalg.norm(s.contacts["knee_contact"].force_n) for s in result.states]
    assert all(50 < f < 2000 for f in forces)                # passive: body weight order or less


def test_input_errors(tmp_path, demo):
    from kneeflow.knee.assemble import assemble_knee
    MESHES, LANDMARKS = demo
    with pytest.raises(InputError, match="landmarks"):
        assemble_knee(MESHES, tmp_path / "none.json", tmp_path / "k.osim")
    bad = tmp_path / "landmarks.json"
    bad.write_text(json.dumps({"computed": False, "reason": "missing fibula"}))
    with pytest.raises(InputError, match="missing fibula"):
        assemble_knee(MESHES, bad, tmp_path / "k.osim")
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    for name in ("femur", "tibia", "patella", "fibula", "tibial_insert"):
        shutil.copy(MESHES / f"{name}.stl", meshes)
    with pytest.raises(InputError, match="femoral component"):
        assemble_knee(meshes, LANDMARKS, tmp_path / "k.osim")
    with pytest.raises(InputError, match="cartilage"):
        assemble_knee(MESHES, LANDMARKS, tmp_path / "k.osim", implant=False)
    # an open tibia (a few faces removed) cannot give a mass
    import trimesh
    shutil.copy(MESHES / "femoral_component.stl", meshes)
    tib = trimesh.load(MESHES / "tibia.stl")
    keep = np.ones(len(tib.faces), bool)
    keep[np.argsort(tib.triangles_center[:, 2])[:400]] = False
    tib.update_faces(keep)
    tib.export(meshes / "tibia.stl")
    with pytest.raises(InputError, match="watertight|closed"):
        assemble_knee(meshes, LANDMARKS, tmp_path / "k.osim")


def test_conservative_knee_is_a_minimisation_with_muscle_potential(assembled):
    """With every contact conservative (elastic foundation along the target's normal), the
    activation-driven muscle tensions follow their lengths in the solve: the residual is the
    gradient of the potential (strain, contact, int T dl, gravity) by central differences, and at
    the solution the tensions are those of the solved lengths, with no tension updates."""
    from kneeflow.knee.equilibrium import EquilibriumSettings, KneeLoads, _Evaluator, solve_equilibrium
    from kneeflow.knee.model import knee_from_osim

    knee = knee_from_osim(assembled[0] / "knee.osim", contact="ef", contact_settings={"force_direction": "target"})
    loads = KneeLoads(muscle_activation={m: 0.1 for m in knee.muscles})
    flexion = np.deg2rad(30.0)
    state = solve_equilibrium(knee, flexion, None, loads, EquilibriumSettings(max_iterations=300))
    assert state.converged
    ev = _Evaluator(knee, flexion, loads, EquilibriumSettings())
    assert ev.conservative and ev.muscle_potential
    np.testing.assert_array_equal(state.muscle_force_n, ev.muscle_forces(state.muscle_length_m))
    assert state.muscle_force_n.max() > 10.0
    q = state.q + np.r_[0.01, -0.02, 1e-3, -5e-4, 3e-4, 0.02, 0.01, -0.01, 5e-4, -5e-4, 2e-4][:len(state.q)]
    ev.freeze(state.q)                 # the potential's reference lengths: those at the freeze
    ev.evaluate(state.q)
    g, K, _ = ev.evaluate(q)
    h = 1e-7
    numeric = np.array([(ev.evaluate(q + h * e)[2].energy_j - ev.evaluate(q - h * e)[2].energy_j) / (2 * h)
                        for e in np.eye(len(q))])
    np.testing.assert_allclose(g, numeric, rtol=1e-4, atol=1e-4 * np.abs(g).max())
    # the muscles' stiffness is in the tangent: central differences of the residual
    Kq = K()
    numeric_K = np.stack([(ev.evaluate(q + 1e-6 * e)[0] - ev.evaluate(q - 1e-6 * e)[0]) / 2e-6
                          for e in np.eye(len(q))], axis=1)
    assert np.abs(Kq - numeric_K).max() < 0.05 * np.abs(numeric_K).max()
