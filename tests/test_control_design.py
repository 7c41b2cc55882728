"""Designed control (docs/control.md): the python-control axis model against closed forms, the
controller's actuator model against the actuator FMU's core, command shaping, law 'track',
and model predictions (stability, settling time) against in-process simulation.

Tolerances are stated per test; simulations are short and use layouts the design never saw
(the design uses none: gains depend on g, W, b, tau and the rates only; the settling-time
prediction uses the scenario's own start, the maps other starts and seeds).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from fmus.actuator_dynamics import core as act
from fmus.common.geometry import Grid, non_planarity, separable_heights
from fmus.controller import core
from orchestrator.design import control_design as cd
from orchestrator.scenarios import system
from orchestrator.scenarios.schema import load
from orchestrator.sweeps import stability_map as sm


# --- the model against closed forms -----------------------------------------------------------
def test_zoh_model_matches_the_hand_discretisation():
    """tau = 0: e' = v, v' = k·u - b·v held over T has A = [[1, (1-q)/b], [0, q]], q = e^{-bT},
    B = k·[(T - (1-q)/b)/b, (1-q)/b]; to 1e-12."""
    m = cd.AxisModel(g=9.81, W=2.0, b=0.1, tau=0.0, T=1 / 11)
    P = m.discrete()
    k, b, T = 9.81 / 2.0, 0.1, 1 / 11
    q = math.exp(-b * T)
    A = np.array([[1, (1 - q) / b], [0, q]])
    B = k * np.array([(T - (1 - q) / b) / b, (1 - q) / b])
    assert np.allclose(np.asarray(P.A)[:2, :2], A, atol=1e-12, rtol=0)
    assert np.allclose(np.asarray(P.B)[:2, 0], B, atol=1e-12, rtol=0)


@pytest.mark.parametrize("K, D, stable", [(0.5, 0.05, True), (0.5, 0.02, False), (0.5, 4.4, True),
                                          (0.5, 4.6, False)])
def test_stability_boundary_matches_jury(K, D, stable):
    """b = 0, tau = 0, PD u = -K·e - D·v on the sampled double integrator (k = g/W): Jury's
    test of z² - (2 - kKT²/2 - kDT)z + (1 - kDT + kKT²/2) gives K·T/2 < D < 2/(k·T)
    (here 0.0227 < D < 4.484)."""
    m = cd.AxisModel(g=9.81, W=2.0, b=0.0, tau=0.0, T=1 / 11)
    assert cd.is_stable(m, cd.Gains(K, D)) is stable


def test_margins_of_the_designed_loop_and_near_the_boundary():
    """python-control's stability_margins on the loop broken at the actuator command: the
    designed single-cell loop (tau = 0.2 s, 11 Hz) has a phase margin > 30 deg and a stability
    margin (least distance to -1) > 0.5; the same gains halved at tau = 1 s, where the model's
    spectral radius is just above 1, leave a stability margin < 0.1."""
    sc = load("single_cell").with_overrides({"actuators.tau": 0.2, "controller.design": "lqr"})
    g = cd.designed_gains(sc)
    gains = cd.Gains(g["Kx"], g["Dx"], g["Fx"])
    mg = cd.margins(cd.model_of(sc, "x"), gains)
    assert mg["phase_margin_deg"] > 30 and mg["stability_margin"] > 0.5
    m1 = cd.model_of(sc, "x", tau=1.0)
    assert cd.spectral_radius(m1, gains.scaled(0.5)) > 1.0
    assert cd.margins(m1, gains.scaled(0.5))["stability_margin"] < 0.1


# --- the controller's own actuator model and the shaping ---------------------------------------
@pytest.mark.parametrize("tau, v", [(0.0, 0.23), (0.3, 0.23), (0.3, 0.0), (1e-3, 5.0)])
def test_controller_actuator_model_equals_the_actuator_core(tau, v):
    """Two implementations of the lag + slew + clamp solution (controller FMU's restatement,
    actuator FMU's core) agree to 1e-12 on random heights, commands and steps."""
    rng = np.random.default_rng(4)
    p = act.ActuatorParams(tau=tau, v_max=v, stroke=1.0)
    for _ in range(50):
        z = rng.uniform(0, 1, 12)
        c = rng.uniform(-0.2, 1.2, 12)
        h = rng.uniform(0.001, 0.5)
        assert np.allclose(core.actuator_model_step(z, c, h, tau, v, 1.0), act.step(z, c, h, p),
                           atol=1e-12, rtol=0)


def test_shaped_command_is_planar_and_bounded():
    """Between two separable surfaces the shaped command is separable (non-planarity <= 1e-12)
    and moves no node by more than the gap (1e-12)."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        Z0 = separable_heights(rng.uniform(-0.1, 0.1, 5), rng.uniform(-0.1, 0.1, 6), 3, 1) + 0.5
        Z1 = separable_heights(rng.uniform(-0.1, 0.1, 5), rng.uniform(-0.1, 0.1, 6), 3, 1) + 0.5
        S = core.shape_command(Z1, Z0, 0.02)
        assert non_planarity(S).max() <= 1e-12
        assert np.abs(S - Z0).max() <= 0.02 + 1e-12


@pytest.mark.parametrize("tau", [0.0, 0.3])
def test_shaping_keeps_cells_planar_under_the_slew_limit(tau):
    """Scenario A in SI, wave law, the prototype's slew (0.23 m/s), 4 plant substeps per
    control period: without shaping cells warp by more than 5 % of the stroke; with it the
    maximum non-planarity stays below 1 % of the stroke (the bound v·T/4 = 5 mm for tau = 0,
    exactly planar for tau >= T/2)."""
    base = load("paper_grid_si").with_overrides({"controller.law": "wave", "actuators.v_max": 0.23,
                                                 "actuators.tau": tau, "run.stop_time": 12.0,
                                                 "run.plant_substeps": 4})
    raw = system.run(base, seed=11, mode="inprocess", record_z=False).metrics.max_nonplanarity
    shaped = system.run(base.with_overrides({"controller.shape": 1}), seed=11, mode="inprocess",
                        record_z=False).metrics.max_nonplanarity
    assert raw > 0.05
    assert shaped < 0.01 * base["surface.stroke"]


# --- law 'track' ---------------------------------------------------------------------------
def test_track_law_by_hand():
    """S(5,4), reference C(3,1), xr = 5, yr = 1, band 0, K = 0.2, D = 0.5, F = 0, a = 0.5:
    column 1 holds objects at x = 1 (v = 0) and x = 1.5 (v = 1): per-object commands
    -0.2·(-4) = 0.8 and -0.2·(-3.5) - 0.5 = 0.2; midrange 0.5; column 5 holds x = 9,
    v = -0.2: -0.8 + 0.1 = -0.7 -> -0.5 (the share a·l); column 3 (x = 5) 0. The x profile
    (0, -0.5, -0.5, -0.5, -0.5, 0) spans 0.5 = a·l: kept. Rows: y = 7 (v 0) -> -1.2, capped at
    -0.5; row 2 (y = 3, 3.4; v = 0, -0.4): -0.4 and -0.48 + 0.2 = -0.28 -> -0.34; the y
    profile spans 0.84 > 0.5: scaled by 0.5/0.84. Tolerance 1e-12."""
    g = Grid(5, 4, 2.0, 2.0)
    p = core.ControlParams(law="track", Ir=3, Jr=1, stroke=1.0, a=0.5, Kx=0.2, Ky=0.2, Dx=0.5, Dy=0.5,
                           Mx=100.0, My=100.0, xr=5.0, yr=1.0)
    x = np.array([1.0, 1.5, 9.0, 5.0, 5.0])
    y = np.array([3.0, 3.4, 1.0, 7.0, 1.0])
    vx = np.array([0.0, 1.0, -0.2, 0.0, 0.0])
    vy = np.array([0.0, -0.4, 0.0, 0.0, 0.0])
    Z, d1, d2 = core.command(g, p, x, y, vx, vy)
    assert np.allclose(d1, [0.5, 0.0, 0.0, 0.0, -0.5], atol=1e-12)
    s = 0.5 / 0.84
    assert np.allclose(d2, np.array([0.0, -0.34, 0.0, -0.5]) * s, atol=1e-12)
    assert Z.min() == pytest.approx(0.0, abs=1e-12) and Z.max() <= 1.0 + 1e-12
    assert non_planarity(Z).max() <= 1e-12


def test_track_law_beats_the_funnel_on_unseen_layouts():
    """Scenario A in SI, 3 layouts not used in tuning (seeds 40-42), tau = 0.3 s (the paper's
    dynamic laws cycle there): law 'track' with designed gains settles every layout and its
    mean is at most 0.8 times the static funnel's."""
    sc = load("paper_grid_si").with_overrides({"actuators.tau": 0.3, "run.stop_time": 100.0,
                                               "run.plant_substeps": 2})
    times = {}
    for law in ("track", "funnel"):
        s2 = sc.with_overrides({"controller.law": law})
        times[law] = [system.run(s2, seed=s, mode="inprocess", record_z=False).metrics.convergence_time_s
                      for s in (40, 41, 42)]
    assert all(t is not None for t in times["track"])
    funnel = [t for t in times["funnel"] if t is not None]
    assert funnel and np.mean(times["track"]) <= 0.8 * np.mean(funnel)


# --- single-cell law: designed gains, predicted vs simulated ---------------------------------
def test_single_cell_designed_gains_settle_as_predicted():
    """11 Hz, tau = 0.2 s: the LQR gains settle within 2 cm in <= 3 s, and the settling time
    the sampled axis model predicts (with the command saturations) agrees with the
    simulation's within 20 %."""
    sc = load("single_cell").with_overrides({"actuators.tau": 0.2, "controller.design": "lqr",
                                             "run.stop_time": 12.0})
    g = cd.designed_gains(sc)
    xr, yr = sc["controller.target_point"]
    tx, ex, _, _ = cd.simulate(cd.model_of(sc, "x"), cd.Gains(g["Kx"], g["Dx"], g["Fx"], g["Mx"]),
                               sc["objects.x0"][0] - xr, t_end=12.0)
    _, ey, _, _ = cd.simulate(cd.model_of(sc, "y"), cd.Gains(g["Ky"], g["Dy"], g["Fy"], g["My"]),
                              sc["objects.y0"][0] - yr, t_end=12.0)
    predicted = cd.settling_time(tx, np.hypot(ex, ey), 0.02)
    simulated = system.run(sc, mode="inprocess", record_z=False).metrics.convergence_time_s
    assert simulated is not None and simulated <= 3.0
    assert abs(predicted - simulated) <= 0.2 * simulated


# --- stability maps: predicted region vs simulation --------------------------------------------
@pytest.mark.parametrize("scale, tau, rate", [(2.0, 1.0, 11.0), (0.5, 1.0, 11.0), (3.0, 0.1, 11.0),
                                              (1.0, 0.3, 4.0)])
def test_single_cell_predicted_stability_holds_in_simulation(scale, tau, rate):
    """Gains designed at tau = 0.2 s, 11 Hz, then scaled and run at another tau/rate from a start
    the design never saw: where the model's spectral radius is < 1 the run settles; where it is
    > 1 the loop ends in a limit cycle (not settled; over the last 5 s the object swings by
    > 5 cm or the four actuators travel > 0.5 m, a chattering command).
    The points straddle the boundary at tau = 1 s (rho 0.973 at twice the gains, 1.005 at half)."""
    sc = load("single_cell").with_overrides({"actuators.tau": 0.2, "objects.x0": [1.7],
                                             "objects.y0": [0.4], "run.stop_time": 30.0})
    g = sm.nominal_gains(sc)
    p = sm.predict_point(sc, g, scale, tau, rate)
    r = system.run(sm.scenario_at(sc, g, scale, tau, rate), mode="inprocess")
    last = r.time >= r.time[-1] - 5.0
    swing = max(np.ptp(r.x[last, 0]), np.ptp(r.y[last, 0]))
    travel = np.abs(np.diff(r.z[np.flatnonzero(last)], axis=0)).sum()
    if p.predicted_stable:
        assert r.metrics.converged
    else:
        # a limit cycle: the object still swings, or the actuators chatter around it
        assert not r.metrics.converged and (swing > 0.05 or travel > 0.5)


@pytest.mark.parametrize("scale, tau, rate", [(1.0, 1.0, 2.0), (1.0, 0.1, 4.0)])
def test_track_predicted_stability_holds_in_simulation(scale, tau, rate):
    """Law 'track' on scenario A in SI (gains designed at tau = 0.3 s, 11 Hz), layout seed 50
    (unseen): at 2 Hz with tau = 1 s the model predicts stability (rho 0.905) and the run
    settles; at 4 Hz with tau = 0.1 s it predicts instability (rho 1.58) and the objects
    cycle (not settled)."""
    sc = load("paper_grid_si").with_overrides({"controller.law": "track", "actuators.tau": 0.3,
                                               "run.stop_time": 120.0, "run.plant_substeps": 2})
    g = sm.nominal_gains(sc)
    p = sm.predict_point(sc, g, scale, tau, rate)
    r = system.run(sm.scenario_at(sc, g, scale, tau, rate), seed=50, mode="inprocess", record_z=False)
    assert r.metrics.converged is p.predicted_stable
