"""Shared by the Lenhart calibration benchmarks: where the data are and how the knee is built
(lenhart2015.osim with its missing femoral cartilage derived from the subchondral surface,
elastic-foundation contact)."""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LENHART = REPO.parent / "shared" / "data" / "lenhart2015"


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
