"""The board's STATUS replies judged against what a working board can send: the prototype's
stroke (``hardware/prototype.toml`` through the protocol spec), the clamp and flag bits the
protocol defines, and counters that only grow. The serial link raises ``BoardFault`` on a reply
this finds impossible; the HIL run then levels and stops the surface and ends with an error.
"""
from __future__ import annotations

from . import protocol as P

__all__ = ["check_status"]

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
