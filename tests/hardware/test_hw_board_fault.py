"""A board that answers STATUS with what no working board can send: the real firmware in simavr
behind the simulated rig, with a pty man in the middle (hw_proxy.FrameProxy) that rewrites its
STATUS replies from the 12th on. `morphsurf hil` must call it a board fault, level and stop the
surface (the rig's own actuator positions, not the board's word), end with rc 2 and one line, and
keep the impossible reply in hil_events.json."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from hardware import protocol as P
from hardware.link import BoardFault, SerialLink
from hardware.status_check import check_status
from hw_proxy import FrameProxy
from orchestrator.cli import main
from orchestrator.hil_rig import SimulatedRig

SAFE_MM = 50.0
STROKE = P.STROKE  # 0.1 mm

#: impossible replies: (name, rewrite of a real STATUS, fragment of the message, check on the kept reply)
BAD = [
    ("height beyond the stroke", lambda st: dataclasses.replace(st, output=(65535,) + st.output[1:]),
     "output height 6553.5 mm of channel 0 is beyond the stroke of 100 mm",
     lambda r: r["output"][0] == 65535),
    ("clamped low and high", lambda st: dataclasses.replace(st, clamped_low=0x3, clamped_high=0x2),
     "channel 1 clamped low and high at once", lambda r: r["clamped_low"] & r["clamped_high"] == 2),
    ("watchdog trips 65535", lambda st: dataclasses.replace(st, watchdog_trips=(st.watchdog_trips - 1) % 2**16),
     "watchdog_trips went back from 0 to 65535", lambda r: r["watchdog_trips"] == 65535),
]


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


@pytest.mark.parametrize("name, rewrite, fragment, kept", BAD, ids=[b[0] for b in BAD])
def test_impossible_status_is_a_board_fault_the_surface_is_levelled_rc_2(tmp_path, capsys, monkeypatch,
                                                                       name, rewrite, fragment, kept):
    hook = _Rewriter(rewrite)
    proxies = []
    start = SimulatedRig.start

    def start_behind_a_proxy(rig):
        start(rig)
        proxy = FrameProxy(rig.port, hook).__enter__()
        proxies.append(proxy)
        rig.port = proxy.port          # the link reaches the board only through the proxy
        close = rig.close

        def close_both():
            proxy.__exit__(None, None, None)
            close()
        rig.close = close_both
        return rig

    monkeypatch.setattr(SimulatedRig, "start", start_behind_a_proxy)
    out = tmp_path / "o"
    rc = main(["hil", "prototype_t", "--simulated", "--inprocess", "--no-video", "--full-time",
               "--set", "run.stop_time=4.0", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, err
    assert len(err) == 1 and err[0].startswith("morphsurf: error: "), err
    assert f"board fault: impossible STATUS ({fragment})" in err[0], err[0]
    assert proxies[0].port in err[0]                                 # names the port
    assert hook.faked >= 1
    ev = json.loads((out / "hil_events.json").read_text())
    kinds = [e["event"] for e in ev]
    fault = ev[kinds.index("board_fault")]
    assert fault["reply"]["message"] == "Status" and kept(fault["reply"])   # the reply as received
    assert kinds[-2:] == ["level_at_end", "stopped"]
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "error"
    # levelled: simavr's actuators (the rig's truth, not the faulty replies) at the safe level
    assert np.allclose(s["rig"]["final_positions_mm"], SAFE_MM, atol=0.3), s["rig"]["final_positions_mm"]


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
