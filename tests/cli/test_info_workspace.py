"""`gsffkit info` shows what would otherwise be invisible: runs whose store was deleted, and a
store folder without manifest.json (which also gets its own message when it blocks an ingest)."""

from __future__ import annotations

import shutil

import pytest

from tests.helpers.cli_runner import invoke, ok

TINY = ["-o", "width=64", "-o", "height=48", "-o", "num_frames=4"]
FAST = ["--set", "mapping.iterations=5", "--set", "mapping.first_iterations=10", "--preset", "cpu"]


@pytest.fixture
def ws(tmp_path):
    ok(invoke(tmp_path, tmp_path, "ingest", "synthetic/room", *TINY))
    ok(invoke(tmp_path, tmp_path, "run", "--priors", "none", "--run-id", "r1", "--no-eval", *FAST))
    return tmp_path


def test_runs_of_a_deleted_store_are_still_listed(ws):
    shutil.rmtree(ws / "sequences" / "synthetic" / "room")
    out = ok(invoke(ws, ws, "info")).output
    assert "synthetic/room: store gone; run r1 kept" in out and "no sequences" not in out


def test_a_store_without_manifest_is_shown_and_named_when_it_blocks(ws):
    store = ws / "sequences" / "synthetic" / "room"
    (store / "manifest.json").unlink()
    out = ok(invoke(ws, ws, "info")).output
    assert "synthetic/room: incomplete store (no manifest.json); remove the folder" in out
    r = invoke(ws, ws, "ingest", "synthetic/room", *TINY)
    assert r.exit_code == 2 and "incomplete store (no manifest.json) is in the way" in r.output
    r = invoke(ws, ws, "ingest", "synthetic/room", *TINY, "--overwrite")  # never deletes what is not a store
    assert r.exit_code == 2 and "not a sequence store" in r.output and store.is_dir()
    shutil.rmtree(store)
    ok(invoke(ws, ws, "ingest", "synthetic/room", *TINY))
    assert (store / "manifest.json").is_file() and "incomplete" not in ok(invoke(ws, ws, "info")).output
