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
    """The proxy's hook: replies of type ``kind`` (STATUS) to the host from the ``after``-th on
    are rewritten (``counts``: the law layout's message counts, for LAW_OUTPUT)."""

    def __init__(self, rewrite, after: int = 12, kind=P.Status, counts=None):
        self.rewrite, self.after, self.seen, self.faked, self.kind = rewrite, after, 0, 0, kind
        self.parser = P.FrameParser("to_host")
        if counts:
            self.parser.set_counts(counts)

    def __call__(self, direction: str, frame: bytes) -> bytes:
        if direction != "to_host":
            return frame
        out = b""
        for ev in self.parser.feed(frame):
            msg = ev.message() if isinstance(ev, P.Frame) else None
            if isinstance(msg, self.kind):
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


def _law_replies(link, board):
    """The real firmware's law replies over a moving run: LAW_ACKs and LAW_OUTPUTs in order."""
    from hardware.boardlaw import position_blocks
    from hardware.lawspec import default_config
    cfg = default_config()
    acks, outs = [link.start_law(cfg.start_law())], []
    period = cfg.params["period"]
    for k in range(8):
        t = k * period
        for blk in position_blocks(cfg.layout, t, 60.0 + 60.0 * t, 440.0, 60.0, 0.0, 0.0):
            acks.append(link.positions(blk))
        board.run(period)
        outs.append(link.law_output())
    return cfg, acks, outs


def test_check_law_reply_accepts_the_real_boards_law_replies_and_names_each_impossibility(board):
    from hardware.status_check import check_law_reply
    with SerialLink(board.port, timeout=2.0) as link:
        cfg, acks, outs = _law_replies(link, board)
        st = link.status()
    stroke = cfg.params["stroke"]
    K = cfg.layout.objects
    for prev, cur in zip(acks, acks[1:]):
        assert check_law_reply(cur, prev, K, stroke) is None
    for prev, cur in zip(outs, outs[1:]):
        assert check_law_reply(cur, prev, K, stroke) is None
    assert outs[-1].tick > outs[0].tick and outs[-1].mode_name == "CONTROL"
    a, o = acks[-1], outs[-1]
    assert check_law_reply(dataclasses.replace(o, mode=9), outs[-2]) == "LAW_OUTPUT law mode 9 is none of [0, 1, 2, 3]"
    assert check_law_reply(dataclasses.replace(a, mode=7)) == "LAW_ACK law mode 7 is none of [0, 1, 2, 3]"
    assert check_law_reply(dataclasses.replace(a, blocks=K + 1), None, K) == \
        f"LAW_ACK has {K + 1} objects of a set received, the law takes {K}"
    assert check_law_reply(dataclasses.replace(a, ticks=acks[-2].ticks - 1), acks[-2]) == \
        f"LAW_ACK evaluations went back from {acks[-2].ticks} to {acks[-2].ticks - 1}"
    assert check_law_reply(dataclasses.replace(o, next_us=10_000_001)) == \
        "LAW_OUTPUT next evaluation in 10000001 us, beyond the longest period of 10000 ms"
    assert check_law_reply(dataclasses.replace(o, tick=outs[0].tick), outs[-2]) == \
        f"LAW_OUTPUT tick went back from {outs[-2].tick} to {outs[0].tick}"
    z = list(o.z)
    z[3] = float("nan")
    assert check_law_reply(dataclasses.replace(o, z=tuple(z))) == "LAW_OUTPUT height nan of node 3 is not finite"
    z[3] = stroke + 1.0
    assert check_law_reply(dataclasses.replace(o, z=tuple(z)), None, K, stroke) == \
        f"LAW_OUTPUT height {stroke + 1:g} of node 3 is beyond the law's stroke of {stroke:g}"
    assert check_status(st) is None
    assert check_status(dataclasses.replace(st, law_mode=4)) == "law mode 4 is none of [0, 1, 2, 3]"


def test_the_link_raises_board_fault_on_an_impossible_law_output(board):
    """A LAW_OUTPUT whose tick goes back (a board that forgot its evaluations without a reboot)."""
    hook = _Rewriter(lambda o: dataclasses.replace(o, tick=0), after=3, kind=P.LawOutput,
                     counts={"block": 1, "nodes": 10})
    with FrameProxy(board.port, hook) as proxy:
        with SerialLink(proxy.port, timeout=1.0) as link:
            with pytest.raises(BoardFault, match=r"board fault: impossible LAW_OUTPUT \(LAW_OUTPUT tick went "
                                                 r"back from \d+ to 0\)") as e:
                _law_replies(link, board)
    assert e.value.reply.tick == 0
