"""The firmware actuator model (fmus/actuator_dynamics/core.py::firmware_step) against hand-
derived values of the prototype firmware's law: straight-line coordinated moves, the farthest
actuator at the slew rate, 20 ms ticks, 0.1 mm commands; and prototype_t run with it."""
from __future__ import annotations

import numpy as np
import pytest

from fmus.actuator_dynamics import core
from hardware.prototype import load_prototype
from orchestrator.scenarios import system
from orchestrator.scenarios.schema import load

PROTO = load_prototype()
FW = core.FirmwareMotion(slew=20.0, period=0.02, resolution=0.1, stroke=100.0)   # mm, s
Z0 = np.full(10, 50.0)
# a flat tilted pose: z = zc(Ia) + zr(Ja), the farthest node 18 mm from the level
TARGET = np.array([50 + [0, 2, 4, 6][ia - 1] + [0, 6, 12][ja - 1] for ia, ja in PROTO.nodes])


def run(z, cmd, t0, t1, h, m=FW):
    n = round((t1 - t0) / h)
    for k in range(n):
        z = core.firmware_step(z, cmd, t0 + k * h, h, m)
    return z


def test_farthest_actuator_moves_0_4_mm_per_tick_and_arrives_after_ceil_d_over_step_ticks():
    # 18 mm at 20 mm/s in 20 ms ticks: 0.4 mm per tick, 45 ticks (0.9 s), exactly
    far = int(np.argmax(np.abs(TARGET - Z0)))
    z = Z0.copy()
    for k in range(1, 46):
        z = core.firmware_step(z, TARGET, (k - 1) * 0.02, 0.02, FW)
        assert z[far] == pytest.approx(50.0 + 0.4 * k, abs=1e-12) if k < 45 else z[far] == TARGET[far]
    np.testing.assert_allclose(z, TARGET, atol=1e-12)


def test_every_actuator_is_on_the_straight_line_so_cells_stay_flat():
    z = Z0.copy()
    for k in range(1, 45):
        z = core.firmware_step(z, TARGET, (k - 1) * 0.02, 0.02, FW)
        # the same fraction of the way for all: each tick truncates every share by less than
        # one grid step (0.1/256 mm), so after k ticks a node is within k steps of the line
        line = Z0 + (TARGET - Z0) * (0.4 * k / 18.0)
        assert np.abs(z - line).max() <= k * 0.1 / 256
        assert PROTO.non_planarity_mm(z).max() <= 4 * k * 0.1 / 256


def test_positions_change_only_at_the_ticks_whatever_the_step():
    """The law is tied to absolute tick times: stepping at 1/77 s (the prototype's base step),
    5 ms or 20 ms gives the same positions at common instants, and nothing moves between ticks."""
    a = run(Z0, TARGET, 0.0, 54 / 77, 1 / 77)               # to 0.7013 s: the same 35 ticks
    b = run(Z0, TARGET, 0.0, 0.7, 0.005)
    c = run(Z0, TARGET, 0.0, 0.7, 0.02)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(b, c)
    d = core.firmware_step(c, TARGET, 0.7, 0.019, FW)          # (0.70, 0.719]: no tick
    np.testing.assert_array_equal(d, c)
    assert core.ticks_in(0.0, 1 / 77, 0.02) == 0 and core.ticks_in(1 / 77, 1 / 77, 0.02) == 1


def test_commands_are_rounded_to_0_1_mm_and_clamped_to_the_stroke():
    cmd = np.array([-10.0, 130.0, 50.04, 50.06] + [50.0] * 6)
    z = run(Z0, cmd, 0.0, 4.0, 0.02)
    np.testing.assert_allclose(z, [0.0, 100.0, 50.0, 50.1] + [50.0] * 6, atol=1e-12)


def test_a_new_target_mid_move_starts_a_new_line_from_where_the_pose_is():
    z = run(Z0, TARGET, 0.0, 0.2, 0.02)                        # 10 ticks: 4 mm along the line
    back = run(z, Z0, 0.2, 0.4, 0.02)                          # 10 ticks back: level again
    np.testing.assert_allclose(back, Z0, atol=1e-12)


def test_without_quantisation_the_same_law_in_floating_point():
    m = core.FirmwareMotion(slew=20.0, period=0.02, resolution=0.0, stroke=100.0)
    z = run(Z0, TARGET, 0.0, 0.3, 0.02, m)
    np.testing.assert_allclose(z, Z0 + (TARGET - Z0) * (15 * 0.4 / 18.0), rtol=0, atol=1e-12)


def test_prototype_t_with_the_firmware_model_moves_at_20_mm_s_and_delivers():
    """The U-turn still delivers through the exit with the firmware model; over any second no
    node moves more than the firmware's slew allows (20 mm/s + one 0.4 mm tick), while the lag
    model moves at the L12-I's 23 mm/s."""
    travel = {}
    for model in ("firmware", "lag"):
        sc = load("prototype_t").with_overrides({"actuators.model": model, "run.stop_time": 8.0})
        r = system.run(sc, mode="inprocess")
        assert r.metrics.delivered == 1
        k = int(round(1.0 / np.diff(r.z_time).mean()))          # samples per second
        travel[model] = np.abs(r.z[k:] - r.z[:-k]).max()
    assert travel["firmware"] <= 20.0 + 0.4 + 1e-9
    assert travel["lag"] > 21.0


def test_the_firmware_model_runs_the_same_in_the_built_fmu(tmp_path):
    """prototype_t with actuators.model = 'firmware' co-simulated with the built FMUs gives the
    in-process node heights to the bit (the model is an FMI parameter of the same block)."""
    sc = load("prototype_t").with_overrides({"actuators.model": "firmware", "run.stop_time": 2.0,
                                            "run.hold_time": 1.0})
    fmus = system.build_fmus(sc, tmp_path)
    a = system.run(sc, mode="fmu", fmu_paths=fmus)
    b = system.run(sc, mode="inprocess")
    np.testing.assert_array_equal(a.z, b.z)
    assert np.abs(b.z - 50.0).max() > 10.0                  # the actuators did move
