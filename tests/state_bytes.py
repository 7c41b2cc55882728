"""A serialised FMU state of the project's FMUs taken apart and put together again, to craft
inconsistent states in tests (layout: docs/fmi.md, "FMU state"). Both formats of the model
part are read: 1 (no step count) and 2 (with it), so a crafted state can be given to an FMU
built from an older checkout as well."""
from __future__ import annotations

import ctypes
import struct
from dataclasses import dataclass, field

import numpy as np

#: the C header: magic, version, n, FMI state, dirty, reserved, GUID (64), t, t0, size
C_HEADER = 112
_STATE_AT, _T_AT, _T0_AT, _SIZE_AT = 12, 88, 96, 104
_ENTRY = struct.Struct("<24scQ")
_DTYPES = {b"d": np.float64, b"q": np.int64, b"?": np.bool_}


def serialized_state(i) -> bytes:
    """The serialised FMU state of ``i`` (an instance with ``dll`` and component ``c``), taken
    through fmi2GetFMUstate and fmi2SerializeFMUstate; every call must answer fmi2OK."""
    from fmpy.fmi2 import fmi2FMUstate, fmi2OK

    st = fmi2FMUstate()
    assert i.dll.fmi2GetFMUstate(i.c, ctypes.byref(st)) == fmi2OK
    size = ctypes.c_size_t()
    assert i.dll.fmi2SerializedFMUstateSize(i.c, st, ctypes.byref(size)) == fmi2OK
    buf = (ctypes.c_char * size.value)()
    assert i.dll.fmi2SerializeFMUstate(i.c, st, buf, size) == fmi2OK
    i.dll.fmi2FreeFMUstate(i.c, ctypes.byref(st))
    return bytes(buf)


@dataclass
class StateBytes:
    """The parts of a serialised state; :meth:`pack` writes them back (sizes recomputed)."""

    header: bytearray
    fmt: int
    init: int
    steps: int
    buf: np.ndarray
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def parse(cls, blob: bytes, n: int) -> "StateBytes":
        """``blob`` of an FMU with ``n`` variables."""
        header = bytearray(blob[:C_HEADER])
        body = blob[C_HEADER:]
        magic, fmt, init, count = struct.unpack_from("<4sIII", body)
        assert magic == b"MSPY", magic
        pos, steps = 16, 0
        if fmt >= 2:
            (steps,) = struct.unpack_from("<Q", body, pos)
            pos += 8
        buf = np.frombuffer(body, np.float64, n, pos).copy()
        pos += 8 * n
        arrays = {}
        for _ in range(count):
            name, code, size = _ENTRY.unpack_from(body, pos)
            pos += _ENTRY.size
            dt = _DTYPES[code]
            arrays[name.rstrip(b"\0").decode()] = np.frombuffer(body, dt, size, pos).copy()
            pos += size * np.dtype(dt).itemsize
        assert pos == len(body)
        return cls(header, fmt, init, steps, buf, arrays)

    @property
    def fmi_state(self) -> int:
        return struct.unpack_from("<i", self.header, _STATE_AT)[0]

    @fmi_state.setter
    def fmi_state(self, value: int) -> None:
        struct.pack_into("<i", self.header, _STATE_AT, value)

    @property
    def t(self) -> float:
        return struct.unpack_from("<d", self.header, _T_AT)[0]

    def pack(self) -> bytes:
        parts = [struct.pack("<4sIII", b"MSPY", self.fmt, self.init, len(self.arrays))]
        if self.fmt >= 2:
            parts.append(struct.pack("<Q", self.steps))
        parts.append(self.buf.tobytes())
        code = {np.dtype(v): k for k, v in _DTYPES.items()}
        for name, a in self.arrays.items():
            parts.append(_ENTRY.pack(name.encode(), code[a.dtype], a.size) + a.tobytes())
        body = b"".join(parts)
        header = bytearray(self.header)
        struct.pack_into("<Q", header, _SIZE_AT, len(body))
        return bytes(header) + body
