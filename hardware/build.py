"""Build the firmware ELF, the simavr harness and the host law library into ``build/hardware``.

``build()`` regenerates ``protocol_gen.h`` from the spec and ``law_gen.h`` from a law config
(default: :func:`hardware.lawspec.default_config`, the prototype T with one object), then runs
the Makefiles; make's own dependency tracking keeps rebuilds cheap (a new law config recompiles
the sketch and the law, not the Arduino core). Each firmware is kept under a name derived from
its headers and MCU, so several configs can be used side by side. ``build_sil()`` builds the
same law for the host (software in the loop). Run ``python -m hardware.build`` to build by hand.
"""
from __future__ import annotations

import fcntl
import hashlib
import os
import re
import shutil
import subprocess
import threading
from dataclasses import dataclass
from pathlib import Path

from fmus.common.errors import BuildError

from .lawspec import LawConfig, LawLayout, default_config, generate_law_header
from .spec import generate_header

__all__ = ["BuildError", "DoesNotFit", "Artifacts", "MCUS", "build", "build_sil", "avr_size", "missing_tools",
           "BUILD_DIR"]

HERE = Path(__file__).resolve().parent
BUILD_DIR = Path(os.environ.get("MORPHSURF_HW_BUILD", HERE.parent / "build" / "hardware"))
_lock = threading.Lock()
_cached: dict[tuple, "Artifacts | DoesNotFit"] = {}
_sil_cached: dict[tuple, Path] = {}

#: the AVRs the firmware builds for: Arduino board (arduino-mk BOARD_TAG, BOARD_SUB), SRAM and
#: flash (bytes), the Arduino pins D2..D12 as (port, bit) for the simulated board, and the
#: ``avr-size`` name
MCUS = {
    "atmega328p": {"board": ("uno", ""), "sram": 2048, "ram_start": 0x100, "flash": 32768, "name": "Arduino Uno",
                   "pins": {2: "D2", 3: "D3", 4: "D4", 5: "D5", 6: "D6", 7: "D7", 8: "B0", 9: "B1",
                            10: "B2", 11: "B3", 12: "B4"}},
    "atmega2560": {"board": ("mega", "atmega2560"), "sram": 8192, "ram_start": 0x200, "flash": 262144,
                   "name": "Arduino Mega 2560",
                   "pins": {2: "E4", 3: "E5", 4: "G5", 5: "E3", 6: "H3", 7: "H4", 8: "H5", 9: "H6",
                            10: "B4", 11: "B5", 12: "B6"}},
}
#: the spare pin the firmware raises while the law evaluates (the harness times it)
MARKER_PIN = 12


class DoesNotFit(BuildError):
    """The firmware's static data does not fit the MCU's SRAM (the linker refused it);
    ``static_ram`` is what it needs, from the address the linker reports."""

    def __init__(self, mcu: str, static_ram: int, output: str):
        self.mcu, self.static_ram = mcu, static_ram
        super().__init__(f"the firmware needs {static_ram} bytes of static RAM, the {MCUS[mcu]['name']} "
                         f"({mcu}) has {MCUS[mcu]['sram']}")


@dataclass(frozen=True)
class Artifacts:
    header: Path      # generated protocol_gen.h
    law_header: Path  # generated law_gen.h of this firmware
    elf: Path         # firmware (simavr loads it as is)
    hex: Path         # the same, for avrdude
    harness: Path     # simulated-board executable
    mcu: str
    config: LawConfig


def _make(directory: Path, *args: str) -> None:
    cmd = ["make", "--no-print-directory", "-C", str(directory), *args]
    res = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         stdin=subprocess.DEVNULL, timeout=600)
    if res.returncode != 0:
        raise BuildError(f"{' '.join(cmd)} failed:\n{res.stdout[-4000:]}")


def _write_if_changed(path: Path, text: str) -> None:
    if not path.exists() or path.read_text() != text:  # keep mtime when unchanged
        path.write_text(text)


