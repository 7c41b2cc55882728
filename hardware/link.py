"""Serial link to the prototype board (real Uno or ``SimBoard``) on pyserial.

Nothing is opened in the constructor. ``open()`` opens any pyserial URL or device and
handshakes with PING/PONG (checking the firmware follows the same protocol spec) instead of
sleeping; every read has a timeout; requests are retried, and the port is reopened on I/O
errors. ``counters`` records lost, corrupted and stale frames.
"""
from __future__ import annotations

import random
import time
from dataclasses import dataclass, asdict
from typing import Callable, Sequence

import numpy as np
import serial

from . import protocol as P

__all__ = ["LinkError", "LinkTimeout", "HandshakeError", "BoardRejected", "LinkCounters", "SerialLink"]

# Rejections that mean "the frame was damaged on the way": worth sending again.
_TRANSIT = {P.SPEC.reject[r] for r in ("COBS", "OVERFLOW", "LENGTH", "CRC")}


class LinkError(IOError):
    """The board could not be reached or answered nonsense."""


class LinkTimeout(LinkError):
    """No valid reply within the timeout, after all retries."""


class HandshakeError(LinkError):
    """The board answered PING but follows another protocol or spec."""


class BoardRejected(LinkError):
    """The firmware refused a well-formed command (e.g. NOT_FLAT); nothing moved."""

    def __init__(self, reject: P.Reject):
        self.reject = reject
        detail = f", cell {reject.detail}" if reject.detail != 0xFF else ""
        super().__init__(f"board rejected the frame: {reject.reason_name}{detail}")


@dataclass
class LinkCounters:
    requests: int = 0
    frames_sent: int = 0
    replies: int = 0
    timeouts: int = 0          # requests whose reply never came (lost frames)
    corrupted: int = 0         # board-to-PC frames that failed framing/CRC checks here
    stale: int = 0             # valid frames that answered no pending request
    board_rejects: int = 0     # REJECT replies received
    retries: int = 0
    reconnects: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


