"""Command round trip (frame out, status back) through the simulated board.

The real firmware runs in simavr behind a pty; pyserial sends SET_HEIGHTS and waits for the
STATUS reply (and PING/PONG). Paced to real time the UART costs what a real 115200-baud line
costs, so the median is compared with that physical floor; unpaced shows the harness overhead.
Run: .venv/bin/python benchmarks/bench_serial_roundtrip.py [-n 300]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hardware import protocol as P  # noqa: E402
from hardware.link import SerialLink  # noqa: E402
from hardware.simboard import SimBoard  # noqa: E402

BAUD = P.SPEC["protocol"]["baudrate"]
BITS_PER_BYTE = 10  # 8N1


def wire_bytes(msg, reply) -> int:
    return len(P.encode(msg, 1)) + len(P.encode(reply, 1))


def measure(link: SerialLink, n: int) -> dict[str, np.ndarray]:
    poses = [P.separable_heights([0, 1, 2, 3], [0, 1, 2]) + 45.0,
             P.separable_heights([3, 2, 1, 0], [2, 1, 0]) + 45.0]
    out = {"SET_HEIGHTS->STATUS": [], "PING->PONG": []}
    for i in range(n):
        t0 = time.perf_counter()
        link.set_heights(poses[i % 2])
        t1 = time.perf_counter()
        link.ping()
        t2 = time.perf_counter()
        out["SET_HEIGHTS->STATUS"].append(t1 - t0)
        out["PING->PONG"].append(t2 - t1)
    return {k: np.array(v) * 1e3 for k, v in out.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("-n", type=int, default=300, help="round trips per message and mode")
    args = ap.parse_args(argv)

    status = P.Status(0, 0, 0, 0, (500,) * 10, (500,) * 10, 0, 0, 1, (0,) * len(P.SPEC.reject), 0, 0, 0, 0)
    floors = {
        "SET_HEIGHTS->STATUS": wire_bytes(P.SetHeights((500,) * 10), status),
        "PING->PONG": wire_bytes(P.Ping(0x12345678), P.Pong(0x12345678, 0, 2, 2, 10, P.SPEC.hash, 1)),
    }
    print(f"simulated board, {BAUD} baud 8N1; floor = bytes on the wire x {BITS_PER_BYTE} bits / baud")
    print(f"{'mode':<22}{'exchange':<22}{'bytes':>6}{'floor ms':>10}{'median ms':>11}{'p95 ms':>9}")
    ok = True
    for mode, speed in (("paced, real time", 1.0), ("unpaced (stepped)", 0.0)):
        with SimBoard(speed=speed) as board, SerialLink(board.port, timeout=2.0) as link:
            measure(link, 10)  # warm-up
            res = measure(link, args.n)
            c = link.counters
        for name, ms in res.items():
            floor = floors[name] * BITS_PER_BYTE / BAUD * 1e3
            med, p95 = np.median(ms), np.percentile(ms, 95)
            print(f"{mode:<22}{name:<22}{floors[name]:>6}{floor:>10.2f}{med:>11.2f}{p95:>9.2f}")
            if speed == 1.0 and med < floor:
                ok = False  # faster than the line allows: the pacing would be broken
        if c.timeouts or c.corrupted or c.retries:
            ok = False
        print(f"{'':<22}link counters: timeouts={c.timeouts} corrupted={c.corrupted} retries={c.retries}")
    print("check:", "paced medians at or above the baud floor, no lost frames" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
