"""Random and corrupted byte streams through the real firmware in simavr.

The firmware must never crash, never pulse outside [0, stroke], and count every bad chunk
exactly as the Python parser (the same rules) counts it on the same bytes.
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import serial

from hardware import protocol as P
from hardware.lawspec import default_config, positions_detail, start_law_detail
from hardware.link import BoardRejected, SerialLink
from hardware.protocol import SPEC

LAYOUT = default_config().layout                 # the layout of the board under test

N_FRAMES = 5000          # corrupted frames in the stream test
N_RANDOM = 20000         # plus this many uniformly random bytes
N_ROUNDS = 500           # command/corruption rounds in the interleaved test
PULSE_STEP_US = 1.0      # pulse timing resolution of the firmware (0.1 mm)
SAFE_MM = SPEC["safety"]["safe_height"] / 10


def corrupt(rng: np.random.Generator, i: int) -> bytes:
    """One bad chunk (with its delimiter), cycling through the ways a frame goes wrong."""
    seq = i & 0xFF
    frame = P.encode(P.SetHeights(tuple(int(v) for v in rng.integers(-2000, 3000, 10))), seq)[:-1]
    kind = i % 9
    if kind == 0:                                   # one bit flipped
        bad = bytearray(frame)
        bad[rng.integers(len(bad))] ^= 1 << int(rng.integers(8))
        return bytes(bad) + b"\x00"
    if kind == 1:                                   # truncated
        return frame[:int(rng.integers(1, len(frame)))] + b"\x00"
    if kind == 2:                                   # spliced with another frame
        other = P.encode(P.SetHeights(tuple(int(v) for v in rng.integers(0, 1000, 10))), seq + 1)[:-1]
        cut = int(rng.integers(4, min(len(frame), len(other))))   # past seq: never `other` itself
        return frame[:cut] + other[cut:] + b"\x00"
    if kind == 3:                                   # line noise
        return bytes(rng.integers(1, 256, int(rng.integers(1, 60)), dtype=np.uint8)) + b"\x00"
    if kind == 4:                                   # good CRC, wrong type (incl. board->host types)
        msg_id = int(rng.choice([0x00, 0x09, 0x7F, 0x81, 0x82, 0x83, 0x84, 0x85, 0xFF]))
        return P.encode_frame(msg_id, seq, bytes(rng.integers(0, 256, 20, dtype=np.uint8)))
    if kind == 5:                                   # good CRC, wrong payload size
        size = int(rng.choice([0, 2, 19, 21, 30]))
        return P.encode_frame(SPEC.messages["SET_HEIGHTS"].id, seq, bytes(rng.integers(0, 256, size, dtype=np.uint8)))
    if kind == 6:                                   # length field disagrees, CRC fixed up
        body = bytearray(P.cobs_decode(frame)[:-2])
        body[2] = (body[2] + int(rng.integers(1, 255))) & 0xFF
        return P.cobs_encode(bytes(body) + P.crc16(bytes(body)).to_bytes(2, "little")) + b"\x00"
    if kind == 7:                                   # well-formed but unsafe: random heights, cells not flat
        return P.encode(P.SetHeights(tuple(int(v) for v in rng.integers(0, 1000, 10))), seq)
    # well-formed law frames the board refuses: a START_LAW for another layout or law, or object
    # states that are not finite
    base = default_config().start_law()
    pick = int(rng.integers(3))
    if pick == 0:
        msg = replace(base, structure=int(rng.integers(0, 2**32)) ^ 1 | 1)
    elif pick == 1:
        msg = replace(base, law=int(rng.choice([3, 4, 6, 255])), param=tuple(rng.uniform(-1e3, 1e3, len(base.param))))
    else:
        v = [float(x) for x in rng.uniform(0, 500, 4)]
        v[int(rng.integers(4))] = float(rng.choice([np.nan, np.inf, -np.inf]))
        msg = P.Positions(int(rng.integers(0, 2**32)), 0, 0, 1, 0, (v[0],), (v[1],), (v[2],), (v[3],))
    return P.encode(msg, seq)


def expected_counts(stream: bytes) -> tuple[int, dict[str, int]]:
    """Frames accepted and rejections per reason, by the firmware's rules run in Python."""
    parser = P.FrameParser("to_board")
    ok, rejected = 0, dict.fromkeys(SPEC.reject, 0)
    for ev in parser.feed(stream):
        if isinstance(ev, P.Rejection):
            rejected[ev.reason_name] += 1
        elif ev.msg_id == SPEC.messages["SET_HEIGHTS"].id and P.check_heights(ev.message().height)[3] is not None:
            rejected["NOT_FLAT"] += 1
        elif ev.msg_id == SPEC.messages["START_LAW"].id and start_law_detail(ev.message(), LAYOUT) is not None:
            rejected["LAW"] += 1
        elif ev.msg_id == SPEC.messages["POSITIONS"].id and positions_detail(ev.message(), LAYOUT) is not None:
            rejected["LAW"] += 1
        else:
            ok += 1
    return ok, rejected


