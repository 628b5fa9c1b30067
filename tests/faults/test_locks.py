"""gsffkit.locks: the entry lock's own contract (the CLI cases are in the other modules)."""

from __future__ import annotations

import threading
import time

import pytest

from gsffkit.locks import EntryLocked, entry_lock, is_locked, lock_path

from ._snapshot import LockHolder


def test_lock_file_beside_the_entry_and_gone_after(tmp_path):
    entry = tmp_path / "seq" / "room"
    with entry_lock(entry, what="sequence store") as lf:
        assert lf == lock_path(entry) == tmp_path / "seq" / ".room.lock" and lf.is_file()
        assert is_locked(entry)
        with entry_lock(entry):  # re-entrant in the holding thread
            pass
        assert is_locked(entry)
    assert not lf.exists() and not is_locked(entry)


def test_another_thread_is_refused_at_once(tmp_path):
    entry = tmp_path / "e"
    errors = []

    def other():
        t = time.monotonic()
        try:
            with entry_lock(entry, what="export"):
                pass
        except EntryLocked as exc:
            errors.append((str(exc), time.monotonic() - t))

    with entry_lock(entry):
        th = threading.Thread(target=other)
        th.start()
        th.join()
    msg, waited = errors[0]
    assert "another gsffkit process" in msg and "export" in msg and str(entry) in msg and waited < 2


def test_wait_blocks_until_the_holder_is_done(tmp_path):
    entry = tmp_path / "state.json"
    order = []

    def waiter():
        with entry_lock(entry, wait=True):
            order.append("waiter")

    with entry_lock(entry):
        th = threading.Thread(target=waiter)
        th.start()
        time.sleep(0.2)
        order.append("holder")
    th.join(5)
    assert order == ["holder", "waiter"]


def test_a_killed_holders_lock_file_is_free(tmp_path):
    entry = tmp_path / "room"
    lock_path(entry).write_text("999999\n")  # what a SIGKILLed writer leaves
    assert not is_locked(entry)
    with entry_lock(entry):
        pass
    assert not lock_path(entry).exists()


def test_other_process_holds_it(tmp_path):
    entry = tmp_path / "run1"
    with LockHolder(entry) as h:
        assert is_locked(entry)
        with pytest.raises(EntryLocked, match=rf"\(pid {h.proc.pid}\) is writing this run"):
            with entry_lock(entry, what="run"):
                pass
    assert not is_locked(entry)
