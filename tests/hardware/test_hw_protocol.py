"""The Python protocol: CRC, COBS, message layouts and the stream parser (hypothesis)."""
from __future__ import annotations

import struct

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hardware import protocol as P
from hardware.protocol import SPEC

int16s = st.integers(-32768, 32767)
u8 = st.integers(0, 255)


def test_crc_check_value_matches_spec_and_reference_loop():
    assert P.crc16(b"123456789") == SPEC["protocol"]["crc_check"] == 0x29B1
    assert P.crc16_reference(b"123456789") == 0x29B1


@settings(deadline=None)  # timing varies on a shared CI machine; the test is about values
@given(st.binary(max_size=300))
def test_crc_table_and_bitwise_loop_agree(data):
    assert P.crc16(data) == P.crc16_reference(data)


def test_cobs_known_vectors():
    # Examples from Cheshire & Baker's COBS paper (as listed on Wikipedia), without delimiter.
    assert P.cobs_encode(b"\x00") == b"\x01\x01"
    assert P.cobs_encode(b"\x00\x00") == b"\x01\x01\x01"
    assert P.cobs_encode(b"\x11\x22\x00\x33") == b"\x03\x11\x22\x02\x33"
    assert P.cobs_encode(b"\x11\x22\x33\x44") == b"\x05\x11\x22\x33\x44"
    assert P.cobs_encode(b"\x11\x00\x00\x00") == b"\x02\x11\x01\x01\x01"
    block = bytes(range(1, 255))  # 254 non-zero bytes
    assert P.cobs_encode(block) == b"\xff" + block + b"\x01"
    assert P.cobs_decode(b"\xff" + block + b"\x01") == block


@settings(deadline=None)  # timing varies on a shared CI machine; the test is about values
@given(st.binary(max_size=600))
def test_cobs_roundtrip_has_no_zero_and_bounded_overhead(data):
    enc = P.cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + len(data) // 254 + 1
    assert P.cobs_decode(enc) == data


def test_frame_layout_is_the_documented_one():
    frame = P.encode(P.Level(-5), seq=7)
    assert frame[-1] == 0 and 0 not in frame[:-1]
    body = P.cobs_decode(frame[:-1])
    msg_id, seq, length = body[:3]
    assert (msg_id, seq, length) == (SPEC.messages["LEVEL"].id, 7, 2)
    assert struct.unpack("<h", body[3:5]) == (-5,)
    assert struct.unpack("<H", body[5:7])[0] == P.crc16(body[:5])


messages = st.one_of(
    st.builds(P.Ping, st.integers(0, 2**32 - 1)),
    st.builds(P.SetHeights, st.tuples(*[int16s] * 10)),
    st.builds(P.Level, int16s),
    st.just(P.Stop()), st.just(P.GetStatus()),
    st.builds(P.Status, u8, u8, u8, st.integers(0, 2**32 - 1), st.tuples(*[st.integers(0, 65535)] * 10),
              st.tuples(*[st.integers(0, 65535)] * 10), st.integers(0, 65535), st.integers(0, 65535),
              st.integers(0, 65535), st.tuples(*[st.integers(0, 65535)] * len(P.SPEC.reject)),
              *[st.integers(0, 65535)] * 4),
    st.builds(P.Pong, st.integers(0, 2**32 - 1), u8, u8, u8, u8, st.integers(0, 2**32 - 1), st.integers(0, 65535)),
    st.builds(P.Reject, u8, u8, u8, st.integers(0, 65535)),
)


@settings(deadline=None)  # timing varies on a shared CI machine; the test is about values
@given(messages, u8)
def test_every_message_roundtrips_through_the_parser(msg, seq):
    direction = msg.spec().dir
    parser = P.FrameParser(direction)
    (ev,) = parser.feed(P.encode(msg, seq))
    assert isinstance(ev, P.Frame) and ev.seq == seq
    assert ev.message() == msg
    assert parser.frames_ok == 1 and parser.rejected_total == 0


def _chunks(stream: bytes) -> int:
    return sum(1 for c in stream.split(b"\x00")[:-1] if c)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2000), st.sampled_from(["to_board", "to_host"]))
def test_random_streams_never_raise_and_every_chunk_is_counted(stream, direction):
    parser = P.FrameParser(direction)
    events = []
    for k in range(0, len(stream), 37):  # arbitrary split points must not matter
        events += parser.feed(stream[k:k + 37])
    assert parser.frames_ok + parser.rejected_total == len(events) == _chunks(stream)
    assert parser.bytes_in == len(stream)


valid_frames = st.builds(lambda h, s: P.encode(P.SetHeights(h), s), st.tuples(*[int16s] * 10), u8)


@settings(max_examples=300, deadline=None)
@given(valid_frames, st.data())
def test_corrupted_frames_are_all_rejected(frame, data):
    """One bit flipped, truncated or spliced: never accepted, always counted as rejected."""
    enc = frame[:-1]
    kind = data.draw(st.sampled_from(["flip", "truncate", "splice"]))
    if kind == "flip":
        pos = data.draw(st.integers(0, len(enc) - 1))
        bad = bytearray(enc)
        bad[pos] ^= 1 << data.draw(st.integers(0, 7))
        bad = bytes(bad)
    elif kind == "truncate":
        bad = enc[:data.draw(st.integers(1, len(enc) - 1))]
    else:
        other = data.draw(valid_frames)[:-1]
        cut = data.draw(st.integers(1, len(enc) - 1))
        bad = enc[:cut] + other[cut:]
        if bad == enc or bad == other:
            return
    parser = P.FrameParser("to_board")
    events = parser.feed(bad + b"\x00")
    assert all(isinstance(e, P.Rejection) for e in events)
    assert parser.frames_ok == 0 and parser.rejected_total == len(events) == _chunks(bad + b"\x00")


@settings(deadline=None)  # timing varies on a shared CI machine; the test is about values
@given(st.binary(max_size=200), valid_frames)
def test_parser_resynchronises_on_the_next_delimiter(garbage, frame):
    parser = P.FrameParser("to_board")
    events = parser.feed(garbage + b"\x00" + frame)
    assert isinstance(events[-1], P.Frame)
    assert P.encode(events[-1].message(), events[-1].seq) == frame
    assert parser.frames_ok == 1 + sum(isinstance(e, P.Frame) for e in events[:-1])


@settings(max_examples=300, deadline=None)
@given(st.tuples(*[int16s] * 10))
def test_safety_rule_output_stays_in_stroke_and_flat(heights):
    clamped, low, high, bad_cell = P.check_heights(heights)
    stroke = SPEC["actuator"]["stroke"]
    assert all(0 <= h <= stroke for h in clamped)
    assert low == sum(1 << k for k, h in enumerate(heights) if h < 0)
    assert high == sum(1 << k for k, h in enumerate(heights) if h > stroke)
    z = np.array(clamped)
    np_flat = [abs(z[a] - z[b] + z[c] - z[d]) for a, b, c, d in SPEC.cell_corners]
    if bad_cell is None:
        assert max(np_flat) <= SPEC["safety"]["flat_tolerance"]
    else:
        assert np_flat[bad_cell] > SPEC["safety"]["flat_tolerance"]
        assert all(v <= SPEC["safety"]["flat_tolerance"] for v in np_flat[:bad_cell])


def test_mm_conversion_rounds_to_tenths_and_saturates():
    np.testing.assert_array_equal(P.mm_to_fixed([0.04, 0.06, -1.26, 5000.0]), [0, 1, -13, 32767])
