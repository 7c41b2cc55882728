"""SIGINT and SIGTERM as a clean stop: outside a co-simulation the signal raises
:class:`Interrupted` at once; inside one (where it could land in an FMU's Python code and turn
into an FMU error) it only sets a flag that the master's loop checks between ticks.

The CLI installs the handlers; every mode then ends with rc 128 + signal number (130, 143).
"""
from __future__ import annotations

import contextlib
import signal
import threading

__all__ = ["Interrupted", "STOP_SIGNALS", "install", "held", "deferred", "requested", "StopObserver", "worker_init",
           "exit_code", "note", "is_deferred"]

_state = {"signum": None, "defer": 0}


class Interrupted(KeyboardInterrupt):
    """The run was stopped by a signal; ``signum`` says which, ``partial`` may hold what was
    done (set by whoever catches it on the way up)."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(f"interrupted by {signal.Signals(signum).name}")
        self.signum = signum
        self.partial = None

    def __reduce__(self):
        # a pool worker's stopped run comes back to the parent as this exception: rebuilt from
        # its signal (the default, from the message, failed and broke the pool)
        return type(self), (self.signum,)


#: the signals that stop a run
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _handler(signum, frame):
    first = _state["signum"] is None
    if first:
        _state["signum"] = signum
    if _state["defer"] > 0 and first:
        return  # checked between ticks by StopObserver; FMU code is never interrupted
    raise Interrupted(signum)


def requested() -> int | None:
    """The signal received since :func:`install` (None if none)."""
    return _state["signum"]


def exit_code(signum: int | None = None) -> int:
    """128 + signal number: 130 for SIGINT, 143 for SIGTERM."""
    return 128 + int(signum if signum is not None else _state["signum"] or signal.SIGINT)


@contextlib.contextmanager
def install():
    """Handle SIGINT and SIGTERM in this (main) thread until the block ends."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    _state["signum"] = None
    for s in old:
        signal.signal(s, _handler)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        _state["signum"] = None  # a later co-simulation in this process starts unstopped


def note(signum: int) -> None:
    """Note a stop signal without raising (a worker's handler; its run stops at the next tick)."""
    if _state["signum"] is None:
        _state["signum"] = signum


def is_deferred() -> bool:
    """Whether a co-simulation (or a store write) is running in a :func:`held` block, where a
    signal must only be noted."""
    return _state["defer"] > 0


def _worker_handler(signum, frame):
    note(signum)


def worker_init() -> None:
    """Process-pool initializer: a worker stops its co-simulation cleanly on SIGTERM or SIGINT
    (its FMUs terminated and their extracted folders removed) instead of dying in FMU code.
    A worker only notes the signal: its run stops at the next tick, a run not yet started does
    not start, and the pool's shutdown ends the idle process."""
    _state["signum"] = None
    for s in STOP_SIGNALS:
        signal.signal(s, _worker_handler)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)  # blocked by the pool while forking


@contextlib.contextmanager
def held():
    """Within the block a first signal only sets the flag, also when one came before; the caller
    checks :func:`requested` after it (a store write and its count, never split by a signal)."""
    _state["defer"] += 1
    try:
        yield
    finally:
        _state["defer"] -= 1


@contextlib.contextmanager
def deferred():
    """Within the block a first signal only sets the flag (see :class:`StopObserver`); a signal
    that came before it stops the block at once."""
    with held():
        if _state["signum"] is not None:
            raise Interrupted(_state["signum"])
        yield


class StopObserver:
    """Master observer that raises :class:`Interrupted` between ticks once a signal came."""

    def on_tick(self, k: int, t: float) -> None:
        if _state["signum"] is not None:
            raise Interrupted(_state["signum"])
