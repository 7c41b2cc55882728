"""The one progress reporter: a line saying how far a job is (one run's ticks, a sweep's runs,
a HIL run's objects), drawn in place on a terminal or written as a new line now and then.

Every progress display of morphsurf is a :class:`Progress` with its own line: the run's bar
(``observers.ProgressBar``), the runs of a sweep, a compare or a stability map
(:func:`runs`), and the live line of ``morphsurf hil``.
"""
from __future__ import annotations

import math
import os
import sys
import time
from typing import Callable, TextIO

__all__ = ["Progress", "runs"]


class Progress:
    """How far a job is, on ``stream`` (default stderr).

    ``text(progress)`` makes the line from ``done``, ``failed``, ``total`` and the clock
    (``elapsed``, ``rate``, ``eta``). On a terminal (``in_place`` None: the stream is a TTY and
    TERM is not "dumb"; True: draw as on one, whatever the stream) the line is redrawn in place
    at most every ``interval`` s; elsewhere a new line is written every ``every`` s (None:
    nothing). Nothing is shown before the job has taken ``after`` s. :meth:`close` writes the
    last line (with ``end`` after it) unless it is the one just written.
    """

    def __init__(self, text: Callable[["Progress"], str], total: int | None = None,
                 stream: TextIO | None = None, *, in_place: bool | None = None, interval: float = 0.0,
                 every: float | None = 5.0, after: float = 0.0):
        self.text, self.total = text, total
        self.stream = stream if stream is not None else sys.stderr
        if in_place is None:
            isatty = getattr(self.stream, "isatty", None)
            in_place = bool(isatty and isatty() and os.environ.get("TERM") != "dumb")
        self.in_place = in_place
        self.interval, self.every, self.after = float(interval), every, float(after)
        self.done = self.failed = 0
        self.shown = None
        self.start()

    @property
    def active(self) -> bool:
        """Whether anything is ever shown."""
        return self.in_place or self.every is not None

    def start(self) -> None:
        """The clock of the rate and the ETA starts (nothing is shown before ``after`` s)."""
        self.t0 = time.monotonic()
        self._next = self.t0 + self.after + (0.0 if self.in_place or self.every is None else self.every)

    @property
    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    @property
    def rate(self) -> float:
        """Done per second so far."""
        el = self.elapsed
        return self.done / el if el > 0 else 0.0

    @property
    def eta(self) -> float:
        """Seconds to go at the rate so far (inf before the first is done)."""
        r = self.rate
        return (self.total - self.done) / r if r > 0 and self.total is not None else math.inf

    def update(self, done: int = 0, failed: int = 0) -> None:
        """``done`` more finished (``failed`` of them failed); the line is drawn when it is due."""
        self.done += done
        self.failed += failed
        if not self.active:
            return
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + (self.interval if self.in_place else self.every)
        self._draw()

    def _draw(self, end: str = "") -> None:
        line = self.text(self)
        self.stream.write(("\r" + line + end) if self.in_place else (line + end + "\n"))
        self.stream.flush()
        self.shown = (self.done, self.failed)

    def close(self, end: str = "") -> None:
        """The last line: redrawn in place once something was shown (ended by a newline), or
        written as a line when it says more than the last one written."""
        if self.in_place and self.shown is not None:
            self._draw(end + "\n")
        elif not self.in_place and self.every is not None and self.shown != (self.done, self.failed):
            self._draw(end)


def runs(label: str, total: int, stream: TextIO | None = None, every: float | None = 5.0) -> Progress:
    """Progress of ``total`` runs: done, failed, the rate and the ETA, as sweeps print it (on a
    terminal a live line; elsewhere a line every ``every`` s, None: nothing)."""
    return Progress(lambda p: (f"{label}: {p.done}/{p.total} done, {p.failed} failed, "
                               f"{p.rate:.2f} runs/s, ETA {p.eta:.0f} s, {p.elapsed:.0f} s elapsed"),
                    total, stream, every=every)
