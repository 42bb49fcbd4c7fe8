"""The demo's knee-extension measurement (kneeflow.demo.knee_extension) on the demo's assembled knee."""
import json

import numpy as np
import pandas as pd
import pytest


@pytest.fixture(scope="module")
def inputs(demo_outputs):
    """(knee.osim, knee_extension_truth.sto) of the demo (conftest.demo_outputs)."""
    return (demo_outputs / "results" / "demo" / "knee" / "knee.osim",
            demo_outputs / "resources" / "demo" / "trials" / "knee_extension_truth.sto")


@pytest.fixture(scope="module")
def generated(tmp_path_factory, inputs):
    from kneeflow.demo.knee_extension import generate_knee_extension
    out = tmp_path_factory.mktemp("knee_extension")
    summary = generate_knee_extension(*inputs, out / "measured.csv", out / "truth.csv", out / "truth.json",
                                      step_deg=10.0)
    return out, summary


def test_truth_differs_from_the_defaults_and_stays_hidden_in_its_own_file(generated):
    from kneeflow.demo.knee_extension import TRUE_REFERENCE_STRAIN_SHIFT
    out, summary = generated
    truth = json.loads((out / "truth.json").read_text())
    assert truth["reference_strain_shift_from_atlas"] == TRUE_REFERENCE_STRAIN_SHIFT
    assert all(abs(s) >= 0.02 for s in TRUE_REFERENCE_STRAIN_SHIFT.values())
    measured = pd.read_csv(out / "measured.csv")
    assert not any("strain" in c or "stiff" in c for c in measured.columns)   # the measurement holds kinematics only


def test_measurement_is_the_truth_plus_the_stated_noise(generated):
    out, summary = generated
    measured, truth = pd.read_csv(out / "measured.csv"), pd.read_csv(out / "truth.csv")
    np.testing.assert_allclose(measured["tf_flexion_deg"], np.arange(0, 71, 10), atol=1e-6)   # to 75 deg
    np.testing.assert_allclose(measured["tf_flexion_deg"], truth["tf_flexion_deg"])
    noise = np.concatenate([(measured[c] - truth[c]).to_numpy() for c in measured.columns
                            if c.endswith(("_mm", "_deg")) and c != "tf_flexion_deg"])
    assert len(noise) == 40
    assert 0.2 < noise.std() < 0.4 and abs(noise.mean()) < 0.13            # 0.3 mm / 0.3 deg, 40 samples
    assert summary["trial"]["noise"] == {"translation_mm": 0.3, "rotation_deg": 0.3, "seed": 0,
                                         "distribution": "independent Gaussian per frame and coordinate"}


def test_the_measurement_reads_as_a_calibration_trial(generated):
    from kneeflow.calibrate.measured import read_measured_kinematics
    out, _ = generated
    measured = read_measured_kinematics(out / "measured.csv")
    assert measured.n_frames == 8 and "anterior_translation_m" in measured.tibiofemoral
    assert np.all(np.abs(measured.tibiofemoral["anterior_translation_m"]) < 0.05)       # metres, not mm


def test_the_truth_contact_is_finite_element_on_a_finer_mesh_than_the_calibration(generated):
    """Issue 5: the truth is simulated with finite-element contact on a finer mesh than the
    calibration's (its defaults), the patellofemoral elastic foundation on a finer grid, its
    force along the femoral normal (conservative beside the FE insert)."""
    from kneeflow.knee.contact_fe import FiniteElementContact
    from kneeflow.knee.spec import DEFAULT_CONTACT
    import inspect
    _, summary = generated
    trial = summary["trial"]
    assert trial["contact"] == DEFAULT_CONTACT == {"tibiofemoral": "fe", "patellofemoral": "ef"}
    defaults = {k: v.default for k, v in inspect.signature(FiniteElementContact).parameters.items()}
    assert trial["fe"]["mesh_size_m"] < defaults["mesh_size_m"]
    assert trial["fe"]["contact_mesh_size_m"] < 0.5 * defaults["mesh_size_m"]     # the default contact size
    assert trial["grid_spacing_m"] < 0.5e-3 and trial["flexion_deg"] == pytest.approx([0.0, 70.0])


def test_the_truth_knee_has_conservative_contact(inputs):
    from kneeflow.demo.knee_extension import truth_knee
    knee, truth = truth_knee(inputs[0])
    models = {p.name: p.model for p in knee.contacts}
    assert type(models["knee_contact"]).__name__ == "FiniteElementContact"
    assert models["pf_contact"].force_direction == "target"
    assert set(truth) == {"PCLal", "PCLpm", "MCLs", "MCLd", "LCL"}


def test_a_shorter_trial_with_conservative_elastic_foundation(tmp_path, inputs):
    """``max_flexion_deg`` keeps the frames up to it; ``ef_settings`` reach the truth knee (the
    patellofemoral forces along the femoral normal) and are recorded with the truth."""
    from kneeflow.demo.knee_extension import TRUTH_GRID_SPACING_M, generate_knee_extension
    summary = generate_knee_extension(*inputs, tmp_path / "measured.csv", tmp_path / "truth.csv",
                                      tmp_path / "truth.json", step_deg=10.0, max_flexion_deg=25.0,
                                      ef_settings={"force_direction": "target"})
    measured = pd.read_csv(tmp_path / "measured.csv")
    np.testing.assert_allclose(measured["tf_flexion_deg"], [0, 10, 20], atol=1e-6)
    assert summary["trial"]["ef"] == {"grid_spacing_m": TRUTH_GRID_SPACING_M, "force_direction": "target"}
    assert json.loads((tmp_path / "truth.json").read_text())["trial"]["flexion_deg"] == pytest.approx([0.0, 20.0])
