"""Scene helpers of the vision tests (a module of its own: ``conftest`` is not importable by
name when several test folders have one)."""
from __future__ import annotations

import numpy as np

from fmus.common.geometry import separable_heights


def tilted(dz1, dz2, base=50.0, ref=(2, 1)):
    """Node heights (4, 3) of the T with flat cells: column differences dz1 (3), row differences
    dz2 (2), the reference cell's south-west node at ``base`` [mm]."""
    return separable_heights(np.asarray(dz1, float), np.asarray(dz2, float), *ref) + base
