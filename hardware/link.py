"""Serial link to the prototype board (real Uno or ``SimBoard``) on pyserial.

Nothing is opened in the constructor. ``open()`` opens any pyserial URL or device and
handshakes with PING/PONG (same protocol spec; the board's boot identifier) instead of sleeping;
every read has a timeout; a request is retried under its own sequence number (the board applies
it once), BUSY refusals are retried after a pause, and the port is reopened on I/O errors.
A board that rebooted behind the port raises :class:`BoardReset`. ``counters`` records it all.
"""
from __future__ import annotations

import math
import random
import time
from dataclasses import asdict, dataclass
from typing import Callable, Sequence

import numpy as np
import serial

from . import protocol as P
from .link_errors import BoardFault, BoardRejected, BoardReset, HandshakeError, InvalidCommand, LinkError, LinkTimeout
from .status_check import Plausibility, check_law_reply, check_status

__all__ = ["LinkError", "LinkTimeout", "HandshakeError", "BoardRejected", "BoardReset", "BoardFault",
           "InvalidCommand", "LinkCounters", "SerialLink", "check_status"]

# Rejections that mean "the frame was damaged on the way": worth sending again.
_TRANSIT = {P.SPEC.reject[r] for r in ("COBS", "OVERFLOW", "LENGTH", "CRC")}
_BUSY = P.SPEC.reject["BUSY"]
_BAUD = P.SPEC["protocol"]["baudrate"]
# Wire time of the longest reply (a STATUS): how long a BUSY board needs to drain its buffer.
_REPLY_S = len(P.encode(P.Status(0, 0, 0, 0, (0,) * P.N_ACT, (0,) * P.N_ACT, 0, 0, 0,
                                 (0,) * len(P.SPEC.reject), 0, 0, 0, 0), 0)) * 10 / _BAUD


def _why(exc: BaseException) -> str:
    """Why a port did not open, once: pyserial's message repeats the port and the OS error it
    wraps (``could not open port X: [Errno 2] No such file or directory: 'X'``)."""
    inner = exc.__context__ if isinstance(exc.__context__, OSError) else exc
    if isinstance(inner, OSError) and inner.errno and inner.strerror:
        return inner.strerror.lower()
    return str(exc)


