"""Where many runs execute: the runner's two backends behind one interface, a process pool on
this machine (:class:`PoolBackend`) and Dask distributed (:class:`DaskBackend`).

Every caller that runs many co-simulations submits to a backend: the stored, resumable
experiments through :class:`~orchestrator.sweeps.runner.Runner` (compare and sweep, on either
backend), and the store-less ones through :func:`run_in_order` on the pool (``run_many`` of
compare and the lag sweep without a store, the main job's tables, the stability map). A job is
a ``(RunSpec, fmus)`` pair; every backend runs it with
:func:`~orchestrator.sweeps.specs.execute_run` and gives back its result dict, so the same
specs give the same metrics on either backend (tests/test_sweeps.py).

The interface (:class:`Backend`): ``start(jobs)`` readies the workers (the pool's size, the Dask
cluster and the FMUs shipped to it) and returns how many runs go on at once; ``results(jobs)``
yields the finished runs in batches of ``(job index, result)`` as they come; ``close()`` ends
what ``start`` began. A run whose process dies (a segfault, a killed worker) is tried again
``retries`` times, then its result is status 'failed'.
"""
from __future__ import annotations

import asyncio
import contextlib
import hashlib
import math
import os
import sys
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, CancelledError, wait
from concurrent.futures.process import BrokenProcessPool
from functools import partial

from orchestrator.cosim.progress import runs
from orchestrator.sweeps.child import execute_runs, install_bundle
from orchestrator.sweeps.localdask import DASK_SETTINGS, NO_WORKER_TIMEOUT, SCHEMES, LocalDask, allowed_failures, close_client
from orchestrator.sweeps.pool import process_pool
from orchestrator.sweeps.specs import FmuBundle, RunSpec, SweepError, execute_run
from orchestrator.sweeps.watchdog import WorkerWatch

__all__ = ["Job", "Backend", "PoolBackend", "DaskBackend", "backend_for", "run_in_order",
           "default_workers", "cap_workers"]

#: one run for a backend: its spec and its FMUs (kind -> path; None in-process)
Job = tuple[RunSpec, object]


def default_workers() -> int:
    """Worker processes when none are asked for: every core of this machine."""
    return os.cpu_count() or 1


def cap_workers(asked: int | None, runs: int, stream=None) -> int:
    """Worker processes for ``runs`` runs: ``asked`` (default every core), but never more than
    the cores or the runs, which would only add processes that wait; says so when it caps."""
    cores = default_workers()
    n = max(1, min(asked or cores, cores, runs))
    if asked is not None and asked > n:
        (stream or sys.stderr).write(f"--workers {asked}: using {n} (no more than the {runs} "
                                     f"run{'s' if runs != 1 else ''} to do and the {cores} "
                                     f"core{'s' if cores != 1 else ''} here)\n")
    return n


