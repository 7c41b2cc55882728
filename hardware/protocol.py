"""Serial protocol of the prototype: COBS framing, CRC-16, message layouts and a stream parser.

Layouts come from ``protocol_spec.toml`` (see ``hardware.spec``); the firmware is built from the
same file. ``FrameParser`` applies exactly the firmware's acceptance rules, in the same order.
"""
from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass, fields
from typing import ClassVar, Iterable, Sequence, Union

import numpy as np

from fmus.common.errors import MorphsurfError

from .spec import _CTYPES, load_spec

__all__ = [
    "SPEC", "REJECT_REASONS", "ProtocolError", "CobsError",
    "crc16", "crc16_reference", "cobs_encode", "cobs_decode",
    "encode_frame", "encode", "decode_message",
    "Ping", "SetHeights", "Level", "Stop", "GetStatus", "Pong", "Status", "Reject",
    "StartLaw", "Positions", "GetLaw", "StepLaw", "LawAck", "LawOutput", "LAW_MODES", "LAW_CODES",
    "Frame", "Rejection", "FrameParser", "check_heights", "separable_heights", "mm_to_fixed", "fixed_to_mm",
]

SPEC = load_spec()
_P = SPEC["protocol"]
_TYPE_SIZE = {t: v[2] for t, v in _CTYPES.items()}
HEADER_SIZE = _P["header_size"]
CRC_SIZE = _P["crc_size"]
REJECT_REASONS: dict[int, str] = {code: name for name, code in SPEC.reject.items()}
N_ACT = SPEC.n_actuators
STROKE = SPEC["actuator"]["stroke"]
FLAT_TOL = SPEC["safety"]["flat_tolerance"]
#: law mode code -> name (OFF, CONTROL, HOLD, LEVEL), and law name -> code (the controller FMU's)
LAW_MODES: dict[int, str] = {code: name for name, code in SPEC["law"]["modes"].items()}
LAW_CODES: dict[str, int] = dict(SPEC["law"]["laws"])


class ProtocolError(MorphsurfError, ValueError):
    """A frame or message that does not follow the protocol."""


class CobsError(ProtocolError):
    """A chunk that is not valid COBS."""


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) of ``data``."""
    return binascii.crc_hqx(data, _P["crc_init"])


def crc16_reference(data: bytes) -> int:
    """Bitwise CRC-16/CCITT-FALSE, the textbook loop the firmware's ``_crc_xmodem_update`` runs."""
    crc = _P["crc_init"]
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data`` (the result has no zero byte; the 0x00 delimiter is not added)."""
    out = bytearray([0])
    code_pos, code = 0, 1
    for byte in data:
        if byte:
            out.append(byte)
            code += 1
        if not byte or code == 0xFF:
            out[code_pos] = code
            code_pos, code = len(out), 1
            out.append(0)
    out[code_pos] = code
    return bytes(out)


def cobs_decode(chunk: bytes) -> bytes:
    """Decode one COBS chunk (without its delimiter); raises CobsError when it is malformed."""
    out = bytearray()
    i, n = 0, len(chunk)
    while i < n:
        code = chunk[i]
        if code == 0 or i + code > n:
            raise CobsError(f"bad COBS code {code} at {i} of {n}")
        out += chunk[i + 1:i + code]
        i += code
        if code < 0xFF and i < n:
            out.append(0)
    return bytes(out)


def encode_frame(msg_id: int, seq: int, payload: bytes = b"") -> bytes:
    """A complete wire frame: COBS(type, seq, len, payload, crc16 LE) + 0x00."""
    if len(payload) > 255:
        raise ProtocolError("payload longer than 255 bytes")
    body = bytes([msg_id & 0xFF, seq & 0xFF, len(payload)]) + payload
    return cobs_encode(body + struct.pack("<H", crc16(body))) + b"\x00"


# ----------------------------------------------------------------------------- messages


class _Message:
    """A message of the spec. Messages sized by the law layout (POSITIONS, LAW_OUTPUT) take
    their counts from the values when packed and from the payload's size when unpacked."""
    NAME: ClassVar[str]

    @classmethod
    def spec(cls, counts: dict[str, int] | None = None):
        if counts is None:
            return SPEC.messages[cls.NAME]
        return SPEC.templates[cls.NAME].resolve(counts)

    def pack(self) -> bytes:
        values, counts = [], {}
        for f, fs in zip(fields(self), SPEC.templates[self.NAME].fields):
            v = getattr(self, f.name)
            if isinstance(fs.count, str):
                if counts.setdefault(fs.count, len(v)) != len(v):
                    raise ProtocolError(f"{self.NAME}: field {f.name} has {len(v)} values, "
                                        f"{fs.count} = {counts[fs.count]}")
            values.extend(v if isinstance(v, (tuple, list)) else [v])
        try:
            return struct.pack(self.spec(counts if counts else None).struct_format, *values)
        except struct.error as e:
            raise ProtocolError(f"{self.NAME}: {e}") from None

    @classmethod
    def counts_for_size(cls, size: int) -> dict[str, int] | None:
        """The layout counts that give a payload of ``size`` bytes (None: a fixed-size message,
        or no count fits)."""
        tpl = SPEC.templates[cls.NAME]
        if not tpl.sized_by_layout:
            return None
        fixed = sum(f.size for f in tpl.fields if not isinstance(f.count, str))
        per, name = 0, None
        for f in tpl.fields:
            if isinstance(f.count, str):
                per += _TYPE_SIZE[f.type]
                name = f.count
        k, rest = divmod(size - fixed, per)
        return {name: k} if rest == 0 and k >= 1 else None

    @classmethod
    def unpack(cls, payload: bytes):
        ms = cls.spec()
        if SPEC.templates[cls.NAME].sized_by_layout:
            counts = cls.counts_for_size(len(payload))
            if counts is None:
                raise ProtocolError(f"{cls.NAME}: payload of {len(payload)} bytes fits no layout")
            ms = cls.spec(counts)
        if len(payload) != ms.size:
            raise ProtocolError(f"{cls.NAME}: payload of {len(payload)} bytes, expected {ms.size}")
        flat = struct.unpack(ms.struct_format, payload)
        values, k = [], 0
        for f, tf in zip(ms.fields, SPEC.templates[cls.NAME].fields):
            values.append(flat[k] if tf.count == 1 else tuple(flat[k:k + f.count]))
            k += f.count
        return cls(*values)


