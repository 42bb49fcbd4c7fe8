"""Shared fixtures: paths of the repository and of the real reference data."""
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = (REPO.parent / "shared" / "data").resolve()
DM = SHARED_DATA / "grand_challenge_DM"


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def dm_dir() -> Path:
    """The Grand Challenge DM folder, or a skip with a clear message when the data are absent."""
    if not (DM / "geometry" / "Femur.stl").is_file():
        pytest.skip(f"real data not found at {DM} (../shared/data is absent); data-driven test skipped")
    return DM


@pytest.fixture(scope="session")
def lenhart_derived() -> dict:
    """lenhart2015.osim names a femoral cartilage mesh the data lack: derived from the subchondral
    surface (2 mm), as the data README asks (the ``derived_meshes`` setting)."""
    return {"lenhart2015-R-femur-cartilage.stl": {"offset_of": "lenhart2015-R-femur-subchondral-bone.stl",
                                                  "offset_m": 0.002}}


@pytest.fixture(scope="session")
def lenhart_dir(dm_dir) -> Path:
    """The Lenhart 2015 folder (next to DM), or a skip with a clear message."""
    folder = dm_dir.parent / "lenhart2015"
    if not (folder / "lenhart2015.osim").is_file():
        pytest.skip(f"{folder} not found; data-driven test skipped")
    return folder
