"""The plant step's cost budget (fmus/surface_plant/core/, StepBudget): a step that would take
more than its budget raises StepBudgetError at once, naming the object and its speed; a step
inside the budget runs as before.

References: the closed form of viscous motion on a level surface, folded at the outline's
elastic walls (an object at 1e4 m/s crosses hundreds of cell lines in one step), and the
budget's own arithmetic (|vx| + |vy|) * h / min(W, L) computed by hand.
"""
from __future__ import annotations

import numpy as np
import pytest

from fmus.common.geometry import Grid
from fmus.surface_plant import core as P


def _model(**kw):
    return P.PlantModel(Grid(5, 6, 2.0, 2.0), P.PlantParams(**kw))


def _fold(x, length):
    """Position on [0, length] of a free motion x reflected elastically at both ends."""
    r = np.mod(x, 2 * length)
    return np.where(r <= length, r, 2 * length - r)


def test_an_object_at_1e12_m_per_s_is_refused_before_its_first_pass_naming_it_and_its_speed():
    """Refused by the speed estimate before the first event pass (by count, not by the clock:
    the step's time budget is out of reach, no event is done and no object has moved)."""
    m = _model()
    s = P.initial_state(m, [1.0, 3.0], [1.0, 3.0], [0.0, 1e12], [0.0, 3e11])
    with pytest.raises(P.StepBudgetError) as e:
        P.step(m, s, np.zeros((6, 7)), 0.0, 0.01, budget=P.StepBudget(seconds=1e9))
    assert s.events == 0 and list(s.x) == [1.0, 3.0] and list(s.y) == [1.0, 3.0]
    msg = str(e.value)
    # (1e12 + 3e11) * 0.01 / 2 = 6.5e9 cell lines, by hand
    assert "obj[2]" in msg and "1e+12" in msg and "6.5e+09 cell lines" in msg, msg
    assert "1000" in msg  # the budget it exceeds


def test_a_fast_object_inside_the_budget_runs_to_the_closed_form():
    """1e4 m/s along x, 3e3 along y, b/m = 0.1, 0.05 s on a level 10 m x 12 m outline:
    (1e4 + 3e3) * 0.05 / 2 = 325 crossings, inside the budget; the position is the viscous
    closed form x0 + v0 (1 - e^{-ct}) / c folded at the walls (1e-6 m after ~300 events)."""
    m = _model()
    s = P.initial_state(m, [1.0], [1.0], [1e4], [3e3])
    h, c = 0.05, 0.1
    P.step(m, s, np.zeros((6, 7)), 0.0, h)
    free = (1 - np.exp(-c * h)) / c
    assert s.x[0] == pytest.approx(float(_fold(1.0 + 1e4 * free, 10.0)), abs=1e-6)
    assert s.y[0] == pytest.approx(float(_fold(1.0 + 3e3 * free, 12.0)), abs=1e-6)
    assert abs(s.vx[0]) == pytest.approx(1e4 * np.exp(-c * h), rel=1e-12)
    assert s.events > 250


def test_the_pass_and_time_budgets_stop_a_step_that_the_speed_estimate_allows():
    m = _model()
    Z = np.zeros((6, 7))
    s = P.initial_state(m, [1.0], [1.0], [1e4], [0.0])  # ~250 wall and line events in 0.05 s
    with pytest.raises(P.StepBudgetError, match=r"obj\[1\].*64 event passes.*budget of 64 passes"):
        P.step(m, s, Z, 0.0, 0.05, budget=P.StepBudget(passes=64))
    s = P.initial_state(m, [1.0], [1.0], [1e4], [0.0])
    with pytest.raises(P.StepBudgetError, match=r"obj\[1\].*past the step budget .* or 0 s"):
        P.step(m, s, Z, 0.0, 0.05, budget=P.StepBudget(seconds=0.0))
    # the same step within the default budget
    s = P.initial_state(m, [1.0], [1.0], [1e4], [0.0])
    P.step(m, s, Z, 0.0, 0.05)
    assert s.x[0] == pytest.approx(float(_fold(1.0 + 1e4 * (1 - np.exp(-0.005)) / 0.1, 10.0)), abs=1e-6)


def test_a_speed_gained_within_the_step_is_caught_by_the_check_every_64_passes():
    """g = 1e16 on a cell tilted 1:2 accelerates an object at rest to ~1e13 m/s within a step
    of 1 ms: the first check (at rest) passes, the one after 64 passes refuses on the speed
    (counted: at most 64 events done, one a pass; the step's time budget out of reach)."""
    m = P.PlantModel(Grid(1, 1, 2.0, 2.0), P.PlantParams(g=1e16))
    Z = np.array([[0.0, 0.0], [1.0, 1.0]])  # z rises by 1 along x over the cell
    s = P.initial_state(m, [1.0], [1.0])
    with pytest.raises(P.StepBudgetError, match=r"obj\[1\].*would cross about .* cell lines"):
        P.step(m, s, Z, 0.0, 1e-3, budget=P.StepBudget(seconds=1e9))
    assert 0 < s.events <= 64
