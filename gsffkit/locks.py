"""One writer per workspace entry: an OS file lock beside the entry.

Every command that creates or replaces a workspace entry (a sequence store, a run folder and
its ``.<id>.partial`` folder, an export file, a prior cache) holds the entry's lock from the
moment it decides whether it may write (``--overwrite``) until the final rename::

    from gsffkit.locks import entry_lock

    with entry_lock(dest, what="sequence store"):
        if dest.exists() and not overwrite:
            raise StoreError(...)
        ... build a temp folder, rename it to dest ...

The lock is ``fcntl.flock`` on ``<parent>/.<name>.lock``. A second writer of the same entry
**fails at once** (no waiting) with :class:`EntryLocked`, a WorkspaceError whose one-line
message names the entry and says another gsffkit process is writing it; ``wait=True`` blocks
instead (used for small shared files such as the workspace's state.json). The kernel drops
the lock when its process dies, even by SIGKILL, so a lock file left behind by a killed
process is free and :func:`is_locked` tells a stale temp or partial folder (its writer is
gone) from a live one. The lock file is removed when the lock is released.

Within one process, the same thread may take the lock of an entry it already holds
(re-entrant: :func:`gsffkit.atomic.atomic_dir` locks its target, and a caller holding the
lock around it keeps it); another thread of the same process is refused like another
process. Locks need a POSIX system (fcntl); elsewhere entries are written unlocked, with a
warning once.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import threading
import time
from pathlib import Path
from typing import Iterator

from gsffkit.errors import WorkspaceError, where

try:  # POSIX only
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

LOCK_SUFFIX = ".lock"

_held: dict[tuple[str, int], int] = {}  # (lock file, thread id) -> depth
_held_guard = threading.Lock()
_warned = False
_TRIES = 5  # ~40 ms of retries before a refusal


class EntryLocked(WorkspaceError):
    """Another gsffkit process (or thread) is writing this workspace entry."""


def lock_path(entry: str | Path) -> Path:
    """The lock file of ``entry``: ``<parent>/.<name>.lock``."""
    entry = Path(entry)
    return entry.parent / f".{entry.name}{LOCK_SUFFIX}"


def _key(entry: Path) -> tuple[str, int]:
    return (str(lock_path(entry).absolute()), threading.get_ident())


def held_here(entry: str | Path) -> bool:
    """True when this thread holds ``entry``'s lock."""
    with _held_guard:
        return _key(Path(entry)) in _held


def _holder(fd: int) -> str:
    try:
        pid = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:  # pragma: no cover
        return ""
    return f" (pid {pid})" if pid.isdigit() else ""


def _flock(fd: int, wait: bool) -> None:
    """flock LOCK_EX; without ``wait`` a few quick tries (an is_locked() probe of another
    process holds the lock for microseconds), then BlockingIOError."""
    if wait:
        fcntl.flock(fd, fcntl.LOCK_EX)
        return
    for attempt in range(_TRIES):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            if attempt == _TRIES - 1:
                raise
            time.sleep(0.01)


def _acquire(path: Path, wait: bool) -> tuple[int | None, str]:
    """Open and flock ``path``: (fd, ""), or (None, " (pid N)") when another process holds it
    and ``wait`` is False."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            _flock(fd, wait)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            return None, holder
        except BaseException:
            os.close(fd)
            raise
        # the holder before us may have removed the file on release: then we locked an
        # orphan inode and must lock the file that is at the path now
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd, ""
        os.close(fd)


@contextlib.contextmanager
def entry_lock(entry: str | Path, *, what: str = "entry", wait: bool = False) -> Iterator[Path]:
    """Hold the write lock of workspace entry ``entry`` (a file or folder path, existing or
    not) for the ``with`` block; yields the lock file's path. Creates ``entry``'s parent
    folder if needed (the caller removes folders it created when it fails).

    Raises :class:`EntryLocked` at once when another process or thread holds it, unless
    ``wait`` (then blocks until it is free).
    """
    entry = Path(entry)
    path = lock_path(entry)
    key = _key(entry)
    with _held_guard:
        if key in _held:  # re-entrant in the thread that holds it
            _held[key] += 1
            reentered = True
        else:
            reentered = False
    if reentered:
        try:
            yield path
        finally:
            with _held_guard:
                _held[key] -= 1
        return
    if fcntl is None:  # pragma: no cover - Windows
        global _warned
        if not _warned:
            log.warning("no fcntl on this system: workspace entries are written without locks")
            _warned = True
        yield path
        return
    if path.parent.exists() and not path.parent.is_dir():  # (mkdir would say "exists")
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(path.parent))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, holder = _acquire(path, wait)
    if fd is None:
        raise EntryLocked(f"another gsffkit process{holder} is writing this {what}; wait for it to finish "
                          f"(or write another name){where(entry)}")
    try:
        with _held_guard:
            _held[key] = 1
        try:
            with contextlib.suppress(OSError):  # the holder's pid is for messages only (a full disk)
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            yield path
        finally:
            with _held_guard:
                del _held[key]
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)  # while still locked: a waiter re-checks the inode
    finally:
        os.close(fd)


def is_locked(entry: str | Path) -> bool:
    """True when a live writer holds ``entry``'s lock (this process's own holds count).
    A missing lock file, or one left by a killed process, is not locked."""
    path = lock_path(entry)
    name = str(path.absolute())
    with _held_guard:
        if any(k[0] == name for k in _held):
            return True
    if fcntl is None:  # pragma: no cover - Windows
        return False
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # closing drops the probe's lock
    return False


__all__ = ["EntryLocked", "entry_lock", "held_here", "is_locked", "lock_path"]
