"""Co-simulation cost of the same SSP archive in every host, one run each (run by hand).

    .venv/bin/python benchmarks/bench_hosts.py [--stop 30] [--sizes 5x6/20,20x20/200]

For each size: the scenario A archive (funnel law, single rate 1/11 s) runs in our master,
fmpy.simulate_ssp, ecospy, libcosimpy and the ecos CLI, each in a fresh process; it prints the
wall time of the stepping, the CPU time of the whole process, both relative to the in-process
run (the same cores without FMI) measured in the same invocation, and the largest deviation
of the object positions from our master's.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from orchestrator.scenarios import system  # noqa: E402
from orchestrator.scenarios.schema import load  # noqa: E402
from orchestrator.ssp.export import export_ssp  # noqa: E402
from orchestrator.ssp.hosts import HostError, run_host  # noqa: E402

HOSTS = ("morphsurf", "ecospy", "libcosimpy", "ecos", "fmpy")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stop", type=float, default=30.0, help="simulated seconds (default 30)")
    ap.add_argument("--sizes", default="5x6/20,20x20/200", help="COLSxROWS/OBJECTS,...")
    a = ap.parse_args()
    print(f"{os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f}; {a.stop:g} s simulated; "
          "funnel law, single rate 1/11 s")
    for size in a.sizes.split(","):
        grid, k = size.split("/")
        n, m = grid.split("x")
        over = [f"surface.cols={n}", f"surface.rows={m}", f"objects.count={k}",
                "controller.law='funnel'", f"run.stop_time={a.stop}", "run.method='jacobi'"]
        sc = load("paper_grid_si").with_overrides(over)
        names = [f"plant.obj[{i}].{f}" for f in "xy" for i in range(1, int(k) + 1)]
        with tempfile.TemporaryDirectory() as d:
            ssp = export_ssp(sc, Path(d) / "a.ssp", seed=0)
            c0 = time.process_time()
            r = system.run(sc, seed=0, mode="inprocess", record_z=False)
            inproc_cpu = time.process_time() - c0  # includes the (small) in-process set-up
            inproc = r.wall_time
            steps = round(a.stop * 11)
            print(f"\nS({n},{m})/{k}: {steps} steps; in-process stepping {inproc:.3f} s "
                  f"({1e3 * inproc / steps:.3f} ms/step), CPU {inproc_cpu:.3f} s")
            print(f"{'host':<12}{'wall s':>9}{'ms/step':>9}{'wall/inproc':>13}{'CPU s':>8}"
                  f"{'CPU/inproc':>12}{'process CPU s':>15}{'max |dx| m':>12}")
            ref = None
            for host in HOSTS:
                try:
                    h = run_host(host, ssp, names)
                except HostError as e:
                    print(f"{host:<12} failed: {e}")
                    continue
                if ref is None:
                    ref = h
                dev = np.nanmax(np.abs(h.values - ref.values))
                print(f"{host:<12}{h.wall_s:>9.3f}{1e3 * h.wall_s / steps:>9.3f}{h.wall_s / inproc:>13.2f}"
                      f"{h.cpu_s:>8.3f}{h.cpu_s / inproc_cpu:>12.2f}{h.process_cpu_s:>15.2f}{dev:>12.2g}")
    print("\nwall s, CPU s: the stepping only, every thread (the ecos CLI: the whole command, "
          "FMU loading included); process CPU s: the whole child process (interpreter start, FMU "
          "load, set-up, exit).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
