"""Output folders that survive faults: one run at a time (a lock), no file of an older run left
beside a new one's (a manifest), and summaries and plots written whole or not at all (written
to a temporary file in the same folder, fsync'd, renamed). docs/outputs.md explains it.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import sys
from pathlib import Path

from fmus.common.procs import HolderLock, LockHeld
from orchestrator.cosim.errors import MorphsurfError

__all__ = ["OutputError", "OutputDir", "atomic_write", "describe_oserror"]

LOCK = ".morphsurf.lock"
MANIFEST = ".morphsurf-files.json"


class OutputError(MorphsurfError):
    """The output folder cannot be used; the message names the option and the path."""


def describe_oserror(e: OSError) -> str:
    """'no space left on device' rather than '[Errno 28] No space left on device: ...'."""
    text = e.strerror or str(e)
    return text[0].lower() + text[1:] if text else type(e).__name__


def atomic_write(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` whole or not at all: a temporary file in the same folder,
    fsync'd, then renamed over ``path`` (and the folder fsync'd). On an error the temporary
    file is removed and ``path`` is left as it was."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError) and e.filename in (None, str(tmp)):  # name the file meant
            raise OSError(e.errno, e.strerror, str(path)) from None
        raise
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:  # some file systems cannot fsync a directory; the rename is done
        pass
    return path


class OutputDir:
    """An output folder owned by one morphsurf command while it is open.

    Opening it creates the folder, takes an exclusive lock (a second command into the same
    folder fails at once), and removes the files the previous command listed in its manifest,
    so an old run's summary or plots never sit beside a new, possibly partial, run's CSV.
    Every file written through :meth:`file`, :meth:`write_text`, :meth:`write_json` or
    :meth:`savefig` is listed in the new manifest before it is written.

    Parameters
    ----------
    path : str or Path
        The folder.
    option : str
        How the user named it, for error messages (``--out``).
    """

    def __init__(self, path, option: str = "--out"):
        self.path = Path(path)
        self.option = option
        self.files: list[str] = []
        self.replaced: list[str] = []
        self._lock: HolderLock | None = None

    def _fail(self, what: str) -> OutputError:
        return OutputError(f"{self.option} {self.path}: {what}")

    def open(self) -> "OutputDir":
        p = self.path
        if p.exists() and not p.is_dir():
            raise self._fail("exists and is not a folder; give a folder for the results")
        lock = HolderLock(p / LOCK)
        try:
            p.mkdir(parents=True, exist_ok=True)
            lock.acquire()
        except LockHeld as e:
            raise self._fail(f"another morphsurf command (pid {e.pid or '?'}) is writing there; "
                             "wait for it or choose another folder") from None
        except OSError as e:
            raise self._fail(describe_oserror(e)) from None
        if lock.took_over is not None:
            print(f"morphsurf: note: {self.option} {p}: took over the lock of pid {lock.took_over}, "
                  "which is gone (a killed command); its files are replaced", file=sys.stderr)
        self._lock = lock
        try:
            self._remove_previous()
            (p / "traceback.txt").unlink(missing_ok=True)  # of an earlier command's crash
            self._write_manifest()
        except OSError as e:
            self.close()
            raise self._fail(describe_oserror(e)) from None
        return self

    def _remove_previous(self) -> None:
        m = self.path / MANIFEST
        try:
            old = json.loads(m.read_text())["files"]
        except (OSError, ValueError, KeyError, TypeError):
            return
        root = self.path.resolve()
        for name in old:
            q = (self.path / name)
            try:
                q.resolve().relative_to(root)
            except (ValueError, OSError):
                continue  # never outside the folder
            if q.is_dir() and not q.is_symlink():
                shutil.rmtree(q, ignore_errors=True)
                self.replaced.append(name)
            elif q.exists() or q.is_symlink():
                q.unlink()
                self.replaced.append(name)

    def _write_manifest(self) -> None:
        atomic_write(self.path / MANIFEST, json.dumps({"files": self.files}, indent=1).encode())

    def file(self, name: str) -> Path:
        """Register ``name`` (relative to the folder) and return its path; parents are made."""
        if name not in self.files:
            self.files.append(name)
            self._write_manifest()
        q = self.path / name
        q.parent.mkdir(parents=True, exist_ok=True)
        return q

    def write_bytes(self, name: str, data: bytes) -> Path:
        return atomic_write(self.file(name), data)

    def write_text(self, name: str, text: str) -> Path:
        return self.write_bytes(name, text.encode("utf-8"))

    def write_json(self, name: str, obj) -> Path:
        return self.write_text(name, json.dumps(obj, indent=2) + "\n")

    def savefig(self, fig, name: str, **kw) -> Path:
        """A matplotlib figure as PNG, written atomically."""
        buf = io.BytesIO()
        fig.savefig(buf, format="png", **kw)
        return self.write_bytes(name, buf.getvalue())

    def close(self) -> None:
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> "OutputDir":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()