@dataclass(frozen=True)
class Ping(_Message):
    NAME = "PING"
    nonce: int


@dataclass(frozen=True)
class SetHeights(_Message):
    """All actuator heights in 0.1 mm (signed; the firmware clamps to [0, stroke])."""
    NAME = "SET_HEIGHTS"
    height: tuple[int, ...]


@dataclass(frozen=True)
class Level(_Message):
    NAME = "LEVEL"
    height: int


@dataclass(frozen=True)
class Stop(_Message):
    NAME = "STOP"


@dataclass(frozen=True)
class GetStatus(_Message):
    NAME = "GET_STATUS"


@dataclass(frozen=True)
class Pong(_Message):
    NAME = "PONG"
    nonce: int
    fw_major: int
    fw_minor: int
    protocol: int
    n_actuators: int
    spec_hash: int
    boot_id: int
    law_hash: int = 0
    law_nodes: int = 0
    law_objects: int = 0
    law_block: int = 0


@dataclass(frozen=True)
class Status(_Message):
    """The board's state; heights in 0.1 mm, see the ``*_mm`` properties for millimetres."""
    NAME = "STATUS"
    fw_major: int
    fw_minor: int
    flags: int
    time_ms: int
    target: tuple[int, ...]
    output: tuple[int, ...]
    clamped_low: int
    clamped_high: int
    frames_ok: int
    rejected: tuple[int, ...]
    frames_lost: int
    duplicates: int
    watchdog_trips: int
    boot_id: int
    law_mode: int = 0
    law_ticks: int = 0
    law_cycles: int = 0
    law_max_cycles: int = 0
    law_late: int = 0
    stale_ms: int = 0
    ram_free: int = 0

    @property
    def law_mode_name(self) -> str:
        return LAW_MODES.get(self.law_mode, f"UNKNOWN({self.law_mode})")

    @property
    def target_mm(self) -> np.ndarray:
        return fixed_to_mm(self.target)

    @property
    def output_mm(self) -> np.ndarray:
        return fixed_to_mm(self.output)

    @property
    def stopped(self) -> bool:
        return bool(self.flags & SPEC["flags"]["STOPPED"])

    @property
    def watchdog(self) -> bool:
        return bool(self.flags & SPEC["flags"]["WATCHDOG"])

    @property
    def moving(self) -> bool:
        return bool(self.flags & SPEC["flags"]["MOVING"])

    @property
    def rejected_by_reason(self) -> dict[str, int]:
        return {REJECT_REASONS[k + 1]: v for k, v in enumerate(self.rejected)}

    def limits_hit(self) -> tuple[list[int], list[int]]:
        """Actuator indices whose last command was clamped at 0 and at the stroke."""
        return ([k for k in range(N_ACT) if self.clamped_low >> k & 1],
                [k for k in range(N_ACT) if self.clamped_high >> k & 1])


