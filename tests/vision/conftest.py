"""Fixtures of the vision tests: the prototype T's geometry, the rig's virtual webcam, and
separable (flat-cell) node heights from column and row height differences."""
from __future__ import annotations

import numpy as np
import pytest

from fmus.common.geometry import separable_heights
from orchestrator.scenario import load
from hardware.vision import SurfaceGeometry, default_view


@pytest.fixture(scope="session")
def geom():
    return SurfaceGeometry.from_scenario(load("prototype_t"))


@pytest.fixture(scope="session")
def view(geom):
    return default_view(geom)


def tilted(dz1, dz2, base=50.0, ref=(2, 1)):
    """Node heights (4, 3) of the T with flat cells: column differences dz1 (3), row differences
    dz2 (2), the reference cell's south-west node at ``base`` [mm]."""
    return separable_heights(np.asarray(dz1, float), np.asarray(dz2, float), *ref) + base