class SerialLink:
    """Request/reply link to the firmware.

    Parameters
    ----------
    url : pyserial URL or device (``/dev/ttyACM0``, ``/dev/pts/3``, ``socket://...``).
    baudrate : must match the firmware (protocol_spec.toml).
    timeout : seconds to wait for each reply before retrying.
    retries : extra attempts per request after a timeout or a damaged frame.
    open_timeout : seconds the handshake may take (a real Uno resets when the port opens
        and its bootloader needs about a second).
    seed : seed of the PING nonces (a fixed seed makes the byte stream, and so a stepped
        simulation, reproducible).
    """

    def __init__(self, url: str, baudrate: int = P.SPEC["protocol"]["baudrate"], timeout: float = 0.5,
                 retries: int = 3, open_timeout: float = 5.0, seed: int | None = None,
                 serial_for_url: Callable[..., serial.SerialBase] = serial.serial_for_url):
        self.url = url
        self.baudrate = baudrate
        self.timeout = timeout
        self.retries = retries
        self.open_timeout = open_timeout
        self._serial_for_url = serial_for_url
        self._rng = random.Random(seed)
        self._ser: serial.SerialBase | None = None
        self._parser = P.FrameParser("to_host")
        self._seq = 0
        self.counters = LinkCounters()
        self.pong: P.Pong | None = None

    # ------------------------------------------------------------------ open / close
    @property
    def is_open(self) -> bool:
        return self._ser is not None and self._ser.is_open

    def open(self) -> "SerialLink":
        """Open the port and handshake; raises LinkError when no board answers in time."""
        deadline = time.monotonic() + self.open_timeout
        while True:
            try:
                self._ser = self._serial_for_url(self.url, baudrate=self.baudrate, timeout=0.02,
                                                 write_timeout=self.timeout, do_not_open=True)
                self._ser.open()
                break
            except (serial.SerialException, OSError) as exc:
                self._ser = None
                if time.monotonic() > deadline:
                    raise LinkError(f"cannot open {self.url}: {exc}") from exc
                time.sleep(0.05)
        self._ser.reset_input_buffer()  # bytes of an earlier session are no answer
        self._parser.reset()
        self._handshake(deadline)
        return self

    def close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except (serial.SerialException, OSError):
                pass
            self._ser = None

    def __enter__(self) -> "SerialLink":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def reconnect(self) -> None:
        """Close and reopen the port (with handshake)."""
        self.counters.reconnects += 1
        self.close()
        self.open()

    def _handshake(self, deadline: float) -> None:
        nonce = self._rng.getrandbits(32)
        while time.monotonic() < deadline:
            seq = self._send(P.Ping(nonce))
            try:
                reply = self._await(seq, min(deadline, time.monotonic() + self.timeout))
            except LinkTimeout:
                continue
            if isinstance(reply, P.Pong) and reply.nonce == nonce:
                if reply.spec_hash != P.SPEC.hash or reply.n_actuators != P.SPEC.n_actuators:
                    raise HandshakeError(
                        f"firmware spec 0x{reply.spec_hash:08X} with {reply.n_actuators} actuators, "
                        f"this side 0x{P.SPEC.hash:08X} with {P.SPEC.n_actuators}: reflash the board")
                self.pong = reply
                return
        raise LinkError(f"no PONG from {self.url} within {self.open_timeout} s")

    # ------------------------------------------------------------------ frames
    def _send(self, msg) -> int:
        if self._ser is None:
            raise LinkError("link not open")
        self._seq = (self._seq + 1) & 0xFF
        self._ser.write(P.encode(msg, self._seq))
        self.counters.frames_sent += 1
        return self._seq

    def _await(self, seq: int, deadline: float):
        """Read (each read times out) until a frame answers ``seq`` or the deadline passes."""
        while time.monotonic() < deadline:
            data = self._ser.read(max(1, self._ser.in_waiting))
            for ev in self._parser.feed(data):
                if isinstance(ev, P.Rejection):
                    self.counters.corrupted += 1
                    continue
                try:
                    msg = ev.message()
                except P.ProtocolError:
                    self.counters.corrupted += 1
                    continue
                if ev.seq != seq:
                    self.counters.stale += 1
                    continue
                self.counters.replies += 1
                return msg
        raise LinkTimeout(f"no reply to seq {seq}")

    def request(self, msg, expect: type):
        """Send ``msg`` and return its reply of type ``expect``, retrying and reconnecting."""
        self.counters.requests += 1
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            if attempt:
                self.counters.retries += 1
            try:
                if not self.is_open:
                    self.open()
                seq = self._send(msg)
                reply = self._await(seq, time.monotonic() + self.timeout)
            except LinkTimeout as exc:
                self.counters.timeouts += 1
                last = exc
                continue
            except (serial.SerialException, OSError) as exc:
                if isinstance(exc, LinkError) and not isinstance(exc, LinkTimeout):
                    raise
                last = exc
                self.counters.reconnects += 1
                self.close()
                continue
            if isinstance(reply, P.Reject):
                self.counters.board_rejects += 1
                if reply.reason in _TRANSIT:
                    last = BoardRejected(reply)
                    continue
                raise BoardRejected(reply)
            if isinstance(reply, expect):
                return reply
            self.counters.stale += 1
            last = LinkError(f"expected {expect.__name__}, got {type(reply).__name__}")
        raise LinkTimeout(f"{type(msg).__name__}: no valid reply after {self.retries + 1} attempts ({last})")

    # ------------------------------------------------------------------ commands
    def ping(self) -> P.Pong:
        nonce = self._rng.getrandbits(32)
        reply = self.request(P.Ping(nonce), P.Pong)
        if reply.nonce != nonce:
            raise LinkError("PONG with a foreign nonce")
        return reply

    def set_heights(self, heights_mm: Sequence[float] | np.ndarray) -> P.Status:
        """Command all actuator heights (mm, spec order); returns the status after applying.

        Raises BoardRejected when a cell would not be flat (the surface does not move).
        """
        h = P.mm_to_fixed(heights_mm)
        if h.shape != (P.N_ACT,):
            raise ValueError(f"need {P.N_ACT} heights, got shape {h.shape}")
        return self.request(P.SetHeights(tuple(int(v) for v in h)), P.Status)

    def level(self, height_mm: float | None = None) -> P.Status:
        """All actuators to one height (default: the spec's safe height)."""
        if height_mm is None:
            height_mm = P.SPEC["safety"]["safe_height"] / 10.0
        return self.request(P.Level(int(P.mm_to_fixed([height_mm])[0])), P.Status)

    def stop(self) -> P.Status:
        """Hold every actuator where it is now."""
        return self.request(P.Stop(), P.Status)

    def status(self) -> P.Status:
        return self.request(P.GetStatus(), P.Status)
