"""Watchdog trip time of the real firmware in simavr, measured on the wire.

For each phase of the feeding frame within the firmware's 20 ms control tick, bisect the silence
(from the last byte of the feeding frame to the last byte of a probing GET_STATUS) at which the
probe first finds ``watchdog_trips`` incremented. Stepped simulated time: the figures do not
depend on the machine's load. Run: .venv/bin/python benchmarks/bench_watchdog_trip.py
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hardware.link import SerialLink  # noqa: E402
from hardware.protocol import SPEC  # noqa: E402
from hardware.simboard import SimBoard  # noqa: E402

FRAME = SPEC["actuator"]["frame_us"] * 1e-6


def probe(board: SimBoard, link: SerialLink, phase: float, silence: float) -> tuple[float, bool]:
    """Feed at ``phase`` (s) of the 20 ms grid, stay silent ``silence`` s, probe.
    Returns (measured silence, tripped)."""
    now = board.time()
    board.run((phase - now) % FRAME + FRAME)
    before = link.status().watchdog_trips
    t_feed = board.last_rx_time()
    board.run(t_feed + silence - board.time())
    after = link.status().watchdog_trips
    return board.last_rx_time() - t_feed, after > before


def trip_time(board, link, phase: float, lo: float = 0.40, hi: float = 0.60, tol: float = 2.5e-4) -> float:
    """Smallest silence (s) that trips the watchdog for a feed at ``phase``."""
    hi_meas = None
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        meas, tripped = probe(board, link, phase, mid)
        if tripped:
            hi, hi_meas = mid, meas
        else:
            lo = mid
    return hi_meas if hi_meas is not None else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--phases", type=int, default=10, help="feed phases across one 20 ms tick")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    with SimBoard() as board, SerialLink(board.port, timeout=2.0, seed=1) as link:
        phases = np.arange(args.phases) * FRAME / args.phases
        trips = np.array([trip_time(board, link, p) for p in phases])
    spec = SPEC["safety"]["watchdog_ms"] * 1e-3
    print(f"watchdog specified {spec * 1e3:.0f} ms; firmware {SPEC['firmware']['version_major']}."
          f"{SPEC['firmware']['version_minor']}, {args.phases} feed phases over one {FRAME * 1e3:.0f} ms tick")
    for p, t in zip(phases, trips):
        print(f"  phase {p * 1e3:5.1f} ms: trips after {t * 1e3:7.2f} ms of silence")
    print(f"trip time min {trips.min() * 1e3:.2f} ms, max {trips.max() * 1e3:.2f} ms "
          f"(min/spec = {trips.min() / spec:.3f}); wall {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
