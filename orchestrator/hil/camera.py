"""What the HIL vision component's camera and tracker exchange: the rig's scene, a tracked frame.

``SceneState`` is what a camera of the simulated rig renders; ``Measurement`` is one frame as
the tracker reports it to the vision component; ``near_exit`` is the exits' reach, by which a
lost track counts as delivered. The camera and the tracker are hardware.vision's, behind the
component's seams in ``vision_adapter`` (docs/hil.md, The simulated rig).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fmus.common.geometry import Grid

__all__ = ["SceneState", "Measurement", "near_exit"]


def near_exit(g: Grid, exits, x: float, y: float, reach: float) -> bool:
    """True when floor point (x, y) is within ``reach`` of an exit opening (scenario exits
    ``{I, J, side, lo, hi}``), on either side of the border."""
    for e in exits:
        I, J, side = int(e["I"]), int(e["J"]), e["side"]
        lo, hi = float(e.get("lo", 0.0)), float(e.get("hi", 1.0))
        if side in ("W", "E"):
            xb = (I - 1) * g.W if side == "W" else I * g.W
            y0, y1 = (J - 1 + lo) * g.L, (J - 1 + hi) * g.L
            if abs(x - xb) <= reach and y0 <= y <= y1:
                return True
        else:
            yb = (J - 1) * g.L if side == "S" else J * g.L
            x0, x1 = (I - 1 + lo) * g.W, (I - 1 + hi) * g.W
            if abs(y - yb) <= reach and x0 <= x <= x1:
                return True
    return False


@dataclass
class SceneState:
    """What a camera of the rig sees: time, object positions and which are still on the surface,
    node heights (scenario order)."""
    t: float
    x: np.ndarray
    y: np.ndarray
    active: np.ndarray
    z: np.ndarray


@dataclass
class Measurement:
    """One tracked frame: per-object positions (scenario length unit), velocities, lost and
    delivered flags, the frame's capture time and the tracking latency (s)."""
    t: float
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    lost: np.ndarray
    delivered: np.ndarray
    latency: float
    t_seen: np.ndarray | None = None
    """Time of each object's last detection (None: this frame's ``t`` for the objects seen)."""
    raw: object = None
    """The tracker's own measurement, for drawing."""