def build(force: bool = False, law: LawConfig | None = None, mcu: str = "atmega328p") -> Artifacts:
    """Generate the headers and build firmware (for ``law`` on ``mcu``) and harness; cached
    for the process."""
    if mcu not in MCUS:
        raise BuildError(f"mcu must be one of {sorted(MCUS)}, got {mcu!r}")
    config = default_config() if law is None else law
    law_text = generate_law_header(config)
    key = (law_text, mcu)
    with _lock:
        if key in _cached and not force:
            if isinstance(_cached[key], DoesNotFit):
                raise _cached[key]
            return _cached[key]
        gen = BUILD_DIR / "gen"
        gen.mkdir(parents=True, exist_ok=True)
        # Another process (a second test run in the same tree) may be building right now.
        with open(BUILD_DIR / ".lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                _cached[key] = _build_locked(gen, config, law_text, mcu)
            except DoesNotFit as e:       # the same answer next time, without relinking
                _cached[key] = e
                raise
        return _cached[key]


def _build_locked(gen: Path, config: LawConfig, law_text: str, mcu: str) -> Artifacts:
    header = gen / "protocol_gen.h"
    text = generate_header()
    _write_if_changed(header, text)
    rx, tx = config.layout.serial_buffers()
    board, sub = MCUS[mcu]["board"]
    fw_dir = BUILD_DIR / f"firmware-{mcu}-rx{rx}-tx{tx}"
    law_gen = fw_dir / "lawgen"
    law_gen.mkdir(parents=True, exist_ok=True)
    _write_if_changed(law_gen / "law_gen.h", law_text)
    flags = f"-DSERIAL_RX_BUFFER_SIZE={rx} -DSERIAL_TX_BUFFER_SIZE={tx}"
    try:
        _make(HERE / "firmware", f"OBJDIR={fw_dir}", f"GEN_DIR={gen}", f"LAW_GEN_DIR={law_gen}",
              f"SERIAL_FLAGS={flags}", f"BOARD_TAG={board}", f"BOARD_SUB={sub}",
              f"MARKER_PIN={MARKER_PIN}")
    except BuildError as e:
        m = re.search(r"address 0x80([0-9a-f]{4}) of \S+ section `\.(?:bss|data|noinit)' is not within region `data'",
                      str(e))
        if m:
            raise DoesNotFit(mcu, int(m.group(1), 16) - MCUS[mcu]["ram_start"], str(e)) from None
        raise
    _make(HERE / "simavr_harness", f"OUT={BUILD_DIR / 'harness'}", f"GEN_DIR={gen}")
    elf = fw_dir / "morphsurf_fw.elf"
    harness = BUILD_DIR / "harness" / "simboard"
    for p in (elf, harness):
        if not p.exists():
            raise BuildError(f"build finished but {p} is missing")
    for h in (header, law_gen / "law_gen.h"):
        if h.stat().st_mtime > elf.stat().st_mtime:
            raise BuildError(f"{elf} is older than {h}: make missed the dependency")
    # a copy per configuration: the next build in this folder replaces morphsurf_fw.elf
    digest = hashlib.sha256((text + law_text + mcu).encode()).hexdigest()[:12]
    keep = BUILD_DIR / "law" / digest
    keep.mkdir(parents=True, exist_ok=True)
    for suffix in ("elf", "hex"):
        shutil.copy2(fw_dir / f"morphsurf_fw.{suffix}", keep / f"morphsurf_fw.{suffix}")
    _write_if_changed(keep / "law_gen.h", law_text)
    return Artifacts(header, keep / "law_gen.h", keep / "morphsurf_fw.elf", keep / "morphsurf_fw.hex",
                     harness, mcu, config)


def build_sil(config: LawConfig | LawLayout, real: str = "float") -> Path:
    """The host shared library of the law for ``config``'s layout, with ``real`` = 'float'
    (the board's arithmetic) or 'double'. Cached for the process."""
    if real not in ("float", "double"):
        raise BuildError(f"real must be 'float' or 'double', got {real!r}")
    if isinstance(config, LawLayout):   # the layout only: any valid law for the compiled defaults
        i, j = config.grid.cells[0]
        config = LawConfig(config, "funnel", i, j, 0, 0, dict(default_config().params))
    law_text = generate_law_header(config)
    key = (law_text, real)
    with _lock:
        if key in _sil_cached:
            return _sil_cached[key]
        gen = BUILD_DIR / "gen"
        gen.mkdir(parents=True, exist_ok=True)
        with open(BUILD_DIR / ".lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            _write_if_changed(gen / "protocol_gen.h", generate_header())
            digest = hashlib.sha256((generate_header() + law_text).encode()).hexdigest()[:12]
            d = BUILD_DIR / "sil" / digest
            d.mkdir(parents=True, exist_ok=True)
            _write_if_changed(d / "law_gen.h", law_text)
            shutil.copy2(gen / "protocol_gen.h", d / "protocol_gen.h")
            out = d / f"liblaw_{real}.so"
            _make(HERE / "sil", f"GEN_DIR={d}", f"OUT={out}", f"REAL={real}")
            if not out.exists():
                raise BuildError(f"build finished but {out} is missing")
        _sil_cached[key] = out
        return out


def missing_tools(firmware: bool = True) -> list[str]:
    """What this machine lacks to build and run the law: a host C compiler (software in the
    loop), and with ``firmware`` the AVR toolchain, Debian's Arduino core and simavr (processor
    in the loop); hardware/install_debian_deps.sh installs them all. Empty when nothing is missing."""
    need = [("cc", shutil.which("cc") is not None)]
    if firmware:
        need += [("avr-gcc", shutil.which("avr-gcc") is not None),
                 ("arduino-core-avr", Path("/usr/share/arduino/Arduino.mk").is_file()),
                 ("simavr (libsimavr-dev)", shutil.which("pkg-config") is not None and subprocess.run(
                     ["pkg-config", "--exists", "simavr", "simavrparts"]).returncode == 0)]
    return [name for name, ok in need if not ok]


def avr_size(art: Artifacts) -> dict[str, int]:
    """Flash (.text + .data) and static RAM (.data + .bss + .noinit) of a firmware, from avr-size."""
    res = subprocess.run(["avr-size", "-A", str(art.elf)], capture_output=True, text=True, check=True)
    sec = {}
    for line in res.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            sec[parts[0]] = int(parts[1])
    data, bss, noinit = sec.get(".data", 0), sec.get(".bss", 0), sec.get(".noinit", 0)
    return {"flash": sec.get(".text", 0) + data, "static_ram": data + bss + noinit,
            "sram": MCUS[art.mcu]["sram"], "flash_size": MCUS[art.mcu]["flash"]}


if __name__ == "__main__":
    a = build()
    print(f"header  {a.header}\nlaw     {a.law_header}\nelf     {a.elf}\nhex     {a.hex}\nharness {a.harness}")
    print(avr_size(a))
