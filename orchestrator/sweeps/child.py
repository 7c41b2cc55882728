"""The run processes of a Dask worker: each worker thread keeps one persistent child process
that executes its runs, over a ``multiprocessing.connection`` pipe.

A Dask worker runs a task in a thread beside its event loop; our run is pure Python (the
master, the FMUs' Python code), so it and the event loop would share one GIL. Each worker
thread therefore hands its runs to a child process and only waits on the pipe (the GIL
released), and a run that segfaults kills only that child, not the worker with its queued runs
(docs/sweeps.md, Performance and Fault tolerance).

The protocol is the standard library's: :func:`multiprocessing.Pipe` makes the socket pair, and
its :class:`multiprocessing.connection.Connection` frames and pickles the messages both ways
(``send``/``recv``; ``recv`` raises ``EOFError`` once the other end is gone). The child's end
reaches it as an inherited file descriptor (``pass_fds``), wrapped there again as a
``Connection``. Only the process itself is ours (``subprocess.Popen`` of ``python -c``), not a
``concurrent.futures.ProcessPoolExecutor`` or a ``multiprocessing.Process``, because:

- Dask's nanny starts each worker as a daemonic ``multiprocessing`` process (the setting
  ``distributed.worker.daemon``, true by default), and ``multiprocessing`` refuses to start a
  child of a daemonic process ("daemonic processes are not allowed to have children"), which
  both of those would do; and on a scheduler with workers started by hand, the setting is
  theirs, not the sweep's;
- the worker is a threaded server (its event loop, the comm threads), which a pool's fork start
  method must not copy mid-use;
- a broken pool tells neither which run crashed nor how; the exit status of our process names
  the signal, which a crashed run's row reports (``killed by SIGSEGV``, tests/test_sweeps.py).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from multiprocessing import Pipe
from multiprocessing.connection import Connection

from fmus.common.errors import MorphsurfError
from orchestrator.cosim import signals
from orchestrator.sweeps.specs import BUNDLES, FmuBundle, RunSpec, bundle_paths, execute_run, worker_name

__all__ = ["RunProcess", "start_run_processes", "execute_in_run_process", "execute_runs", "install_bundle"]


def install_bundle(bundle: FmuBundle, folder, nthreads: int, run_processes: bool = True) -> None:
    """On a Dask worker (the setup of :class:`~orchestrator.sweeps.dask_plugin.ShipFmus`):
    write ``bundle``'s FMUs into ``folder`` and, with ``run_processes``, start one run process
    per worker thread now rather than at the first runs."""
    BUNDLES[bundle.digest] = bundle.write(folder)
    if run_processes:
        start_run_processes(nthreads)


def main(fd: int) -> None:
    """Entry point of a run process: ``(spec, fmus, hook)`` messages on the connection ``fd``,
    a result for each, until the connection closes (its worker ended)."""
    # Ctrl-C on a terminal reaches the whole process group: the sweep's own process handles
    # it; here it would only turn a run that is fine into a crash
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _exit_when_orphaned()
    conn = Connection(fd)
    # import what a run needs before saying ready: the start-up (about a second of imports) is
    # then part of the worker's start-up, not of its first run or of the sweep's time per run
    from orchestrator.scenarios import system  # noqa: F401, PLC0415
    conn.send({"ready": os.getpid()})
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        except Exception as e:  # e.g. a hook the run process cannot import
            out = {"status": "failed", "error": f"run process: cannot read the run: "
                                                f"{type(e).__name__}: {e}".splitlines()[0]}
        else:
            out = execute_run(*msg)
        try:
            conn.send(out)
        except OSError:  # the worker is gone: nobody waits for the result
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
        self.conn, theirs = Pipe()
        fd = theirs.fileno()
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", f"from orchestrator.sweeps.child import main; main({fd})"],
                stdin=subprocess.DEVNULL, env=env, close_fds=True, pass_fds=(fd,))
        finally:
            theirs.close()  # the child's copy is its own: its death closes the pipe
        self.ready = False

    def _died(self) -> ChildProcessError:
        rc = self.proc.wait()
        how = f"killed by {signal.Signals(-rc).name}" if rc < 0 else f"exit code {rc}"
        return ChildProcessError(how)

    def wait_ready(self) -> None:
        """Block until the process has imported what runs need (its first message)."""
        if not self.ready:
            try:
                self.conn.recv()
            except (EOFError, OSError):
                raise self._died() from None
            self.ready = True

    def run(self, spec: RunSpec, fmus, hook) -> dict:
        """The run's result; raises ``ChildProcessError`` (naming the signal) if the process died."""
        self.wait_ready()
        try:
            self.conn.send((spec, fmus, hook))
            return self.conn.recv()
        except (EOFError, OSError):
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

    ``fmus`` is as for :func:`~orchestrator.sweeps.specs.execute_run`; a bundle digest is
    resolved here, in the worker that the FMUs were shipped to.
    """
    where = worker_name()
    try:
        fmus = bundle_paths(fmus, where)  # resolved here: the files are in this worker's directory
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
