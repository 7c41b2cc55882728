"""Run metrics: convergence verdict and time, per-object arrival times, non-planarity, travel.

A run has converged when every object is at its goal (inside the reference cell, within the
target tolerance of the single-cell law's point, or delivered through an exit) and at rest
(speed at most ``run.speed_bound``) at every sample of a final stretch of at least
``run.hold_time`` seconds; see docs/metrics.md. Samples are taken at the control instants.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from fmus.common import params as table
from fmus.common.geometry import Grid

__all__ = ["verdict_of", "Metrics", "Convergence", "settle_time", "convergence", "inside_cell", "near_point",
           "compute_metrics", "default_speed_bound", "default_target_tolerance"]

#: relative tolerance on sample times when comparing a stretch with the hold time
_T_TOL = 1e-9


@dataclass
class Metrics:
    """What :func:`compute_metrics` measured over one run.

    ``convergence_time_s`` is None unless ``converged``; ``entry_time_s`` is the time from which
    every object stays at its goal to the end, speed ignored (not a verdict: an object crossing
    the target at the stop time has one).
    """

    converged: bool
    verdict: str
    convergence_time_s: float | None
    rest_time_s: float | None
    entry_time_s: float | None
    hold_time_s: float
    speed_bound: float
    final_max_speed: float
    arrival_times_s: list
    delivered: int
    objects: int
    max_nonplanarity: float
    actuator_travel: float

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Convergence:
    """Verdict of :func:`convergence`: times are None where the condition never holds to the end."""

    converged: bool
    verdict: str
    time: float | None
    rest_time: float | None
    entry_time: float | None


def settle_time(t: np.ndarray, ok: np.ndarray) -> float | None:
    """First t[i] such that ok[i:] is all True; None if ok[-1] is False."""
    ok = np.asarray(ok, bool)
    if ok.size == 0 or not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return float(t[0] if bad.size == 0 else t[bad[-1] + 1])


def convergence(t, at_goal, slow, hold_time: float) -> Convergence:
    """Convergence of a run from samples (rows = samples, columns = objects).

    Parameters
    ----------
    t : array (n,)
        Sample times, s, increasing.
    at_goal, slow : bool arrays (n, K)
        Object k is at its goal / at rest (speed at most the bound, or delivered) at sample i.
    hold_time : float
        s; the final stretch in which every object is at its goal and at rest must last at
        least this long, else the run ended before it could tell and is not converged.

    Returns
    -------
    Convergence
        ``time`` is the entry time (from which every object stays at its goal to the end,
        the paper's "conveys the objects to the reference cell") when converged, else None.
    """
    t = np.asarray(t, float)
    at_goal = np.asarray(at_goal, bool).reshape(len(t), -1)
    settled = at_goal & np.asarray(slow, bool).reshape(len(t), -1)
    entry = settle_time(t, at_goal.all(axis=1))
    rest = settle_time(t, settled.all(axis=1))
    if entry is None:
        return Convergence(False, "not at the goal at the end", None, None, None)
    if rest is None:
        return Convergence(False, "at the goal but still moving at the end", None, None, entry)
    span = float(t[-1]) - rest
    if span < hold_time - _T_TOL * max(1.0, hold_time):
        return Convergence(False, f"ended {span:.3g} s after coming to rest, before the hold time "
                           f"of {hold_time:g} s", None, rest, entry)
    return Convergence(True, "converged", entry, rest, entry)


def inside_cell(grid: Grid, x, y, ref) -> np.ndarray:
    I, J = ref
    return ((x >= (I - 1) * grid.W) & (x <= I * grid.W) &
            (y >= (J - 1) * grid.L) & (y <= J * grid.L))


def near_point(x, y, point, tol) -> np.ndarray:
    """True where an object is within ``tol`` of ``point`` (the single-cell law's target)."""
    return np.hypot(np.asarray(x) - point[0], np.asarray(y) - point[1]) <= tol


def default_speed_bound(W: float, L: float) -> float:
    """Default ``run.speed_bound``: the table's share of the smaller cell side per second
    (length unit / s; 1 %, docs/metrics.md quotes it)."""
    return table.cell_default("run.speed_bound", W, L)


def default_target_tolerance(W: float, L: float) -> float:
    """Default ``controller.target_tolerance`` (the single-cell "at the goal" radius): the
    table's share of the smaller cell side (length unit; 2 %, docs/metrics.md quotes it)."""
    return table.cell_default("controller.target_tolerance", W, L)


def compute_metrics(t, inside, delivered, nonplanarity, travel, *, vx, vy, hold_time: float,
                    speed_bound: float) -> Metrics:
    """Metrics from recorded samples (rows = samples, columns = objects).

    ``inside`` says where an object is at its goal (reference cell, or target point for the
    single-cell law); ``delivered`` objects are at their goal and at rest. ``vx``, ``vy`` are
    velocities in length unit / s, ``speed_bound`` in the same unit, ``hold_time`` in s.
    """
    delivered = np.asarray(delivered, bool)
    at_goal = np.asarray(inside, bool) | delivered
    speed = np.hypot(vx, vy)
    slow = delivered | (speed <= speed_bound)
    c = convergence(t, at_goal, slow, hold_time)
    arrivals = [settle_time(t, at_goal[:, k]) for k in range(at_goal.shape[1])]
    moving = np.where(delivered[-1], 0.0, speed[-1])
    return Metrics(c.converged, c.verdict, c.time, c.rest_time, c.entry_time, float(hold_time),
                   float(speed_bound), float(moving.max()) if moving.size else 0.0, arrivals,
                   int(delivered[-1].sum()), at_goal.shape[1], float(np.max(nonplanarity)),
                   float(travel[-1]))


def verdict_of(r) -> str:
    """One phrase: converged at which time, or why not (docs/metrics.md)."""
    m = r.metrics
    if m.converged:
        return f"converged in {m.convergence_time_s:.2f} s (at rest from {m.rest_time_s:.2f} s)"
    return (f"not converged within {r.time[-1]:g} s: {m.verdict} (fastest object "
            f"{m.final_max_speed:.3g} {r.scenario['length_unit']}/s, bound {m.speed_bound:.3g})")
