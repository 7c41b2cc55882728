"""End to end through the real firmware in simavr: pyserial -> pty -> UART0 -> firmware ->
Timer1 pulses -> measured widths -> L12-I model. Time is simulated time (stepped)."""
from __future__ import annotations

import numpy as np
import pytest

from hardware import protocol as P
from hardware.link import BoardRejected
from hardware.protocol import SPEC

STROKE_MM = SPEC["actuator"]["stroke"] / 10
SLEW = SPEC["safety"]["slew_rate"] / 10          # mm/s
FRAME = SPEC["actuator"]["frame_us"] * 1e-6      # s
PULSE_STEP_MM = 0.1                              # one command count: 1 us of pulse = 0.1 mm
PULSE_STEP_US = 1.0
WATCHDOG = SPEC["safety"]["watchdog_ms"] * 1e-3
SAFE_MM = SPEC["safety"]["safe_height"] / 10
# Command to pulse: next control tick (<= 1 frame), latched at a frame boundary (<= 1 frame),
# sent and measured (1 frame).
LATENCY = 3 * FRAME


def pulse_mm(state, frame=False):
    a = SPEC["actuator"]
    w = state.frame_pulse_us if frame else state.pulse_us
    return (w - a["pulse_min_us"]) / (a["pulse_max_us"] - a["pulse_min_us"]) * STROKE_MM


def nonplanarity(z):
    return np.array([abs(z[a] - z[b] + z[c] - z[d]) for a, b, c, d in SPEC.cell_corners])


def test_handshake_reports_the_same_spec(link):
    assert link.pong.spec_hash == SPEC.hash
    assert (link.pong.fw_major, link.pong.fw_minor) == (SPEC["firmware"]["version_major"],
                                                          SPEC["firmware"]["version_minor"])
    assert link.pong.protocol == SPEC["protocol"]["version"] and link.pong.n_actuators == 10


def test_power_up_pose_is_the_safe_level(board, link):
    st = link.status()
    assert st.target == st.output == (SPEC["safety"]["safe_height"],) * 10
    board.run(0.1)
    np.testing.assert_allclose(board.positions(), SAFE_MM, atol=PULSE_STEP_MM)


def test_height_frame_moves_actuators_to_target_in_the_slew_limited_time(board, link):
    target = P.separable_heights([0, 8, 16, 24], [10, 5, 0]) + 45.0     # tilted in x and y, all flat
    assert P.check_heights(P.mm_to_fixed(target))[3] is None
    t0 = board.time()
    st = link.set_heights(target)
    np.testing.assert_array_equal(st.target, P.mm_to_fixed(target))   # status reports what was applied
    assert st.clamped_low == st.clamped_high == 0
    move = np.max(np.abs(target - SAFE_MM)) / SLEW              # 1.2 s for the farthest actuator
    samples = []
    board.hold(link, move - 0.1 - (board.time() - t0), period=0.1, sample=samples.append)
    early = board.state()
    # 0.1 s before the slew-limited time the farthest actuator is still 2 mm (+ latency) away.
    far = np.argmax(np.abs(target - SAFE_MM))
    assert SLEW * 0.1 - 0.2 <= abs(target[far] - early.position_mm[far]) <= SLEW * (0.1 + LATENCY) + 0.2
    board.hold(link, 0.1 + LATENCY + FRAME, period=0.1, sample=samples.append)
    end = board.state()
    np.testing.assert_allclose(end.position_mm, target, atol=PULSE_STEP_MM)
    np.testing.assert_allclose(pulse_mm(end), target, atol=PULSE_STEP_MM)
    # On the way: no actuator faster than the slew limit, every cell flat (straight-line motion).
    for a, b in zip(samples, samples[1:]):
        step = np.abs(pulse_mm(b, frame=True) - pulse_mm(a, frame=True))
        assert step.max() <= SLEW * (b.t - a.t + FRAME) + PULSE_STEP_MM
    for s in samples:
        assert nonplanarity(pulse_mm(s, frame=True)).max() <= 0.2            # 4 corners x 0.05 mm rounding
    final = link.status()
    assert final.output == final.target and not final.moving


def test_level_and_stop(board, link):
    st = link.level(30.0)
    assert st.target == (300,) * 10 and not st.stopped
    board.hold(link, 20.0 / SLEW + LATENCY + FRAME)
    np.testing.assert_allclose(board.positions(), 30.0, atol=PULSE_STEP_MM)

    link.level(70.0)                                            # 2 s of motion
    board.hold(link, 0.8)
    st = link.stop()
    assert st.stopped and st.target == st.output
    stopped_at = st.output_mm
    assert 30.0 + 0.7 * SLEW < stopped_at.min() <= stopped_at.max() < 30.0 + 0.9 * SLEW
    board.hold(link, 0.5)
    np.testing.assert_allclose(board.positions(), stopped_at, atol=PULSE_STEP_MM)
    st = link.status()
    assert st.stopped and st.output == st.target and not st.moving

    st = link.level()                                           # default: the safe height
    assert st.target == (SPEC["safety"]["safe_height"],) * 10 and not st.stopped


