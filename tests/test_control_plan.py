"""Law 'track' with planning (fmus/controller/plan.py, docs/control.md): its pieces against
hand-derived values, the design's regime switch, and scenario A in the paper's units on
layouts neither the design nor any other test used."""
from __future__ import annotations

import math

import numpy as np
import pytest

from fmus.controller import plan
from orchestrator.design import control_design as cd
from orchestrator.scenarios import system
from orchestrator.scenarios.schema import load


def test_slope_for_inverts_the_in_plane_acceleration_by_hand():
    # s = 0.25: a = g·0.25/(1 + 0.0625) = 9.81·0.25/1.0625 = 2.308235...; s = 0 gives 0
    a = np.array([9.81 * 0.25 / 1.0625, -9.81 * 0.25 / 1.0625, 0.0])
    assert plan.slope_for(a, 9.81) == pytest.approx([0.25, -0.25, 0.0], abs=1e-12)
    # beyond g/2 (s = 1) the slope is capped at 1
    assert plan.slope_for(np.array([9.0]), 9.81)[0] == pytest.approx(1.0, abs=1e-12)


def test_braking_speed_by_hand():
    # without friction: w² = v_in² + 2·A·d; 0.3² + 2·1.5·2 = 6.09
    assert plan.braking_speed(np.array([2.0]), 1.5, 0.0, 0.3)[0] == pytest.approx(math.sqrt(6.09), rel=1e-12)
    # with friction b = 1, A = 1 (c = 1), v_in = 0: d(w) = w - ln(1 + w), so w = e - 1 at
    # d = e - 2 (decelerating by 1 + w from e - 1 to 0 takes that distance)
    w = plan.braking_speed(np.array([math.e - 2.0, 0.0]), 1.0, 1.0, 0.0)
    assert w == pytest.approx([math.e - 1.0, 0.0], abs=1e-9)


def test_entry_speed_by_hand():
    # b·(room - 0.2·W): SI column entry 0.1·(2 - 0.4) = 0.16 m/s; against a wall 0.1·(4 - 0.4)
    assert plan.entry_speed(0.1, 2.0, 2.0) == pytest.approx(0.16, rel=1e-12)
    assert plan.entry_speed(0.1, 4.0, 2.0) == pytest.approx(0.36, rel=1e-12)


def test_span_allocation_by_need_by_hand():
    # five columns, the reference the middle one (r = 2), share 0.5. Column 2 brakes (-0.3),
    # column 1 and column 4 push (+0.5 and -0.5). Braking first: the profile z (z0 = 0,
    # z[j+1] = z[j] - d[j]) is 0, 0, 0.3, 0.3, 0.3, 0.3. Column 1 then may take d in
    # [0.3 - 0 - 0.5, 0.5 + 0 - 0] = [-0.2, 0.5]: its 0.5; z = 0, -0.5, -0.2, -0.2, -0.2, -0.2.
    # Column 4 may take [-0.2 + 0.5 - 0.5, 0.5 - 0.2 - 0] = [-0.2, 0.3]: -0.2 of its -0.5
    d = plan.allocate_span(np.array([0.5, -0.3, 0.0, -0.5, 0.0]), np.array([False, True, False, False, False]),
                           np.array([3.0, 1.0, -1.0, 2.0, -1.0]), 0.5, 2)
    assert d == pytest.approx([0.5, -0.3, 0.0, -0.2, 0.0], abs=1e-12)
    # two lines on one side pushing the same way: the farther one (reach 5 against 1) takes the
    # whole share, the nearer gets nothing (the wave's rule); the other side's push fits beside
    d = plan.allocate_span(np.array([0.5, 0.5, 0.0, -0.5, 0.0]), np.zeros(5, bool),
                           np.array([5.0, 1.0, -1.0, 2.0, -1.0]), 0.5, 2)
    assert d == pytest.approx([0.5, 0.0, 0.0, -0.5, 0.0], abs=1e-12)


def test_the_design_plans_only_where_friction_dominates():
    # the friction number (A/b)/(b·W) with A = 9.81·0.25/1.0625 = 2.3082: the paper's units
    # 23.082/(0.1·200) = 1.154, SI 23.082/(0.1·2) = 115.4; the prototype T has an exit (inf)
    paper = load("paper_grid").with_overrides({"controller.law": "track"})
    si = load("paper_grid_si").with_overrides({"controller.law": "track"})
    A = 9.81 * 0.25 / 1.0625
    assert cd.plan_regime(paper) == pytest.approx(A / 0.1 / 20.0, rel=1e-12)
    assert cd.plan_regime(si) == pytest.approx(A / 0.1 / 0.2, rel=1e-12)
    assert cd.designed_gains(paper)["plan"] == 1.0
    assert "plan" not in cd.designed_gains(si)
    assert math.isinf(cd.plan_regime(load("prototype_t").with_overrides({"controller.law": "track"})))


def test_planning_track_beats_the_wave_within_60_s_in_paper_units_on_unseen_layouts():
    # scenario A in the paper's units, ideal actuators, ten layouts neither the design (seeds
    # 0-19) nor any other test used (seeds 9001-9010): every layout settles, the mean is at
    # most 60 s (the bound for the fixed shares is 53.7 s) and below the wave's on the same
    # layouts (docs/control.md: measured 57.6 s against 72.6 s on seeds 0-19)
    base = load("paper_grid").with_overrides({"run.stop_time": 330.0})
    seeds = range(9001, 9011)
    times = {}
    for law in ("track", "wave"):
        sc = base.with_overrides({"controller.law": law})
        t = [system.run(sc, seed=s, mode="inprocess", record_z=False).metrics.convergence_time_s for s in seeds]
        assert all(v is not None for v in t), (law, t)
        times[law] = float(np.mean(t))
    assert times["track"] <= 60.0, times
    assert times["track"] < times["wave"], times


def test_the_controller_fmu_runs_the_planning_law_as_in_process(tmp_path):
    # scenario A in the paper's units through the three FMUs (the controller FMU bundles
    # fmus/controller/plan.py) against the in-process blocks: every recorded position within
    # 1e-9 (bit for bit in fact), with plan = 1 designed (a bundled module imported only when
    # first used was once missing inside the FMU)
    sc = load("paper_grid").with_overrides({"controller.law": "track", "run.stop_time": 20.0})
    assert system.parameters_of(sc, *system.initial_positions(sc, 4))["controller"]["plan"] == 1.0
    paths = system.build_fmus(sc, tmp_path / "fmu")
    a = system.run(sc, seed=4, mode="fmu", fmu_paths=paths)
    b = system.run(sc, seed=4, mode="inprocess")
    assert a.status == b.status == "completed"
    assert np.max(np.abs(a.x - b.x)) <= 1e-9 and np.max(np.abs(a.y - b.y)) <= 1e-9
    assert np.max(np.abs(a.z - b.z)) <= 1e-9
    # and the objects moved: the law acted (at least one object 1 cell from its start)
    assert np.max(np.hypot(a.x[-1] - a.x[0], a.y[-1] - a.y[0])) > 200.0
