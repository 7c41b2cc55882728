"""Simulated prototype board: the real firmware ELF running in simavr behind a pseudo-terminal.

``SimBoard`` starts the C harness (``hardware/simavr_harness``), exposes its pty path as a
pyserial port, reads pulse widths and L12-I model positions, and advances simulated time.
"""
from __future__ import annotations

import os
import select
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fmus.common.errors import MorphsurfError
from fmus.common.procs import preexec_die_with_parent

from .build import MARKER_PIN, MCUS, build

__all__ = ["SimBoardError", "BoardState", "LawTiming", "RamScan", "SimBoard"]


class SimBoardError(MorphsurfError):
    """The harness did not answer, answered an error, or the simulated CPU crashed."""


@dataclass(frozen=True)
class BoardState:
    """Snapshot of the simulated board; widths in µs, positions in mm, time in s."""
    t: float
    cpu: str
    pulse_us: np.ndarray
    position_mm: np.ndarray
    min_pulse_us: np.ndarray
    max_pulse_us: np.ndarray
    min_position_mm: np.ndarray
    max_position_mm: np.ndarray
    pulses: np.ndarray
    frame_pulse_us: np.ndarray   # the ten widths of the last complete pulse frame


@dataclass(frozen=True)
class LawTiming:
    """The firmware's law evaluations as the harness timed them on the marker pin (CPU cycles,
    interrupts included): count, last, longest, shortest, sum."""
    n: int
    last: int
    max: int
    min: int
    total: int
    busy: bool


@dataclass(frozen=True)
class RamScan:
    """The longest run of SRAM bytes still holding the firmware's paint pattern."""
    start: int
    length: int
    ram_start: int
    ram_end: int

    @property
    def high_water(self) -> int:
        """Bytes of SRAM written at some time since boot (static data, heap and stack)."""
        return self.ram_end + 1 - self.ram_start - self.length