def test_out_of_stroke_heights_are_clamped_and_reported(board, link):
    # Rows Ja = 1, 2, 3 at -10, 100, 110 mm: a row tilt, flat before and after clamping.
    cmd = P.separable_heights([0, 0, 0, 0], [-10.0, 100.0, 110.0])
    st = link.set_heights(cmd)
    assert st.target == (0, 0) + (1000,) * 8
    low, high = st.limits_hit()
    assert low == [0, 1] and high == [6, 7, 8, 9]
    board.hold(link, 50.0 / SLEW + LATENCY + FRAME)
    state = board.state()
    np.testing.assert_allclose(state.position_mm, [0, 0] + [100] * 8, atol=PULSE_STEP_MM)
    assert state.min_pulse_us.min() >= 1000 - PULSE_STEP_US and state.max_pulse_us.max() <= 2000 + PULSE_STEP_US

    st = link.level(150.0)
    assert st.target == (1000,) * 10 and st.limits_hit() == ([], list(range(10)))
    st = link.level(-3.0)
    assert st.target == (0,) * 10 and st.limits_hit() == (list(range(10)), [])


def test_non_flat_frame_is_rejected_and_nothing_moves(board, link):
    good = P.separable_heights([0, 5, 10, 15], [0, 0, 0]) + 50.0
    link.set_heights(good)
    board.hold(link, 15.0 / SLEW + LATENCY + FRAME)
    before = board.state()
    bad = good.copy()
    bad[7] += 1.5                                # node (2,3): corner of cells C(1,2) and C(2,2)
    expected_cell = P.check_heights(P.mm_to_fixed(bad))[3]
    assert SPEC.cells[expected_cell] == (1, 2)      # the first cell (row-major) it breaks
    board.reset_stats()
    with pytest.raises(BoardRejected) as err:
        link.set_heights(bad)
    assert err.value.reject.reason_name == "NOT_FLAT" and err.value.reject.detail == expected_cell
    board.hold(link, 0.5)
    after = board.state()
    np.testing.assert_allclose(after.position_mm, before.position_mm, atol=PULSE_STEP_MM)
    np.testing.assert_allclose(after.max_position_mm - after.min_position_mm, 0, atol=PULSE_STEP_MM)
    st = link.status()
    np.testing.assert_array_equal(st.target, P.mm_to_fixed(good))
    assert st.rejected_by_reason["NOT_FLAT"] == 1 and sum(st.rejected) == 1


def test_watchdog_levels_the_surface_after_the_link_goes_silent(board, link):
    target = P.separable_heights([0, 3, 6, 9], [0, 1, 2]) + 45.0    # within 6 mm of the safe level
    link.set_heights(target)
    t_last = board.time()                                    # last valid frame (reply received)
    board.run(WATCHDOG - 0.06)                               # silent, still inside the timeout
    np.testing.assert_allclose(pulse_mm(board.state()), target, atol=PULSE_STEP_MM)
    board.run(0.06 + 0.02 + LATENCY + 0.06)                  # past the timeout (+1 frame), +latency: levelling
    moved = np.abs(pulse_mm(board.state()) - target)
    assert moved.max() > 0.5
    board.run(10.0 / SLEW + LATENCY + FRAME)
    state = board.state()
    np.testing.assert_allclose(state.position_mm, SAFE_MM, atol=PULSE_STEP_MM)
    assert state.t - t_last > WATCHDOG
    st = link.status()
    assert st.watchdog_trips == 1 and st.target == (SPEC["safety"]["safe_height"],) * 10
    # A live link is not tripped: 2 s of keep-alive pings at 5 Hz, no second trip.
    link.set_heights(target)
    board.hold(link, 2.0)
    assert link.status().watchdog_trips == 1
    np.testing.assert_allclose(board.positions(), target, atol=PULSE_STEP_MM)


def test_lost_frames_are_counted_not_gap_events(board, link):
    link.status()
    link._seq = (link._seq + 5) & 0xFF           # as if five frames were lost on the way
    st = link.status()
    link._seq = (link._seq + 250) & 0xFF         # 250 more, the seq wrapping past 255
    st = link.status()
    assert st.frames_lost == 255 and st.frames_ok == 4 and st.duplicates == 0
