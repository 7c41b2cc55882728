"""Sweep throughput and per-run overhead: the process pool, a Dask LocalCluster, and a localhost
`dask scheduler` with separate `dask worker` processes, on the same number of cores.

One run: ``--runs`` short FMU co-simulations (default 2,000, a 2 x 2 surface with 3 objects) and
``--long-runs`` of at least 1 s through each backend, each into a fresh results store. Printed per
backend: runs/s, the run's own time (worker-side, FMU set-up included) and CPU time, the overhead
per run (worker time not spent in a run: scheduling, transfers, storing, idling) and its share of
the run time; then the ratios to the pool, and the load average before and after.
Run: .venv/bin/python benchmarks/bench_sweeps.py (under the machine's heavy-job lock if shared).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator import system  # noqa: E402
from orchestrator.distributed import Runner  # noqa: E402
from orchestrator.scenario import load  # noqa: E402

BIN = Path(sys.executable).parent


class LocalhostDask:
    """`dask scheduler` + ``n`` single-thread `dask worker` processes on 127.0.0.1, ephemeral
    ports, each in its own process group (killed on exit), in this session."""

    def __init__(self, n: int, tmp: Path, saturation: float = 1.1):
        self.n, self.tmp, self.procs, self.saturation = n, tmp, [], saturation

    def __enter__(self) -> str:
        from distributed import Client

        self.tmp.mkdir(parents=True, exist_ok=True)
        f = self.tmp / "scheduler.json"
        log = open(self.tmp / "dask.log", "w")
        # own process group (for killpg) but this session: with the kernel's autogroup
        # scheduling a new session would get its own CPU share, unfair to the other backends
        kw = dict(process_group=0, stdout=subprocess.DEVNULL, stderr=log,
                  env={**os.environ, "DASK_DISTRIBUTED__SCHEDULER__WORKER_SATURATION": str(self.saturation),
                       "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False"})
        try:
            self.procs.append(subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1",
                                                "--port", "0", "--dashboard-address", "127.0.0.1:0",
                                                "--scheduler-file", str(f)], **kw))
            t0 = time.monotonic()
            while not f.exists():
                if time.monotonic() - t0 > 60:
                    raise RuntimeError("dask scheduler did not start")
                time.sleep(0.1)
            for i in range(self.n):
                self.procs.append(subprocess.Popen(
                    [str(BIN / "dask"), "worker", "--scheduler-file", str(f), "--host", "127.0.0.1",
                     "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
                     "--local-directory", str(self.tmp / f"w{i}")], **kw))
            self.address = json.loads(f.read_text())["address"]
            with Client(self.address, timeout="30s") as c:
                c.wait_for_workers(self.n, timeout=120)
            return self.address
        except BaseException:
            self.__exit__()
            raise

    def __exit__(self, *exc):
        for p in self.procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()


def measure(name, runner, tasks) -> dict:
    t0 = time.perf_counter()
    runner(tasks, f"{name}")
    total = time.perf_counter() - t0
    st = runner.stats
    rows = list(runner.store.rows().values())
    bad = [r["error"] for r in rows if r["status"] != "ok"]
    assert len(rows) == len(tasks) and not bad, f"{name}: {len(bad)} failed, e.g. {bad[:1]}"
    own = sum(r["task_time_s"] for r in rows) / len(rows)
    cpu = sum(r["task_cpu_s"] for r in rows) / len(rows)
    phase = st["t_last_stored"] - st["t_first_submit"]
    w = st["workers"]
    over = (phase * w - own * len(rows)) / len(rows)
    return {"backend": name, "runs": len(rows), "workers": w, "total_s": total, "phase_s": phase,
            "rate": len(rows) / phase, "own_s": own, "cpu_s": cpu, "over_s": over, "share": over / own}


def run_all(sc, paths, n, workers, tmp: Path, tag: str, saturation: float, backends) -> list[dict]:
    tasks = [(sc, s, "fmu", paths) for s in range(n)]
    out = []
    if "pool" in backends:
        out.append(measure(f"pool {tag}", Runner(tmp / f"pool_{tag}", workers=workers), tasks))
    if "local" in backends:
        out.append(measure(f"LocalCluster {tag}", Runner(tmp / f"lc_{tag}", cluster="local",
                                                         workers=workers, saturation=saturation), tasks))
    if "external" in backends:
        with LocalhostDask(workers, tmp / f"dask_{tag}", saturation) as address:
            out.append(measure(f"scheduler+{workers} workers {tag}", Runner(tmp / f"ext_{tag}", cluster=address),
                               tasks))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=2000, help="short runs per backend")
    p.add_argument("--stop-time", type=float, default=5.0, help="simulated seconds of a short run")
    p.add_argument("--long-runs", type=int, default=20, help="runs of about 1 s per backend (0: none)")
    p.add_argument("--long-stop-time", type=float, default=300.0, help="simulated seconds of a long run")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--backends", default="pool,local,external", help="which backends, pool first")
    p.add_argument("--saturation", type=float, default=1.1,
                   help="Dask worker-saturation (1.1: Dask's default, a second task queued on each worker; "
                        "1.0: one at a time)")
    a = p.parse_args()
    load0 = os.getloadavg()
    base = load("paper_grid_si").with_overrides({
        "surface.cols": 2, "surface.rows": 2, "objects.count": 3, "controller.reference": [1, 1],
        "controller.law": "funnel"})
    with tempfile.TemporaryDirectory(prefix="bench_sweeps_") as d:
        tmp = Path(d)
        paths = system.build_fmus(base, tmp / "fmus")  # one build: law, lag and seed are parameters
        res = run_all(base.with_overrides({"run.stop_time": a.stop_time}), paths, a.runs, a.workers, tmp, "short", a.saturation,
                      a.backends.split(","))
        if a.long_runs:
            res += run_all(base.with_overrides({"run.stop_time": a.long_stop_time}), paths, a.long_runs,
                           a.workers, tmp, "long", a.saturation, a.backends.split(","))
    load1 = os.getloadavg()
    print(f"\n{os.cpu_count()} cores; load average (1, 5, 15 min) before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, "
          f"after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}; {a.workers} workers each, Dask worker-saturation "
          f"{a.saturation}; short runs {a.stop_time:g} s simulated, long {a.long_stop_time:g} s")
    print(f"{'backend':<34}{'runs':>6}{'runs/s':>9}{'own s':>8}{'cpu s':>8}{'overhead ms':>13}{'share':>8}"
          f"{'phase s':>9}{'total s':>9}{'rate/pool':>11}")
    pool = {}
    for r in res:
        tag = r["backend"].split()[-1]
        pool.setdefault(tag, r)
        print(f"{r['backend']:<34}{r['runs']:>6}{r['rate']:>9.2f}{r['own_s']:>8.3f}{r['cpu_s']:>8.3f}"
              f"{1000 * r['over_s']:>13.1f}"
              f"{100 * r['share']:>7.1f}%{r['phase_s']:>9.1f}{r['total_s']:>9.1f}"
              f"{r['rate'] / pool[tag]['rate']:>11.3f}")
    print("\nown s: mean worker-side time of one run (FMU set-up and stepping); cpu s: its CPU time; "
          "overhead: worker time per "
          "run not spent in a run;\nshare: overhead / own time; phase: first submit to last run stored; "
          "total: with cluster start-up and compaction.\nTargets: share <= 5 % for runs >= 1 s on Dask; "
          "rate/pool >= 0.90.")


if __name__ == "__main__":
    main()
