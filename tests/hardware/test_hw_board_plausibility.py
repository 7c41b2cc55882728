"""A board that answers plausibly but wrongly (issue 28, item 4): each STATUS is checked against
what was commanded and what time allows (hardware/status_check.py, ``Plausibility``). A board
whose clock and counters stop (every STATUS after the 12th replaced by the first one replaced)
or that reports every actuator at 40.0 mm while commanded to move is a board fault: `morphsurf
hil prototype_t --simulated` ends rc 2 in one line, the surface levelled and stopped, the
fault kept in hil_events.json. The real firmware (simavr) is not: its replies over a moving,
levelling and stopping sequence pass, and so does a whole run through the same man in the
middle passing every reply unchanged.

References: the motion law by hand (slew 20 mm/s, one move per 20 ms pulse frame: 0.4 mm a
frame for the farthest actuator, the others in proportion), the real firmware's own replies,
and runs through the simulated rig with the reply stream manipulated by a pty man in the
middle (tests/hw_proxy.FrameProxy, via tests/hostile_corpus.fake_board)."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from hardware import protocol as P
from hardware.link import BoardFault, SerialLink
from hardware.status_check import MOTION_TOL_MM, Plausibility, check_motion


def _status(output, target, time_ms, frames_ok=10, **kw):
    base = dict(fw_major=1, fw_minor=0, flags=0, time_ms=time_ms, target=tuple(target), output=tuple(output),
                clamped_low=0, clamped_high=0, frames_ok=frames_ok, rejected=(0,) * 9, frames_lost=0,
                duplicates=0, watchdog_trips=0, boot_id=7)
    base.update(kw)
    return P.Status(**base)


def test_the_motion_law_envelope_by_hand():
    """From 50.0 mm towards 60.0 mm (channel 0; channel 1 towards 55.0 mm, half the distance)
    in 80 ms of board time, 4 pulse frames, the law took 3 to 5 moves: channel 0 within
    [51.2, 52.0] mm, channel 1 within [50.6, 51.0] mm (hand-derived, 0.4 mm a frame for the
    farthest), each +- MOTION_TOL_MM (0.2 mm); beyond either end is named. Without held
    targets only the slew bound is checked (5 moves: 2.0 mm + 0.2 mm)."""
    n = P.N_ACT
    target = [600, 550] + [500] * (n - 2)
    prev = _status([500] * n, target, 1000)
    assert MOTION_TOL_MM == 0.2
    for z0, z1, ok in ((516, 508, True), (512, 506, True), (520, 510, True), (509, 508, False),
                       (523, 508, False), (516, 513, False), (516, 503, False)):
        st = _status([z0, z1] + [500] * (n - 2), target, 1080)
        why = check_motion(st, prev)
        assert (why is None) == ok, (z0, z1, why)
    why = check_motion(_status([523] + [500] * (n - 1), target, 1080), prev)
    assert why == ("output height 52.3 mm of channel 0 is not where the motion law puts it: from 50 mm "
                   "towards 60 mm in 3 to 5 frames of 20 ms it is within [51.2, 52] mm (+- 0.2 mm)")
    # targets not known to have held (a retry, the law, a watchdog trip): the slew bound only
    assert check_motion(_status([522] + [500] * (n - 1), target, 1080), prev, targets_held=False) is None
    assert "beyond the slew limit's 2.2" in check_motion(_status([523] + [500] * (n - 1), target, 1080), prev,
                                                        targets_held=False)


def test_frozen_replayed_and_wrong_replies_are_named_and_the_real_boards_pass(board):
    """The firmware's own STATUS replies over a sequence that moves, levels, stops and waits
    pass the checks; the same reply again (frozen), a reply with the clock held while 40 more
    exchanges cross the wire, heights at 40.0 mm while moving elsewhere, and a target other
    than the one commanded are each named."""
    poses = [P.separable_heights([0, 2, 4, 6], [0, 1, 2]) + 45.0, P.separable_heights([6, 4, 2, 0], [2, 1, 0]) + 40.0]
    seen = []
    with SerialLink(board.port, timeout=2.0) as link:
        seen.append(link.status())
        for k in range(12):
            seen.append(link.set_heights(poses[k % 2]))
            board.run(0.03 * (k % 3))
            seen.append(link.status())
        seen.append(link.level(70.0))
        board.run(0.5)
        seen.append(link.status())
        seen.append(link.stop())
        board.run(0.2)
        seen.append(link.status())
        assert link.counters.retries == 0
        moved = np.abs(seen[-1].output_mm - seen[0].output_mm).max()
        assert moved > 5.0  # the sequence really moved the actuators
        # the same checks on a fresh checker fed the same replies and the bytes they took: a
        # replayed reply (frozen clock and counters) is refused at once
        chk = Plausibility()
        chk.exchanged(7, True)
        assert chk.check(seen[0], P.GetStatus(), True) is None
        chk.replied(len(P.encode(seen[0], 1)), True)
        chk.exchanged(7, True)
        assert "did not grow since the last STATUS" in chk.check(seen[0], P.GetStatus(), True)
        # the clock held while the counters grow: refused once more than a frame of wire time
        # (20 ms, about 30 bytes) has crossed since
        msgs = []
        last = seen[0]
        for k in range(1, 40):
            fake = dataclasses.replace(last, frames_ok=last.frames_ok + k)
            chk.exchanged(7, True)
            msgs.append(chk.check(fake, P.GetStatus(), True))
            chk.replied(len(P.encode(fake, 1)), True)
            if msgs[-1] is not None:
                break
        assert msgs[-1] is not None and "board time advanced 0 ms" in msgs[-1], msgs
        assert all(m is None for m in msgs[:-1]) and len(msgs) >= 2
        # heights at 40.0 mm while moving: after a real reply that was moving elsewhere
        with_40 = dataclasses.replace(seen[2], output=(400,) * P.N_ACT)
        why = check_motion(with_40, seen[1])
        assert why is not None and "is not where the motion law puts it" in why
        # a SET_HEIGHTS reply whose targets are not the command's
        fresh = Plausibility()
        cmd = P.SetHeights(tuple(int(v) for v in P.mm_to_fixed(poses[0])))
        wrong = dataclasses.replace(seen[1], target=(seen[1].target[0] + 10,) + seen[1].target[1:])
        fresh.exchanged(27, True)
        assert fresh.check(wrong, cmd, True) == (f"target of channel 0 is {wrong.target[0] / 10:g} mm after "
                                                 f"SetHeights commanded {cmd.height[0] / 10:g} mm")


def test_the_link_raises_board_fault_on_a_frozen_board(board):
    """Through the pty man in the middle: from the 4th STATUS on the board answers with the 4th
    again (with each request's seq): the link raises BoardFault at the 5th."""
    from hw_proxy import FrameProxy
    from test_hw_board_fault import _Rewriter

    first = []

    def frozen(st):
        first.append(first[0] if first else st)
        return first[0]
    with FrameProxy(board.port, _Rewriter(frozen, after=4)) as proxy:
        with SerialLink(proxy.port, timeout=1.0) as link:
            for _ in range(3):
                link.status()
            link.set_heights(np.full(P.N_ACT, 60.0))
            with pytest.raises(BoardFault, match="did not grow since the last STATUS"):
                link.status()


def _frozen():
    first = []

    def rewrite(st):
        if not first:
            first.append(st)
        return first[0]
    return rewrite


def _hil(tmp_path, rewrite):
    """`morphsurf hil prototype_t --simulated` (in process, 4 s) through the man in the middle."""
    from tests import hostile_corpus as H

    case = H.Case("board", "plausibility", lambda root, b: [
        "hil", "prototype_t", "--simulated", "--inprocess", "--no-video", "--full-time",
        "--set", "run.stop_time=4.0", "--out", "OUT"], "", context=lambda: H.fake_board(rewrite))
    r = H.run_case(case, tmp_path, None)
    events = json.loads((r.out / "hil_events.json").read_text())
    summary = json.loads((r.out / "summary.json").read_text()) if (r.out / "summary.json").exists() else None
    return r, events, summary


@pytest.mark.parametrize("name,rewrite,words", [
    ("frozen", _frozen, "did not grow since the last STATUS"),
    ("all-at-40mm", lambda: lambda st: dataclasses.replace(st, output=(400,) * len(st.output)),
     "is not where the motion law puts it"),
])
def test_hil_against_a_board_that_answers_plausibly_but_wrongly_ends_rc_2_levelled(tmp_path, name, rewrite, words):
    """The issue's two cases (on main both ended rc 0, "completed"): rc 2, one line naming the
    board fault, the events board_fault then level_at_end and stopped, the fault's reply kept
    in hil_events.json, the surface levelled at the safe 50 mm (+- 0.3 mm, the L12-I model's
    settling) and nothing left in the temporary folder."""
    r, events, summary = _hil(tmp_path, rewrite())
    assert r.rc == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "board fault: impossible STATUS" in lines[0] and words in lines[0], lines
    kinds = [e["event"] for e in events]
    assert "board_fault" in kinds and kinds[-2:] == ["level_at_end", "stopped"], kinds
    fault = next(e for e in events if e["event"] == "board_fault")
    assert words in fault["message"] and "output" in fault["reply"]
    fin = summary["rig"]["final_positions_mm"]
    assert all(abs(v - 50.0) <= 0.3 for v in fin), fin
    assert summary["status"] == "error"
    assert r.tmp_left == []


def test_hil_through_the_same_man_in_the_middle_passing_every_reply_completes(tmp_path):
    """The healthy board behind the same proxy (every STATUS re-encoded unchanged): rc 0,
    "completed", no board fault (so the proxy itself is no fault)."""
    r, events, summary = _hil(tmp_path, lambda st: st)
    assert r.rc == 0, r.stderr
    assert summary["status"] == "completed"
    assert "board_fault" not in [e["event"] for e in events]
