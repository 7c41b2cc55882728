"""A man in the middle for link tests: a pty pair between the link and the simulated board that
hands every frame (split at 0x00) to a hook, which returns the bytes to pass on."""
from __future__ import annotations

import os
import select
import threading
import tty
from typing import Callable

import serial

from hardware.protocol import SPEC

Hook = Callable[[str, bytes], bytes]   # (direction "to_board" / "to_host", frame) -> bytes to forward


class FrameProxy(threading.Thread):
    """Forward frames between ``port`` (for the link) and ``board_port``, through ``hook``."""

    def __init__(self, board_port: str, hook: Hook):
        super().__init__(daemon=True)
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.board = serial.serial_for_url(board_port, baudrate=SPEC["protocol"]["baudrate"], timeout=0)
        self.hook = hook
        self._halt = threading.Event()
        self._buf = {"to_board": bytearray(), "to_host": bytearray()}

    def _frames(self, direction: str, data: bytes):
        buf = self._buf[direction]
        buf += data
        while b"\x00" in buf:
            k = buf.index(b"\x00") + 1
            frame = bytes(buf[:k])
            del buf[:k]
            yield self.hook(direction, frame)

    def run(self):
        while not self._halt.is_set():
            r, _, _ = select.select([self.master, self.board.fileno()], [], [], 0.02)
            if self.master in r:
                for f in self._frames("to_board", os.read(self.master, 4096)):
                    if f:
                        self.board.write(f)
            if self.board.fileno() in r:
                for f in self._frames("to_host", self.board.read(4096)):
                    if f:
                        os.write(self.master, f)

    def __enter__(self) -> "FrameProxy":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self._halt.set()
        self.join(2)
        self.board.close()
        os.close(self.master)
        os.close(self.slave)
