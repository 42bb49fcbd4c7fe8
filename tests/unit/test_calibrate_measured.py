"""Measured kinematics readers: CSV of Grood & Suntay columns and OpenSim body-transform tables."""

import re

import numpy as np
import pandas as pd
import pytest

from kneeflow.calibrate.measured import (read_body_poses, read_body_transforms, read_kinematics_csv,
                                        read_measured_kinematics)
from kneeflow.errors import InputError
from kneeflow.knee.kinematics import grood_suntay_pose
from kneeflow.ms.motion_io import write_storage


def test_csv_in_degrees_and_millimetres_is_converted(tmp_path):
    path = tmp_path / "trial.csv"
    pd.DataFrame({"time_s": [0.0, 0.1, 0.2], "tf_flexion_deg": [10.0, 20.0, 30.0],
                  "tf_anterior_translation_mm": [1.0, 2.0, 3.0], "tf_internal_rotation_rad": [0.0, 0.01, 0.02]}
                 ).to_csv(path, index=False)
    m = read_kinematics_csv(path)
    np.testing.assert_allclose(m.flexion_rad, np.deg2rad([10, 20, 30]))
    np.testing.assert_allclose(m.tibiofemoral["anterior_translation_m"], [1e-3, 2e-3, 3e-3])
    assert set(m.table().columns) == {"time_s", "tf_flexion_rad", "tf_anterior_translation_m",
                                      "tf_internal_rotation_rad"}


@pytest.mark.parametrize("columns, message", [
    ({"tf_anterior_translation_m": [0.001, 0.002]}, "tf_flexion_rad"),
    ({"tf_flexion_rad": [0.1, 0.2]}, "at least one measured secondary"),
    ({"tf_flexion_rad": [0.1, 0.2], "tf_anterior_translation_m": [3.0, 4.0]}, "wrong units"),
    ({"tf_flexion_rad": [0.1, np.nan], "tf_anterior_translation_m": [0.001, 0.002]}, "non-finite"),
    ({"tf_flexion_rad": [0.1, 0.2], "tf_anterior_m": [0.001, 0.002]}, "unknown name"),
    # the column as the file has it, in its unit, and the file line (not the internal _rad name)
    ({"tf_flexion_deg": [10.0, 20.0, np.nan], "tf_anterior_translation_mm": [1.0, 2.0, 3.0]},
     r"column tf_flexion_deg: expected finite values in every frame \(found 1 missing or non-finite \(first at "
     r"line 4\)\)"),
    ({"tf_flexion_deg": [10.0, 200.0], "tf_anterior_translation_mm": [1.0, 2.0]},
     r"column tf_flexion_deg: expected \|values\| <= 180 deg .*found 200\)"),
    ({"tf_flexion_deg": [10.0, 20.0], "tf_anterior_translation_mm": [1.0, 300.0]},
     r"column tf_anterior_translation_mm: expected \|values\| <= 200 mm .*found 300\)"),
    ({"knee_flexion": [10.0, 20.0], "tf_anterior_translation_mm": [1.0, 2.0]},
     r"knee flexion column: expected the measured knee flexion, tf_flexion_deg or tf_flexion_rad"),
])
def test_csv_bad_input(tmp_path, columns, message):
    path = tmp_path / "bad.csv"
    pd.DataFrame(columns).to_csv(path, index=False)
    with pytest.raises(InputError, match=message):
        read_kinematics_csv(path)


@pytest.mark.parametrize("separator", [";", "\t"])
def test_csv_separated_by_something_else_is_named(tmp_path, separator):
    """A spreadsheet's semicolon (or tab) export reads as one column: said so, not 'no flexion column'."""
    from kneeflow.predict.trial import read_targets

    path = tmp_path / "trial.csv"
    pd.DataFrame({"time_s": [0.0, 0.1], "tf_flexion_deg": [10.0, 20.0],
                  "tf_anterior_translation_mm": [1.0, 2.0]}).to_csv(path, index=False, sep=separator)
    for reader in (read_kinematics_csv, read_targets):
        with pytest.raises(InputError, match=f"expected comma-separated columns.*separated by {re.escape(repr(separator))}"):
            reader(path)


class _Knee:
    """The attributes of a KneeModel the body-transform reader uses."""
    femur, tibia, patella, side = "femur_r", "tibia_r", "patella_r", "right"
    femur_frame = np.eye(4)
    tibia_frame = np.eye(4)
    patella_frame = np.eye(4)


def _write_poses(path, femur, tibia, bodies=("femur_r", "tibia_r")):
    columns, values = [], []
    for body, T in zip(bodies, (femur, tibia)):
        columns += [f"{body}_T{i}{j}" for i in range(1, 5) for j in range(1, 5)]
        values.append(T.reshape(len(T), 16))
    write_storage(path, np.arange(len(femur), dtype=float), columns, np.hstack(values))


