"""The receding-horizon optimiser (orchestrator/sweeps/optimal.py, docs/control.md): its
prediction matrices against the closed forms of a held acceleration, and one plan by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from fmus.common.geometry import Grid
from fmus.controller.core import ControlParams
from orchestrator.sweeps import optimal


def _planner(b: float, n: int = 3):
    grid = Grid(n, 1, 2.0, 2.0)
    p = ControlParams(law="track", Ir=2, Jr=1, stroke=1.0, a=0.5, g=9.81, b=b, mass=1.0, tau=0.0,
                      period=1 / 11, xr=3.0, yr=1.0)
    return optimal.MpcPlanner(grid, p)


def test_prediction_matrices_are_the_closed_forms_of_a_held_acceleration():
    # without friction a unit acceleration over step s moves an object by dt²·(t - s + 1/2)
    # by the end of step t >= s; an initial speed v by v·dt·(t + 1)
    pl = _planner(0.0)
    dt, H = pl.dt, pl.H
    t, s = np.meshgrid(np.arange(H), np.arange(H), indexing="ij")
    assert pl.P == pytest.approx(np.where(t >= s, dt * dt * (t - s + 0.5), 0.0), abs=1e-12)
    assert pl.Pv == pytest.approx(dt * (np.arange(H) + 1), rel=1e-12)
    # with friction b a unit acceleration held from rest over the whole horizon T reaches
    # x = (T - (1 - e^(-bT))/b)/b and v = (1 - e^(-bT))/b
    b = 0.1
    pl = _planner(b)
    T = pl.dt * pl.H
    assert pl.P[-1].sum() == pytest.approx((T - (1 - math.exp(-b * T)) / b) / b, rel=1e-12)
    assert pl.V[-1].sum() == pytest.approx((1 - math.exp(-b * T)) / b, rel=1e-12)
    # SI scenario A: the horizon is 4·sqrt(W/A), A = 9.81·0.25/1.0625 (shorter than 2/b = 20 s)
    assert pl.dt * pl.H == pytest.approx(4 * math.sqrt(2.0 / (9.81 * 0.25 / 1.0625)), rel=1e-12)


def test_one_object_west_of_the_reference_cell_is_pushed_east_within_the_share():
    # S(3,1), reference the middle column; one object at rest in column 1: its column's
    # difference dZ1 = Z1 - Z2 > 0 (west side higher) pushes it east (measured 0.23 of the
    # share 0.5: the plan weighs the endpoint's overshoot), the reference column carries under
    # a tenth of it (a little braking for the arrival); every step's column profile spans at most the share 0.5 (OSQP's
    # tolerance 1e-4, relative to values of order 1: within 1e-3)
    pl = _planner(0.1)
    u = pl.solve(np.array([0.5]), np.array([1.0]), np.array([0.0]), np.array([0.0]),
                 np.zeros(3), np.zeros(1))
    assert u.shape == (4, pl.H)
    assert u[0, 0] > 0.1 and abs(u[1, 0]) < 0.1 * u[0, 0], u[:, 0]
    z = np.vstack([np.zeros(pl.H), -np.cumsum(u[:3], axis=0)])
    assert np.all(z.max(axis=0) - z.min(axis=0) <= 0.5 + 1e-3)