def test_thousands_of_corrupted_frames_are_all_rejected_and_nothing_moves(board):
    rng = np.random.default_rng(20261213)
    stream = b"".join(corrupt(rng, i) for i in range(N_FRAMES))
    stream += bytes(rng.integers(0, 256, N_RANDOM, dtype=np.uint8)) + b"\x00"
    ok, expected = expected_counts(stream)
    total = sum(expected.values())
    assert ok == 0 and total >= N_FRAMES          # every chunk is bad, none slipped through
    # every reason of the parser's rules; BUSY (a full reply buffer) is no property of the bytes
    assert all(expected[r] > 0 for r in SPEC.reject if r != "BUSY") and expected["BUSY"] == 0

    replies = P.FrameParser("to_host")
    rejects: list[P.Reject] = []

    def drain(ser):
        for ev in replies.feed(ser.read(ser.in_waiting or 1)):
            assert isinstance(ev, P.Frame), "the firmware sent a damaged frame"
            msg = ev.message()
            assert isinstance(msg, P.Reject), f"unexpected reply {msg}"
            rejects.append(msg)

    board.reset_stats()
    with serial.serial_for_url(board.port, baudrate=SPEC["protocol"]["baudrate"], timeout=0.01) as ser:
        for k in range(0, len(stream), 1024):
            ser.write(stream[k:k + 1024])
            drain(ser)
        deadline = time.monotonic() + 120
        while len(rejects) < total and time.monotonic() < deadline:
            drain(ser)
    assert len(rejects) == total                  # one REJECT reply per bad chunk
    got = dict.fromkeys(SPEC.reject, 0)
    for r in rejects:
        got[r.reason_name] += 1
        assert r.count == got[r.reason_name]      # running count reported with each rejection
    assert got == expected

    state = board.state()                         # raises if the simulated CPU crashed
    np.testing.assert_allclose([state.min_position_mm, state.max_position_mm], SAFE_MM, atol=0.1)
    assert state.min_pulse_us.min() >= 1500 - PULSE_STEP_US and state.max_pulse_us.max() <= 1500 + PULSE_STEP_US
    assert state.pulses.min() >= int(state.t / 0.02) - 2  # pulsing went on all along (50 Hz)
    with SerialLink(board.port, timeout=2.0) as link:   # still alive and never reset
        st = link.status()
    assert st.rejected_by_reason == expected and st.frames_ok == 2
    assert abs(st.time_ms - board.time() * 1e3) <= 2 * SPEC["actuator"]["frame_us"] / 1e3


def test_interleaved_commands_and_garbage_never_leave_the_stroke(board):
    rng = np.random.default_rng(4)
    stroke = SPEC["actuator"]["stroke"]
    bad_bytes = bytearray()
    not_flat = accepted = 0
    with SerialLink(board.port, timeout=2.0) as link:
        for i in range(N_ROUNDS):
            chunk = corrupt(rng, i)
            bad_bytes += chunk
            link._ser.write(chunk)                # raw garbage between the link's own frames
            try:
                if i % 3 == 0:
                    st = link.level(float(rng.uniform(-3000, 3000)))
                else:
                    zc, zr = rng.uniform(-80, 160, 4), rng.uniform(-80, 80, 3)
                    st = link.set_heights(P.separable_heights(zc, zr))
                accepted += 1
            except BoardRejected as exc:
                assert exc.reject.reason_name == "NOT_FLAT"
                not_flat += 1
                continue
            assert all(0 <= v <= stroke for v in st.target + st.output)
            flat = [abs(st.target[a] - st.target[b] + st.target[c] - st.target[d])
                    for a, b, c, d in SPEC.cell_corners]
            assert max(flat) <= SPEC["safety"]["flat_tolerance"]
        state = board.state()
        assert state.min_pulse_us.min() >= 1000 - PULSE_STEP_US
        assert state.max_pulse_us.max() <= 2000 + PULSE_STEP_US
        assert state.min_position_mm.min() >= 0 and state.max_position_mm.max() <= 100
        st = link.status()
    ok, expected = expected_counts(bytes(bad_bytes))
    expected["NOT_FLAT"] += not_flat
    assert ok == 0 and accepted > N_ROUNDS // 3 and not_flat > 0
    assert st.rejected_by_reason == expected
    assert st.frames_ok == accepted + 2           # + handshake PING + this GET_STATUS
    assert link.counters.timeouts == 0 and link.counters.retries == 0