@dataclass(frozen=True)
class Reject(_Message):
    NAME = "REJECT"
    reason: int
    seq: int
    detail: int
    count: int

    @property
    def reason_name(self) -> str:
        return REJECT_REASONS.get(self.reason, f"UNKNOWN({self.reason})")


@dataclass(frozen=True)
class StartLaw(_Message):
    """Start the board's law (hardware/lawspec.py builds it from a controller's parameters):
    ``param`` are the [law] params in spec order; ``structure`` the law layout's hash."""
    NAME = "START_LAW"
    structure: int
    law: int
    Ir: int
    Jr: int
    exit_side: int
    shape: int
    flags: int
    param: tuple[float, ...]


@dataclass(frozen=True)
class Positions(_Message):
    """One block of a set of object states (the set is identified by ``t_ms``)."""
    NAME = "POSITIONS"
    t_ms: int
    age_ms: int
    first: int
    count: int
    delivered: int
    x: tuple[float, ...]
    y: tuple[float, ...]
    vx: tuple[float, ...]
    vy: tuple[float, ...]


@dataclass(frozen=True)
class GetLaw(_Message):
    NAME = "GET_LAW"


@dataclass(frozen=True)
class StepLaw(_Message):
    NAME = "STEP_LAW"


class _LawMode:
    @property
    def mode_name(self) -> str:
        """The law's mode by name (OFF, CONTROL, HOLD, LEVEL)."""
        return LAW_MODES.get(self.mode, f"UNKNOWN({self.mode})")


@dataclass(frozen=True)
class LawAck(_LawMode, _Message):
    NAME = "LAW_ACK"
    mode: int
    ticks: int
    blocks: int
    next_us: int
    boot_id: int


@dataclass(frozen=True)
class LawOutput(_LawMode, _Message):
    """The node heights of the board's last law evaluation (law node order, scenario unit)."""
    NAME = "LAW_OUTPUT"
    tick: int
    t_ms: int
    mode: int
    boot_id: int
    next_us: int
    z: tuple[float, ...]


Message = Union[Ping, SetHeights, Level, Stop, GetStatus, Pong, Status, Reject, StartLaw, Positions, GetLaw,
                StepLaw, LawAck, LawOutput]
_CLASSES = {c.NAME: c for c in (Ping, SetHeights, Level, Stop, GetStatus, Pong, Status, Reject, StartLaw,
                                Positions, GetLaw, StepLaw, LawAck, LawOutput)}
_BY_ID = {SPEC.messages[name].id: cls for name, cls in _CLASSES.items()}

for _name, _cls in _CLASSES.items():  # the dataclasses must follow the spec field by field
    _spec_fields = [f.name for f in SPEC.messages[_name].fields]
    if [f.name for f in fields(_cls)] != _spec_fields:
        raise ImportError(f"{_name}: dataclass fields differ from protocol_spec.toml {_spec_fields}")
if set(_CLASSES) != set(SPEC.messages):
    raise ImportError("protocol_spec.toml has messages without a dataclass")


def encode(msg: Message, seq: int) -> bytes:
    """Wire frame for ``msg`` with sequence number ``seq``."""
    return encode_frame(msg.spec().id, seq, msg.pack())


def decode_message(msg_id: int, payload: bytes) -> Message:
    cls = _BY_ID.get(msg_id)
    if cls is None:
        raise ProtocolError(f"unknown message id 0x{msg_id:02X}")
    return cls.unpack(payload)


# ----------------------------------------------------------------------------- parser


@dataclass(frozen=True)
class Frame:
    """A frame that passed framing, length, CRC, type and payload-size checks."""
    msg_id: int
    seq: int
    payload: bytes

    def message(self) -> Message:
        return decode_message(self.msg_id, self.payload)


@dataclass(frozen=True)
class Rejection:
    reason: int
    seq: int          # seq byte of the frame when readable, else 0
    detail: int = 0xFF

    @property
    def reason_name(self) -> str:
        return REJECT_REASONS[self.reason]


