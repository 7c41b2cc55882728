"""How far FMPy's own SSP runner (``fmpy.simulate_ssp``) ends from every other host on an archive
of ``morphsurf ssp``, and why: the figures of docs/hosts.md, "FMPy's SSP runner".

    python benchmarks/fmpy_ssp_gap.py [--stop 60] [--seed 0] [--law wave]

Exports scenario A (paper_grid_si, Jacobi coupling, the law given) and runs the archive in
``simulate_ssp``, in the FMPy master of docs/examples/fmpy_cosim.py and in our master reading the
SSD, each in a process of its own. Prints, in metres over all objects: the largest difference
from our master at any tick and at the end, (a) for FMPy's runner with its rows read as the
outputs after each step (the tick they hold), (b) for its rows read by their own time label
(the step's start), and (c) for the example master. Load average before and after.
"""
from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator.cli.main import main as cli  # noqa: E402
from orchestrator.ssp.hosts import run_host  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stop", type=float, default=60.0, help="stop time, s (default 60)")
    ap.add_argument("--seed", type=int, default=0, help="layout seed (default 0)")
    ap.add_argument("--law", default="wave", help="controller law (default wave, scenario A's)")
    a = ap.parse_args()
    print(f"load average before: {Path('/proc/loadavg').read_text().split()[:3]}")
    with tempfile.TemporaryDirectory(prefix="msurf_gap_") as d:
        ssp = Path(d) / "a.ssp"
        assert cli(["ssp", "paper_grid_si", "--seed", str(a.seed), "--controller", a.law,
                    "--set", "run.method='jacobi'", "--set", f"run.stop_time={a.stop!r}", "--out", str(ssp)]) == 0
        K = 20
        names = [f"plant.obj[{k}].{f}" for f in "xy" for k in range(1, K + 1)]
        ours = run_host("morphsurf", ssp, names).values
        fmpy = run_host("fmpy", ssp, names).values  # row k: FMPy's row k - 1 (the outputs after its step)
        out = Path(d) / "ex.csv"
        subprocess.run([sys.executable, str(ROOT / "docs" / "examples" / "fmpy_cosim.py"), str(ssp),
                        "--out", str(out)], check=True, capture_output=True, cwd=d)
        rows = list(csv.reader(out.open()))
        ex = np.array([[float(v) for v in r] for r in rows[1:]])[:, [rows[0].index(n) for n in names]]

    def gap(x):
        dx = np.abs(x[1:] - ours[1:])
        dx = dx[~np.isnan(dx).any(axis=1)]  # the rows both hold
        return float(dx.max()), float(dx[-1].max())

    n = len(ours) - 1
    by_label = np.full_like(fmpy, np.nan)
    by_label[:n] = fmpy[1:]  # a reader who takes FMPy's time column at its word: row at t_k holds t_(k+1)
    print(f"paper_grid_si, law {a.law}, seed {a.seed}, {n} steps to {a.stop:g} s, Jacobi, 20 objects:")
    for label, x in (("simulate_ssp, rows as the tick they hold", fmpy),
                     ("simulate_ssp, rows by their time label  ", by_label),
                     ("docs/examples/fmpy_cosim.py            ", ex)):
        worst, end = gap(x)
        print(f"  {label}: largest {worst:.3g} m, at the end {end:.3g} m")
    print(f"load average after: {Path('/proc/loadavg').read_text().split()[:3]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
