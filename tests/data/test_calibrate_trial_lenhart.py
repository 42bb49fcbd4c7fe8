"""The Lenhart passive dynamic-MRI trial simulated by the lenhart2015.osim knee at its measured
flexion (quasi-static equilibrium, elastic foundation), and the model-vs-measured error."""

import warnings

import numpy as np
import pytest

from kneeflow.errors import InputError

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def lenhart(lenhart_dir, lenhart_derived):
    folder = lenhart_dir
    from kneeflow.calibrate.measured import read_measured_kinematics
    from kneeflow.knee.model import knee_from_osim
    knee = knee_from_osim(folder / "lenhart2015.osim", contact="ef", derived_meshes=lenhart_derived)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        measured = read_measured_kinematics(folder / "dynamic_mri" / "passive_body_transformations.sto", knee)
    return knee, measured


def test_trial_simulation_and_error(lenhart):
    from kneeflow.calibrate.trial import TrialLoads, kinematic_error, simulate_trial

    knee, measured = lenhart
    frames = np.arange(0, 60, 10)
    result = simulate_trial(knee, measured, TrialLoads(), frames=frames)
    assert len(result.states) == len(frames) and all(s.converged for s in result.states)
    np.testing.assert_allclose([s.flexion_rad for s in result.states], measured.flexion_rad[frames])
    error = kinematic_error(knee, result, measured, frames, dofs=("ap", "ie", "vv"))
    assert set(error) == {"objective", "ap_rms_mm", "ie_rms_deg", "vv_rms_deg"}
    assert error["objective"] == pytest.approx(error["ap_rms_mm"] + error["ie_rms_deg"] + error["vv_rms_deg"])
    # uncalibrated literature model: millimetres and degrees, not centimetres
    assert 0.1 < error["ap_rms_mm"] < 10 and 0.1 < error["ie_rms_deg"] < 10


def test_trial_bad_input(lenhart):
    from kneeflow.calibrate.measured import MeasuredKinematics
    from kneeflow.calibrate.trial import TrialLoads, kinematic_error, simulate_trial

    knee, measured = lenhart
    beyond = MeasuredKinematics(np.arange(2.0), {"flexion_rad": np.deg2rad([30.0, 175.0]),
                                                 "anterior_translation_m": np.zeros(2)}, source="beyond.csv")
    with pytest.raises(InputError, match="beyond.csv: measured flexion"):
        simulate_trial(knee, beyond)
    with pytest.raises(InputError, match="posture coordinates hip_flexion_r"):
        simulate_trial(knee, measured, TrialLoads(posture={"hip_flexion_r": 1.0}), frames=[0])