def test_body_transforms_round_trip(tmp_path):
    """Poses built from known GS coordinates in an arbitrary scanner frame read back to them."""
    rng = np.random.default_rng(0)
    gs = np.column_stack([np.linspace(0.1, 1.2, 5), rng.normal(0, 0.03, 5), rng.normal(0, 0.05, 5),
                          rng.normal(0, 2e-3, 5), rng.normal(0, 3e-3, 5), -0.02 + rng.normal(0, 1e-3, 5)])
    scanner = grood_suntay_pose([0.3, 0.2, -0.4, 0.1, 0.05, 0.7])           # femur in the scanner
    femur = np.repeat(scanner[None], 5, axis=0)
    tibia = np.stack([scanner @ grood_suntay_pose(row) for row in gs])
    path = tmp_path / "poses.sto"
    _write_poses(path, femur, tibia)
    m = read_measured_kinematics(path, _Knee())
    got = np.column_stack([m.tibiofemoral[c] for c in ("flexion_rad", "adduction_rad", "internal_rotation_rad",
                                                        "lateral_translation_m", "anterior_translation_m",
                                                        "superior_translation_m")])
    np.testing.assert_allclose(got, gs, atol=1e-12)
    assert not m.patellofemoral


def test_body_transforms_bad_input(tmp_path):
    femur = np.repeat(np.eye(4)[None], 2, axis=0)
    tibia = femur.copy()
    tibia[1, 0, 0] = 1.5                                      # not a rotation
    path = tmp_path / "skewed.sto"
    _write_poses(path, femur, tibia)
    with pytest.raises(InputError, match="rigid transforms"):
        read_body_transforms(path, _Knee())
    path = tmp_path / "other_bodies.sto"
    _write_poses(path, femur, femur, bodies=("femur_r", "shank_r"))
    with pytest.raises(InputError, match="tibia_r_T11"):
        read_body_transforms(path, _Knee())
    with pytest.raises(InputError, match="a knee model"):
        read_measured_kinematics(path, None)


def test_body_poses_as_written(tmp_path):
    femur = np.stack([grood_suntay_pose([0.1 * k, 0.0, 0.2, 0.01, 0.02, 0.3]) for k in range(3)])
    tibia = np.stack([f @ grood_suntay_pose([0.4, 0.05, -0.1, 0.001, 0.004, -0.02]) for f in femur])
    path = tmp_path / "poses.sto"
    _write_poses(path, femur, tibia)
    poses = read_body_poses(path, ("femur_r", "tibia_r"))
    np.testing.assert_allclose(poses["femur_r"], femur, atol=1e-12)
    np.testing.assert_allclose(poses["tibia_r"], tibia, atol=1e-12)
    with pytest.raises(InputError, match="patella_r_T11"):
        read_body_poses(path, ("patella_r",))
    with pytest.raises(InputError, match="no such file"):
        read_body_poses(tmp_path / "absent.sto", ("femur_r",))


def test_muscle_forces_table(tmp_path):
    from kneeflow.calibrate.trial import read_muscle_forces

    path = tmp_path / "muscle_forces.csv"
    pd.DataFrame({"time_s": [0.0, 1.0], "vasmed_r_N": [100.0, 300.0], "bflh_r_N": [10.0, 10.0]}).to_csv(path, index=False)
    loads = read_muscle_forces(path, activation=0.01)
    frame = loads.at(0.25, ["vasmed_r", "recfem_r"])
    assert frame.muscle_tension_n == {"vasmed_r": pytest.approx(150.0)}
    assert frame.muscle_activation == {"recfem_r": 0.01}          # a knee muscle without a tension
    # the musculoskeletal stage's trial folder (as predict --loads takes) reads its muscle_forces.csv
    from_folder = read_muscle_forces(tmp_path)
    assert from_folder.muscle_tension_n["vasmed_r"].tolist() == [100.0, 300.0]
    assert from_folder.source == str(path)              # what provenance checksums: the file
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"empty.muscle_forces.csv: loads: expected an existing muscle_forces.csv"):
        read_muscle_forces(tmp_path / "empty")
    pd.DataFrame({"time_s": [0.0, 1.0], "vasmed_r_N": [100.0, -3.0]}).to_csv(path, index=False)
    with pytest.raises(InputError, match=r"vasmed_r_N: expected finite, non-negative.*-3\.0 at time 1 s \(row 3\)"):
        read_muscle_forces(path)
    # a static-optimisation solution's round-off below zero (the demo's muscle_forces.csv: -7e-17 N) is zero
    pd.DataFrame({"time_s": [0.0, 1.0], "vasmed_r_N": [100.0, -7e-17]}).to_csv(path, index=False)
    assert read_muscle_forces(path).muscle_tension_n["vasmed_r"].tolist() == [100.0, 0.0]
    pd.DataFrame({"t": [0.0, 1.0], "vasmed_r_N": [1.0, 2.0]}).to_csv(path, index=False)
    with pytest.raises(InputError, match="column time_s"):
        read_muscle_forces(path)
