"""Shared fixtures: the real recording in ../shared/data and small generated studies."""

from __future__ import annotations

from pathlib import Path

import pytest

from preshape.pages import tune_memory

# the tests call preshape in process: the same memory settings as the `preshape` command
tune_memory()

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO.parent / "shared" / "data"
REAL_BAG = SHARED_DATA / "geomagic1_2016-11-29-21-49-47.bag"
GEOMAGIC_URDF = SHARED_DATA / "geomagic.urdf"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The folder of real third-party data; tests that need it skip when it is absent."""
    if not REAL_BAG.exists() or not GEOMAGIC_URDF.exists():
        pytest.skip(f"real data not found at {SHARED_DATA} (the project's ../shared/data)")
    return SHARED_DATA
