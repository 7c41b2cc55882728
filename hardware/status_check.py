"""The board's STATUS replies judged against what a working board can send: the prototype's
stroke (``hardware/prototype.toml`` through the protocol spec), the clamp and flag bits the
protocol defines, and counters that only grow; and its law replies (LAW_ACK, LAW_OUTPUT): a
mode the protocol defines, evaluation counts that only grow within one START_LAW, the next
evaluation within the longest period, finite heights within the law's stroke. The serial link
raises ``BoardFault`` on a reply this finds impossible; the HIL run then levels and stops the
surface and ends with an error.
"""

from __future__ import annotations

import math

from . import protocol as P

__all__ = ["check_status", "check_law_reply"]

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
