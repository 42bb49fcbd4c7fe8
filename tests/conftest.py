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
