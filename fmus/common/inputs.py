"""Files from outside read with their size known before they are read: regular files only (a
FIFO would block, a device never ends), at most ``limit`` bytes, text decoded as UTF-8 with a
one-line error naming the file. Not bundled into the FMUs."""
from __future__ import annotations

import os
import stat
from pathlib import Path

__all__ = ["read_input", "read_text_input"]


def read_input(path, what: str, limit: int, error=ValueError) -> bytes:
    """The bytes of ``path``; ``error(message)`` when it is not a regular file, is larger than
    ``limit`` bytes or cannot be read. ``what`` names it in the message (``--images a.png``)."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise error(f"{what}: no such file") from None
    except OSError as e:
        raise error(f"{what}: cannot read it ({e.strerror or e})") from None
    if stat.S_ISDIR(st.st_mode):
        raise error(f"{what}: is a folder, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{what}: is not a regular file (a device, FIFO or socket)")
    if st.st_size > limit:
        raise error(f"{what}: {st.st_size} bytes, over the limit of {limit}")
    try:
        with open(p, "rb") as f:
            data = f.read(limit + 1)
    except OSError as e:
        raise error(f"{what}: cannot read it ({e.strerror or e})") from None
    if len(data) > limit:  # grew since the stat
        raise error(f"{what}: over the limit of {limit} bytes")
    return data


def read_text_input(path, what: str, limit: int, error=ValueError) -> str:
    """:func:`read_input` decoded as UTF-8 (a byte-order mark is dropped)."""
    data = read_input(path, what, limit, error)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise error(f"{what}: not UTF-8 text (byte {e.start} is 0x{data[e.start]:02x})") from None
