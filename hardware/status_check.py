"""The board's STATUS replies judged against what a working board can send: the prototype's
stroke (``hardware/prototype.toml`` through the protocol spec), the clamp and flag bits the
protocol defines, and counters that only grow; against what was commanded and what time allows
(:class:`Plausibility`: counters and the board's clock advancing with the frames exchanged,
heights following the firmware's motion law from the previous reply, targets equal to the
command); and its law replies (LAW_ACK, LAW_OUTPUT): a
mode the protocol defines, evaluation counts that only grow within one START_LAW, the next
evaluation within the longest period, finite heights within the law's stroke. The serial link
raises ``BoardFault`` on a reply this finds impossible; the HIL run then levels and stops the
surface and ends with an error.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from fmus.actuator_dynamics.core import FirmwareMotion, firmware_step

from . import protocol as P

__all__ = ["check_status", "check_law_reply", "check_motion", "Plausibility", "MOTION_TOL_MM"]

#: STATUS counters that only grow (modulo 2**16, the firmware's uint16 wrap)
_COUNTERS = ("frames_ok", "frames_lost", "duplicates", "watchdog_trips")
_FLAG_BITS = sum(P.SPEC["flags"].values())


def check_status(st, previous=None) -> str | None:
    """What is impossible about STATUS ``st`` for the prototype (``hardware/prototype.toml``
    via the protocol spec), given the ``previous`` STATUS of the same boot; None when nothing is.

    Checked: every target and output height within [0, stroke]; no actuator clamped low and high
    at once, no clamp or flag bit beyond those defined; the board's time and its counters never
    going back (half-range comparison, so a uint16 wrap is growth); watchdog trips at most one
    per watchdog period of board time, plus one. (Accepted frames are not bounded by the frames
    this side sent: another client on the port is allowed.)
    """
    stroke = P.STROKE
    for name in ("target", "output"):
        bad = [k for k, v in enumerate(getattr(st, name)) if not 0 <= v <= stroke]
        if bad:
            k = bad[0]
            return (f"{name} height {getattr(st, name)[k] / 10:g} mm of channel {k} is beyond the "
                    f"stroke of {stroke / 10:g} mm")
    every = (1 << P.N_ACT) - 1
    if st.clamped_low & st.clamped_high:
        k = (st.clamped_low & st.clamped_high).bit_length() - 1
        return f"channel {k} clamped low and high at once"
    if (st.clamped_low | st.clamped_high) & ~every:
        return f"clamp bits beyond the {P.N_ACT} channels (0x{st.clamped_low:04x}, 0x{st.clamped_high:04x})"
    if st.flags & ~_FLAG_BITS:
        return f"undefined flag bits 0x{st.flags & ~_FLAG_BITS:02x}"
    if st.law_mode not in P.LAW_MODES:
        return f"law mode {st.law_mode} is none of {sorted(P.LAW_MODES)}"
    if previous is None:
        return None
    if (st.time_ms - previous.time_ms) % 2**32 >= 2**31:
        return f"board time went back from {previous.time_ms} to {st.time_ms} ms"
    grew = {}
    for name in _COUNTERS + tuple(f"rejected[{k}]" for k in range(len(st.rejected))):
        if name.startswith("rejected"):
            k = int(name[9:-1])
            new, old = st.rejected[k], previous.rejected[k]
        else:
            new, old = getattr(st, name), getattr(previous, name)
        d = (new - old) % 2**16
        if d >= 2**15:
            return f"{name} went back from {old} to {new}"
        grew[name] = d
    trips = 1 + (st.time_ms - previous.time_ms) % 2**32 // P.SPEC["safety"]["watchdog_ms"]
    if grew["watchdog_trips"] > trips:
        return (f"watchdog_trips grew by {grew['watchdog_trips']} in "
                f"{(st.time_ms - previous.time_ms) % 2**32} ms of board time (at most {trips})")
    return None


_LAW = P.SPEC["law"]
_NONE = 0xFFFFFFFF     # LAW_OUTPUT.tick before the first evaluation


def check_law_reply(msg, previous=None, objects: int | None = None, stroke: float | None = None) -> str | None:
    """What is impossible about a LAW_ACK or LAW_OUTPUT ``msg``, given the ``previous`` reply of
    the same kind since the last START_LAW, the law layout's ``objects`` (PONG's) and the
    ``stroke`` START_LAW sent (scenario unit; None when unknown); None when nothing is.

    Checked: the mode is one of [law.modes]; the next evaluation no further than the longest
    period ([law] max_period_ms); LAW_ACK: objects received of the set being assembled within
    the layout's, evaluations never going back; LAW_OUTPUT: its tick never going back, every
    height finite and (with ``stroke``) within [0, stroke] (the law clamps to the stroke; a
    float32 rounding of it allowed).
    """
    name = msg.NAME
    if msg.mode not in P.LAW_MODES:
        return f"{name} law mode {msg.mode} is none of {sorted(P.LAW_MODES)}"
    if msg.next_us > _LAW["max_period_ms"] * 1000:
        return f"{name} next evaluation in {msg.next_us} us, beyond the longest period of {_LAW['max_period_ms']} ms"
    if isinstance(msg, P.LawAck):
        if objects is not None and msg.blocks > objects:
            return f"LAW_ACK has {msg.blocks} objects of a set received, the law takes {objects}"
        if previous is not None and msg.ticks < previous.ticks:
            return f"LAW_ACK evaluations went back from {previous.ticks} to {msg.ticks}"
        return None
    bad = [k for k, v in enumerate(msg.z) if not math.isfinite(v)]
    if bad:
        return f"LAW_OUTPUT height {msg.z[bad[0]]!r} of node {bad[0]} is not finite"
    if stroke is not None:
        tol = 1e-6 * max(stroke, 1.0)
        bad = [k for k, v in enumerate(msg.z) if not -tol <= v <= stroke + tol]
        if bad:
            return f"LAW_OUTPUT height {msg.z[bad[0]]:g} of node {bad[0]} is beyond the law's stroke of {stroke:g}"
    if previous is not None and msg.tick != _NONE and previous.tick != _NONE and msg.tick < previous.tick:
        return f"LAW_OUTPUT tick went back from {previous.tick} to {msg.tick}"
    if previous is not None and msg.tick == _NONE and previous.tick != _NONE:
        return f"LAW_OUTPUT has no evaluation after tick {previous.tick}"
    return None


# --- what was commanded and what time allows ------------------------------------------------------
_FRAME_MS = P.SPEC["actuator"]["frame_us"] / 1000.0      # the board's clock counts pulse frames
_BYTE_MS = 10 * 1000.0 / P.SPEC["protocol"]["baudrate"]  # 8N1: ten bits a byte on the wire
#: the firmware's motion law (hardware/firmware/morphsurf_fw.ino, control_tick), in mm: every
#: pulse frame all actuators move along the straight line to the target, the farthest by
#: slew·frame, positions in 1/256 of 0.1 mm (fmus.actuator_dynamics.core.firmware_step)
_MOTION = FirmwareMotion(slew=P.SPEC["safety"]["slew_rate"] / 10.0, period=_FRAME_MS / 1000.0,
                      resolution=0.1, stroke=P.STROKE / 10.0)
#: how far a reported height may lie outside the motion law's envelope: the reply reports the
#: position rounded to 0.1 mm from 1/256 of it (half a unit at each end) and the law truncates
#: each actuator's share of a tick toward zero (below 1/256 unit a tick, added per tick)
MOTION_TOL_MM = 0.2


def _law(z_mm: np.ndarray, target_mm: np.ndarray, ticks: int) -> np.ndarray:
    if ticks <= 0:
        return z_mm.copy()
    return firmware_step(z_mm, target_mm, 0.0, ticks * _MOTION.period, _MOTION)


def check_motion(st, previous, targets_held: bool = True) -> str | None:
    """What the firmware's motion law cannot give between STATUS ``previous`` and ``st`` of
    one boot; None when nothing.

    The board's clock counts pulse frames, and the law moves once a frame: between the two
    replies it took the frames their clocks differ by, one more or less (a frame's tick may
    fall on either side of a reply). With ``targets_held`` (nothing but the request ``st``
    answers could have changed the targets since ``previous``: no retried frame, no law, no
    watchdog trip) every height lies between where the law puts it after the fewest and the
    most ticks from ``previous``'s heights towards its targets, within :data:`MOTION_TOL_MM`;
    otherwise no height moved further than the slew allows in the most ticks.
    """
    frames = ((st.time_ms - previous.time_ms) % 2**32) / _FRAME_MS
    lo, hi = max(0, math.ceil(frames) - 1), math.floor(frames) + 1
    z0, z = P.fixed_to_mm(previous.output), P.fixed_to_mm(st.output)
    tol = MOTION_TOL_MM + hi * 0.1 / 256
    if targets_held:
        target = P.fixed_to_mm(previous.target)
        a, b = _law(z0, target, lo), _law(z0, target, hi)
        low, high = np.minimum(a, b) - tol, np.maximum(a, b) + tol
        bad = np.flatnonzero((z < low) | (z > high))
        if bad.size:
            k = int(bad[0])
            return (f"output height {z[k]:g} mm of channel {k} is not where the motion law puts it: from "
                    f"{z0[k]:g} mm towards {target[k]:g} mm in {lo} to {hi} frames of "
                    f"{_FRAME_MS:g} ms it is within [{min(a[k], b[k]):g}, {max(a[k], b[k]):g}] mm "
                    f"(+- {tol:.2g} mm)")
        return None
    reach = hi * _MOTION.slew * _MOTION.period + tol
    moved = np.abs(z - z0)
    k = int(np.argmax(moved))
    if moved[k] > reach:
        return (f"output height of channel {k} moved {moved[k]:g} mm (from {z0[k]:g} to {z[k]:g}) in "
                f"{hi} frames at most, beyond the slew limit's {reach:g} mm")
    return None


def _expected_target(msg, st) -> tuple | None:
    """The targets a STATUS must report right after applying ``msg`` (None: not a command)."""
    if isinstance(msg, P.SetHeights):
        return P.check_heights(msg.height)[0]
    if isinstance(msg, P.Level):
        return (min(max(int(msg.height), 0), P.STROKE),) * P.N_ACT
    if isinstance(msg, P.Stop):
        return tuple(st.output)   # held where the actuators are
    return None


class Plausibility:
    """The STATUS replies of one boot checked against each other, what this side commanded and
    the time the frames exchanged took on the wire (:meth:`check`)."""

    #: replies kept to bound the clock over (the longer, the slower a clock that is caught)
    WINDOW = 32

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        """A new boot (or a link that sent a frame it cannot account for) starts afresh."""
        self._recent: deque = deque(maxlen=self.WINDOW)   # (STATUS, wire bytes before it)
        self.wire_bytes = 0       # bytes of clean exchanges since the first STATUS of this boot
        self.held = True          # nothing but the next request can have changed the targets
        self.answered = 0         # requests of this side answered since the last STATUS

    def exchanged(self, request_bytes: int, clean: bool) -> None:
        """A request of ``request_bytes`` was answered; ``clean``: at its first attempt, nothing
        stale read (its bytes then crossed the wire after the last reply, before the next)."""
        self.answered += 1
        if clean:
            self.wire_bytes += request_bytes
        else:
            self.held = False

    def replied(self, reply_bytes: int, clean: bool) -> None:
        if clean:
            self.wire_bytes += reply_bytes

    def check(self, st, msg, clean: bool) -> str | None:
        """What is implausible about ``st``, the reply to ``msg``; None when nothing. Call after
        :func:`check_status` passed, before :meth:`replied` of ``st``'s own bytes.

        Checked against the previous STATUS of the boot: its counters frames_ok + duplicates
        grew (the board counts every frame it answers: a reply that did not count its own
        request is replayed or frozen); its clock advanced by at least the wire time of the
        clean exchanges since each of the last :data:`WINDOW` replies, less one frame (the
        clock counts whole frames); its heights follow the motion law (:func:`check_motion`);
        and a command's reply reports the command's targets (clamped to the stroke), unless a
        watchdog trip or a retry may have changed them since."""
        prev = self._recent[-1][0] if self._recent else None
        why = None
        if prev is not None:
            grew = ((st.frames_ok - prev.frames_ok) + (st.duplicates - prev.duplicates)) % 2**16
            if grew == 0:
                why = (f"frames_ok {st.frames_ok} and duplicates {st.duplicates} did not grow since the "
                       f"last STATUS: the board did not count the frame it answered (a replayed or "
                       f"frozen reply)")
            for old, before in self._recent if why is None else ():
                wire_ms = (self.wire_bytes - before) * _BYTE_MS
                board_ms = (st.time_ms - old.time_ms) % 2**32
                if board_ms < wire_ms - _FRAME_MS - 1.0:
                    why = (f"board time advanced {board_ms} ms (from {old.time_ms} to {st.time_ms} ms) "
                           f"while {self.wire_bytes - before} bytes crossed the wire at "
                           f"{P.SPEC['protocol']['baudrate']} baud, {wire_ms:.1f} ms (a clock that stopped "
                           f"or answers from the past)")
                    break
            if why is None:
                # the targets held since prev: no retry, no law, no watchdog trip, and no frame
                # but this side's counted (another client on the port may have commanded)
                steady = self.held and clean and st.law_mode == prev.law_mode == 0 \
                    and st.watchdog_trips == prev.watchdog_trips and grew == self.answered
                why = check_motion(st, prev, steady)
        if why is None and clean and st.law_mode == 0 and (prev is None or st.watchdog_trips == prev.watchdog_trips):
            # (a duplicate's reply reports what its first copy set: the same targets)
            want = _expected_target(msg, st)
            if want is not None and tuple(st.target) != tuple(want):
                k = next(i for i, (a, b) in enumerate(zip(st.target, want)) if a != b)
                why = (f"target of channel {k} is {st.target[k] / 10:g} mm after {type(msg).__name__} "
                       f"commanded {want[k] / 10:g} mm")
        if why is None:
            self._recent.append((st, self.wire_bytes))
            self.held, self.answered = True, 0
        return why
