"""Real-time pacing of the co-simulation master: tick k starts no earlier than ``k * base_step``
after the start on the wall clock, deadline overruns are counted in a histogram, and a late
loop is re-anchored (skip-to-now, no burst of catch-up ticks).

The master calls :meth:`RealTimePacer.begin` before its first tick, :meth:`wait` before each
tick and :meth:`done` after it; without a pacer it runs as fast as it can (the default).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

__all__ = ["RealTimePacer", "PacingReport", "LATENESS_BINS"]

# Upper edges of the lateness histogram, in periods of the base tick (last bin: beyond).
LATENESS_BINS = (0.0, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0)


@dataclass
class PacingReport:
    """What the pacer measured; ``histogram[i]`` counts ticks whose lateness (finish minus
    deadline, in base periods) is at most ``LATENESS_BINS[i]`` and above the previous edge; the
    last entry counts the rest. Bin 0 (lateness <= 0) holds the ticks that met their deadline."""

    period_s: float
    ticks: int = 0
    overruns: int = 0
    skips: int = 0
    slip_s: float = 0.0
    max_lateness_s: float = 0.0
    max_work_s: float = 0.0
    histogram: list = field(default_factory=lambda: [0] * (len(LATENESS_BINS) + 1))

    @property
    def overrun_share(self) -> float:
        return self.overruns / self.ticks if self.ticks else 0.0

    def as_dict(self) -> dict:
        labels = ["<=0"] + [f"({a:g},{b:g}]" for a, b in zip(LATENESS_BINS, LATENESS_BINS[1:])] + \
                 [f">{LATENESS_BINS[-1]:g}"]
        return {"period_s": self.period_s, "ticks": self.ticks, "overruns": self.overruns,
                "overrun_share": self.overrun_share, "skips": self.skips, "slip_s": self.slip_s,
                "max_lateness_s": self.max_lateness_s, "max_work_s": self.max_work_s,
                "catch_up_policy": RealTimePacer.policy,
                "lateness_histogram_periods": dict(zip(labels, self.histogram))}


class RealTimePacer:
    """Pace master ticks to the wall clock.

    Tick k's start deadline is ``anchor + (k - k_anchor) * period`` computed from integers
    (never an accumulated float); its finish deadline is the next tick's start. A tick that
    finishes after its finish deadline is an overrun, binned by its lateness. Catch-up policy
    (``policy``): a late tick starts at once, without sleeping; when a tick would start more
    than ``max_lag`` periods behind schedule, the schedule is re-anchored to now (a *skip*,
    counted, its lag added to ``slip_s``): the loop never bursts through missed ticks, and
    simulated time then runs behind the wall clock by ``slip_s``.

    Parameters
    ----------
    period : float
        The master's base step, s.
    max_lag : float
        Lag, in periods, beyond which the schedule is re-anchored.
    clock, sleep : callables
        ``time.perf_counter``-like clock and ``time.sleep``-like sleep (for tests).
    """

    policy = "late ticks start at once; more than max_lag periods behind: re-anchor to now (skip, counted); never a burst"

    def __init__(self, period: float, max_lag: float = 1.0,
                 clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep):
        if not period > 0:
            raise ValueError(f"period must be > 0, got {period!r}")
        self.period = float(period)
        self.max_lag = float(max_lag)
        self.clock, self.sleep = clock, sleep
        self.report = PacingReport(self.period)
        self._anchor_t: float | None = None
        self._anchor_k = 0
        self._started = 0.0

    def _deadline(self, k: int) -> float:
        return self._anchor_t + (k - self._anchor_k) * self.period

    def begin(self, k: int) -> None:
        """Anchor tick ``k`` at now."""
        self._anchor_t, self._anchor_k = self.clock(), int(k)

    def wait(self, k: int) -> None:
        """Sleep until tick ``k``'s start (or re-anchor when too late); call before the tick."""
        if self._anchor_t is None:
            self.begin(k)
        now = self.clock()
        lag = now - self._deadline(k)
        if lag > self.max_lag * self.period:
            self.report.skips += 1
            self.report.slip_s += lag
            self.begin(k)
        else:
            while True:
                left = self._deadline(k) - self.clock()
                if left <= 0:
                    break
                self.sleep(left)
        self._started = self.clock()

    def done(self, k: int) -> None:
        """Record tick ``k``'s finish (call after its steps and observers)."""
        now = self.clock()
        r = self.report
        r.ticks += 1
        r.max_work_s = max(r.max_work_s, now - self._started)
        late = now - self._deadline(k + 1)
        r.max_lateness_s = max(r.max_lateness_s, late)
        if late > 0:
            r.overruns += 1
        x = late / self.period
        for i, edge in enumerate(LATENESS_BINS):
            if x <= edge:
                r.histogram[i] += 1
                break
        else:
            r.histogram[-1] += 1