class SimBoard:
    """The firmware in simavr. Nothing starts until ``start()`` (or ``with``).

    Parameters
    ----------
    initial_mm : starting position of every simulated actuator.
    speed : 0 for stepped simulated time (advances on ``run`` and while UART bytes flow, plus
        ``grace_ms`` after the last byte); > 0 to free-run at that multiple of real time.
    link : optional path of a symlink to the pty (a stable port name across ``unplug``).
    law : the law config the firmware is built for (default: ``lawspec.default_config()``).
    mcu : the AVR (``hardware.build.MCUS``): the Uno's ATmega328P, or the Mega's ATmega2560.
    """

    def __init__(self, initial_mm: float = 50.0, speed: float = 0.0, grace_ms: float = 5.0,
                 link: str | os.PathLike | None = None, timeout: float = 30.0, law=None,
                 mcu: str = "atmega328p"):
        self.initial_mm = initial_mm
        self.speed = speed
        self.grace_ms = grace_ms
        self.link = Path(link) if link else None
        self.timeout = timeout
        self.law = law
        self.mcu = mcu
        self.artifacts = None
        self.pty: str | None = None
        self._proc: subprocess.Popen | None = None
        self._log = None
        self._buf = b""

    # ------------------------------------------------------------------ lifecycle
    @property
    def port(self) -> str:
        """pyserial port: the symlink when one was asked for, else the pty itself."""
        if self.pty is None:
            raise SimBoardError("board not started")
        return str(self.link) if self.link else self.pty

    def start(self) -> "SimBoard":
        art = self.artifacts = build(law=self.law, mcu=self.mcu)
        from .spec import load_spec
        pins = MCUS[self.mcu]["pins"]
        cmd = [str(art.harness), "--elf", str(art.elf), "--initial-mm", repr(self.initial_mm),
               "--grace-ms", repr(self.grace_ms), "--speed", repr(self.speed), "--mcu", self.mcu,
               "--pins", ",".join(pins[p] for p in load_spec()["surface"]["pins"]),
               "--marker", pins[MARKER_PIN]]
        if self.link:
            cmd += ["--link", str(self.link)]
        self._log = tempfile.TemporaryFile()
        # the harness dies with this process (a SIGKILLed command leaves no board running)
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      stderr=self._log, bufsize=0,
                                      preexec_fn=preexec_die_with_parent(signal.SIGKILL))
        reply = self._readline(self.timeout)
        if not reply.startswith("ready pty="):
            self.close()
            raise SimBoardError(f"harness did not start: {reply!r}")
        self.pty = reply.split("=", 1)[1]
        return self

    def close(self) -> None:
        if self._proc is not None:
            try:
                if self._proc.poll() is None:
                    self._proc.stdin.write(b"quit\n")
                    self._proc.stdin.flush()
                    self._proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                self._proc.kill()
                self._proc.wait()
            self._proc = None
        if self._log is not None:
            self._log.close()
            self._log = None
        self.pty = None

    def __enter__(self) -> "SimBoard":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def log(self) -> str:
        """The harness's stderr so far (simavr's messages)."""
        if self._log is None:
            return ""
        self._log.seek(0)
        return self._log.read().decode(errors="replace")

    # ------------------------------------------------------------------ control channel
    def _readline(self, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        fd = self._proc.stdout.fileno()
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise SimBoardError(f"harness timed out; log:\n{self.log()[-2000:]}")
            ready, _, _ = select.select([fd], [], [], left)
            if ready:
                chunk = os.read(fd, 65536)
                if not chunk:
                    raise SimBoardError(f"harness exited ({self._proc.poll()}); log:\n{self.log()[-2000:]}")
                self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return line.decode()

    def _cmd(self, line: str, timeout: float | None = None) -> str:
        if self._proc is None:
            raise SimBoardError("board not started")
        self._proc.stdin.write(line.encode() + b"\n")
        self._proc.stdin.flush()
        reply = self._readline(self.timeout if timeout is None else timeout)
        if not reply.startswith("ok"):
            raise SimBoardError(f"{line!r} -> {reply!r}")
        return reply

    @staticmethod
    def _t(reply: str) -> float:
        for tok in reply.split():
            if tok.startswith("t="):
                return int(tok[2:]) * 1e-9
        raise SimBoardError(reply)

    # ------------------------------------------------------------------ simulated time
    def run(self, seconds: float) -> float:
        """Advance simulated time by ``seconds`` (serving the UART meanwhile); return the time."""
        wall = self.timeout + seconds * 5.0  # simavr runs ~6x faster than real time
        return self._t(self._cmd(f"run {seconds * 1e3:.6f}", timeout=wall))

    def time(self) -> float:
        """Simulated time in seconds since power-up."""
        return self._t(self._cmd("time"))

    def last_rx_time(self) -> float:
        """Simulated time (s) at which the last byte from the port entered the UART."""
        reply = self._cmd("time")
        return int(reply.split("rx=", 1)[1].split()[0]) * 1e-9

    def reset(self) -> float:
        """Reset the CPU behind the port (like the reset button: RAM cleared, EEPROM kept);
        simulated time, the pty and the actuator positions go on. Returns the time."""
        return self._t(self._cmd("reset"))

    def pace(self, speed: float) -> None:
        """``speed`` > 0: free-run at that multiple of real time; 0: back to stepped time."""
        self._cmd(f"pace {speed!r}")
        self.speed = speed

    def state(self) -> BoardState:
        reply = self._cmd("state")
        kv = dict(tok.split("=", 1) for tok in reply.split()[1:])

        def arr(key):
            return np.array([float(v) for v in kv[key].split(",")])

        st = BoardState(int(kv["t"]) * 1e-9, kv["cpu"], arr("w"), arr("pos"), arr("minw"),
                        arr("maxw"), arr("minpos"), arr("maxpos"), arr("n").astype(int), arr("fw"))
        if st.cpu != "running":
            raise SimBoardError(f"simulated CPU {st.cpu}; log:\n{self.log()[-2000:]}")
        return st

    def positions(self) -> np.ndarray:
        """Actuator model positions in mm, in the spec's actuator order."""
        return self.state().position_mm

    def reset_stats(self) -> None:
        """Restart the min/max pulse and position records and the pulse counts."""
        self._cmd("reset_stats")

    def hold(self, link, duration: float, period: float = 0.2, sample=None) -> float:
        """Advance ``duration`` s of simulated time, pinging over ``link`` every ``period`` s
        so the firmware watchdog stays fed. ``sample(state)`` is called after every step.
        Returns the simulated time at the end."""
        end = self.time() + duration
        while True:
            now = self.time()
            if now >= end - 1e-9:
                return now
            self.run(min(period, end - now))
            if sample is not None:
                sample(self.state())
            if self.time() < end - 1e-9:
                link.ping()

    def law_timing(self) -> LawTiming:
        """The law evaluations timed on the marker pin since start (or ``law_timing_reset``)."""
        kv = dict(tok.split("=", 1) for tok in self._cmd("law").split()[1:])
        return LawTiming(int(kv["n"]), int(kv["last"]), int(kv["max"]), int(kv["min"]), int(kv["total"]),
                         kv["busy"] == "1")

    def law_timing_reset(self) -> None:
        self._cmd("law_reset")

    def ram_scan(self) -> RamScan:
        """SRAM never written since boot, found by the harness in the simulated memory."""
        kv = dict(tok.split("=", 1) for tok in self._cmd("ram").split()[1:])
        return RamScan(int(kv["start"]), int(kv["len"]), int(kv["ramstart"]), int(kv["ramend"]))

    def unplug(self) -> str:
        """Replace the pty by a new one (like a USB cable pulled and plugged back)."""
        self.pty = self._cmd("unplug").split("=", 1)[1]
        return self.pty
