"""Many runs on a local process pool or on Dask distributed, each stored as it finishes.

The FMUs are built once by the caller; Dask workers get them through a worker plugin (sent
again to every new or restarted worker) and run them in persistent child processes, and only
parameters change from run to run. Runs already in the store are skipped, so an interrupted
sweep resumes where it stopped.
"""
from __future__ import annotations

import asyncio
import hashlib
import json
import math
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections import deque
from concurrent.futures import FIRST_COMPLETED, CancelledError, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from datetime import datetime, timezone
from functools import partial
from pathlib import Path

from fmus.common.procs import owned_tempdir, preexec_die_with_parent
from orchestrator.cosim import signals
from orchestrator.cosim.errors import MorphsurfError, require
from orchestrator.cosim.progress import Progress, runs
from orchestrator.scenarios.schema import Scenario, timing
from orchestrator.sweeps.pool import process_pool
from orchestrator.sweeps.store import Store, code_version, flatten, run_key

__all__ = ["SweepError", "RunSpec", "make_specs", "execute_run", "execute_in_run_process", "execute_runs",
           "FmuBundle", "install_bundle", "Runner", "DASK_SETTINGS", "dask_env", "LocalDask",
           "NO_WORKER_TIMEOUT"]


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


def install_bundle(bundle: FmuBundle, folder: Path, nthreads: int, run_processes: bool = True) -> None:
    """On a Dask worker (the setup of :class:`~orchestrator.sweeps.dask_plugin.ShipFmus`):
    write ``bundle``'s FMUs into ``folder`` and, with ``run_processes``, start one run process
    per worker thread now rather than at the first runs."""
    _BUNDLES[bundle.digest] = bundle.write(folder)
    if run_processes:
        start_run_processes(nthreads)


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"pool:{os.uname().nodename}:{os.getpid()}"


def _bundle_paths(fmus, where: str):
    """``fmus`` as FMU paths: a bundle digest is looked up among the bundles shipped to this
    worker (a MorphsurfError naming the worker if it was not), anything else is returned."""
    if not isinstance(fmus, str):
        return fmus
    if fmus not in _BUNDLES:
        raise MorphsurfError(f"FMU bundle {fmus} was not shipped to worker {where}")
    return _BUNDLES[fmus]


