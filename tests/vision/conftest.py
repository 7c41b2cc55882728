"""Fixtures of the vision tests: the prototype T's geometry and the rig's virtual webcam."""
from __future__ import annotations

import pytest

from hardware.vision import SurfaceGeometry, default_view
from orchestrator.scenarios.schema import load


@pytest.fixture(scope="session")
def geom():
    return SurfaceGeometry.from_scenario(load("prototype_t"))


@pytest.fixture(scope="session")
def view(geom):
    return default_view(geom)

