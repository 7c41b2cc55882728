"""The simulated rig in real time: prototype_t at its 11 Hz control and 7 Hz vision, paced to
the wall clock; prints the deadline overruns with their lateness histogram and the machine load.

    .venv/bin/python benchmarks/hil_realtime.py [--seconds 30] [--fmu] [--nice -10]
"""
from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

from orchestrator.hil.system import HilOptions, run_hil
from orchestrator.scenarios import system
from orchestrator.scenarios.schema import load


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--fmu", action="store_true", help="controller FMU (default: in-process block)")
    ap.add_argument("--nice", type=int, default=0,
                    help="change this process's niceness first (negative needs root): a HIL loop "
                         "on a shared machine competes with every other job")
    a = ap.parse_args()
    if a.nice:
        os.nice(a.nice)
    sc = load("prototype_t").with_overrides({"run.stop_time": a.seconds})
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as d:
        paths = system.build_fmus(sc, Path(d) / "fmus") if a.fmu else None
        r = run_hil(sc, HilOptions(realtime=True, controller="fmu" if a.fmu else "inprocess",
                                   fmu_paths=paths), out_dir=Path(d) / "run")
    load1 = os.getloadavg()
    p = r.extra["pacing"]
    print(f"prototype_t on the simulated rig, real time, {a.seconds:g} s: 11 Hz control, 7 Hz vision, "
          f"base tick {1e3 * p['period_s']:.2f} ms ({'FMU' if a.fmu else 'in-process'} controller, "
          f"niceness {os.nice(0)}, vision perspective)")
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