class Backend:
    """Runs jobs somewhere (see the module doc); use :meth:`start`, :meth:`results`, :meth:`close`.

    ``what`` names its workers in the estimate line; ``local`` says whether they share this
    machine's cores (the estimate's contention); ``retries`` is how many more times a run whose
    process dies is tried (a Dask backend reads its scheduler's own setting when given None);
    ``stats`` holds the backend's own counts (Dask: ``tasks_sent``)."""

    what = "workers"
    local = True

    def __init__(self, workers: int | None = None, retries: int | None = 2, hook=None, stream=None):
        self.workers, self.retries, self.hook = workers, retries, hook
        self.stream = stream or sys.stderr
        self.stats: dict = {}

    def start(self, jobs: Sequence[Job]) -> int:
        raise NotImplementedError

    def results(self, jobs: Sequence[Job]) -> Iterator[list[tuple[int, dict]]]:
        raise NotImplementedError

    def close(self) -> None:
        """End what :meth:`start` began (idempotent)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class PoolBackend(Backend):
    """A process pool on this machine (orchestrator/sweeps/pool.py, with its signal handling).

    Up to two runs per process are queued ahead. When a pool process dies, every run then in
    flight is a suspect: each is rerun alone in a fresh process, up to ``retries`` more times.
    With ``strict`` a run's exception is raised here rather than returned as a failed result
    (the store-less callers, whose runs must all succeed)."""

    what = "processes"

    def __init__(self, workers: int | None = None, retries: int | None = 2, hook=None, stream=None,
                 strict: bool = False):
        super().__init__(workers, retries, hook, stream)
        self.strict = strict
        self.n = 1

    def start(self, jobs: Sequence[Job]) -> int:
        self.n = cap_workers(self.workers, len(jobs), self.stream)
        return self.n

    def _task(self, ex, job: Job):
        spec, fmus = job
        return ex.submit(execute_run, spec, fmus, self.hook, self.strict)

    def results(self, jobs: Sequence[Job]) -> Iterator[list[tuple[int, dict]]]:
        queue = deque(range(len(jobs)))
        while queue:
            # on Ctrl-C or SIGTERM the pool's processes stop their runs between ticks, and
            # none is left behind (also when the caller closes this generator)
            with process_pool(self.n) as ex:
                futs: dict = {}
                broken = False

                def fill(k):
                    nonlocal broken
                    for _ in range(min(k, len(queue))):
                        i = queue.popleft()
                        try:
                            futs[self._task(ex, jobs[i])] = i
                        except BrokenProcessPool:
                            queue.appendleft(i)
                            broken = True
                            return
                fill(2 * self.n)
                while futs and not broken:
                    finished, _ = wait(futs, return_when=FIRST_COMPLETED)
                    batch = []
                    for f in finished:
                        try:
                            batch.append((futs[f], f.result()))
                            del futs[f]
                        except BrokenProcessPool:
                            broken = True
                    yield batch
                    if not broken:
                        fill(len(finished))
            if broken:  # a process died: every run in flight is a suspect, rerun alone
                for i in futs.values():
                    yield [(i, self._isolated(jobs[i]))]

    def _isolated(self, job: Job) -> dict:
        """Run a suspect (in flight when a pool process died) alone in a fresh process, up to
        ``retries`` more times: which of the runs in flight crashed is not known."""
        retries = self.retries if self.retries is not None else 2
        for _ in range(retries):
            with process_pool(1) as one:
                try:
                    return self._task(one, job).result()
                except BrokenProcessPool:
                    pass
        return {"status": "failed", "error": f"the worker process died while running it, "
                                             f"{1 + retries} attempts (a crash such as a segfault)"}


class DaskBackend(Backend):
    """Dask distributed: a :class:`~orchestrator.sweeps.localdask.LocalDask` of ``workers``
    single-threaded workers (``cluster="local"``) or an existing scheduler (its address).

    The FMUs go to every worker once, by a worker plugin (orchestrator/sweeps/dask_plugin.py);
    each worker thread runs its tasks' runs in a persistent run process (``run_process``,
    orchestrator/sweeps/child.py). The first tasks hold one run each, later ones as many as fit
    in ``task_seconds`` by the mean run time so far (see ``Runner``). A sweep whose scheduler has
    no worker for ``no_worker_timeout`` s ends with a SweepError (orchestrator/sweeps/watchdog.py);
    ``stored()`` is how many runs the caller has stored, for that message."""

    what = "Dask worker threads"

    def __init__(self, cluster: str, workers: int | None = None, retries: int | None = 2, hook=None,
                 stream=None, saturation: float = 1.1, run_process: bool = True, task_seconds: float = 1.0,
                 no_worker_timeout: float = NO_WORKER_TIMEOUT, stored=lambda: 0):
        super().__init__(workers, retries, hook, stream)
        self.cluster, self.saturation, self.run_process = cluster, saturation, run_process
        self.task_seconds, self.no_worker_timeout, self.stored = task_seconds, no_worker_timeout, stored
        self.local = cluster == "local"
        self.client = self.local_cluster = None
        self.refs: dict = {}
        self.threads = 1
        self.stats = {"tasks_sent": 0}

    def _connect(self, runs: int) -> None:
        from distributed import Client

        if self.cluster == "local":
            n = cap_workers(self.workers, runs, self.stream)
            self.local_cluster = LocalDask(n, {**DASK_SETTINGS,
                                               "distributed.scheduler.worker-saturation": self.saturation,
                                               "distributed.scheduler.allowed-failures": self.retries
                                               if self.retries is not None else 2})
            self.client = self.local_cluster.start()
        elif self.cluster.startswith(SCHEMES):
            try:
                self.client = Client(self.cluster)  # waits distributed.comm.timeouts.connect (30 s)
            except (OSError, TimeoutError) as e:
                raise SweepError(f"--cluster {self.cluster}: no Dask scheduler answered ({e})") from None
        else:
            raise SweepError(f"--cluster {self.cluster!r}: expected 'local' or tcp://HOST:PORT")
        client = self.client
        self.retries = client.run_on_scheduler(allowed_failures, self.retries)
        info = client.scheduler_info(n_workers=-1)
        nw = len(info["workers"])
        port = (info.get("services") or {}).get("dashboard")
        host = client.scheduler.address.split("://", 1)[-1].rsplit(":", 1)[0]
        dash = f"dashboard http://{host}:{port}/status" if port else "no dashboard"
        self.stream.write(f"dask: scheduler {client.scheduler.address}, {nw} workers, {dash}, a run is "
                          f"retried {self.retries} times if its "
                          f"{'run process' if self.run_process else 'worker'} dies\n")

    def start(self, jobs: Sequence[Job]) -> int:
        from orchestrator.sweeps.dask_plugin import ShipFmus

        self._connect(len(jobs))
        by_paths: dict = {}
        for spec, p in jobs:  # one bundle per set of FMUs, shipped once to every worker
            if p is None:
                self.refs[spec.key] = None
                continue
            pk = tuple(sorted((k, str(v)) for k, v in p.items()))
            if pk not in by_paths:
                bundle = FmuBundle.from_paths(p)
                self.client.register_plugin(ShipFmus(bundle, partial(install_bundle,
                                                                     run_processes=self.run_process)))
                by_paths[pk] = bundle.digest
            self.refs[spec.key] = by_paths[pk]
        self.threads = sum(self.client.nthreads().values()) or 1
        return self.threads

    def results(self, jobs: Sequence[Job]) -> Iterator[list[tuple[int, dict]]]:
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        client, threads = self.client, self.threads
        pending = deque(range(len(jobs)))
        by_key: dict = {}
        own = [0.0, 0]  # sum and count of the runs' own time so far

        def chunk_size() -> int:
            if not self.run_process or not own[1]:
                return 1
            size = int(self.task_seconds / max(own[0] / own[1], 1e-3))
            return max(1, min(size, 64, math.ceil(len(pending) / (4 * threads))))

        def submit():
            chunk = [pending.popleft() for _ in range(min(chunk_size(), len(pending)))]
            key = "morphsurf-runs-" + hashlib.sha256(
                "".join(f"{i}:{jobs[i][0].key}" for i in chunk).encode()).hexdigest()[:32]
            by_key[key] = chunk
            self.stats["tasks_sent"] += 1
            return client.submit(execute_runs, [(jobs[i][0], self.refs[jobs[i][0].key]) for i in chunk],
                                 self.hook, self.retries, self.run_process, key=key)

        ac = as_completed([submit() for _ in range(min(2 * threads + 2, len(pending)))])
        watch = WorkerWatch(client, self.cluster, self.no_worker_timeout, self.stored)
        for finished in watch.batches(ac):
            batch = []
            for f in finished:
                chunk = by_key.pop(f.key)
                try:
                    results = watch.result(f)
                except (CancelledError, asyncio.CancelledError):
                    # the scheduler lost the task (a closed connection, a restart): not a
                    # result of the runs, so they are not stored and a rerun does them
                    raise SweepError(f"--cluster {self.cluster}: the scheduler cancelled runs "
                                     f"{jobs[chunk[0]][0].key}... ({self.stored()} runs stored); "
                                     f"rerun to do the rest") from None
                except SweepError:  # the watch: no worker left, the scheduler gone
                    raise
                except KilledWorker as e:
                    results = [{"status": "failed",
                                "error": f"the worker process died while running it, {self.retries + 1} "
                                         f"attempts (a crash such as a segfault, or killed); last on "
                                         f"{e.last_worker.address}"}] * len(chunk)
                except Exception as e:
                    results = [{"status": "failed",
                                "error": f"{type(e).__name__}: {e}".splitlines()[0]}] * len(chunk)
                f.release()
                for i, res in zip(chunk, results):
                    if res.get("task_time_s") is not None:
                        own[0] += res["task_time_s"]
                        own[1] += 1
                    batch.append((i, res))
            yield batch
            for _ in range(len(finished)):
                if pending:
                    ac.add(submit())

    def close(self) -> None:
        self.client = close_client(self.client)
        if self.local_cluster is not None:
            self.local_cluster.close()
            self.local_cluster = None


def backend_for(cluster: str | None, **options) -> Backend:
    """The backend of ``--cluster``: None, the process pool; 'local' or an address, Dask."""
    if cluster is None:
        options = {k: options[k] for k in ("workers", "retries", "hook", "stream") if k in options}
        return PoolBackend(**options)
    return DaskBackend(cluster, **options)


def run_in_order(jobs: Sequence[Job], workers: int | None = None, label: str = "runs",
                 every: float | None = 5.0, progress_stream=None) -> list[dict]:
    """Run ``jobs`` on the process pool, each run's exception raised here (``strict``); their
    results in job order. Progress as cosim.progress.runs prints it (``every`` s; None: none).

    On SIGINT/SIGTERM (orchestrator/cosim/signals.py) the pool's processes stop their runs
    between ticks, the runs not started are dropped, and the
    :class:`~orchestrator.cosim.signals.Interrupted` raised here carries the finished results
    (None for the others) as ``partial``."""
    out: list = [None] * len(jobs)
    prog = runs(label, len(jobs), progress_stream, every=every)
    backend = PoolBackend(workers, strict=True)
    try:
        backend.start(jobs)
        with contextlib.closing(backend.results(jobs)) as batches:  # closed: its pool ends here
            for batch in batches:
                for i, res in batch:
                    if res["status"] != "ok":  # its process died every time it was tried
                        raise SweepError(f"{label}: the run of seed {jobs[i][0].seed} failed: {res['error']}")
                    out[i] = res
                prog.update(len(batch))
    except KeyboardInterrupt as e:  # the pool's processes are stopped (sweeps/pool.py)
        e.partial = out
        raise
    finally:
        prog.close()
    return out
