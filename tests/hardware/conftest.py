"""Fixtures for the hardware tests: the firmware and harness built once, one SimBoard per test."""
from __future__ import annotations

import pytest

from hardware.build import build
from hardware.link import SerialLink
from hardware.simboard import SimBoard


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
