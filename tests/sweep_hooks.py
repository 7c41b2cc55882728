"""Task hooks the sweep tests run inside worker processes (importable there through
PYTHONPATH): they log each attempt to a file, slow runs down, or crash the worker."""
from __future__ import annotations

import ctypes
import faulthandler
import os
import time


def log_and_sleep(log: str, seconds: float, spec) -> None:
    """Append 'key pid' to ``log`` and sleep (a run long enough to be caught in flight)."""
    with open(log, "a") as f:
        f.write(f"{spec.key} {os.getpid()}\n")
    time.sleep(seconds)


def segfault_seed(log: str, seed: int, spec) -> None:
    """Log the attempt; segfault this process (read address 0) for the run with ``seed``."""
    with open(log, "a") as f:
        f.write(f"{spec.key} {spec.seed} {os.getpid()}\n")
    if spec.seed == seed:
        faulthandler.disable()  # no fatal-error dump from pytest's handler in a forked child
        ctypes.string_at(0)
