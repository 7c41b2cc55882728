"""Benchmark (run by hand, not a test): what a user of FMPy waits for with our FMUs, before and
after the FMI binary found its Python at run time (issue 17): load + instantiate of the three
scenario-A FMUs, and load + instantiate + 30 s of scenario A, in FMPy.

    .venv/bin/python benchmarks/bench_fmi_load.py [--before DIR] [--repeat 5]

``--before DIR`` names a checkout of an older commit (e.g. ``git archive 5e2f983 | tar -x -C
DIR``): its ``morphsurf ssp`` exports the "before" archive, run in the same way. Each timing
is a fresh Python process (so the binary's interpreter search, if any, is in it): the time of
``fmpy.simulate_ssp`` for 30 s of scenario A (funnel law, seed 0, Jacobi, every FMU at 1/11 s)
and, apart, the time of the three ``fmi2Instantiate`` calls alone (FMPy's FMU2Slave, the
archive extracted beforehand). Median and spread of --repeat processes, both archives
alternating in one invocation so that the ratio is comparable on a shared machine.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OVERRIDES = ["controller.law='funnel'", "run.stop_time=30.0", "run.method='jacobi'"]

CHILD = textwrap.dedent("""
    import sys, time, zipfile, tempfile, os
    t0 = time.perf_counter()
    import fmpy
    from fmpy.ssp.simulation import simulate_ssp
    from fmpy import read_model_description, extract
    from fmpy.fmi2 import FMU2Slave
    t_import = time.perf_counter() - t0
    archive, what = sys.argv[1], sys.argv[2]
    if what == "run":
        t0 = time.perf_counter()
        r = simulate_ssp(archive, stop_time=30.0, step_size=1 / 11)
        print("T", time.perf_counter() - t0, float(r["plant.obj[1].x"][-1]))
    else:
        d = tempfile.mkdtemp()
        with zipfile.ZipFile(archive) as z:
            z.extractall(d)
        total = 0.0
        for name in ("MorphsurfController", "MorphsurfActuators", "MorphsurfPlant"):
            p = os.path.join(d, "resources", name + ".fmu")
            md = read_model_description(p)
            u = extract(p)
            f = FMU2Slave(guid=md.guid, modelIdentifier=md.coSimulation.modelIdentifier, unzipDirectory=u,
                          instanceName=name)
            t0 = time.perf_counter()
            f.instantiate()
            total += time.perf_counter() - t0
        print("T", total, 0.0)
        os._exit(0)
""")


def export(checkout: Path, out: Path) -> Path:
    env = dict(os.environ, PYTHONPATH=str(checkout))
    cmd = [sys.executable, "-m", "orchestrator.cli.main", "ssp", "paper_grid_si", "--seed", "0",
           *sum((["--set", o] for o in OVERRIDES), []), "--out", str(out)]
    r = subprocess.run(cmd, cwd=checkout, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"export in {checkout} failed: {r.stderr.strip()[-500:]}")
    return out


def one(archive: Path, what: str) -> tuple[float, float]:
    r = subprocess.run([sys.executable, "-c", CHILD, str(archive), what], capture_output=True, text=True,
                       cwd=tempfile.gettempdir(), stdin=subprocess.DEVNULL)
    line = next((ln for ln in r.stdout.splitlines() if ln.startswith("T ")), None)
    if r.returncode != 0 or line is None:
        raise SystemExit(f"{archive} {what}: {(r.stderr or r.stdout).strip()[-800:]}")
    _, t, x = line.split()
    return float(t), float(x)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, help="checkout of the older commit to compare with")
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_load_") as tmp:
        archives = {"after": export(ROOT, Path(tmp) / "after.ssp")}
        if a.before:
            archives["before"] = export(a.before.resolve(), Path(tmp) / "before.ssp")
        times = {(k, w): [] for k in archives for w in ("instantiate", "run")}
        finals = {}
        for _ in range(a.repeat):
            for k, p in archives.items():
                for w in ("instantiate", "run"):
                    t, x = one(p, w)
                    times[(k, w)].append(t)
                    if w == "run":
                        finals.setdefault(k, x)
        print(f"load average {os.getloadavg()[0]:.2f}; {a.repeat} processes each; median (min-max)")
        for (k, w), ts in times.items():
            label = ("3 x fmi2Instantiate" if w == "instantiate"
                     else "simulate_ssp: load + instantiate + 30 s of scenario A")
            print(f"  {k:6s} {label:55s} {statistics.median(ts) * 1e3:9.1f} ms "
                  f"({min(ts) * 1e3:.1f}-{max(ts) * 1e3:.1f})")
        if "before" in archives:
            for w in ("instantiate", "run"):
                r = statistics.median(times[("after", w)]) / statistics.median(times[("before", w)])
                print(f"  after/before {w}: {r:.3f}")
            print(f"  obj[1].x at 30 s: before {finals['before']!r}, after {finals['after']!r}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