@dataclass
class LinkCounters:
    requests: int = 0
    frames_sent: int = 0
    replies: int = 0
    timeouts: int = 0          # requests whose reply never came (lost frames)
    corrupted: int = 0         # board-to-PC frames that failed framing/CRC checks here
    stale: int = 0             # valid frames that answered no pending request
    board_rejects: int = 0     # REJECT replies received (BUSY included)
    busy: int = 0              # BUSY refusals (the board's reply buffer was full), retried
    retries: int = 0
    reconnects: int = 0
    bad_nonce: int = 0         # PONGs whose nonce was not the one sent
    board_resets: int = 0      # boot identifier changes seen (BoardReset raised)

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

    Flow control: one request at a time; the next is sent only after the reply (or the
    timeout). A retry repeats the frame byte for byte (same sequence number), which the board
    acknowledges without applying it again; a BUSY refusal is retried after one reply's wire
    time. ``boot_id`` is the board's boot identifier from the handshake.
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
        self.boot_id: int | None = None
        self.check_replies = True    # STATUS replies checked by check_status (BoardFault)
        self._last_status = None     # the last STATUS of this boot (counters only grow)
        self.plausibility = Plausibility()  # STATUS against commands and the time on the wire
        self._sent_bytes = self._reply_bytes = 0  # wire sizes of the last request and reply
        self._last_law: dict = {}    # the last LAW_ACK and LAW_OUTPUT since START_LAW
        self._law_stroke = None      # the stroke the last START_LAW sent (None: the compiled one)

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
                    raise LinkError(f"cannot open {self.url}: {_why(exc)}") from exc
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
        pause = 0.01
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
                # POSITIONS and LAW_OUTPUT are sized by the law layout the board was built for
                self._parser.set_counts({"block": reply.law_block, "nodes": reply.law_nodes})
                old, self.boot_id = self.boot_id, reply.boot_id
                if old != reply.boot_id:
                    self._last_status = None  # a new boot counts from zero
                    self.plausibility.reset()
                    self._last_law = {}
                if old is not None and old != reply.boot_id:
                    self.counters.board_resets += 1
                    raise BoardReset(old, reply.boot_id, reply)
                return
            if isinstance(reply, P.Pong):
                # Something answers with another nonce (an echo, a second client, a stale
                # session): asking again at once would flood the line; back off, doubling.
                self.counters.bad_nonce += 1
                time.sleep(min(pause, max(0.0, deadline - time.monotonic())))
                pause = min(2 * pause, 0.5)
        if self.counters.bad_nonce:
            raise HandshakeError(f"{self.url}: {self.counters.bad_nonce} PONGs with a foreign nonce "
                                 f"within {self.open_timeout} s (another client on the port?)")
        raise LinkError(f"no PONG from {self.url} within {self.open_timeout} s")

    # ------------------------------------------------------------------ frames
    def _send(self, msg, seq: int | None = None) -> int:
        """Write ``msg`` under ``seq`` (default: the next sequence number); returns the seq."""
        if self._ser is None:
            raise LinkError("link not open")
        if seq is None:
            self._seq = seq = (self._seq + 1) & 0xFF
        frame = P.encode(msg, seq)
        self._ser.write(frame)
        self._sent_bytes = len(frame)
        self.counters.frames_sent += 1
        return seq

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
                self._reply_bytes = len(P.encode(msg, ev.seq))  # its size on the wire
                return msg
        raise LinkTimeout(f"no reply to seq {seq}")

    def request(self, msg, expect: type):
        """Send ``msg`` and return its reply of type ``expect``, retrying and reconnecting.

        Every attempt sends the same frame (same seq): the board acknowledges a repeat without
        applying it again, so a command whose reply was lost or late runs once. Raises
        BoardReset when the reply shows the board rebooted since the handshake.
        """
        self.counters.requests += 1
        last: Exception | None = None
        seq = None
        noise = (self.counters.stale, self.counters.corrupted)
        for attempt in range(self.retries + 1):
            if attempt:
                self.counters.retries += 1
            try:
                if not self.is_open:
                    self.open()
                    seq = None          # a new session: the board has not seen this frame
                seq = self._send(msg, seq)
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
                if reply.reason == _BUSY:
                    # The board is still sending an earlier reply: wait until it has drained.
                    self.counters.busy += 1
                    last = BoardRejected(reply)
                    time.sleep(_REPLY_S)
                    continue
                if reply.reason in _TRANSIT:
                    last = BoardRejected(reply)
                    continue
                raise BoardRejected(reply)
            if isinstance(reply, expect):
                # clean: answered at the first attempt with nothing stale or damaged read, so its
                # request and the reply before it crossed the wire one after the other
                clean = attempt == 0 and (self.counters.stale, self.counters.corrupted) == noise
                self.plausibility.exchanged(self._sent_bytes, clean)
                self._check_boot(reply)
                if isinstance(reply, P.Status):
                    self._check_status(reply, msg, clean)
                elif isinstance(reply, (P.LawAck, P.LawOutput)):
                    self._check_law(reply)
                self.plausibility.replied(self._reply_bytes, clean)
                return reply
            self.counters.stale += 1
            last = LinkError(f"expected {expect.__name__}, got {type(reply).__name__}")
        raise LinkTimeout(f"{type(msg).__name__}: no valid reply after {self.retries + 1} attempts ({last})")

    def _check_status(self, st, msg=None, clean: bool = False) -> None:
        prev = self._last_status
        if self.pong is not None and (st.fw_major, st.fw_minor) != (self.pong.fw_major, self.pong.fw_minor):
            why = (f"firmware {st.fw_major}.{st.fw_minor}, the handshake said "
                   f"{self.pong.fw_major}.{self.pong.fw_minor}")
        else:
            why = check_status(st, prev)
        if why is None:
            why = self.plausibility.check(st, msg, clean)
        if why is not None and self.check_replies:
            raise BoardFault(why, st)
        if why is None:
            self._last_status = st
        else:  # not trusted, not checked (the end's blind stop): start the comparisons afresh
            self.plausibility.reset()

    def _check_law(self, reply) -> None:
        kind = type(reply)
        why = check_law_reply(reply, self._last_law.get(kind), self.pong.law_objects if self.pong else None,
                              self._law_stroke)
        if why is not None and self.check_replies:
            raise BoardFault(why, reply)
        if why is None:
            self._last_law[kind] = reply

    def _check_boot(self, reply) -> None:
        boot = getattr(reply, "boot_id", None)
        if boot is not None and self.boot_id is not None and boot != self.boot_id:
            old, self.boot_id = self.boot_id, boot
            self._last_status = None
            self.plausibility.reset()
            self._last_law = {}
            self.counters.board_resets += 1
            raise BoardReset(old, boot, reply)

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
        h = np.asarray(heights_mm, dtype=float)
        if h.shape != (P.N_ACT,):
            raise InvalidCommand(f"need {P.N_ACT} heights, got shape {h.shape}")
        _check_finite(h)
        return self.request(P.SetHeights(tuple(int(v) for v in P.mm_to_fixed(h))), P.Status)

    def level(self, height_mm: float | None = None) -> P.Status:
        """All actuators to one height (default: the spec's safe height)."""
        if height_mm is None:
            height_mm = P.SPEC["safety"]["safe_height"] / 10.0
        if not math.isfinite(float(height_mm)):
            raise InvalidCommand(f"LEVEL height {height_mm!r} mm is not a finite number: nothing sent")
        return self.request(P.Level(int(P.mm_to_fixed([height_mm])[0])), P.Status)

    def stop(self) -> P.Status:
        """Hold every actuator where it is now."""
        return self.request(P.Stop(), P.Status)

    def status(self) -> P.Status:
        return self.request(P.GetStatus(), P.Status)

    # ------------------------------------------------------------------ law mode
    def start_law(self, msg: P.StartLaw) -> P.LawAck:
        """Start (or restart) the board's law; raises BoardRejected (LAW) when it refuses."""
        self._last_law = {}          # a new law counts its evaluations from zero
        defaults = msg.flags & P.SPEC["law"]["flags"]["DEFAULTS"]
        self._law_stroke = None if defaults else float(msg.param[P.SPEC["law"]["params"].index("stroke")])
        return self.request(msg, P.LawAck)

    def positions(self, block: P.Positions) -> P.LawAck:
        """Send one POSITIONS block (a set is complete with its last object)."""
        return self.request(block, P.LawAck)

    def law_output(self) -> P.LawOutput:
        """The node heights of the board's last law evaluation."""
        return self.request(P.GetLaw(), P.LawOutput)

    def step_law(self) -> P.LawOutput:
        """Evaluate a stepped law once (START_LAW with the STEPPED flag); its heights."""
        return self.request(P.StepLaw(), P.LawOutput)


def _check_finite(h: np.ndarray) -> None:
    bad = np.flatnonzero(~np.isfinite(h))
    if bad.size:
        k = int(bad[0])
        ia, ja = P.SPEC.actuators[k]
        raise InvalidCommand(f"height {float(h[k])!r} mm for channel {k} (node ({ia},{ja})) is not a finite "
                             f"number: nothing sent" + (f" ({bad.size} such channels)" if bad.size > 1 else ""))
