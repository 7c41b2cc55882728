"""The watch of a Dask sweep's workers: a sweep whose scheduler has had no worker for a while
(every worker died or left, none joined) ends with a SweepError saying so, instead of waiting
for good; its finished runs are stored (tests/test_cli_guards.py, a sweep with no worker left).
"""
from __future__ import annotations

import asyncio
import time

from orchestrator.sweeps.specs import SweepError

__all__ = ["WorkerWatch"]


class WorkerWatch:
    """Whether a Dask sweep's scheduler still has workers: :meth:`check` (at most once a
    second) raises a SweepError once it has had none for ``timeout`` s; :meth:`result` waits
    for a future's result with the same watch (a finished task whose worker died is
    recomputed, and with no worker left would be waited for forever).

    ``cluster`` names the scheduler in the messages; ``stored()`` is how many runs the sweep
    has stored so far."""

    def __init__(self, client, cluster: str, timeout: float, stored):
        self.client, self.cluster, self.timeout, self.stored = client, cluster, timeout, stored
        self.alone: float | None = None
        self.checked = 0.0

    def check(self) -> None:
        now = time.monotonic()
        if now - self.checked < 1.0:
            return
        self.checked = now
        try:  # a scheduler that does not answer in 5 s counts as one without workers
            workers = len(self.client.nthreads(callback_timeout=5))
        except (TimeoutError, asyncio.TimeoutError):
            workers = 0
        except OSError as e:
            raise SweepError(f"--cluster {self.cluster}: the scheduler is gone ({e}); "
                             f"{self.stored()} runs stored, rerun to do the rest") from None
        if workers:
            self.alone = None
        elif self.alone is None:
            self.alone = now
        elif now - self.alone >= self.timeout:
            raise SweepError(f"--cluster {self.cluster}: no Dask worker for {self.timeout:g} s "
                             f"(every worker died or left); {self.stored()} runs stored, rerun "
                             "to do the rest when workers are back")

    def result(self, future):
        while True:
            try:
                return future.result(timeout=1.0)
            except (TimeoutError, asyncio.TimeoutError):
                self.check()

    def batches(self, ac):
        """The finished futures of the ``as_completed`` ``ac`` as they come, while workers are seen."""
        while not ac.is_empty():
            batch = ac.next_batch(block=False)
            if batch:
                yield batch
                continue
            self.check()
            time.sleep(0.05)