def execute_run(spec: RunSpec, fmus, hook=None) -> dict:
    """Run one spec in this process; never raises for a failing run (status 'failed').

    ``fmus`` is a kind -> path dict, a bundle digest (Dask workers) or None (inprocess mode);
    ``hook(spec)`` is called first (fault injection and instrumentation).
    """
    from orchestrator.scenarios import system

    t0, c0 = time.perf_counter(), time.thread_time()
    out = {"worker": _worker_name(), "worker_pid": os.getpid(), "worker_code_version": code_version()}
    try:
        if hook is not None:
            hook(spec)
        r = system.run(Scenario(spec.scenario), seed=spec.seed, mode=spec.mode,
                       fmu_paths=_bundle_paths(fmus, out["worker"]),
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
    out["task_cpu_s"] = time.thread_time() - c0  # CPU of this thread: the run without waiting
    return out


def _pool_task(args):
    return execute_run(*args)


# -- the run process of a Dask worker -------------------------------------------------------------
# A Dask worker runs a task in a thread beside its event loop; our run is pure Python (the
# master, the FMUs' Python code), so it and the event loop would share one GIL. Each worker
# thread therefore keeps one persistent child process that executes the runs: the worker thread
# only waits on a pipe (the GIL released), and a run that segfaults kills only that child, not
# the worker with its queued runs (docs/sweeps.md, Performance and Fault tolerance).
_FRAME = 8  # bytes of the little-endian length before each pickled message


def _send(f, obj) -> None:
    b = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    f.write(len(b).to_bytes(_FRAME, "little") + b)
    f.flush()


def _receive(f):
    """The next message, or raise EOFError when the other end is gone."""
    head = f.read(_FRAME)
    if len(head) < _FRAME:
        raise EOFError
    n = int.from_bytes(head, "little")
    body = f.read(n)
    if len(body) < n:
        raise EOFError
    return pickle.loads(body)


def _run_process_main() -> None:
    """Entry point of a run process: ``(spec, fmus, hook)`` messages on stdin, results on stdout,
    until stdin closes (its worker ended)."""
    # Ctrl-C on a terminal reaches the whole process group: the sweep's own process handles
    # it; here it would only turn a run that is fine into a crash
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _exit_when_orphaned()
    results = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # anything a run prints goes to stderr, never into the result stream
    requests = sys.stdin.buffer
    # import what a run needs before saying ready: the start-up (about a second of imports) is
    # then part of the worker's start-up, not of its first run or of the sweep's time per run
    from orchestrator.scenarios import system  # noqa: F401, PLC0415
    _send(results, {"ready": os.getpid()})
    while True:
        try:
            msg = _receive(requests)
        except EOFError:
            return
        except Exception as e:  # e.g. a hook the run process cannot import
            out = {"status": "failed", "error": f"run process: cannot read the run: "
                                                f"{type(e).__name__}: {e}".splitlines()[0]}
        else:
            out = execute_run(*msg)
        try:
            _send(results, out)
        except (BrokenPipeError, OSError):  # the worker is gone: nobody waits for the result
            return


def _exit_when_orphaned(every: float = 0.5) -> None:
    """A thread that ends this run process once its worker process is gone (its parent
    changes), so that a run in flight never outlives the sweep's cluster."""
    parent = os.getppid()

    def watch():
        while True:
            time.sleep(every)
            if os.getppid() != parent:  # the run in flight stops at its next tick, then exit
                signals.note(signal.SIGTERM)
                time.sleep(0.5)
                os._exit(0)
    threading.Thread(target=watch, name="orphan-watch", daemon=True).start()


class RunProcess:
    """One persistent child process that executes runs for the calling thread."""

    def __init__(self):
        env = dict(os.environ)
        # the child imports what this process imports (the package, the hooks of the tests)
        env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from orchestrator.sweeps.distributed import _run_process_main as m; m()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, close_fds=True)
        self.ready = False

    def _died(self) -> ChildProcessError:
        rc = self.proc.wait()
        how = f"killed by {signal.Signals(-rc).name}" if rc < 0 else f"exit code {rc}"
        return ChildProcessError(how)

    def wait_ready(self) -> None:
        """Block until the process has imported what runs need (its first message)."""
        if not self.ready:
            try:
                _receive(self.proc.stdout)
            except (EOFError, OSError):
                raise self._died() from None
            self.ready = True

    def run(self, spec: RunSpec, fmus, hook) -> dict:
        """The run's result; raises ``ChildProcessError`` (naming the signal) if the process died."""
        self.wait_ready()
        try:
            _send(self.proc.stdin, (spec, fmus, hook))
            return _receive(self.proc.stdout)
        except (EOFError, BrokenPipeError, OSError):
            raise self._died() from None


#: idle run processes of this worker process (a task takes one, and gives it back after)
_IDLE: list[RunProcess] = []
_IDLE_LOCK = threading.Lock()


def start_run_processes(n: int) -> None:
    """Start run processes until ``n`` are idle and wait until they are ready (a worker starts
    them with its FMUs, so that neither the first runs nor the sweep's time per run include a
    Python start-up: the plugin's set-up, which the client waits for, does)."""
    with _IDLE_LOCK:
        started = []
        while len(_IDLE) < n:
            started.append(RunProcess())
            _IDLE.append(started[-1])
    for rp in started:  # started together, so their start-ups overlap
        try:
            rp.wait_ready()
        except ChildProcessError:
            with _IDLE_LOCK:
                _IDLE.remove(rp)  # the next run starts a fresh one


