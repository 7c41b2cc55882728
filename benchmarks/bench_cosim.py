"""Benchmark (run by hand, not a test): co-simulation vs in-process cost for scenario A, and
how the cost per simulated second grows with the grid and the number of objects.

    .venv/bin/python benchmarks/bench_cosim.py [--quick]

Prints, for scenario A (SI) over 300 s with ideal and with lagging actuators: co-simulation
wall time, in-process wall time, their ratio and the real-time factor; the convergence time
against a run at a ten times finer plant step; and cost per simulated second for S(5,6)/20,
S(20,20)/200 and S(100,100)/1000 objects (in-process and FMU), with cost / (nodes + objects).
Everything in one run, so the ratios are comparable on a shared machine.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from orchestrator import system  # noqa: E402
from orchestrator.scenario import load, validate  # noqa: E402


def timed(sc, mode, paths=None, seed=0):
    r = system.run(sc, seed=seed, mode=mode, fmu_paths=paths, record_z=False)
    return r


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="shorter runs (60 s simulated)")
    a = ap.parse_args()
    stop = 60.0 if a.quick else 300.0
    tmp = Path(tempfile.mkdtemp(prefix="msurf_bench_"))
    base = load("paper_grid_si")
    paths = system.build_fmus(base, tmp / "A")
    print(f"Scenario A (SI), {stop:g} s simulated, seed 0, 11 Hz control")
    print(f"{'case':<28}{'cosim s':>9}{'inproc s':>10}{'ratio':>7}{'RTF cosim':>11}{'conv s':>9}{'conv fine':>10}{'diff %':>8}")
    for label, over in (("ideal actuators", {"actuators.tau": 0.0, "run.plant_substeps": 1}),
                        ("lag tau=0.1 s, 5 substeps", {"actuators.tau": 0.1, "run.plant_substeps": 5})):
        sc = base.with_overrides({**over, "run.stop_time": stop, "controller.law": "funnel"})
        rc = timed(sc, "fmu", paths)
        ri = timed(sc, "inprocess")
        fine = base.with_overrides({**over, "run.stop_time": stop, "controller.law": "funnel",
                                    "run.plant_substeps": over["run.plant_substeps"] * 10})
        rf = timed(fine, "inprocess")
        c, cf = rc.metrics.convergence_time_s, rf.metrics.convergence_time_s
        diff = 100 * abs(c - cf) / cf if (c is not None and cf) else float("nan")
        print(f"{label:<28}{rc.wall_time:>9.2f}{ri.wall_time:>10.2f}{rc.wall_time / ri.wall_time:>7.2f}"
              f"{stop / rc.wall_time:>11.0f}{c if c is not None else float('nan'):>9.2f}"
              f"{cf if cf is not None else float('nan'):>10.2f}{diff:>8.2f}")
    print("\nGrowth of cost per simulated second (funnel law, ideal actuators, plant at 11 Hz):")
    print(f"{'structure':<20}{'nodes+obj':>10}{'inproc ms/s':>12}{'cosim ms/s':>12}{'ratio':>7}"
          f"{'us/(node+obj)/s':>17}{'FMU setup s':>13}")
    for n, m, K, T in ((5, 6, 20, 60.0), (20, 20, 200, 30.0), (100, 100, 1000, 10.0)):
        sc = validate({"name": f"S{n}x{m}", "surface": {"cols": n, "rows": m, "W": 2.0, "L": 2.0, "stroke": 1.0},
                       "objects": {"count": K, "layout": "random"},
                       "controller": {"reference": [max(1, n // 2), 1], "law": "funnel"},
                       "run": {"stop_time": T}})
        p = system.build_fmus(sc, tmp / f"S{n}x{m}")
        ri = timed(sc, "inprocess")
        rc = timed(sc, "fmu", p)
        size = (n + 1) * (m + 1) + K
        print(f"S({n},{m})/{K:<10}{size:>10}{1e3 * ri.wall_time / T:>12.2f}{1e3 * rc.wall_time / T:>12.2f}"
              f"{rc.wall_time / ri.wall_time:>7.2f}{1e6 * ri.wall_time / T / size:>17.2f}"
              f"{rc.extra['setup_time_s']:>13.2f}")
    print("(stepping only; the FMU set-up, pythonfmu declaring every variable, is listed apart)")


if __name__ == "__main__":
    main()
