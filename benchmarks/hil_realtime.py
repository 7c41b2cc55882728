"""The simulated rig in real time: prototype_t at its 11 Hz control and 7 Hz vision, paced to
the wall clock; prints the deadline overruns with their lateness histogram, the skips, the
worst lateness, the loop's priority and the machine load, optionally beside a load of its own.

    .venv/bin/python benchmarks/hil_realtime.py [--seconds 30] [--fmu] [--nice -10]
        [--busy 10 | --mixed 10] [--warmup 30] [--no-priority]

``--busy N`` runs N busy-loop processes beside it; ``--mixed N`` N processes of a mixed load
(busy loops, numpy memory streams, processes started one after another as a test suite or an
install does, disk writes with fsync, a half-busy process), the kinds cycled in that order.
The load processes are this script's children, ended by their pids at the end. Run it under
the heavy-job lock (``flock /tmp/morphsurf-heavy.lock ...``) on a shared machine.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from orchestrator.hil.system import HilOptions, run_hil
from orchestrator.scenarios import system
from orchestrator.scenarios.schema import load

#: the kinds of the mixed load, as Python one-liners (``{dir}``: a scratch folder of its own)
LOADS = {
    "busy": "while True: pass",
    "memory": "import numpy as np\na = np.ones(8_000_000)\nwhile True: b = a.copy(); a += 1e-9",
    "spawn": "import subprocess, sys\nwhile True: subprocess.run([sys.executable, '-c', 'import numpy, json, email'])",
    "disk": ("import os\np = os.path.join({dir!r}, 'f')\nb = os.urandom(4 << 20)\nwhile True:\n"
             "    with open(p, 'wb') as f: f.write(b); f.flush(); os.fsync(f.fileno())\n    os.unlink(p)"),
    "bursty": ("import time\nwhile True:\n    t = time.perf_counter()\n    while time.perf_counter() - t < 0.03: pass\n"
               "    time.sleep(0.03)"),
}


def start_load(n: int, mixed: bool, scratch: str) -> list[subprocess.Popen]:
    kinds = list(LOADS) if mixed else ["busy"]
    procs = []
    for k in range(n):
        kind = kinds[k % len(kinds)]
        d = os.path.join(scratch, f"load{k}")
        os.makedirs(d, exist_ok=True)
        procs.append(subprocess.Popen([sys.executable, "-c", LOADS[kind].format(dir=d)],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      start_new_session=True))
    return procs


def stop_load(procs: list[subprocess.Popen]) -> None:
    for p in procs:   # each by its own process group (the spawners' children too)
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    for p in procs:
        p.wait()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--fmu", action="store_true", help="controller FMU (default: in-process block)")
    ap.add_argument("--nice", type=int, default=0,
                    help="change this process's niceness first (negative needs root): a HIL loop "
                         "on a shared machine competes with every other job")
    ap.add_argument("--busy", type=int, default=0, help="busy-loop processes beside the run")
    ap.add_argument("--mixed", type=int, default=0, help="processes of a mixed load beside the run")
    ap.add_argument("--warmup", type=float, default=30.0,
                    help="seconds the load runs before the run starts (the 1-min load average rises)")
    ap.add_argument("--no-priority", action="store_true",
                    help="run the loop at normal priority (the real-time scheduling off, for comparison)")
    a = ap.parse_args()
    if a.nice:
        os.nice(a.nice)
    sc = load("prototype_t").with_overrides({"run.stop_time": a.seconds})
    with tempfile.TemporaryDirectory() as d:
        paths = system.build_fmus(sc, Path(d) / "fmus") if a.fmu else None
        procs = start_load(a.busy or a.mixed, bool(a.mixed), d)
        try:
            if procs:
                time.sleep(a.warmup)   # the 1-min load average shows them
            load0 = os.getloadavg()
            r = run_hil(sc, HilOptions(realtime=True, controller="fmu" if a.fmu else "inprocess",
                                       fmu_paths=paths, realtime_priority=not a.no_priority),
                        out_dir=Path(d) / "run")
            load1 = os.getloadavg()
        finally:
            stop_load(procs)
    p = r.extra["pacing"]
    beside = (f"beside {a.busy} busy-loop processes" if a.busy else
              f"under a mixed load of {a.mixed} processes ({', '.join(list(LOADS)[:a.mixed])})" if a.mixed
              else "without a load of its own")
    print(f"prototype_t on the simulated rig, real time, {a.seconds:g} s {beside}: 11 Hz control, 7 Hz vision, "
          f"base tick {1e3 * p['period_s']:.2f} ms ({'FMU' if a.fmu else 'in-process'} controller, "
          f"niceness {os.nice(0)}, vision perspective)")
    print(f"scheduling: {r.extra['realtime']}")
    print(f"load average (1, 5, 15 min) before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, "
          f"after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f} on {os.cpu_count()} cores")
    print(f"status {r.status}; delivered {r.metrics.delivered}; wall {r.wall_time:.2f} s")
    print(f"ticks {p['ticks']}, overruns {p['overruns']} ({100 * p['overrun_share']:.2f} %), "
          f"skips {p['skips']} (slip {1e3 * p['slip_s']:.1f} ms), max lateness {1e3 * p['max_lateness_s']:.1f} ms, "
          f"longest tick {1e3 * p['max_work_s']:.1f} ms")
    print("lateness (periods) : ticks")
    for k, v in p["lateness_histogram_periods"].items():
        print(f"  {k:>10} : {v}")
    link = r.extra["link"]
    print(f"link: {link['requests']} requests, {link['timeouts']} timeouts, {link['retries']} retries; "
          f"camera frames {r.extra['rig']['frames']}, watchdog trips "
          f"{sum(e['event'] == 'watchdog_trip' for e in r.extra['events'])}")


if __name__ == "__main__":
    main()
