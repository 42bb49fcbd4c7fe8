"""Shared by the Lenhart calibration benchmarks: where the data are, how the knee is built
(lenhart2015.osim with its missing femoral cartilage derived from the subchondral surface,
elastic-foundation contact) and the dynamic-MRI trials' loading (gravity per posture)."""

from __future__ import annotations

import kneeflow  # noqa: F401  (first: kneeflow pins numpy's CPU dispatch before numpy loads)
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
LENHART = REPO.parent / "shared" / "data" / "lenhart2015"
#: calibration_lenhart.py's default JSON (the follow-on benchmarks' --calibration)
CALIBRATION = REPO / "benchmarks" / "results" / "calibration_lenhart.json"


def available(benchmark: str) -> bool:
    """Whether the data are there; a message on stderr when not."""
    if (LENHART / "lenhart2015.osim").is_file():
        sys.path.insert(0, str(REPO / "workflow"))
        return True
    print(f"{benchmark}: {LENHART} not found (../shared/data absent); benchmark skipped", file=sys.stderr)
    return False


def lenhart_spec(cartilage_mm: float = 2.0):
    """The knee's build recipe (a picklable KneeSpec for the worker processes)."""
    from kneeflow.knee.spec import KneeSpec
    return KneeSpec(str(LENHART / "lenhart2015.osim"), "ef",
                    derived_meshes=(("lenhart2015-R-femur-cartilage.stl", "lenhart2015-R-femur-subchondral-bone.stl",
                                     cartilage_mm * 1e-3),))


def passive_trial(knee):
    """The passive dynamic-MRI trial as measured kinematics of ``knee``."""
    from kneeflow.calibrate.measured import read_measured_kinematics
    return read_measured_kinematics(LENHART / "dynamic_mri" / "passive_body_transformations.sto", knee)


#: --posture: (other model coordinates, rad; what the loading assumption says)
POSTURES = {"none": (None, "gravity off"),
            "supine": ({"pelvis_tilt": float(np.pi / 2)},
                       "gravity on, supine (pelvis_tilt +90 deg: the anterior facing up; hip 0): the shank's "
                       "weight along the femur's posterior axis, the thigh muscles at their standing lengths")}


def trial_loads(posture: str):
    """The dynamic-MRI trials' loads: 2 % activation of every knee muscle, gravity per ``posture``."""
    from kneeflow.calibrate.trial import TrialLoads

    coordinates, _ = POSTURES[posture]
    return TrialLoads(activation=0.02, gravity=coordinates is not None, posture=dict(coordinates or {}))


def calibrated_loads(calibration: dict):
    """The loads a ``calibration_lenhart.json`` was calibrated under (gravity off if not recorded)."""
    from kneeflow.calibrate.trial import TrialLoads

    recorded = calibration.get("loads") or {}
    return TrialLoads(activation=float(recorded.get("activation", 0.02)), gravity=bool(recorded.get("gravity", False)),
                      posture=dict(recorded.get("posture") or {}))


def calibrated_values(calibration: dict) -> dict[str, float]:
    """A ``calibration_lenhart.json``'s calibrated parameters ({name: value}, SI)."""
    return {p["name"]: p["calibrated"] for p in calibration["parameters"]}


def add_calibration_argument(parser) -> None:
    """The follow-on benchmarks' ``--calibration``: a calibration_lenhart.py JSON."""
    parser.add_argument("--calibration", default=str(CALIBRATION),
                        help="a calibration_lenhart.py JSON: its calibrated parameters and loads")


def calibrated_knee(calibration_path, benchmark: str, cartilage_mm: float = 2.0):
    """(the calibration's JSON, the Lenhart knee with its calibrated parameters in its trials'
    posture, the trials' loads), or None with a message on stderr when the JSON is absent."""
    import json

    calibration_path = Path(calibration_path)
    if not calibration_path.is_file():
        print(f"{benchmark}: {calibration_path} not found: run benchmarks/calibration_lenhart.py first",
              file=sys.stderr)
        return None
    from kneeflow.calibrate.parameters import apply_parameters
    from kneeflow.calibrate.trial import knee_in_posture
    from kneeflow.knee.spec import cached_knee

    calibration = json.loads(calibration_path.read_text())
    loads = calibrated_loads(calibration)
    knee = knee_in_posture(apply_parameters(cached_knee(lenhart_spec(cartilage_mm)), calibrated_values(calibration)),
                           loads.posture)
    return calibration, knee, loads
