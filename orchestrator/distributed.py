"""Many runs on a local process pool or on Dask distributed, each stored as it finishes.

The FMUs are built once by the caller; Dask workers get them through a worker plugin (sent
again to every new or restarted worker) and only parameters change from run to run. Runs
already in the store are skipped, so an interrupted sweep resumes where it stopped.
"""
from __future__ import annotations

import asyncio
import hashlib
import json
import math
import os
import sys
import time
import traceback
from collections import deque
from concurrent.futures import FIRST_COMPLETED, CancelledError, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from datetime import datetime, timezone
from itertools import islice
from pathlib import Path

from distributed.diagnostics.plugin import WorkerPlugin

from .component import MorphsurfError
from .scenario import Scenario, timing
from .store import Store, code_version, flatten, run_key

__all__ = ["SweepError", "RunSpec", "make_specs", "execute_run", "FmuBundle", "ShipFmus", "Runner",
           "Progress"]


class SweepError(MorphsurfError):
    """A sweep cannot go on (no scheduler, interrupted); the runs finished so far are stored."""


@dataclass
class RunSpec:
    """One run: the validated scenario data, the layout seed, the mode and its store key."""

    scenario: dict
    seed: int
    mode: str
    key: str

    def params(self) -> dict:
        """The resolved parameters as store columns (scenario fields flattened, timing)."""
        p = flatten(self.scenario)
        tm = timing(Scenario(self.scenario))
        p["run.base_step"] = tm.base_step
        p["run.stop_time"] = tm.stop_time
        p["run.dec_controller"] = tm.dec_controller
        p["run.dec_camera"] = tm.dec_camera
        return p


def make_specs(tasks, version: str | None = None) -> list[RunSpec]:
    """RunSpecs of ``(scenario, seed, mode, fmu_paths)`` tasks, keyed with ``version``."""
    version = version or code_version()
    return [RunSpec(sc.data, int(seed), mode, run_key(sc.data, seed, mode, version))
            for sc, seed, mode, _ in tasks]


# -- the worker side ------------------------------------------------------------------------------
@dataclass
class FmuBundle:
    """The built FMUs of one structure as bytes: kind -> (file name, content)."""

    files: dict
    digest: str = ""

    @classmethod
    def from_paths(cls, paths: dict) -> "FmuBundle":
        files = {k: (Path(p).name, Path(p).read_bytes()) for k, p in sorted(paths.items())}
        h = hashlib.sha256()
        for k, (n, b) in files.items():
            h.update(k.encode() + b"\0" + n.encode() + b"\0" + b)
        return cls(files, h.hexdigest()[:16])

    def write(self, root) -> dict:
        """Write the FMUs under ``root/<digest>`` (atomically, once); kind -> path."""
        d = Path(root) / self.digest
        d.mkdir(parents=True, exist_ok=True)
        out = {}
        for k, (n, b) in self.files.items():
            p = d / n
            if not p.exists() or p.stat().st_size != len(b):
                tmp = d / f".{n}.{os.getpid()}.tmp"
                tmp.write_bytes(b)
                os.replace(tmp, p)
            out[k] = p
        return out


#: digest -> FMU paths on this worker process (filled by the plugin's setup)
_BUNDLES: dict[str, dict] = {}


class ShipFmus(WorkerPlugin):
    """Writes a bundle's FMUs into each worker's local directory when the worker starts (the
    scheduler keeps the plugin and sends it to workers that join or restart later)."""

    idempotent = True

    def __init__(self, bundle: FmuBundle):
        self.bundle = bundle
        self.name = f"morphsurf-fmus-{bundle.digest}"

    def setup(self, worker):
        _BUNDLES[self.bundle.digest] = self.bundle.write(Path(worker.local_directory) / "morphsurf-fmus")


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"pool:{os.uname().nodename}:{os.getpid()}"


def execute_run(spec: RunSpec, fmus, hook=None) -> dict:
    """Run one spec in this process; never raises for a failing run (status 'failed').

    ``fmus`` is a kind -> path dict, a bundle digest (Dask workers) or None (inprocess mode);
    ``hook(spec)`` is called first (fault injection and instrumentation).
    """
    from . import system

    t0 = time.perf_counter()
    out = {"worker": _worker_name(), "worker_pid": os.getpid(), "worker_code_version": code_version()}
    try:
        if hook is not None:
            hook(spec)
        if isinstance(fmus, str):
            if fmus not in _BUNDLES:
                raise MorphsurfError(f"FMU bundle {fmus} was not shipped to worker {out['worker']}")
            fmus = _BUNDLES[fmus]
        r = system.run(Scenario(spec.scenario), seed=spec.seed, mode=spec.mode, fmu_paths=fmus,
                       record_z=False)
        out.update(status="ok", error=None, cosim_status=r.status, wall_time_s=r.wall_time,
                   setup_time_s=r.extra.get("setup_time_s"),
                   **{"initial.x": json.dumps(r.x0.tolist()), "initial.y": json.dumps(r.y0.tolist())},
                   **flatten(r.metrics.as_dict()))
    except Exception as e:  # a failing run is a result, not the end of the sweep
        tb = traceback.extract_tb(e.__traceback__)
        where = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
        out.update(status="failed", error=f"{type(e).__name__}: {e}".splitlines()[0] + where)
    out["task_time_s"] = time.perf_counter() - t0
    return out


