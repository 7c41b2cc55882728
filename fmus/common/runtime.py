"""Run-time side of the FMUs' own FMI 2.0 binary (fmi2_layer.c): one BlockRuntime per instance.

The C layer reads and writes ``buf`` directly (index = value reference) and calls the methods
below only for initialisation, steps, reset and the FMU state. A method returns None on
success or a message when it refuses (and then has changed nothing); an exception means the
model failed half-way, and the C layer puts the instance in its error state.
"""
from __future__ import annotations

import math
import pickle
import sys

import numpy as np

from .block import Block

__all__ = ["BlockRuntime"]

_CAUSALITY = {"parameter": 0, "input": 1, "output": 2}


class BlockRuntime:
    """A :class:`~.block.Block` with its value buffer, as the FMI layer drives it."""

    def __init__(self, block_cls: type[Block], structure: dict):
        self.block = block = block_cls(structure)
        self.buf = np.ascontiguousarray(block.start_values(), dtype=np.float64)
        self._start = self.buf.copy()
        n = len(block.vars)
        self._names = [v.name for v in block.vars]
        meta = bytearray(n)
        limit = np.full(n, sys.float_info.max)
        for k, v in enumerate(block.vars):
            meta[k] = _CAUSALITY[v.causality] | (4 if v.kind == "integer" else 0)
            if v.causality == "input":
                limit[k] = block.input_limit
        #: per variable: causality code | 4 if Integer (read once by the C layer)
        self.meta = bytes(meta)
        #: per variable: the largest |value| fmi2SetReal accepts (float64 bytes)
        self.limit = limit.tobytes()
        self._outputs = block.indices("output")
        o = self._outputs
        # the blocks declare their outputs last: a slice view checks them without a copy
        self._out_view = (slice(int(o[0]), int(o[-1]) + 1)
                          if o.size and np.array_equal(o, np.arange(o[0], o[-1] + 1)) else o)
        # attributes that exist after construction describe the structure, not the state
        self._static = frozenset(block.__dict__)

    def name(self, k: int) -> str:
        return self._names[k]

    # --- life cycle ----------------------------------------------------------------------
    def _initialized_copy(self, t0: float):
        """Initialise on a copy of the buffer; (copy, None) or (None, reason)."""
        work = self.buf.copy()
        try:
            self.block.initialize(work, float(t0))
        except Exception as e:  # a refused parameter: the instance stays as it was
            return None, str(e) or type(e).__name__
        bad = np.flatnonzero(~np.isfinite(work[self._outputs]))
        if bad.size:
            k = int(self._outputs[bad[0]])
            return None, f"output {self._names[k]} = {float(work[k])!r} is not finite at initialisation"
        return work, None

    def preview(self, t0: float):
        """Initialization mode: compute the initial outputs from the values set so far."""
        work, why = self._initialized_copy(t0)
        if why is not None:
            return why
        self.buf[self._outputs] = work[self._outputs]
        return None

    def initialize(self, t0: float):
        work, why = self._initialized_copy(t0)
        if why is not None:
            return why
        self.buf[:] = work
        return None

    def step(self, t: float, h: float):
        # the inputs were checked when they were set: fmi2SetReal refuses a value that is not
        # finite or beyond the block's input_limit, so each value is checked once (issue 21)
        self.block.step(self.buf, t, h)
        out = self.buf[self._out_view]
        # one reduction: the sum of finite outputs is finite unless it overflows (then look)
        if not math.isfinite(float(np.add.reduce(out))):
            bad = np.flatnonzero(~np.isfinite(out))
            if bad.size:
                k = int(self._outputs[bad[0]])
                raise FloatingPointError(f"output {self._names[k]} = {float(self.buf[k])!r} is not finite")
        return None

    def reset(self):
        self.buf[:] = self._start
        for key in [k for k in self.block.__dict__ if k not in self._static]:
            delattr(self.block, key)
        return None

    # --- FMU state: the buffer and the block's attributes set since construction ----------
    def get_state(self) -> bytes:
        dyn = {k: v for k, v in self.block.__dict__.items() if k not in self._static}
        return pickle.dumps((self.buf.copy(), dyn), protocol=pickle.HIGHEST_PROTOCOL)

    def set_state(self, blob: bytes):
        try:
            buf, dyn = pickle.loads(blob)
            if not (isinstance(buf, np.ndarray) and buf.shape == self.buf.shape and isinstance(dyn, dict)):
                raise ValueError("wrong shape")
        except Exception as e:
            return f"not a state of this FMU ({type(e).__name__}: {e})"
        self.buf[:] = buf
        for key in [k for k in self.block.__dict__ if k not in self._static]:
            delattr(self.block, key)
        self.block.__dict__.update(dyn)
        return None
