"""A board that answers STATUS with what no working board can send: the check of each reply
against the prototype, on the real firmware's replies (simavr) and on variants of them, and the
link raising BoardFault through a pty man in the middle (hw_proxy.FrameProxy) that rewrites
them. The whole `morphsurf hil` run against such a board (board fault, surface levelled, rc 2,
the reply kept in hil_events.json) is in the hostile-input corpus (tests/hostile_corpus.py,
kind "board"), with the same man in the middle behind the simulated rig."""
from __future__ import annotations

import dataclasses

import pytest
from hw_proxy import FrameProxy

from hardware import protocol as P
from hardware.link import BoardFault, SerialLink
from hardware.status_check import check_status

STROKE = P.STROKE  # 0.1 mm

class _Rewriter:
    """The proxy's hook: STATUS replies to the host from the ``after``-th on are rewritten."""

    def __init__(self, rewrite, after: int = 12):
        self.rewrite, self.after, self.seen, self.faked = rewrite, after, 0, 0
        self.parser = P.FrameParser("to_host")

    def __call__(self, direction: str, frame: bytes) -> bytes:
        if direction != "to_host":
            return frame
        out = b""
        for ev in self.parser.feed(frame):
            msg = ev.message() if isinstance(ev, P.Frame) else None
            if isinstance(msg, P.Status):
                self.seen += 1
                if self.seen >= self.after:
                    self.faked += 1
                    out += P.encode(self.rewrite(msg), ev.seq)
                    continue
            out += frame
        return out


def test_check_status_accepts_the_real_boards_replies_and_names_each_impossibility(board):
    """The firmware's own replies over a moving sequence pass; each impossible variant of one
    is named (a reference independent of the link: the values are set by hand)."""
    with SerialLink(board.port, timeout=2.0) as link:
        a = link.status()
        link.set_heights(P.separable_heights([0, 2, 4, 6], [0, 1, 2]) + 45.0)
        board.run(0.6)
        b = link.status()
    assert check_status(a) is None and check_status(b, a) is None
    assert check_status(a, b) == f"board time went back from {b.time_ms} to {a.time_ms} ms"
    assert (check_status(dataclasses.replace(a, time_ms=b.time_ms), b)
            == f"frames_ok went back from {b.frames_ok} to {a.frames_ok}")
    bad = dataclasses.replace(b, target=(STROKE + 1,) + b.target[1:])
    assert check_status(bad) == "target height 100.1 mm of channel 0 is beyond the stroke of 100 mm"
    assert "went back" in check_status(dataclasses.replace(b, time_ms=a.time_ms - 20), a)
    assert check_status(dataclasses.replace(b, flags=0x80)) == "undefined flag bits 0x80"
    assert "clamp bits beyond" in check_status(dataclasses.replace(b, clamped_high=1 << P.N_ACT))
    bound = 1 + (b.time_ms - a.time_ms) // 500             # one trip per 500 ms watchdog, plus one
    many = dataclasses.replace(b, watchdog_trips=a.watchdog_trips + bound + 1)
    assert check_status(many, a) == (f"watchdog_trips grew by {bound + 1} in {b.time_ms - a.time_ms} ms "
                                     f"of board time (at most {bound})")
    assert check_status(dataclasses.replace(b, watchdog_trips=a.watchdog_trips + bound), a) is None
    # a uint16 wrap is growth, not a fault
    wrapped_a = dataclasses.replace(a, frames_ok=65535)
    wrapped_b = dataclasses.replace(b, frames_ok=1)
    assert check_status(wrapped_b, wrapped_a) is None


def test_the_link_raises_board_fault_with_the_reply(board):
    hook = _Rewriter(lambda st: dataclasses.replace(st, output=(STROKE + 5,) + st.output[1:]), after=2)
    with FrameProxy(board.port, hook) as proxy:
        with SerialLink(proxy.port, timeout=1.0) as link:
            link.status()
            with pytest.raises(BoardFault, match=r"board fault: impossible STATUS \(output height 100.5 mm") as e:
                link.status()
    assert e.value.reply.output[0] == STROKE + 5