def _pool_task(args):
    return execute_run(*args)


# -- progress -------------------------------------------------------------------------------------
class Progress:
    """Runs done, failed, rate and ETA on stderr (a live line on a terminal, else every 5 s)."""

    def __init__(self, label: str, total: int, stream=None, every: float = 5.0):
        self.label, self.total, self.stream = label, total, stream or sys.stderr
        self.tty = getattr(self.stream, "isatty", lambda: False)()
        self.every = 0.0 if self.tty else every
        self.t0 = time.perf_counter()
        self.last = self.t0
        self.done = self.failed = 0

    def text(self) -> str:
        el = time.perf_counter() - self.t0
        rate = self.done / el if el > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else math.inf
        return (f"{self.label}: {self.done}/{self.total} done, {self.failed} failed, "
                f"{rate:.2f} runs/s, ETA {eta:.0f} s, {el:.0f} s elapsed")

    def update(self, done: int, failed: int) -> None:
        self.done += done
        self.failed += failed
        now = time.perf_counter()
        if now - self.last >= self.every:
            self.last = now
            self.stream.write(("\r" if self.tty else "") + self.text() + ("" if self.tty else "\n"))
            self.stream.flush()

    def close(self) -> None:
        self.stream.write(("\r" if self.tty else "") + self.text() + "\n")
        self.stream.flush()


# -- the runner -----------------------------------------------------------------------------------
#: address schemes of a Dask scheduler
_SCHEMES = ("tcp://", "tls://", "ws://", "wss://", "inproc://")


def _allowed_failures(n=None, dask_scheduler=None):
    if n is not None:
        dask_scheduler.allowed_failures = int(n)
    return dask_scheduler.allowed_failures


