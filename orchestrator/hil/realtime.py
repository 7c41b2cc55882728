"""Real-time scheduling of a HIL run in real time: the loop's thread under SCHED_FIFO while the
run lasts, so that processes of normal priority (a busy machine) cannot delay its ticks.

Linux gives a thread's policy to the threads and processes it starts: raised before the rig
and the components start, the link's worker, the camera's grabber, the rig's world thread and
the simavr harness share it. Where the system refuses it (no CAP_SYS_NICE, an RLIMIT_RTPRIO
of 0, another OS) the run goes on at normal priority and its summary says why
(``extra["realtime"]``).
"""
from __future__ import annotations

import contextlib
import os

__all__ = ["PRIORITY", "realtime_scheduling"]

#: SCHED_FIFO priority of the loop (1..99): above every normal process, below the kernel's own
#: real-time threads (50 and up on a PREEMPT_RT kernel)
PRIORITY = 20


@contextlib.contextmanager
def realtime_scheduling(enabled: bool = True, priority: int = PRIORITY):
    """Run the block under SCHED_FIFO ``priority`` (the calling thread, and what it starts);
    yields a one-line note of what was set, or why not. The thread's own policy is restored at
    the end."""
    if not enabled:
        yield "normal priority (real-time scheduling not asked for)"
        return
    setter = getattr(os, "sched_setscheduler", None)
    if setter is None:
        yield "normal priority: this system has no sched_setscheduler (real-time scheduling is Linux's)"
        return
    old = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        setter(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as e:
        yield (f"normal priority: SCHED_FIFO {priority} refused ({e.strerror}; it needs root or "
               f"CAP_SYS_NICE, or an RLIMIT_RTPRIO of {priority} or more)")
        return
    try:
        yield f"SCHED_FIFO priority {priority} (the loop, the link, the camera and the simulated rig)"
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, old[0], old[1])
