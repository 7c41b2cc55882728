"""The simulated rig's camera rendering in a process of its own (real-time runs): a frame takes
20-30 ms of Python and OpenCV, which in the loop's process would hold its interpreter lock
while the loop's ticks wait. The loop's process sends the scene (a few hundred bytes) and
receives the frame's bytes; waiting on the pipe it holds no lock.

The process (``python -m orchestrator.hil.render_process``, its stdin and stdout the pipes)
runs one ``hardware.vision.VirtualCamera`` built from the arguments the loop side sends first,
one priority below the loop's when the loop runs under SCHED_FIFO
(orchestrator/hil/realtime.py), so the rig never delays a tick.
"""
from __future__ import annotations

import contextlib
import os
import pickle
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np

__all__ = ["RenderProcess"]

_SHAPE = struct.Struct("<III")
_ROOT = Path(__file__).resolve().parents[2]   # the checkout that holds orchestrator/


def _read_exactly(f, n: int) -> bytearray:
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        k = f.readinto(view[got:])
        if not k:
            raise EOFError(f"the rig's camera process ended after {got} of {n} bytes")
        got += k
    return buf


class RenderProcess:
    """``render(t, heights, positions, visible)`` -> frame, by a VirtualCamera(*args, **kwargs)
    in a process of its own; :meth:`close` ends it."""

    def __init__(self, args: tuple, kwargs: dict):
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        self.proc = subprocess.Popen([sys.executable, "-m", "orchestrator.hil.render_process"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        self.pid = self.proc.pid
        self._send((args, kwargs))
        if self.proc.stdout.read(5) != b"ready":
            self.close()
            raise RuntimeError("the rig's camera process did not start (see its error above)")

    def _send(self, obj) -> None:
        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        self.proc.stdin.write(struct.pack("<I", len(data)) + data)
        self.proc.stdin.flush()

    def render(self, t: float, heights, positions, visible) -> np.ndarray:
        self._send((float(t), np.asarray(heights, float), np.asarray(positions, float),
                    np.asarray(visible, bool)))
        shape = _SHAPE.unpack(bytes(_read_exactly(self.proc.stdout, _SHAPE.size)))
        buf = _read_exactly(self.proc.stdout, int(np.prod(shape)))   # a frame of its own
        return np.frombuffer(buf, np.uint8).reshape(shape)

    def close(self) -> None:
        if self.proc is None:
            return
        with contextlib.suppress(OSError, ValueError):
            self.proc.stdin.close()          # end of input: the process ends
        try:
            self.proc.wait(2.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(2.0)
        with contextlib.suppress(OSError, ValueError):
            self.proc.stdout.close()
        self.proc = None


def _serve() -> None:
    with contextlib.suppress(OSError, AttributeError):
        if os.sched_getscheduler(0) == os.SCHED_FIFO:   # one below the loop that started it
            prio = max(1, os.sched_getparam(0).sched_priority - 1)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    from hardware.vision import VirtualCamera
    inp, out = sys.stdin.buffer, sys.stdout.buffer

    def recv():
        head = inp.read(4)
        if len(head) < 4:
            return None
        return pickle.loads(_read_exactly(inp, struct.unpack("<I", head)[0]))
    args, kwargs = recv()
    vc = VirtualCamera(*args, **kwargs)
    out.write(b"ready")
    out.flush()
    while (msg := recv()) is not None:
        vc.set_state(*msg)
        frame = np.ascontiguousarray(vc.render(), np.uint8)
        out.write(_SHAPE.pack(*frame.shape))
        out.write(frame.data)
        out.flush()


if __name__ == "__main__":
    _serve()
