"""Software in the loop: the firmware's law (``hardware/firmware/law.c``) compiled for the host
and called through ctypes.

``SilLaw(config)`` runs the same C source as the board, in the board's arithmetic (IEEE single:
inputs and parameters rounded to float32 as the wire rounds them) or, with ``real="double"``,
in the model's (to tell what float32 changes from what the port changes).
"""
from __future__ import annotations

import ctypes

import numpy as np

from . import lawspec
from .build import build_sil
from .lawspec import LawConfig, LawError, law_detail_name

__all__ = ["SilLaw"]

_DBL = ctypes.POINTER(ctypes.c_double)
_U8 = ctypes.POINTER(ctypes.c_uint8)


class SilLaw:
    """The board's law on the host, one sample per :meth:`step` (see ``hardware.boardlaw``)."""

    def __init__(self, config: LawConfig, real: str = "float"):
        self.config = config
        self.real = real
        self.lib = ctypes.CDLL(str(build_sil(config.layout, real)))
        lib = self.lib
        lib.law_sil_state_size.restype = ctypes.c_size_t
        lib.law_sil_real_size.restype = ctypes.c_size_t
        lib.law_sil_hash.restype = ctypes.c_uint32
        lib.law_sil_init.argtypes = [ctypes.c_void_p] + [ctypes.c_int] * 5 + [_DBL]
        lib.law_sil_init.restype = ctypes.c_int
        lib.law_sil_step.argtypes = [ctypes.c_void_p, _DBL, _DBL, _DBL, _DBL, _U8, _DBL]
        lib.law_sil_step.restype = None
        lib.law_sil_fixed.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_double, _DBL]
        lib.law_sil_fixed.restype = None
        lay = config.layout
        if lib.law_sil_hash() != lay.hash or lib.law_sil_nodes() != lay.n_nodes or lib.law_sil_objects() != lay.objects:
            raise LawError(f"host law library for layout 0x{lib.law_sil_hash():08X}, expected 0x{lay.hash:08X}")
        if lib.law_sil_real_size() != (4 if real == "float" else 8):
            raise LawError(f"host law library computes in {lib.law_sil_real_size()}-byte reals, asked {real}")
        self._state = ctypes.create_string_buffer(lib.law_sil_state_size())
        self._z = np.zeros(lay.n_nodes)

    def start(self, t0: float = 0.0) -> None:
        """(Re)start the law: the estimate at z_start, no previous command."""
        c = self.config
        p = np.array([c.params[k] for k in lawspec.PARAMS], dtype=float)
        rc = self.lib.law_sil_init(self._state, lawspec.LAWS[c.law], c.Ir, c.Jr, c.exit_side, c.shape,
                                   p.ctypes.data_as(_DBL))
        if rc >= 0:
            raise LawError(f"the law refused its configuration: {law_detail_name(rc)}")

    def step(self, t: float, x, y, vx, vy, delivered) -> np.ndarray:
        """One control tick: node heights (law node order, scenario unit) from the objects'
        states; ``delivered`` objects (true or >= 0.5) are ignored by the law."""
        K = self.config.layout.objects
        arrs = [np.ascontiguousarray(np.broadcast_to(np.asarray(v, float), (K,))) for v in (x, y, vx, vy)]
        active = np.ascontiguousarray(np.broadcast_to(~(np.asarray(delivered, float) >= 0.5), (K,)), dtype=np.uint8)
        z = np.empty(self.config.layout.n_nodes)
        self.lib.law_sil_step(self._state, *(a.ctypes.data_as(_DBL) for a in arrs),
                              active.ctypes.data_as(_U8), z.ctypes.data_as(_DBL))
        return z

    def fixed(self, how: int, value: float = 0.0) -> np.ndarray:
        """A tick without the law (``how``: 0 level at ``value``, 1 hold here, 2 keep)."""
        z = np.empty(self.config.layout.n_nodes)
        self.lib.law_sil_fixed(self._state, int(how), float(value), z.ctypes.data_as(_DBL))
        return z
