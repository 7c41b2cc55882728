"""Process lifetimes: children that die with their parent, and lock files that name their holder.

* :func:`die_with_parent` asks the kernel (Linux ``prctl(PR_SET_PDEATHSIG)``) to send this
  process a signal when its parent dies; :func:`preexec_die_with_parent` is the same for a
  ``subprocess.Popen`` child. A SIGKILLed or out-of-memory-killed command then leaves no pool
  worker, Dask process or simulated board behind (tests/test_signals.py).
* :class:`HolderLock` is an exclusive ``flock`` on a lock file that records its holder as
  ``pid START`` (START: the process's start time in clock ticks since boot, so a reused pid is
  not taken for the holder). A lock whose recorded holder is gone, but that is still held (by a
  descendant that outlived it), is taken over: the file is replaced and the caller says so in
  one line (:attr:`HolderLock.took_over`).
"""
from __future__ import annotations

import ctypes
import errno
import fcntl
import os
import signal
import sys
from pathlib import Path

from .errors import MorphsurfError

__all__ = ["die_with_parent", "preexec_die_with_parent", "start_time", "alive", "holder_text",
           "HolderLock", "LockHeld", "owned_tempdir"]

_PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int = signal.SIGTERM, parent: int | None = None) -> bool:
    """Have the kernel send ``sig`` to this process when its parent dies (Linux); True if set.

    ``parent`` is the pid the caller expects as its parent: if it is already gone (the parent
    died before the request), the signal is sent at once."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        ok = libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False
    if ok and parent is not None and os.getppid() != parent:
        os.kill(os.getpid(), sig)
    return ok


def preexec_die_with_parent(sig: int = signal.SIGTERM):
    """A ``preexec_fn`` for ``subprocess.Popen``: the child gets ``sig`` when the process that
    started it dies. (The kernel ties it to the starting thread: start from a thread that lives
    as long as the child should, e.g. the main thread.)"""
    parent = os.getpid()

    def pre():
        die_with_parent(sig, parent)
    return pre


def start_time(pid: int) -> int | None:
    """Start time of process ``pid`` in clock ticks since boot (Linux /proc), None if there is no
    such process; 0 where the system does not tell (then only the pid is compared)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return None
    except OSError:
        stat = None
    if stat is None or not sys.platform.startswith("linux"):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return None
        except PermissionError:
            pass
        return 0
    fields = stat.rsplit(")", 1)[1].split()  # the name in parentheses may hold spaces
    if fields and fields[0] in ("Z", "X"):  # a zombie holds nothing
        return None
    return int(fields[19])


def alive(pid: int, start: int | None) -> bool:
    """Whether the process ``pid`` that started at ``start`` (None: not recorded) still runs."""
    now = start_time(pid)
    if now is None:
        return False
    return start is None or now == 0 or start == 0 or now == start


def holder_text() -> str:
    """What a lock file records of this process: ``pid START``."""
    return f"{os.getpid()} {start_time(os.getpid()) or 0}\n"


def _parse(text: str) -> tuple[int | None, int | None]:
    parts = text.replace("pid", " ").split()
    try:
        pid = int(parts[0])
    except (IndexError, ValueError):
        return None, None
    try:
        return pid, int(parts[1])
    except (IndexError, ValueError):
        return pid, None


_OWNER = ".owner"


def owned_tempdir(prefix: str) -> Path:
    """A new temporary folder ``prefix*`` that records its owner (this process); first the
    folders ``prefix*`` whose owner is gone are removed (left by a killed command)."""
    import shutil
    import tempfile

    for d in Path(tempfile.gettempdir()).glob(prefix + "*"):
        pid, start = _parse(_read(d / _OWNER))
        if pid is not None and start is not None and not alive(pid, start):
            shutil.rmtree(d, ignore_errors=True)
    d = Path(tempfile.mkdtemp(prefix=prefix))
    (d / _OWNER).write_text(holder_text())
    return d


def _read(p: Path) -> str:
    try:
        return p.read_text(errors="replace")[:64]
    except OSError:
        return ""


class LockHeld(MorphsurfError):
    """The lock is held by a live process: ``pid`` (None when the file names no holder)."""

    def __init__(self, pid: int | None):
        super().__init__(f"held by pid {pid}")
        self.pid = pid


class HolderLock:
    """An exclusive, non-blocking lock on ``path`` that records its holder (``pid START``).

    :meth:`acquire` returns at once: it raises :class:`LockHeld` when a live process holds
    the lock; when the file names a holder that is gone (killed, its pid free or reused) while
    the lock is still held (by an orphan that inherited the descriptor), it replaces the file
    with a new one, locks that, and sets :attr:`took_over` to the gone holder's pid. The
    descriptor is close-on-exec (commands this process starts do not hold the lock)."""

    def __init__(self, path):
        self.path = Path(path)
        self.fd: int | None = None
        self.took_over: int | None = None

    def _open_locked(self) -> int | None:
        """A descriptor of the file now at ``path`` with the lock taken, None when held."""
        for _ in range(20):  # the file may be replaced by a takeover between open and flock
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                os.close(fd)
                if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    return None
                raise
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                return fd
            os.close(fd)
        raise OSError(errno.EAGAIN, "the lock file keeps being replaced", str(self.path))

    def _holder(self) -> tuple[int | None, int | None]:
        return _parse(_read(self.path))

    def acquire(self) -> "HolderLock":
        fd = self._open_locked()
        if fd is None:
            pid, start = self._holder()
            if pid is None or alive(pid, start):
                raise LockHeld(pid)
            fd = self._take_over(pid)
        self.fd = fd
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, holder_text().encode(), 0)
        except OSError:
            self.release()
            raise
        return self

    def _take_over(self, gone: int) -> int:
        """Replace a lock file whose holder ``gone`` is dead, under a short second lock so that
        two commands taking it over at once do not both win."""
        guard = os.open(self.path.with_name(self.path.name + ".takeover"),
                        os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(guard, fcntl.LOCK_EX)
            fd = self._open_locked()  # freed meanwhile, or replaced by another taker
            if fd is not None:
                return fd
            pid, start = self._holder()
            if pid is None or alive(pid, start):  # another command took it over first
                raise LockHeld(pid)
            tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.new")
            fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            os.pwrite(fd, holder_text().encode(), 0)
            os.replace(tmp, self.path)
            self.took_over = gone
            return fd
        finally:
            os.close(guard)

    def release(self) -> None:
        if self.fd is not None:
            try:
                fcntl.flock(self.fd, fcntl.LOCK_UN)
            finally:
                os.close(self.fd)
                self.fd = None
