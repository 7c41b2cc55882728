"""Sweep throughput and per-run overhead: the process pool, a Dask LocalCluster, and a localhost
`dask scheduler` with separate `dask worker` processes, on the same number of cores.

One run: ``--runs`` short FMU co-simulations (default 2,000, a 2 x 2 surface with 3 objects) and
``--long-runs`` (default 100) of at least 1 s through each backend in turn, each into a fresh
results store, ``--rounds`` times (the backends interleaved). Printed per backend and round:
runs/s, the run's own time (worker-side, FMU set-up included) and CPU time, the overhead per run
(worker time not spent in a run: scheduling, transfers, storing, idling) and its share of the run
time, the ratio of its rate to the same round's pool, and the 1-minute load average before and
after that sweep; with several rounds, the median and range of each ratio and share; the load
average before and after the whole run.
Run: .venv/bin/python benchmarks/bench_sweeps.py (under the machine's heavy-job lock if shared).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator.scenarios import system  # noqa: E402
from orchestrator.scenarios.schema import load  # noqa: E402
from orchestrator.sweeps.localdask import dask_env  # noqa: E402
from orchestrator.sweeps.runner import Runner  # noqa: E402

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
        # the settings docs/sweeps.md recommends for scheduler and worker processes started by hand
        kw = dict(process_group=0, stdout=subprocess.DEVNULL, stderr=log,
                  env={**os.environ, **dask_env(),
                       "DASK_DISTRIBUTED__SCHEDULER__WORKER_SATURATION": str(self.saturation)})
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


class CpuAccount:
    """CPU seconds of this process and every process under it (pool, worker and run processes, the
    localhost scheduler and its workers) since the account was opened: read again each time the
    runner writes runs to the store, so the last reading is at the last write, before the pool or
    the cluster shuts down. Start-up is included, the close is not."""

    def __init__(self):
        self.cpu, self.base = {}, {}
        self.read()
        self.base, self.total = dict(self.cpu), 0.0  # this process's CPU so far is not the sweep's

    def read(self, rows=None) -> None:
        me = psutil.Process()
        for p in [me, *me.children(recursive=True)]:
            try:
                t = p.cpu_times()
                self.cpu[(p.pid, p.create_time())] = t.user + t.system
            except psutil.Error:
                pass
        self.total = sum(c - self.base.get(k, 0.0) for k, c in self.cpu.items())


def measure(name, backend, tasks) -> dict:
    """Run ``tasks`` through the runner that the context manager ``backend`` gives, with the CPU
    of every process involved from before ``backend`` starts (a localhost scheduler and its
    workers) to the last write."""
    load0 = os.getloadavg()[0]
    acc = CpuAccount()
    with backend as runner:
        runner.on_stored = acc.read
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
            "rate": len(rows) / phase, "own_s": own, "cpu_s": cpu, "over_s": over, "share": over / own,
            "load": (load0, os.getloadavg()[0]), "all_cpu_s": acc.total / len(rows)}


BACKENDS = {"pool": "pool", "local": "LocalCluster", "external": "scheduler+{} workers"}


@contextlib.contextmanager
def localhost_runner(workers: int, tmp: Path, store: Path, saturation: float):
    with LocalhostDask(workers, tmp, saturation) as address:
        yield Runner(store, cluster=address)


def run_all(sc, paths, n, workers, tmp: Path, tag: str, saturation: float, backends):
    """The measures of one sweep of ``n`` runs through each backend in turn, each into a fresh
    store under ``tmp``, as each finishes."""
    tasks = [(sc, s, "fmu", paths) for s in range(n)]
    for b in backends:
        name = f"{BACKENDS[b].format(workers)} {tag}"
        if b == "pool":
            backend = contextlib.nullcontext(Runner(tmp / f"pool_{tag}", workers=workers))
        elif b == "local":
            backend = contextlib.nullcontext(Runner(tmp / f"lc_{tag}", cluster="local", workers=workers,
                                                    saturation=saturation))
        else:
            backend = localhost_runner(workers, tmp / f"dask_{tag}", tmp / f"ext_{tag}", saturation)
        yield measure(name, backend, tasks)


def idle_cores(workers: int, seconds: float, settings: dict) -> dict:
    """CPU (cores) of an idle LocalCluster like the runner's, with ``settings`` on top of Dask's
    defaults: this process (scheduler, nannies, client) and each worker, over ``seconds``."""
    import dask
    from distributed import Client, LocalCluster

    with dask.config.set(settings):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0")
    try:
        with Client(cluster):
            time.sleep(2.0)  # the start-up's tail
            procs = [psutil.Process(), *psutil.Process().children(recursive=True)]
            spawned = ["spawn_main" in " ".join(p.cmdline()) for p in procs]  # the nannies' workers
            c0 = [sum(p.cpu_times()[:2]) for p in procs]
            t0 = time.perf_counter()
            time.sleep(seconds)
            c1 = [sum(p.cpu_times()[:2]) for p in procs]
            el = time.perf_counter() - t0
    finally:
        cluster.close()
    per = [(b - a) / el for a, b in zip(c0, c1)]
    return {"sweep process": per[0], "workers": [c for c, w in zip(per, spawned) if w],
            "other": sum(c for c, w in zip(per[1:], spawned[1:]) if not w), "total": sum(per)}


def main_idle(workers: int, seconds: float) -> None:
    from orchestrator.sweeps.localdask import DASK_SETTINGS

    load0 = os.getloadavg()
    print(f"an idle LocalCluster of {workers} workers, {seconds:g} s each; load average before "
          f"{load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")
    profile_off = {"distributed.worker.profile.enabled": False}
    for name, settings in (("Dask's defaults, profiler off", profile_off), ("DASK_SETTINGS", DASK_SETTINGS)):
        r = idle_cores(workers, seconds, settings)
        print(f"  {name:<32} {r['total']:.3f} cores: this process (scheduler, nannies, client) "
              f"{r['sweep process']:.3f}, workers {' '.join(f'{w:.3f}' for w in r['workers'])}, other "
              f"{r['other']:.3f}", flush=True)
    load1 = os.getloadavg()
    print(f"load average after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")


def median(xs):
    xs = sorted(xs)
    return (xs[(len(xs) - 1) // 2] + xs[len(xs) // 2]) / 2


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=2000, help="short runs per backend and round")
    p.add_argument("--stop-time", type=float, default=5.0, help="simulated seconds of a short run")
    p.add_argument("--long-runs", type=int, default=100,
                   help="runs of at least 1 s per backend and round (0: none); 100 on 2 workers are 50 rounds "
                        "of runs, so the start and the last round weigh about 1 %% (20 weighed 5 %%)")
    p.add_argument("--long-stop-time", type=float, default=400.0,
                   help="simulated seconds of a long run (400: 1.3-1.5 s of a core here, comfortably >= 1 s)")
    p.add_argument("--rounds", type=int, default=1,
                   help="repetitions; each round runs every backend in turn, short then long runs, and its "
                        "ratios are to that round's pool; the summary gives the median and the range")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--backends", default="pool,local,external", help="which backends, pool first")
    p.add_argument("--saturation", type=float, default=1.1,
                   help="Dask worker-saturation (1.1: Dask's default, a second task queued on each worker; "
                        "1.0: one at a time)")
    p.add_argument("--idle", type=float, default=0.0, metavar="SECONDS",
                   help="only this: the CPU of an idle LocalCluster with Dask's defaults and with ours "
                        "(orchestrator.sweeps.localdask.DASK_SETTINGS), SECONDS each")
    a = p.parse_args()
    if a.idle:
        return main_idle(a.workers, a.idle)
    backends = a.backends.split(",")
    if backends[0] != "pool" or not set(backends) <= set(BACKENDS):
        p.error(f"--backends {a.backends}: a list of {', '.join(BACKENDS)}, pool first")
    load0 = os.getloadavg()
    base = load("paper_grid_si").with_overrides({
        "surface.cols": 2, "surface.rows": 2, "objects.count": 3, "controller.reference": [1, 1],
        "controller.law": "funnel"})
    print(f"{os.cpu_count()} cores; load average (1, 5, 15 min) before {load0[0]:.2f} {load0[1]:.2f} "
          f"{load0[2]:.2f}; {a.workers} workers each, Dask worker-saturation {a.saturation}; short runs "
          f"{a.stop_time:g} s simulated, long {a.long_stop_time:g} s; {a.rounds} round(s)")
    print(f"{'round':>5} {'backend':<28}{'runs':>6}{'runs/s':>9}{'own s':>8}{'cpu s':>8}{'overhead ms':>13}"
          f"{'share':>8}{'phase s':>9}{'total s':>9}{'rate/pool':>11}{'load 1 min':>13}"
          f"{'all ms':>10}{'runs':>8}", flush=True)
    res, pool = [], {}
    with tempfile.TemporaryDirectory(prefix="bench_sweeps_") as d:
        tmp = Path(d)
        paths = system.build_fmus(base, tmp / "fmus")  # one build: law, lag and seed are parameters
        for k in range(a.rounds):
            kinds = [("short", a.stop_time, a.runs)]
            if a.long_runs:
                kinds.append(("long", a.long_stop_time, a.long_runs))
            for tag, stop, n in kinds:
                for r in run_all(base.with_overrides({"run.stop_time": stop}), paths, n, a.workers,
                                 tmp / f"round{k}", tag, a.saturation, backends):
                    r["round"] = k + 1
                    r["ratio"] = r["rate"] / pool.setdefault((k, tag), r)["rate"]
                    res.append(r)
                    print(f"{r['round']:>5} {r['backend']:<28}{r['runs']:>6}{r['rate']:>9.2f}{r['own_s']:>8.3f}"
                          f"{r['cpu_s']:>8.3f}{1000 * r['over_s']:>13.1f}{100 * r['share']:>7.1f}%"
                          f"{r['phase_s']:>9.1f}{r['total_s']:>9.1f}{r['ratio']:>11.3f}"
                          f"{r['load'][0]:>7.2f}>{r['load'][1]:.2f}"
                          f"{1000 * r['all_cpu_s']:>10.1f}{r['cpu_s'] / r['all_cpu_s']:>8.3f}", flush=True)
    load1 = os.getloadavg()
    print(f"load average after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    if a.rounds > 1:
        print(f"\nover {a.rounds} rounds, median [min, max]:")
        for name in dict.fromkeys(r["backend"] for r in res):
            rs = [r for r in res if r["backend"] == name]
            ratio, share = [r["ratio"] for r in rs], [100 * r["share"] for r in rs]
            print(f"  {name:<28} rate/pool {median(ratio):.3f} [{min(ratio):.3f}, {max(ratio):.3f}]   "
                  f"share {median(share):.1f} % [{min(share):.1f}, {max(share):.1f}]")
    print("\nown s: mean worker-side time of one run (FMU set-up and stepping); cpu s: its CPU time; "
          "overhead: worker time per "
          "run not spent in a run;\nshare: overhead / own time; phase: first submit to last run stored; "
          "total: with cluster start-up and compaction;\nload 1 min: before > after that sweep; "
          "all ms: CPU of every process of the sweep per run, start-up included, to the last write; runs: "
          "the runs' share of it.\n"
          "Targets: share <= 5 % for runs >= 1 s on Dask; rate/pool >= 0.90.")


if __name__ == "__main__":
    main()
