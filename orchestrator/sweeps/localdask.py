"""A Dask cluster on this machine for ``--cluster local`` (a scheduler and single-threaded
worker processes, each in a session of its own), and the Dask settings of the sweeps' clusters.

Only the Dask backend (orchestrator/sweeps/backends.py) uses it; it imports ``distributed``
(the 'cluster' extra) when it starts a cluster.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from fmus.common.procs import owned_tempdir, preexec_die_with_parent
from orchestrator.sweeps.specs import SweepError

__all__ = ["SCHEMES", "NO_WORKER_TIMEOUT", "DASK_SETTINGS", "dask_env", "LocalDask", "allowed_failures"]


#: address schemes of a Dask scheduler
SCHEMES = ("tcp://", "tls://", "ws://", "wss://", "inproc://")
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
        self.client = close_client(self.client)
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
            shutil.rmtree(self.dir, ignore_errors=True)
            self.dir = None


def close_client(client) -> None:
    """Close a Dask client if there is one (a client whose scheduler is gone may fail to close:
    that is not an error here); returns None, the client's new value."""
    if client is not None:
        try:
            client.close(timeout=2)
        except Exception:  # noqa: BLE001 - closing a client whose scheduler is gone
            pass
    return None


def allowed_failures(n=None, dask_scheduler=None):
    """Run on the scheduler: set its ``allowed_failures`` to ``n`` (None: keep it); return it."""
    if n is not None:
        dask_scheduler.allowed_failures = int(n)
    return dask_scheduler.allowed_failures
