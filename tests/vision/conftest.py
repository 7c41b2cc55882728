"""Fixtures of the vision tests: the prototype T's geometry and the rig's virtual webcam."""
from __future__ import annotations

import pytest

from orchestrator.scenario import load
from hardware.vision import SurfaceGeometry, default_view


@pytest.fixture(scope="session")
def geom():
    return SurfaceGeometry.from_scenario(load("prototype_t"))


@pytest.fixture(scope="session")
def view(geom):
    return default_view(geom)

