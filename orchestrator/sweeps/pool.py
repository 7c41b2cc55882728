"""The process pool of the runner's pool backend (orchestrator/sweeps/backends.py), with the
signal handling: its workers stop their runs cleanly on SIGINT or SIGTERM, and a signal or
an error in the parent ends them before it goes on up (orchestrator/cosim/signals.py).

Workers die with their parent: each asks for SIGHUP when its parent dies (Linux
``prctl(PR_SET_PDEATHSIG)``, fmus/common/procs.py) and watches its parent from a thread
elsewhere; an orphaned worker stops its run at the next tick (its FMUs terminated, their
folders removed) and exits instead of waiting on the pool's pipe for good, so a SIGKILLed
sweep leaves no process and no held lock behind (tests/test_signals.py).

Only public API of the standard library: the pool's processes come from a ``multiprocessing``
context of our own (``mp_context``, :class:`_Context`), the fork context whose ``Process``
starts each worker with the stop signals blocked and keeps it, so that the pool can be ended
with ``Process.terminate`` (tests/test_layout.py scans the project for private attributes of
the standard library's executors and processes)."""
from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from functools import partial

from fmus.common.procs import die_with_parent
from orchestrator.cosim import signals

__all__ = ["process_pool"]


_FORK = multiprocessing.get_context("fork")


class _Worker(_FORK.Process):
    """A pool process forked with SIGINT and SIGTERM blocked: a forked worker inherits the
    parent's handler (the CLI's, which raises), so a Ctrl-C between the fork and
    ``signals.worker_init`` raised in the worker's bootstrap and printed "Process ForkProcess-N:"
    on the terminal. Blocked, the signal waits until worker_init has put the worker's own handler
    in place and unblocks."""

    def start(self):
        old = signal.pthread_sigmask(signal.SIG_BLOCK, signals.STOP_SIGNALS)
        try:
            super().start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


class _Context:
    """The pool's ``mp_context``: the fork context (everything else is its own), whose
    ``Process`` is a :class:`_Worker` recorded in ``started``."""

    def __init__(self):
        self.started: list[_Worker] = []

    def __getattr__(self, name):
        return getattr(_FORK, name)

    def Process(self, *args, **kwargs):  # noqa: N802 - the context's API
        p = _Worker(*args, **kwargs)
        self.started.append(p)
        return p


class _Pool(ProcessPoolExecutor):
    """The executor on a :class:`_Context`, each task run by :func:`_in_worker`."""

    def __init__(self, workers: int):
        self.context = _Context()
        super().__init__(workers, mp_context=self.context, initializer=_worker_start,
                         initargs=(os.getpid(),))

    def submit(self, fn, /, *args, **kwargs):
        return super().submit(partial(_in_worker, fn), *args, **kwargs)

    def terminate(self) -> None:
        """SIGTERM to every live process of the pool."""
        for p in self.context.started:
            try:
                if p.is_alive():
                    p.terminate()
            except (OSError, ValueError, AssertionError):  # already gone or reaped
                pass


#: the worker's parent pid and whether a task runs (set in each worker by _worker_start)
_worker = {"parent": None, "busy": False}


def _orphaned() -> bool:
    return _worker["parent"] is not None and os.getppid() != _worker["parent"]


def _on_signal(signum, frame):
    """A worker's SIGINT/SIGTERM: noted (its run stops at the next tick); an orphan's ends it:
    at once when idle, by unwinding a task outside a run, at the next tick inside one."""
    signals.note(signum)
    if not _orphaned():
        return
    if not _worker["busy"]:
        os._exit(128 + signum)
    if not signals.is_deferred():
        raise signals.Interrupted(signum)


def _on_parent_death(signum, frame):
    """SIGHUP, the parent-death signal asked for: a stop like SIGTERM when the parent is gone;
    ignored otherwise (the kernel also sends it when the thread that forked the worker ends)."""
    if _orphaned():
        _on_signal(signal.SIGTERM, frame)


def _watch_parent(every: float = 0.25) -> None:
    """Where the kernel sends no parent-death signal: note it from a thread (the run stops at the
    next tick), and end an idle orphan."""
    while True:
        time.sleep(every)
        if _orphaned():
            signals.note(signal.SIGTERM)
            if not _worker["busy"]:
                os._exit(128 + signal.SIGTERM)


def _worker_start(parent: int) -> None:
    """Pool initializer: the signal handling of :func:`signals.worker_init`, plus death with
    the parent."""
    _worker["parent"] = parent
    signals.worker_init()
    for s in signals.STOP_SIGNALS:
        signal.signal(s, _on_signal)
    signal.signal(signal.SIGHUP, _on_parent_death)
    if not die_with_parent(signal.SIGHUP, parent):
        threading.Thread(target=_watch_parent, name="orphan-watch", daemon=True).start()


def _in_worker(fn, *args, **kwargs):
    """A task in a worker; an orphan exits after it (nobody reads its result)."""
    _worker["busy"] = True
    try:
        return fn(*args, **kwargs)
    finally:
        _worker["busy"] = False
        if _orphaned():
            os._exit(128 + signal.SIGTERM)


@contextlib.contextmanager
def process_pool(workers: int):
    """A ``ProcessPoolExecutor`` of ``workers`` processes for the block.

    A Ctrl-C reaches the workers too: each stops its run between ticks (its FMUs terminated,
    their folders removed) instead of failing inside FMU code (``signals.worker_init``). When
    anything leaves the block by an exception (an interrupt of the parent alone, an error), the
    workers are sent SIGTERM, which stops them the same way, the tasks not started are dropped
    and the pool is shut down before the exception goes on; no process is left behind. A block
    that ends normally shuts the pool down once its tasks are done (pending ones cancelled)."""
    pool = _Pool(workers)
    try:
        yield pool
    except BaseException:
        while True:
            try:
                pool.terminate()
                pool.shutdown(wait=True, cancel_futures=True)
                break
            except KeyboardInterrupt:  # a second signal while stopping them: stop them all the same
                continue
        raise
    pool.shutdown(wait=True, cancel_futures=True)
