"""Waits on events for the tests, bounded by a count of polls, never by the clock: on a loaded
machine each poll only takes longer, so a wait can never run out sooner there. The process a
test waits on ending first is the usual way such a wait ends early, and it is reported."""
from __future__ import annotations

import time
from typing import Callable

#: polls of 50 ms: about 5 min on an idle machine, more on a loaded one
POLLS = 6000


def poll_until(cond: Callable[[], bool], *, proc=None, polls: int = POLLS, every: float = 0.05) -> bool:
    """Poll ``cond()`` until it holds (True); False when ``proc`` (a Popen) ended first or after
    ``polls`` polls without it."""
    for _ in range(polls):
        if cond():
            return True
        if proc is not None and proc.poll() is not None:
            return cond()
        time.sleep(every)
    return cond()