class FrameParser:
    """Split a byte stream at 0x00 and check each chunk as the firmware does.

    Parameters
    ----------
    direction : "to_host" (a PC reading the board) or "to_board" (the firmware's rules).
    max_encoded : longest accepted chunk; default: the firmware's limit for "to_board",
        otherwise room for the longest message.
    counts : the law layout's message counts (``block``, ``nodes``; default: the default
        build's), which size POSITIONS and LAW_OUTPUT (see :meth:`set_counts`).

    Counters: ``frames_ok``, ``rejected`` (per reason name), ``bytes_in``.
    """

    def __init__(self, direction: str = "to_host", max_encoded: int | None = None,
                 counts: dict[str, int] | None = None):
        if direction not in ("to_host", "to_board"):
            raise ValueError(direction)
        self.direction = direction
        self._fixed_max = max_encoded
        self.set_counts(counts)
        self._buf = bytearray()
        self._overflow = False
        self.frames_ok = 0
        self.rejected = {name: 0 for name in SPEC.reject}
        self.bytes_in = 0

    def set_counts(self, counts: dict[str, int] | None) -> None:
        """Size the layout-dependent messages for a board built for another law layout."""
        msgs = SPEC.messages if counts is None else SPEC.messages_for(counts)
        self._sizes = {m.id: m.size for m in msgs.values() if m.dir == self.direction}
        max_encoded = self._fixed_max
        if max_encoded is None:
            if self.direction == "to_board":
                max_encoded = SPEC.max_encoded_to_board(msgs)
            else:
                longest = HEADER_SIZE + CRC_SIZE + max(self._sizes.values())
                max_encoded = longest + longest // 254 + 1
        self.max_encoded = max_encoded


    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def reset(self) -> None:
        """Drop a partial chunk (e.g. after a reconnect); counters are kept."""
        self._buf.clear()
        self._overflow = False

    def feed(self, data: Iterable[int] | bytes) -> list[Frame | Rejection]:
        """Consume bytes; return the frames and rejections completed by them, in order."""
        events: list[Frame | Rejection] = []
        for byte in bytes(data):
            self.bytes_in += 1
            if byte != 0:
                if len(self._buf) < self.max_encoded:
                    self._buf.append(byte)
                else:
                    self._overflow = True
                continue
            if self._overflow:
                ev = Rejection(SPEC.reject["OVERFLOW"], 0)
            elif not self._buf:
                continue  # idle delimiter
            else:
                ev = self._check(bytes(self._buf))
            self.reset()
            if isinstance(ev, Frame):
                self.frames_ok += 1
            else:
                self.rejected[ev.reason_name] += 1
            events.append(ev)
        return events

    def _check(self, chunk: bytes) -> Frame | Rejection:
        rej = SPEC.reject
        try:
            body = cobs_decode(chunk)
        except CobsError:
            return Rejection(rej["COBS"], 0)
        if len(body) < HEADER_SIZE + CRC_SIZE or body[2] != len(body) - HEADER_SIZE - CRC_SIZE:
            return Rejection(rej["LENGTH"], body[1] if len(body) > 1 else 0)
        seq = body[1]
        if crc16(body[:-CRC_SIZE]) != int.from_bytes(body[-CRC_SIZE:], "little"):
            return Rejection(rej["CRC"], seq)
        size = self._sizes.get(body[0])
        if size is None:
            return Rejection(rej["TYPE"], seq)
        if body[2] != size:
            return Rejection(rej["PAYLOAD"], seq)
        return Frame(body[0], seq, body[HEADER_SIZE:-CRC_SIZE])


# ----------------------------------------------------------------------------- safety mirror


def mm_to_fixed(heights_mm: Sequence[float] | np.ndarray) -> np.ndarray:
    """Millimetres to the signed 0.1 mm wire format (rounded, saturated to int16)."""
    a = np.rint(np.asarray(heights_mm, dtype=float) * 10.0)
    return np.clip(a, -32768, 32767).astype(np.int64)


def fixed_to_mm(values: Sequence[int]) -> np.ndarray:
    return np.asarray(values, dtype=float) / 10.0


def separable_heights(zc: Sequence[float], zr: Sequence[float]) -> np.ndarray:
    """Heights z = zc(Ia) + zr(Ja) of every actuator (spec order): all cells exactly flat."""
    return np.array([zc[ia - 1] + zr[ja - 1] for ia, ja in SPEC.actuators], dtype=float)


def check_heights(height: Sequence[int]) -> tuple[tuple[int, ...], int, int, int | None]:
    """The firmware's SET_HEIGHTS rule: clamp to [0, stroke], then test every cell's flatness.

    Returns (clamped heights, low-limit mask, high-limit mask, first non-flat cell or None).
    """
    clamped, low, high = [], 0, 0
    for k, h in enumerate(height):
        if h < 0:
            low |= 1 << k
        elif h > STROKE:
            high |= 1 << k
        clamped.append(min(max(int(h), 0), STROKE))
    for c, (z1, z2, z3, z4) in enumerate(SPEC.cell_corners):
        if abs(clamped[z1] - clamped[z2] + clamped[z3] - clamped[z4]) > FLAT_TOL:
            return tuple(clamped), low, high, c
    return tuple(clamped), low, high, None
