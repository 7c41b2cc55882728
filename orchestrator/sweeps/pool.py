"""The one local process pool of the sweeps (experiments, the runner, the stability map), with
the signal handling: its workers stop their runs cleanly on SIGINT or SIGTERM, and a signal or
an error in the parent ends them before it goes on up (orchestrator/cosim/signals.py)."""
from __future__ import annotations

import contextlib
import signal
from concurrent.futures import ProcessPoolExecutor

from orchestrator.cosim import signals

__all__ = ["process_pool"]


class _Pool(ProcessPoolExecutor):
    """Forks its workers with SIGINT and SIGTERM blocked: a forked worker inherits the parent's
    handler (the CLI's, which raises), so a Ctrl-C between the fork and ``signals.worker_init``
    raised in the worker's bootstrap and printed "Process ForkProcess-N:" on the terminal. Blocked,
    the signal waits until worker_init has put the worker's own handler in place and unblocks."""

    def _spawn_process(self):
        old = signal.pthread_sigmask(signal.SIG_BLOCK, signals.STOP_SIGNALS)
        try:
            super()._spawn_process()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextlib.contextmanager
def process_pool(workers: int):
    """A ``ProcessPoolExecutor`` of ``workers`` processes for the block.

    A Ctrl-C reaches the workers too: each stops its run between ticks (its FMUs terminated,
    their folders removed) instead of failing inside FMU code (``signals.worker_init``). When
    anything leaves the block by an exception (an interrupt of the parent alone, an error), the
    workers are sent SIGTERM, which stops them the same way, the tasks not started are dropped
    and the pool is shut down before the exception goes on; no process is left behind. A block
    that ends normally shuts the pool down once its tasks are done (pending ones cancelled)."""
    pool = _Pool(workers, initializer=signals.worker_init)
    try:
        yield pool
    except BaseException:
        while True:
            try:
                for p in list((getattr(pool, "_processes", None) or {}).values()):
                    try:
                        p.terminate()
                    except Exception:  # noqa: BLE001 - already gone
                        pass
                pool.shutdown(wait=True, cancel_futures=True)
                break
            except KeyboardInterrupt:  # a second signal while stopping them: stop them all the same
                continue
        raise
    pool.shutdown(wait=True, cancel_futures=True)