def execute_in_run_process(spec: RunSpec, fmus, hook=None, retries: int = 2) -> dict:
    """Run one spec in a persistent run process of this worker (started if none is idle,
    replaced after a crash); a run whose process dies is tried ``retries`` more times, then
    returned as failed.

    ``fmus`` is as for :func:`execute_run`; a bundle digest is resolved here, in the worker
    that the FMUs were shipped to.
    """
    where = _worker_name()
    try:
        fmus = _bundle_paths(fmus, where)  # resolved here: the files are in this worker's directory
    except MorphsurfError as e:
        return {"status": "failed", "error": str(e), "worker": where}
    how = ""
    for attempt in range(1 + retries):
        with _IDLE_LOCK:
            rp = _IDLE.pop() if _IDLE else None
        rp = rp or RunProcess()
        try:
            out = rp.run(spec, fmus, hook)
        except ChildProcessError as e:
            how = str(e)  # this process is gone; the next attempt starts a fresh one
            continue
        with _IDLE_LOCK:
            _IDLE.append(rp)
        out.update(worker=where, attempts=attempt + 1)
        return out
    return {"status": "failed", "worker": where, "attempts": 1 + retries,
            "error": f"the run's process died while running it ({how}), {1 + retries} attempts "
                     f"(a crash such as a segfault); on {where}"}


def execute_runs(items, hook=None, retries: int = 2, run_process: bool = True) -> list[dict]:
    """The Dask task: several ``(spec, fmus)`` runs one after the other, their results in order.

    A task of several runs costs the scheduler, the client and the worker's event loop the
    same as a task of one; the runner sizes them to about a second (``Runner.task_seconds``).
    With ``run_process`` each run goes to :func:`execute_in_run_process`.
    """
    if run_process:
        return [execute_in_run_process(s, f, hook, retries) for s, f in items]
    return [execute_run(s, f, hook) for s, f in items]


# -- the runner -----------------------------------------------------------------------------------
#: address schemes of a Dask scheduler
_SCHEMES = ("tcp://", "tls://", "ws://", "wss://", "inproc://")
#: s a Dask sweep waits with no worker on its scheduler before it ends, saying so
NO_WORKER_TIMEOUT = 30.0

#: Dask settings of our LocalCluster (its scheduler, nannies and workers), recommended for a
#: `dask scheduler` and `dask worker` processes started by hand (:func:`dask_env`). Dask's
#: defaults wake every server 50 times a second to time its event loop (``tick``), read the
#: process's CPU and memory twice a second (``system-monitor``) and the worker's memory ten times
#: a second (``memory.monitor-interval``). An idle LocalCluster of two workers took 0.09-0.13
#: core with them and 0.02 with these (docs/sweeps.md, Performance), CPU that the runs' processes
#: wait for on a small machine. What they give up: an event loop blocked for more than
#: ``admin.tick.limit`` (3 s) is still reported, to the second rather than to 20 ms; the
#: dashboard's CPU and memory plots update every 5 s; a worker process over its memory limit is
#: paused or restarted up to a second later (the runs' own memory is in the run processes, which
#: the worker's monitor does not see). The statistical profiler samples each worker every 10 ms;
#: our runs go on in another process, so it profiles nothing and costs the GIL.
DASK_SETTINGS = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
}


def dask_env(settings: dict = DASK_SETTINGS) -> dict:
    """``settings`` as the environment variables that `dask scheduler` / `dask worker` read
    (``distributed.admin.tick.interval`` -> ``DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL``)."""
    return {"DASK_" + k.upper().replace(".", "__").replace("-", "_"): str(v) for k, v in settings.items()}


