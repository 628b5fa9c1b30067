"""Atomic writes: temp file or folder beside the target, renamed into place at the end.

An interrupted write (exception, Ctrl-C) leaves the target as it was. :func:`atomic_dir`
also holds the target's write lock (:mod:`gsffkit.locks`) from its ``overwrite`` check to the
final rename, so two writers of one entry cannot replace each other's output, and removes
stale temp folders that killed writers left beside it (:func:`sweep_stale`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterable, Iterator

from gsffkit.errors import GsffError
from gsffkit.locks import EntryLocked, entry_lock, held_here

log = logging.getLogger(__name__)

# names of what a writer leaves beside its target while it works: the temp of
# tempfile.mkdtemp/mkstemp (prefix ".<name>.", 8 random characters, suffix ".tmp") and the
# previous entry moved aside by atomic_dir's replace (".<name>.old-<pid>")
_TEMP_RE = re.compile(r"^\.(?P<name>.+)\.[a-z0-9_]{8}\.tmp$")
_OLD_RE = re.compile(r"^\.(?P<name>.+)\.old-\d+$")


@contextlib.contextmanager
def naming_os_errors(path: str | Path) -> Iterator[None]:
    """Give an OSError that names no file (a failed ``write``: disk full, file-size limit)
    ``path`` as its filename, so the CLI's one-line message says what was being written."""
    try:
        yield
    except OSError as exc:
        if exc.errno is None or exc.filename is not None:
            raise
        raise OSError(exc.errno, exc.strerror or os.strerror(exc.errno), str(path)) from exc


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with naming_os_errors(path), os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


@contextlib.contextmanager
def atomic_dir(path: str | Path, overwrite: bool = False, what: str = "output") -> Iterator[Path]:
    """Yield an empty temp folder; on success it replaces ``path`` (which must not exist
    unless ``overwrite``). On failure the temp folder is removed and ``path`` is untouched.

    Holds ``path``'s entry lock throughout (re-entrant: a caller may already hold it), so a
    second writer of ``path`` gets :class:`~gsffkit.locks.EntryLocked` at once; stale temp
    folders of killed writers in ``path``'s parent are removed first."""
    path = Path(path)
    with naming_os_errors(path), entry_lock(path, what=what):
        sweep_stale(path.parent, own=path)
        if path.exists() and not overwrite:
            raise GsffError(f"{what} already exists (pass --overwrite to replace it) (path={path})")
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        try:
            yield tmp
            if path.exists():
                old = path.with_name(f".{path.name}.old-{os.getpid()}")
                os.replace(path, old)
                os.replace(tmp, path)  # a kill between the two renames: sweep_stale puts old back
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, path)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)


def sweep_stale(folder: str | Path, *, own: str | Path | None = None,
                names: Iterable[str] | None = None) -> list[Path]:
    """Remove what killed writers left in ``folder``: temp files/folders ``.<name>.XXXXXXXX.tmp``
    and moved-aside entries ``.<name>.old-<pid>`` whose entry ``<name>`` no live writer holds
    (its lock is free; an old entry whose replacement never arrived is renamed back).
    ``own``: the entry this thread holds and is about to write (its temps are stale too);
    ``names``: only these entries. Returns the removed paths."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    keep = set(names) if names is not None else None
    removed = []
    for p in sorted(folder.iterdir()):
        m = _TEMP_RE.match(p.name) or _OLD_RE.match(p.name)
        if m is None or (keep is not None and m["name"] not in keep):
            continue
        entry = folder / m["name"]
        if held_here(entry) and (own is None or Path(own).absolute() != entry.absolute()):
            continue  # this thread is writing it
        try:
            with entry_lock(entry, what="entry"):
                if not p.exists():
                    continue
                if _OLD_RE.match(p.name) and not entry.exists():
                    os.replace(p, entry)
                    log.warning("restored %s from %s (a writer was killed while replacing it)", entry, p.name)
                    continue
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
                else:
                    p.unlink()
                removed.append(p)
                log.info("removed %s, left by a killed writer of %s", p, entry)
        except EntryLocked:
            continue  # a live writer's temp
    return removed
