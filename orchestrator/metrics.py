"""Run metrics: convergence time, per-object arrival times, non-planarity, actuator travel.

Convergence time is the first sample time after which every object stays inside the
reference cell (or has been delivered through an exit) until the end of the run; for the
single-cell law, within a tolerance of its target point. The orchestrator samples at the
controller's instants.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from fmus.common.geometry import Grid

__all__ = ["Metrics", "settle_time", "inside_cell", "near_point", "compute_metrics"]


@dataclass
class Metrics:
    convergence_time_s: float | None
    arrival_times_s: list
    delivered: int
    objects: int
    max_nonplanarity: float
    actuator_travel: float

    def as_dict(self) -> dict:
        return asdict(self)


def settle_time(t: np.ndarray, ok: np.ndarray) -> float | None:
    """First t[i] such that ok[i:] is all True; None if ok[-1] is False."""
    ok = np.asarray(ok, bool)
    if ok.size == 0 or not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return float(t[0] if bad.size == 0 else t[bad[-1] + 1])


def inside_cell(grid: Grid, x, y, ref) -> np.ndarray:
    I, J = ref
    return ((x >= (I - 1) * grid.W) & (x <= I * grid.W) &
            (y >= (J - 1) * grid.L) & (y <= J * grid.L))


def near_point(x, y, point, tol) -> np.ndarray:
    """True where an object is within ``tol`` of ``point`` (the single-cell law's target)."""
    return np.hypot(np.asarray(x) - point[0], np.asarray(y) - point[1]) <= tol


def compute_metrics(t, inside, delivered, nonplanarity, travel) -> Metrics:
    """Metrics from recorded samples (rows = samples, columns = objects): ``inside`` says where
    an object is at its goal (reference cell, or target point for the single-cell law)."""
    ok = np.asarray(inside, bool) | delivered
    arrivals = [settle_time(t, ok[:, k]) for k in range(ok.shape[1])]
    return Metrics(settle_time(t, ok.all(axis=1)), arrivals, int(delivered[-1].sum()), ok.shape[1],
                   float(np.max(nonplanarity)), float(travel[-1]))