class LocalDask:
    """A Dask scheduler and ``n`` single-threaded worker processes (with their nannies) on this
    machine, for ``--cluster local``.

    Each is a ``dask`` process in a session of its own, configured by :func:`dask_env`: a
    Ctrl-C on the terminal reaches only the sweep's process (not the workers, whose logs, tasks
    and run processes would otherwise end in a burst of tracebacks), and :meth:`close` ends them
    all, run processes included: SIGTERM to each process group, SIGKILL after ``grace`` s. Their
    logs go to a temporary folder, removed at close (and quoted when they fail to start). They
    die with the sweep's process (a SIGKILLed sweep leaves no cluster; the next one removes the folder).
    """

    def __init__(self, n: int, settings: dict, grace: float = 2.0, start_timeout: float = 90.0):
        self.n, self.settings, self.grace, self.start_timeout = n, settings, grace, start_timeout
        self.procs: list[subprocess.Popen] = []
        self.dir: Path | None = None
        self.client = None

    def _spawn(self, args: list[str], log: str) -> subprocess.Popen:
        env = {**os.environ, **dask_env(self.settings), "TMPDIR": str(self.dir),  # scratch space too
               "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        with open(self.dir / log, "wb") as f:
            p = subprocess.Popen([sys.executable, "-m", "dask", *args], stdin=subprocess.DEVNULL,
                                 stdout=f, stderr=subprocess.STDOUT, env=env, cwd=self.dir,
                                 start_new_session=True, close_fds=True,
                                 preexec_fn=preexec_die_with_parent(signal.SIGKILL))
        self.procs.append(p)
        return p

    def _failed(self, what: str) -> SweepError:
        tail = ""
        for log in ("scheduler.log", "workers.log"):
            try:
                lines = (self.dir / log).read_text(errors="replace").strip().splitlines()
            except OSError:
                continue
            if lines:
                tail = f"; {log}: {lines[-1][:200]}"
        return SweepError(f"--cluster local: {what}{tail}")

    def start(self):
        """Start the scheduler and the workers; return a connected Client."""
        from distributed import Client

        self.dir = owned_tempdir("morphsurf-dask-")  # and those of killed commands removed
        try:
            sched = self.dir / "scheduler.json"
            self._spawn(["scheduler", "--host", "127.0.0.1", "--port", "0", "--scheduler-file",
                         str(sched), "--dashboard-address", "127.0.0.1:0"], "scheduler.log")
            deadline = time.monotonic() + self.start_timeout
            while not sched.is_file() or not sched.stat().st_size:
                if self.procs[0].poll() is not None or time.monotonic() > deadline:
                    raise self._failed("the scheduler did not start")
                time.sleep(0.05)
            address = json.loads(sched.read_text())["address"]
            self._spawn(["worker", "--scheduler-file", str(sched), "--host", "127.0.0.1",
                         "--nworkers", str(self.n), "--nthreads", "1", "--no-dashboard",
                         "--local-directory", str(self.dir / "workers")], "workers.log")
            self.client = Client(address, timeout="30s")
            try:
                self.client.wait_for_workers(self.n, timeout=max(1.0, deadline - time.monotonic()))
            except TimeoutError:
                raise self._failed(f"{self.n} workers did not start within "
                                   f"{self.start_timeout:g} s") from None
            return self.client
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """End every process of the cluster (idempotent): SIGTERM to their groups, SIGKILL to
        what is left after ``grace`` s; remove the folder of logs and worker files."""
        if self.client is not None:
            try:
                self.client.close(timeout=2)
            except Exception:  # noqa: BLE001 - closing a client whose scheduler is gone
                pass
            self.client = None
        for sig, patience in ((signal.SIGTERM, self.grace), (signal.SIGKILL, 5.0)):
            alive = [p for p in self.procs if p.poll() is None]
            for p in alive:
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + patience
            for p in alive:
                try:
                    p.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
        for p in self.procs:  # the groups too: run processes outlive a killed nanny otherwise
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        self.procs = []
        if self.dir is not None:
            import shutil

            shutil.rmtree(self.dir, ignore_errors=True)
            self.dir = None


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
        (ceil). 1.1 (Dask's default) queues a second run on each single-threaded worker, which
        saves the scheduler round trip between runs; 1.0 sends one at a time.
    run_process : bool
        Dask only: each worker thread executes the runs in one persistent child process (see
        :func:`execute_in_run_process`) rather than in the worker's own thread. A segfaulting
        run then kills only that child, and the run does not share the worker's GIL.
    task_seconds : float
        Dask only: the runs' own time one task should take. The first tasks hold one run each;
        later ones as many as fit in ``task_seconds`` by the mean run time so far (at most 64,
        and at most a quarter of what remains per worker thread, so the end stays balanced).
        Scheduler, client and worker cost the same per task whatever it holds. Without
        ``run_process`` a task holds one run: a segfault would take every run of the task down.
    flush_seconds : float
        Finished runs are written to the store as one Parquet file at most this often (and at
        the end, or when the sweep is interrupted): a file per run costs the sweep's process
        ~10 ms, a real share of short runs. 0 writes each batch as it comes.
    no_worker_timeout : float
        Dask only: a sweep whose scheduler has had no worker for this long (all died, none
        joined) ends with a SweepError saying so; the runs finished are stored.
    estimate : bool
        Before the runs start, time a 5 s probe of the first one here and print the sweep's
        expected duration from it (:func:`orchestrator.sweeps.experiments.probe`).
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
    saturation: float = 1.1
    run_process: bool = True
    task_seconds: float = 1.0
    flush_seconds: float = 1.0
    no_worker_timeout: float = NO_WORKER_TIMEOUT
    estimate: bool = True
    stats: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.cluster is not None:  # before the store is made: a missing extra leaves nothing
            require("cluster", "--cluster", "distributed")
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
        stream = self.progress_stream or sys.stderr
        with self.store:
            for q in self.store.check():  # damaged parts aside: their runs are missing, so run
                stream.write(f"store {self.store.path}: {q['file']} is {q['reason']}; moved to "
                             f"{q['moved_to']}, its runs are run again\n")
            self.store.add_experiment(self.experiment, [s.key for s in specs], label)
            done = self.store.keys("ok" if self.retry_failed else None)
            todo, seen = [], set()
            for s in specs:
                if s.key not in done and s.key not in seen:
                    seen.add(s.key)
                    todo.append(s)
            self.stats = {"tasks": len(specs), "stored_before": len({s.key for s in specs} & done),
                          "to_run": len(todo), "ran": 0, "failed": 0}
            stream.write(f"{label}: {len(specs)} runs, {self.stats['stored_before']} already in "
                         f"{self.store.path}, {len(todo)} to run (code {self.version})\n")
            if todo:
                prog = runs(label, len(todo), stream)
                self._buffer, self._flushed = [], time.perf_counter()
                try:
                    try:
                        if self.cluster:
                            self._run_dask(todo, paths, prog)
                        else:
                            self._run_pool(todo, paths, prog)
                    finally:  # what finished is stored, also when interrupted
                        self._store([], prog, flush=True)
                except KeyboardInterrupt:
                    total = len({s.key for s in specs})
                    stored = self.stats["stored_before"] + self.stats["ran"]
                    raise SweepError(f"interrupted: {stored} of {total} runs stored in "
                                     f"{self.store.path}; rerun the same command to do the other "
                                     f"{total - stored}") from None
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

    def _store(self, rows: list[dict], prog: Progress, flush: bool = False) -> None:
        """Buffer ``rows``; write the buffer as one file once ``flush_seconds`` have passed
        since the last write, when it holds the last of the runs to do, or when ``flush``."""
        self._buffer.extend(rows)
        now = time.perf_counter()
        # the last runs are written as soon as they are in, not after the cluster or the
        # pool has shut down (a LocalCluster takes most of a second to close)
        last = self.stats["ran"] + len(self._buffer) >= self.stats["to_run"]
        if not self._buffer or not (flush or last or now - self._flushed >= self.flush_seconds):
            return
        before = signals.requested()
        with signals.held():  # a signal here would leave the runs written but not counted
            rows, self._buffer = self._buffer, []
            self.store.append(rows)
            self._flushed = now
            self.stats["t_last_stored"] = time.perf_counter()
            failed = sum(r["status"] != "ok" for r in rows)
            self.stats["ran"] += len(rows)
            self.stats["failed"] += failed
            prog.update(len(rows), failed)
        if before is None and signals.requested() is not None:
            raise signals.Interrupted(signals.requested())
        if self.on_stored is not None:
            self.on_stored(rows)

    def _expect(self, todo: list[RunSpec], paths: dict, workers: int, what: str) -> None:
        """Print the expected duration of ``todo`` from a probe of its first run, timed here."""
        from orchestrator.sweeps.experiments import duration, probe

        if not self.estimate or not todo:
            return
        stream = self.progress_stream or sys.stderr
        first = todo[0]
        try:
            p = probe(Scenario(first.scenario), first.mode, paths[first.key])
        except Exception as e:  # noqa: BLE001 - only the estimate is lost; the run reports it
            stream.write(f"no estimate of the duration: the probe run failed "
                         f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})\n")
            return
        stops = [timing(Scenario(s.scenario)).stop_time for s in todo]
        w = max(1, min(workers, len(todo)))
        local = self.cluster in (None, "local")  # this machine's cores, shared with its load
        total = sum(p.run_s(t) for t in stops) / w * (p.contention(w) if local else 1.0)
        self.stats["expected_s"] = total
        stream.write(f"expected about {duration(total)} for {len(todo)} runs on {workers} {what} "
                     f"(a {p.seconds:g} s probe of the first took {p.wall_s:.2f} s here at load "
                     f"{p.load:.1f}; the ETA below follows the runs)\n")
        stream.flush()

    # -- process pool -------------------------------------------------------------------------
    def _run_pool(self, todo: list[RunSpec], paths: dict, prog: Progress) -> None:
        from orchestrator.sweeps.experiments import cap_workers

        n = cap_workers(self.workers, len(todo), self.progress_stream)
        self.stats["workers"] = n
        self._expect(todo, paths, n, "processes")
        self.stats["t_first_submit"] = time.perf_counter()
        prog.start()
        queue = deque(todo)
        while queue:
            # the one pool with the signal handling (sweeps/pool.py): on Ctrl-C or SIGTERM its
            # processes stop their runs between ticks, and none is left behind
            with process_pool(n) as ex:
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
            if broken:  # a process died: every run in flight is a suspect, rerun alone
                for s in futs.values():
                    self._store([self._row(s, self._isolated(s, paths[s.key]))], prog)

    def _isolated(self, spec: RunSpec, paths) -> dict:
        """Run a suspect (in flight when a pool process died) alone in a fresh process, up to
        ``retries`` more times: which of the runs in flight crashed is not known."""
        retries = self.retries if self.retries is not None else 2
        tries = 1 + retries
        for _ in range(retries):
            with process_pool(1) as one:
                try:
                    return one.submit(_pool_task, (spec, paths, self.hook)).result()
                except BrokenProcessPool:
                    pass
        return {"status": "failed", "error": f"the worker process died while running it, "
                                             f"{tries} attempts (a crash such as a segfault)"}

    # -- Dask ---------------------------------------------------------------------------------
    def _client(self, runs: int):
        from distributed import Client

        from orchestrator.sweeps.experiments import cap_workers

        stream = self.progress_stream or sys.stderr
        if self.cluster == "local":
            n = cap_workers(self.workers, runs, stream)
            cluster = LocalDask(n, {**DASK_SETTINGS,
                                    "distributed.scheduler.worker-saturation": self.saturation,
                                    "distributed.scheduler.allowed-failures": self.retries
                                    if self.retries is not None else 2})
            client = cluster.start()
        elif self.cluster.startswith(_SCHEMES):
            cluster = None
            try:
                client = Client(self.cluster)  # waits distributed.comm.timeouts.connect (30 s)
            except (OSError, TimeoutError) as e:
                raise SweepError(f"--cluster {self.cluster}: no Dask scheduler answered ({e})") from None
        else:
            raise SweepError(f"--cluster {self.cluster!r}: expected 'local' or tcp://HOST:PORT")
        try:
            self.retries = client.run_on_scheduler(_allowed_failures, self.retries)
            info = client.scheduler_info(n_workers=-1)
        except BaseException:
            client.close()
            if cluster is not None:
                cluster.close()
            raise
        nw = len(info["workers"])
        port = (info.get("services") or {}).get("dashboard")
        host = client.scheduler.address.split("://", 1)[-1].rsplit(":", 1)[0]
        dash = f"dashboard http://{host}:{port}/status" if port else "no dashboard"
        stream.write(f"dask: scheduler {client.scheduler.address}, {nw} workers, {dash}, a run is "
                     f"retried {self.retries} times if its "
                     f"{'run process' if self.run_process else 'worker'} dies\n")
        return client, cluster

    def _run_dask(self, todo: list[RunSpec], paths: dict, prog: Progress) -> None:
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        from orchestrator.sweeps.dask_plugin import ShipFmus

        client, cluster = self._client(len(todo))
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
                    client.register_plugin(ShipFmus(bundle, partial(install_bundle,
                                                                    run_processes=self.run_process)))
                    refs[pk] = bundle.digest
                refs[s.key] = refs[pk]
            threads = sum(client.nthreads().values()) or 1
            self.stats["workers"] = threads
            self._expect(todo, paths, threads, "Dask worker threads")
            self.stats["tasks_sent"] = 0
            self.stats["t_first_submit"] = time.perf_counter()
            prog.start()
            pending = deque(todo)
            by_key: dict = {}
            own = [0.0, 0]  # sum and count of the runs' own time so far

            def chunk_size() -> int:
                if not self.run_process or not own[1]:
                    return 1
                size = int(self.task_seconds / max(own[0] / own[1], 1e-3))
                return max(1, min(size, 64, math.ceil(len(pending) / (4 * threads))))

            def submit():
                chunk = [pending.popleft() for _ in range(min(chunk_size(), len(pending)))]
                key = "morphsurf-runs-" + hashlib.sha256("".join(s.key for s in chunk).encode()).hexdigest()[:32]
                by_key[key] = chunk
                self.stats["tasks_sent"] += 1
                return client.submit(execute_runs, [(s, refs[s.key]) for s in chunk], self.hook,
                                     self.retries, self.run_process, key=key)

            ac = as_completed([submit() for _ in range(min(2 * threads + 2, len(pending)))])
            watch = _WorkerWatch(self, client)
            for batch in self._batches(ac, watch):
                rows = []
                for f in batch:
                    chunk = by_key.pop(f.key)
                    try:
                        results = watch.result(f)
                    except (CancelledError, asyncio.CancelledError):
                        # the scheduler lost the task (a closed connection, a restart): not a
                        # result of the runs, so they are not stored and a rerun does them
                        raise SweepError(f"--cluster {self.cluster}: the scheduler cancelled runs "
                                         f"{chunk[0].key}... ({self.stats['ran'] + len(self._buffer)} "
                                         f"runs stored); rerun to do the rest") from None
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
                    for s, res in zip(chunk, results):
                        if res.get("task_time_s") is not None:
                            own[0] += res["task_time_s"]
                            own[1] += 1
                        rows.append(self._row(s, res))
                self._store(rows, prog)
                for _ in range(len(batch)):
                    if pending:
                        ac.add(submit())
        finally:
            try:
                client.close(timeout=2)
            except Exception:  # noqa: BLE001 - closing a client whose scheduler is gone
                pass
            if cluster is not None:
                cluster.close()

    def _batches(self, ac, watch: "_WorkerWatch"):
        """The finished futures of ``ac`` as they come, while ``watch`` sees workers."""
        while not ac.is_empty():
            batch = ac.next_batch(block=False)
            if batch:
                yield batch
                continue
            watch.check()
            time.sleep(0.05)


class _WorkerWatch:
    """Whether a Dask sweep's scheduler still has workers: :meth:`check` (at most once a
    second) raises a SweepError once it has had none for the runner's ``no_worker_timeout``;
    :meth:`result` waits for a future's result with the same watch (a finished task whose
    worker died is recomputed, and with no worker left would be waited for forever)."""

    def __init__(self, runner: "Runner", client):
        self.runner, self.client = runner, client
        self.alone: float | None = None
        self.checked = 0.0

    def _stored(self) -> int:
        r = self.runner
        return r.stats["ran"] + len(r._buffer)

    def check(self) -> None:
        now = time.monotonic()
        if now - self.checked < 1.0:
            return
        self.checked = now
        r = self.runner
        try:  # a scheduler that does not answer in 5 s counts as one without workers
            workers = len(self.client.nthreads(callback_timeout=5))
        except (TimeoutError, asyncio.TimeoutError):
            workers = 0
        except OSError as e:
            raise SweepError(f"--cluster {r.cluster}: the scheduler is gone ({e}); "
                             f"{self._stored()} runs stored, rerun to do the rest") from None
        if workers:
            self.alone = None
        elif self.alone is None:
            self.alone = now
        elif now - self.alone >= r.no_worker_timeout:
            raise SweepError(f"--cluster {r.cluster}: no Dask worker for {r.no_worker_timeout:g} s "
                             f"(every worker died or left); {self._stored()} runs stored, rerun "
                             "to do the rest when workers are back")

    def result(self, future):
        while True:
            try:
                return future.result(timeout=1.0)
            except (TimeoutError, asyncio.TimeoutError):
                self.check()
