"""Build the firmware ELF and the simavr harness into ``build/hardware`` (once per process).

``build()`` regenerates ``protocol_gen.h`` from the spec, then runs both Makefiles; make's own
dependency tracking keeps rebuilds cheap. Run ``python -m hardware.build`` to build by hand.
"""
from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import threading
from dataclasses import dataclass
from pathlib import Path

from .spec import generate_header, load_spec

__all__ = ["BuildError", "Artifacts", "build", "BUILD_DIR"]

HERE = Path(__file__).resolve().parent
BUILD_DIR = Path(os.environ.get("MORPHSURF_HW_BUILD", HERE.parent / "build" / "hardware"))
_lock = threading.Lock()
_cached: "Artifacts | None" = None


class BuildError(RuntimeError):
    """make failed; the message holds the tail of its output."""


@dataclass(frozen=True)
class Artifacts:
    header: Path      # generated protocol_gen.h
    elf: Path         # firmware for the Uno (simavr loads it as is)
    hex: Path         # the same, for avrdude
    harness: Path     # simulated-board executable


def _make(directory: Path, *args: str) -> None:
    cmd = ["make", "--no-print-directory", "-C", str(directory), *args]
    res = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         stdin=subprocess.DEVNULL, timeout=600)
    if res.returncode != 0:
        raise BuildError(f"{' '.join(cmd)} failed:\n{res.stdout[-4000:]}")


def build(force: bool = False) -> Artifacts:
    """Generate the header and build firmware and harness; cached for the process."""
    global _cached
    with _lock:
        if _cached is not None and not force:
            return _cached
        gen = BUILD_DIR / "gen"
        gen.mkdir(parents=True, exist_ok=True)
        # Another process (a second test run in the same tree) may be building right now.
        with open(BUILD_DIR / ".lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            _cached = _build_locked(gen)
        return _cached


def _build_locked(gen: Path) -> Artifacts:
    header = gen / "protocol_gen.h"
    text = generate_header()
    if not header.exists() or header.read_text() != text:  # keep mtime when unchanged
        header.write_text(text)
    fw_dir = BUILD_DIR / "firmware"
    # make does not track compiler flags: objects built with other serial buffer sizes (the
    # core's HardwareSerial object and the sketch would disagree on its layout) are removed.
    fw = load_spec()["firmware"]
    flags = f"-DSERIAL_RX_BUFFER_SIZE={fw['serial_rx_buffer']} -DSERIAL_TX_BUFFER_SIZE={fw['serial_tx_buffer']}"
    stamp = fw_dir / ".serial_flags"
    if fw_dir.exists() and (not stamp.exists() or stamp.read_text() != flags):
        shutil.rmtree(fw_dir)
    _make(HERE / "firmware", f"OBJDIR={fw_dir}", f"GEN_DIR={gen}", f"SERIAL_FLAGS={flags}")
    stamp.write_text(flags)
    _make(HERE / "simavr_harness", f"OUT={BUILD_DIR / 'harness'}", f"GEN_DIR={gen}")
    art = Artifacts(header, fw_dir / "morphsurf_fw.elf", fw_dir / "morphsurf_fw.hex",
                    BUILD_DIR / "harness" / "simboard")
    for p in (art.elf, art.harness):
        if not p.exists():
            raise BuildError(f"build finished but {p} is missing")
    if header.stat().st_mtime > art.elf.stat().st_mtime:
        raise BuildError(f"{art.elf} is older than {header}: make missed the dependency")
    return art


if __name__ == "__main__":
    a = build()
    print(f"header  {a.header}\nelf     {a.elf}\nhex     {a.hex}\nharness {a.harness}")
