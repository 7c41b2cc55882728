"""Fixtures for the hardware tests: the firmware and harness built once, one SimBoard per test."""
from __future__ import annotations

import numpy as np
import pytest

from hardware.build import build
from hardware.link import SerialLink
from hardware.simboard import SimBoard

KEEPALIVE_S = 0.2  # well inside the firmware watchdog (500 ms)


@pytest.fixture(scope="session")
def artifacts():
    return build()


@pytest.fixture
def board(artifacts, tmp_path):
    """A fresh simulated board in stepped time, its pty also linked under this test's tmp dir."""
    with SimBoard(link=tmp_path / "uno.pty") as b:
        yield b


@pytest.fixture
def link(board):
    with SerialLink(board.port, timeout=2.0) as lk:
        yield lk


def hold(board: SimBoard, link: SerialLink, duration: float, period: float = KEEPALIVE_S,
         sample=None) -> float:
    """Advance simulated time by ``duration``, pinging every ``period`` to feed the watchdog.

    ``sample(state)`` is called after every step. Returns the simulated time at the end.
    """
    end = board.time() + duration
    while True:
        now = board.time()
        if now >= end - 1e-9:
            return now
        board.run(min(period, end - now))
        if sample is not None:
            sample(board.state())
        if board.time() < end - 1e-9:
            link.ping()


def flat_heights(zc, zr) -> np.ndarray:
    """Separable (flat-cell) heights z = zc(Ia) + zr(Ja) in the spec's actuator order, mm."""
    from hardware.protocol import SPEC
    return np.array([zc[ia - 1] + zr[ja - 1] for ia, ja in SPEC.actuators], dtype=float)
