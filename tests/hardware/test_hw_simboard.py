"""The simulated board itself: the L12-I model, and reproducible stepped time."""
from __future__ import annotations

import numpy as np

from hardware import protocol as P
from hardware.link import SerialLink
from hardware.protocol import SPEC
from hardware.simboard import SimBoard

L12_SPEED = SPEC["actuator"]["speed"] / 10      # mm/s


def test_actuator_model_follows_the_pulse_at_its_own_speed(artifacts):
    """Actuators start at 0 mm; the firmware pulses the 50 mm safe level from power-up, a step
    the model must follow at 23 mm/s (the firmware's slew limit does not apply to power-up)."""
    with SimBoard(initial_mm=0.0) as board:
        board.run(0.02)                           # first complete pulse frame
        s0 = board.state()
        board.run(1.0)
        s1 = board.state()
        # Moving at exactly the model speed since the first pulse (each channel's first pulse
        # ends within the first frame, so the start is known to one frame).
        travelled = s1.position_mm - s0.position_mm
        np.testing.assert_allclose(travelled, L12_SPEED * (s1.t - s0.t), atol=0.02)
        board.run(2.0)
        np.testing.assert_allclose(board.positions(), 50.0, atol=0.1)


def _scripted_run() -> tuple[float, np.ndarray, np.ndarray, tuple]:
    with SimBoard() as board, SerialLink(board.port, timeout=2.0, seed=7) as link:
        link.set_heights(P.separable_heights([0, 4, 8, 12], [0, 3, 6]) + 40.0)
        board.hold(link, 0.45, period=0.15)
        link.stop()
        board.run(0.1)
        st = board.state()
        return st.t, st.position_mm, st.pulse_us, link.status().output


def test_stepped_time_makes_runs_reproducible(artifacts):
    """Two runs of the same script (same bytes: seeded PING nonces) agree exactly: time,
    positions and pulses to the cycle, whatever the load on the machine."""
    a, b = _scripted_run(), _scripted_run()
    assert a[0] == b[0]
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
    assert a[3] == b[3]
