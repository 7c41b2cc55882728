"""Expected durations against measured ones (issue 30): compare, sweep and the main job.

    flock /tmp/morphsurf-heavy.lock .venv/bin/python benchmarks/bench_estimates.py --load 1
    flock /tmp/morphsurf-heavy.lock .venv/bin/python benchmarks/bench_estimates.py --load 4

Each command runs as a user runs it (``python -m orchestrator.cli.main``, output unbuffered,
stdout and stderr in one pipe, every line timestamped as it arrives). The estimate is parsed
from its "expected about ..." line; the measured duration is what that line estimates:

- compare, sweep: from the estimate line to the "N/N done" progress line (the runs);
- main: the runs, that is the layout-0 runs through the FMUs (each line's own "simulated in
  X s") plus each table's runs (from the scenario's last layout-0 line to its table); the whole
  command's wall time is printed beside it (plots and FMU builds come on top of the estimate).

``--load N`` makes the load itself: N - 1 busy-loop processes (the command is the N-th), started
``--warm`` s before the first command so that the 1-minute load average approaches it. Seeds
start at 5000 (no test uses them; the main job's layouts are always 0..--main-seeds-1, and
sweep's are 0..--seeds-1, which have no --first-seed). Prints, per command: the estimate, the
measured time, their ratio and the load averages before and after.

With ``--record`` it also runs the README's two big-compare figures, 30 runs of paper_grid on
the process pool and 12 on the LocalCluster (``--cluster``), and prints them in the form of
``orchestrator/sweeps/experiments.py`` ``MEASURED_RUNS`` (the record README and tests/test_readme.py
hold to).
"""
from __future__ import annotations

import argparse
import multiprocessing
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
UNITS = {"s": 1.0, "min": 60.0, "h": 3600.0}


def busy() -> None:
    while True:
        pass


def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def estimate_s(line: str) -> float:
    m = re.search(r"expected about ([\d.]+) (s|min|h)\b", line)
    return float(m.group(1)) * UNITS[m.group(2)]


def run(argv: list[str]) -> list[tuple[float, str]]:
    """The command's output lines, each with the time it arrived (perf_counter)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "MORPHSURF_PROGRESS": "1",
           "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.Popen([sys.executable, "-m", "orchestrator.cli.main", *argv], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    t0 = time.perf_counter()
    lines = [(0.0, "")]
    for line in p.stdout:
        lines.append((time.perf_counter() - t0, line.rstrip("\n")))
    if p.wait() != 0:
        sys.exit(f"{' '.join(argv)}: rc {p.returncode}\n" + "\n".join(x for _, x in lines[-20:]))
    lines.append((time.perf_counter() - t0, "(exit)"))
    return lines


def measure_runs(lines) -> tuple[float, float]:
    """(estimate, measured) of compare or sweep: estimate line to the last 'N/N done' line."""
    t_est, est = next((t, estimate_s(x)) for t, x in lines if x.startswith("expected about"))
    t_done = max(t for t, x in lines if re.search(r": (\d+)/\1 done", x))
    return est, t_done - t_est


def measure_main(lines) -> tuple[float, float]:
    """(estimate, measured runs) of the main job (see the module's docstring)."""
    est = next(estimate_s(x) for _, x in lines if x.startswith("expected about"))
    runs = 0.0
    for name in ("paper_grid", "paper_grid_si"):
        show = [(t, x) for t, x in lines if x.startswith(f"{name} [") and "layout 0 (FMUs)" in x]
        runs += sum(float(re.search(r"simulated in ([\d.]+) s", x).group(1)) for _, x in show)
        table = next(t for t, x in lines if x.startswith(f"{name} [") and "random layouts" in x)
        runs += table - show[-1][0]
    return est, runs


def bench(name: str, argv: list[str], main: bool = False) -> None:
    before = loadavg()
    with tempfile.TemporaryDirectory() as d:
        lines = run([*argv, "--out", str(Path(d) / "o")])
    after = loadavg()
    est, meas = (measure_main if main else measure_runs)(lines)
    line = next(x for _, x in lines if x.startswith("expected about"))
    print(f"{name:<34} estimate {est:6.1f} s  measured {meas:6.1f} s  ratio {est / meas:4.2f}  "
          f"(whole command {lines[-1][0]:.1f} s; load {before} -> {after})\n    {line}", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--load", type=int, default=1, help="target load: N-1 busy loops (default 1)")
    ap.add_argument("--warm", type=float, default=60.0, help="s of busy loops before the first command")
    ap.add_argument("--seeds", type=int, default=10, help="compare layouts per law (default 10)")
    ap.add_argument("--main-seeds", type=int, default=20, help="main job layouts per law (default 20; 0: skip)")
    ap.add_argument("--record", action="store_true", help="also the README's big-compare figures")
    ap.add_argument("--only", default="inprocess,fmu,sweep,main",
                    help="commands, comma-separated, of inprocess, fmu, sweep, main (default all)")
    a = ap.parse_args()
    only = a.only.split(",")
    if bad := set(only) - {"inprocess", "fmu", "sweep", "main"}:
        ap.error(f"--only: unknown {', '.join(sorted(bad))}")
    loops = [multiprocessing.Process(target=busy, daemon=True) for _ in range(max(0, a.load - 1))]
    for p in loops:
        p.start()
    try:
        print(f"{os.cpu_count()} cores, {len(loops)} busy loops, load {loadavg()}", flush=True)
        if loops:
            time.sleep(a.warm)
        s = str(a.seeds)
        if "inprocess" in only:
            bench(f"compare inprocess --seeds {s}", ["compare", "paper_grid_si", "--seeds", s,
                  "--first-seed", "5000", "--mode", "inprocess"])
        if "fmu" in only:
            bench(f"compare fmu --seeds {s}", ["compare", "paper_grid_si", "--seeds", s,
                  "--first-seed", "5100", "--mode", "fmu"])
        if "sweep" in only:
            bench("sweep 2 laws x 2 taus x 4 seeds", ["sweep", "paper_grid_si", "--taus", "0,0.3", "--laws",
                  "wave,funnel", "--seeds", "4", "--mode", "inprocess"])
        if a.main_seeds and "main" in only:
            bench(f"main --seeds {a.main_seeds}", ["main", "--seeds", str(a.main_seeds)], main=True)
        if a.record:
            bench("compare paper_grid --seeds 10 (pool)", ["compare", "paper_grid", "--seeds", "10",
                  "--first-seed", "5200"])
            bench("compare paper_grid --seeds 4 --cluster", ["compare", "paper_grid", "--seeds", "4",
                  "--first-seed", "5300", "--cluster"])
    finally:
        for p in loops:
            p.terminate()
    return 0


if __name__ == "__main__":
    sys.exit(main())
