"""Shared test fixtures: seeded generators, and a switch for the simulator's disk cache."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest


@pytest.fixture(scope="module")
def no_disk_cache() -> Iterator[None]:
    """The simulator's table cache off (``FREESN_SIM_CACHE=""``) for a whole module: tests that
    build tables on small grids measure the build, not a cached file
    (``pytestmark = pytest.mark.usefixtures("no_disk_cache")``)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FREESN_SIM_CACHE", "")
        yield


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261214)