@dataclass
class Runner:
    """Runs tasks into a store, on a process pool (``cluster=None``) or on Dask.

    Parameters
    ----------
    store : Store or path
        The results store; runs whose key it holds are not run again.
    cluster : None, "local" or "tcp://HOST:PORT"
        None: a process pool on this machine; "local": a Dask LocalCluster of ``workers``
        single-threaded worker processes; an address: an existing Dask scheduler.
    workers : int, optional
        Pool processes or LocalCluster workers; default every core.
    retries : int or None
        How many times a run whose worker process dies (a segfault, a killed worker) is tried
        again before it is stored as failed. Dask: the scheduler's ``allowed-failures``, set on
        a LocalCluster and, when given, on an existing scheduler (None reads its own setting).
    experiment : str
        Kind of the experiment recorded in the store (``compare``, ``lag_sweep``): the report
        rebuilds its table from the runs it asked for.
    hook : callable, optional
        ``hook(spec)`` called in the worker before each run.
    on_stored : callable, optional
        ``on_stored(rows)`` called after each batch of rows is written.
    retry_failed : bool
        Run again the runs stored as failed (the new row replaces the failed one).
    saturation : float
        The LocalCluster's ``worker-saturation``: tasks sent ahead to a worker per thread
        (ceil). 1.0 sends one at a time, so a run that crashes its worker takes no queued run
        down with it (each such run would lose one of its retries); 1.1 (Dask's default) queues
        a second one on each worker, which saves the scheduler round trip between runs.
    """

    store: Store | str | Path
    cluster: str | None = None
    workers: int | None = None
    retries: int | None = 2
    experiment: str = "runs"
    hook: object = None
    on_stored: object = None
    progress_stream: object = None
    retry_failed: bool = False
    saturation: float = 1.0
    stats: dict = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.store, Store):
            self.store = Store(self.store)
        if self.retries is not None and self.retries < 0:
            raise SweepError(f"--retries {self.retries}: must be >= 0")
        if self.workers is not None and self.workers < 1:
            raise SweepError(f"--workers {self.workers}: must be >= 1")
        if self.cluster is not None and self.cluster != "local" and not self.cluster.startswith(_SCHEMES):
            raise SweepError(f"--cluster {self.cluster!r}: expected 'local' or tcp://HOST:PORT")
        self.version = code_version()

    # the interface experiments.compare/lag_sweep use
    def __call__(self, tasks, label: str = "runs") -> list:
        """Run ``(scenario, seed, mode, fmu_paths)`` tasks; per task ``(convergence_time_s,
        max_nonplanarity, wall_time_s, entry_time_s)`` or None for a failed run."""
        rows = self.run(tasks, label)
        specs = make_specs(tasks, self.version)
        out = []
        for s in specs:
            r = rows[s.key]
            out.append(None if r["status"] != "ok" else
                       (r["convergence_time_s"], r["max_nonplanarity"], r["wall_time_s"], r["entry_time_s"]))
        return out

    def run(self, tasks, label: str = "runs") -> dict:
        """Run the tasks not yet stored; key -> stored row of every task."""
        specs = make_specs(tasks, self.version)
        paths = {s.key: t[3] for s, t in zip(specs, tasks)}
        with self.store:
            self.store.add_experiment(self.experiment, [s.key for s in specs], label)
            done = self.store.keys("ok" if self.retry_failed else None)
            todo, seen = [], set()
            for s in specs:
                if s.key not in done and s.key not in seen:
                    seen.add(s.key)
                    todo.append(s)
            self.stats = {"tasks": len(specs), "stored_before": len({s.key for s in specs} & done),
                          "to_run": len(todo), "ran": 0, "failed": 0}
            stream = self.progress_stream or sys.stderr
            stream.write(f"{label}: {len(specs)} runs, {self.stats['stored_before']} already in "
                         f"{self.store.path}, {len(todo)} to run (code {self.version})\n")
            if todo:
                prog = Progress(label, len(todo), stream)
                try:
                    if self.cluster:
                        self._run_dask(todo, paths, prog)
                    else:
                        self._run_pool(todo, paths, prog)
                except KeyboardInterrupt:
                    raise SweepError(f"interrupted: {self.stats['ran']} of {len(todo)} runs stored in "
                                     f"{self.store.path}; rerun the same command to do the rest") from None
                finally:
                    prog.close()
                self.store.compact()
            return self.store.rows({s.key for s in specs})

    # -- rows ---------------------------------------------------------------------------------
    def _row(self, spec: RunSpec, result: dict) -> dict:
        row = {"key": spec.key, "mode": spec.mode, "seed": spec.seed,
               "code_version": self.version, "retries": self.retries, **spec.params(),
               "scenario_json": json.dumps(spec.scenario, sort_keys=True)}
        row.update(result)
        if row.get("status") == "ok" and row.get("worker_code_version") not in (None, self.version):
            row.update(status="failed", error=f"worker runs code {row['worker_code_version']}, "
                                              f"this sweep {self.version}")
        row["finished_at"] = datetime.now(timezone.utc).isoformat(timespec="microseconds")
        return row

    def _store(self, rows: list[dict], prog: Progress) -> None:
        self.store.append(rows)
        self.stats["t_last_stored"] = time.perf_counter()
        failed = sum(r["status"] != "ok" for r in rows)
        self.stats["ran"] += len(rows)
        self.stats["failed"] += failed
        prog.update(len(rows), failed)
        if self.on_stored is not None:
            self.on_stored(rows)

    # -- process pool -------------------------------------------------------------------------
    def _run_pool(self, todo: list[RunSpec], paths: dict, prog: Progress) -> None:
        n = self.workers or os.cpu_count() or 1
        self.stats["workers"] = n
        self.stats["t_first_submit"] = time.perf_counter()
        queue = deque(todo)
        while queue:
            ex = ProcessPoolExecutor(n)
            futs: dict = {}
            broken = False

            def fill(k):
                nonlocal broken
                for _ in range(min(k, len(queue))):
                    s = queue.popleft()
                    try:
                        futs[ex.submit(_pool_task, (s, paths[s.key], self.hook))] = s
                    except BrokenProcessPool:
                        queue.appendleft(s)
                        broken = True
                        return
            try:
                fill(2 * n)
                while futs and not broken:
                    finished, _ = wait(futs, return_when=FIRST_COMPLETED)
                    rows = []
                    for f in finished:
                        try:
                            rows.append(self._row(futs[f], f.result()))
                            del futs[f]
                        except BrokenProcessPool:
                            broken = True
                    self._store(rows, prog)
                    if not broken:
                        fill(len(finished))
            except BaseException:
                ex.shutdown(wait=False, cancel_futures=True)
                raise
            ex.shutdown(wait=True, cancel_futures=True)
            if broken:  # a process died: every run in flight is a suspect, rerun alone
                for s in futs.values():
                    self._store([self._row(s, self._isolated(s, paths[s.key]))], prog)

    def _isolated(self, spec: RunSpec, paths) -> dict:
        """Run a suspect (in flight when a pool process died) alone in a fresh process, up to
        ``retries`` more times: which of the runs in flight crashed is not known."""
        retries = self.retries if self.retries is not None else 2
        tries = 1 + retries
        for _ in range(retries):
            with ProcessPoolExecutor(1) as one:
                try:
                    return one.submit(_pool_task, (spec, paths, self.hook)).result()
                except BrokenProcessPool:
                    pass
        return {"status": "failed", "error": f"the worker process died while running it, "
                                             f"{tries} attempts (a crash such as a segfault)"}

    # -- Dask ---------------------------------------------------------------------------------
    def _client(self):
        import dask
        from distributed import Client, LocalCluster

        stream = self.progress_stream or sys.stderr
        if self.cluster == "local":
            n = self.workers or os.cpu_count() or 1
            # one task per worker thread at a time: a crashing run then takes no queued
            # innocent run down with it (each would count as one of its retries)
            # no statistical profiler in the workers: its 10 ms sampling thread competes for the
            # GIL with the run (runs took ~10 % longer with it, docs/sweeps.md)
            with dask.config.set({"distributed.worker.profile.enabled": False,
                                  "distributed.scheduler.worker-saturation": self.saturation,
                                  "distributed.scheduler.allowed-failures": self.retries
                                  if self.retries is not None else 2}):
                cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                       host="127.0.0.1", dashboard_address="127.0.0.1:8787")
            client = Client(cluster)
        elif self.cluster.startswith(_SCHEMES):
            cluster = None
            try:
                client = Client(self.cluster)  # waits distributed.comm.timeouts.connect (30 s)
            except (OSError, TimeoutError) as e:
                raise SweepError(f"--cluster {self.cluster}: no Dask scheduler answered ({e})") from None
        else:
            raise SweepError(f"--cluster {self.cluster!r}: expected 'local' or tcp://HOST:PORT")
        self.retries = client.run_on_scheduler(_allowed_failures, self.retries)
        nw = len(client.scheduler_info(n_workers=-1)["workers"]) if cluster is None else n
        stream.write(f"dask: scheduler {client.scheduler.address}, {nw} workers, dashboard "
                     f"{client.dashboard_link}, a run is retried {self.retries} times if its "
                     f"worker dies\n")
        return client, cluster

    def _run_dask(self, todo: list[RunSpec], paths: dict, prog: Progress) -> None:
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        client, cluster = self._client()
        try:
            refs = {}
            for s in todo:
                p = paths[s.key]
                if p is None:
                    refs[s.key] = None
                    continue
                pk = tuple(sorted((k, str(v)) for k, v in p.items()))
                if pk not in refs:
                    bundle = FmuBundle.from_paths(p)
                    client.register_plugin(ShipFmus(bundle))
                    refs[pk] = bundle.digest
                refs[s.key] = refs[pk]
            threads = sum(client.nthreads().values()) or 1
            self.stats["workers"] = threads
            self.stats["t_first_submit"] = time.perf_counter()
            pending = iter(todo)
            by_key = {}

            def submit(s):
                by_key[f"morphsurf-run-{s.key}"] = s
                return client.submit(execute_run, s, refs[s.key], self.hook, key=f"morphsurf-run-{s.key}")

            ac = as_completed([submit(s) for s in islice(pending, 2 * threads + 2)])
            for batch in ac.batches():
                rows = []
                for f in batch:
                    s = by_key.pop(f.key)
                    try:
                        res = f.result()
                    except (CancelledError, asyncio.CancelledError):
                        # the scheduler lost the task (a closed connection, a restart): not a
                        # result of the run, so it is not stored and a rerun does it
                        raise SweepError(f"--cluster {self.cluster}: the scheduler cancelled run "
                                         f"{s.key} ({self.stats['ran']} runs stored); rerun to "
                                         f"do the rest") from None
                    except KilledWorker as e:
                        res = {"status": "failed",
                               "error": f"the worker process died while running it, {self.retries + 1} "
                                        f"attempts (a crash such as a segfault, or killed); last on "
                                        f"{e.last_worker.address}"}
                    except Exception as e:
                        res = {"status": "failed", "error": f"{type(e).__name__}: {e}".splitlines()[0]}
                    f.release()
                    rows.append(self._row(s, res))
                self._store(rows, prog)
                for s in islice(pending, len(batch)):
                    ac.add(submit(s))
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
