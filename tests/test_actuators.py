"""Tier 1, actuator core (eq. 4, docs/model.md): exact lag, slew limit, stroke clamp, faults.

Tolerances: 1e-9 on the lag's step response at any communication step (the brief's bound;
the discretisation is exact, so round-off of ~1e-15 per step is all that accumulates),
1e-12 on the slew bound and the clamp.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fmus.actuator_dynamics.core import FAULT_DEAD, FAULT_NONE, FAULT_STUCK, ActuatorParams, step


@pytest.mark.parametrize("h", [0.001, 0.01, 0.1, 0.29, 0.3, 0.7, 2.0])
def test_lag_step_response_is_exact_at_any_step(h):
    tau = 0.3
    p = ActuatorParams(tau=tau, v_max=0.0, stroke=2.0)
    z = np.zeros(3)
    cmd = np.array([1.0, 0.5, 1.5])
    n = max(1, int(round(3.0 / h)))
    for k in range(1, n + 1):
        z = step(z, cmd, h, p)
        ref = cmd * (1.0 - np.exp(-k * h / tau))
        np.testing.assert_allclose(z, ref, rtol=0, atol=1e-9)


def _slew_lag_reference(t, e0, tau, v):
    """Unit-free closed form from z = 0 towards e0 > tau·v: constant speed v until the error is
    tau·v (at t1 = (e0 - tau v)/v), then exponential decay with tau."""
    t1 = (e0 - tau * v) / v
    return np.where(t <= t1, v * t, e0 - tau * v * np.exp(-(t - t1) / tau))


@pytest.mark.parametrize("h", [0.01, 0.1, 0.25, 1.0, 3.0])
def test_slew_then_lag_closed_form(h):
    tau, v, e0 = 0.3, 0.5, 0.9  # t1 = 1.5 s
    p = ActuatorParams(tau=tau, v_max=v, stroke=1.0)
    z = np.zeros(1)
    n = int(round(6.0 / h))
    for k in range(1, n + 1):
        z = step(z, np.array([e0]), h, p)
        ref = _slew_lag_reference(np.array([k * h]), e0, tau, v)
        np.testing.assert_allclose(z, ref, rtol=0, atol=1e-9)


def test_slew_lag_against_independent_fine_euler():
    # zd = clip((cmd - z)/tau, -v, v) by explicit Euler at 1e-5 s: global error O(h) ~ 1e-5
    tau, v, cmd, T = 0.3, 0.5, 0.9, 3.0
    z, dt = 0.0, 1e-5
    for _ in range(int(round(T / dt))):
        z += dt * min(max((cmd - z) / tau, -v), v)
    zc = step(np.zeros(1), np.array([cmd]), T, ActuatorParams(tau=tau, v_max=v, stroke=1.0))
    assert zc[0] == pytest.approx(z, abs=1e-5)


def test_ideal_actuators_follow_the_clamped_command():
    p = ActuatorParams(tau=0.0, v_max=0.0, stroke=0.1)
    z = step(np.array([0.05, 0.0, 0.1]), np.array([0.02, -1.0, 7.0]), 0.01, p)
    np.testing.assert_array_equal(z, [0.02, 0.0, 0.1])


def test_pure_slew_reaches_the_target_exactly():
    p = ActuatorParams(tau=0.0, v_max=0.023, stroke=0.1)  # Firgelli L12-I, SI units
    z = np.zeros(2)
    cmd = np.array([0.1, 0.046])  # 4.35 s and 2 s of travel
    for k in range(1, 11):
        z = step(z, cmd, 0.5, p)
        np.testing.assert_allclose(z, np.minimum(cmd, 0.023 * 0.5 * k), rtol=0, atol=1e-12)


def test_faults_stuck_and_dead():
    p = ActuatorParams(tau=0.2, v_max=0.0, stroke=1.0)
    z0 = np.array([0.5, 0.5, 0.5])
    modes = np.array([FAULT_NONE, FAULT_STUCK, FAULT_DEAD])
    z = step(z0, np.ones(3), 0.1, p, modes, np.array([0.0, 1.7, 0.3]))
    assert z[0] == pytest.approx(1.0 - 0.5 * np.exp(-0.5), abs=1e-15)
    assert z[1] == 1.0  # stuck height clamped to the stroke
    assert z[2] == 0.0  # dead: retracted


def test_bad_actuator_params_name_the_parameter():
    for kw, word in ((dict(tau=-0.1), "tau"), (dict(v_max=-1.0), "v_max"),
                     (dict(stroke=0.0), "stroke"), (dict(tau=np.nan), "tau")):
        with pytest.raises(ValueError, match=word):
            ActuatorParams(**kw)
    with pytest.raises(ValueError, match="step size"):
        step(np.zeros(1), np.zeros(1), 0.0, ActuatorParams())


@settings(max_examples=300, deadline=None)
@given(z0=st.floats(0.0, 1.0), cmd=st.floats(-3.0, 3.0), h=st.floats(1e-4, 10.0),
       tau=st.one_of(st.just(0.0), st.floats(1e-6, 2.0)), v=st.floats(1e-3, 5.0), stroke=st.floats(0.05, 1.0))
def test_slew_and_clamp_always_hold(z0, cmd, h, tau, v, stroke):
    z0 = min(z0, stroke)
    p = ActuatorParams(tau=tau, v_max=v, stroke=stroke)
    z = step(np.array([z0]), np.array([cmd]), h, p)[0]
    assert abs(z - z0) <= v * h + 1e-12
    assert 0.0 <= z <= stroke
    # no overshoot: the new position lies between the old one and the clamped target
    target = min(max(cmd, 0.0), stroke)
    assert min(z0, target) - 1e-12 <= z <= max(z0, target) + 1e-12


@settings(max_examples=100, deadline=None)
@given(z0=st.floats(0.0, 1.0), cmd=st.floats(-1.0, 2.0), tau=st.floats(0.01, 2.0),
       v=st.sampled_from([0.0, 0.05, 0.5]), cuts=st.lists(st.floats(0.01, 1.0), min_size=1, max_size=6))
def test_result_does_not_depend_on_how_time_is_cut(z0, cmd, tau, v, cuts):
    p = ActuatorParams(tau=tau, v_max=v, stroke=1.0)
    z = np.array([z0])
    for h in cuts:
        z = step(z, np.array([cmd]), h, p)
    whole = step(np.array([z0]), np.array([cmd]), float(sum(cuts)), p)
    assert z[0] == pytest.approx(whole[0], abs=1e-12)


def test_firmware_ticks_are_counted_on_libcosims_nanosecond_grid():
    """libcosim steps 1/11 s as 90909090 ns, so step n ends n·0.9 ns before n/11 s; at every
    whole second (n a multiple of 11) a 20 ms tick falls on that end. The ticks counted over
    the steps must be those of the exact grid, (50·n) // 11 after step n (integer arithmetic),
    for 2000 steps; with a tolerance of 1e-9 of a period one tick was lost per second."""
    from fmus.actuator_dynamics.core import ticks_in

    total, got, want = 0, [], []
    for n in range(2000):
        t = n * 90909090 * 1e-9
        total += ticks_in(t, (n + 1) * 90909090 * 1e-9 - t, 0.02)
        got.append(total)
        want.append((50 * (n + 1)) // 11)
    assert got == want
