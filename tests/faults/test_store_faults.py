"""Damaged stores: every frame a run or eval reads is verified (MCAP chunk and summary CRCs),
so a flipped bit is a one-line StoreError naming the file and frame; info and check name what
is wrong; nothing is written."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest

from gsffkit.errors import StoreError
from tests.helpers.cli_runner import invoke

from ._snapshot import NUM_FRAMES, RUN_ARGS, assert_unchanged, one_line_error, snapshot


def _flip(path, offset, bit=0):
    b = bytearray(path.read_bytes())
    b[offset] ^= 1 << bit
    path.write_bytes(bytes(b))


def _frames(store_dir, verify=True):
    from gsffkit.io.store import SequenceStore

    with SequenceStore(store_dir, verify=verify) as s:
        return [s[i] for i in range(len(s))]


def _same(a, b):
    return (np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth) and np.array_equal(a.labels, b.labels)
            and np.array_equal(a.cam_to_world, b.cam_to_world) and a.timestamp == b.timestamp
            and a.intrinsics == b.intrinsics and a.index == b.index)


def test_random_bit_flips_never_change_frames_silently(store):
    """40 seeded single-bit flips anywhere in sequence.mcap: each one is a StoreError naming the
    file (and the frame, when it hits frame data), or the frames read back unchanged."""
    ref = _frames(store)
    mcap = store / "sequence.mcap"
    clean = mcap.read_bytes()
    g = random.Random(17)
    caught = unchanged = 0
    for _ in range(40):
        mcap.write_bytes(clean)
        _flip(mcap, g.randrange(len(clean)), g.randrange(8))
        try:
            got = _frames(store)
        except StoreError as exc:
            assert str(mcap) in str(exc) and "\n" not in str(exc)
            caught += 1
            continue
        assert all(_same(a, b) for a, b in zip(ref, got))
        unchanged += 1
    assert caught >= 30  # (only bytes no frame is built from are harmless: header, message indexes)
    mcap.write_bytes(clean)


def test_without_verification_a_flip_changes_the_frames(store):
    """The reference for the test above: read with verify=False, a seeded flip inside a chunk
    returns different pixels without an error; verified reading names the CRC."""
    from mcap.reader import SeekingReader

    mcap = store / "sequence.mcap"
    with open(mcap, "rb") as f:
        chunks = SeekingReader(f).get_summary().chunk_indexes
    ref = _frames(store)
    clean = mcap.read_bytes()
    g = random.Random(3)
    for _ in range(20):  # the first flip that zstd itself does not notice
        ci = g.choice(chunks)
        mcap.write_bytes(clean)
        _flip(mcap, ci.chunk_start_offset + g.randrange(60, ci.chunk_length), g.randrange(8))
        try:
            got = _frames(store, verify=False)
        except StoreError:
            continue
        if not all(_same(a, b) for a, b in zip(ref, got)):
            break
    else:
        pytest.fail("no silent flip found")
    with pytest.raises(StoreError, match="CRC"):
        _frames(store)


def _chunk_of_frame(mcap, frame, log_times):
    from mcap.reader import SeekingReader

    with open(mcap, "rb") as f:
        for ci in SeekingReader(f).get_summary().chunk_indexes:
            if ci.message_start_time <= log_times[frame] <= ci.message_end_time:
                return ci
    raise AssertionError("no chunk")


def test_run_on_a_flipped_store_names_file_and_frame(ws, store):
    m = json.loads((store / "manifest.json").read_text())
    lts = [r["log_time_ns"] for r in m["frames"]]
    mcap = store / "sequence.mcap"
    ci = _chunk_of_frame(mcap, 0, lts)
    _flip(mcap, ci.chunk_start_offset + ci.chunk_length - 40, 5)
    before = snapshot(ws)
    r = invoke(ws, ws, *RUN_ARGS, "--run-id", "bad")
    assert r.exit_code == 2
    one_line_error(r.stderr, "sequence.mcap is damaged", str(mcap), "frame=0")
    assert_unchanged(before, ws)  # no run folder, no partial: nothing to resume


def test_eval_on_a_flipped_store(ws, store):
    m = json.loads((store / "manifest.json").read_text())
    mcap = store / "sequence.mcap"
    ci = _chunk_of_frame(mcap, 0, [r["log_time_ns"] for r in m["frames"]])
    _flip(mcap, ci.chunk_start_offset + ci.chunk_length - 40, 1)
    before = snapshot(ws)
    r = invoke(ws, ws, "eval", "done")
    assert r.exit_code == 2
    one_line_error(r.stderr, "sequence.mcap is damaged", str(mcap), "frame=0")
    assert_unchanged(before, ws)


def test_flipped_summary_is_caught_at_open(store):
    mcap = store / "sequence.mcap"
    data = mcap.read_bytes()
    summary_start = int.from_bytes(data[-8 - 29 + 9:-8 - 29 + 17], "little")
    _flip(mcap, summary_start + 30, 2)
    with pytest.raises(StoreError, match=r"summary section's CRC.*sequence\.mcap"):
        _frames(store)


def test_check_lists_the_damage(ws, store):
    mcap = store / "sequence.mcap"
    _flip(mcap, len(mcap.read_bytes()) // 3, 4)
    before = snapshot(ws)
    r = invoke(ws, ws, "check")
    assert r.exit_code == 2 and "Traceback" not in r.stderr
    assert "sha256" in r.stderr and str(mcap) in r.stderr
    assert_unchanged(before, ws)


def test_truncated_store_is_refused_by_run(ws, store):
    mcap = store / "sequence.mcap"
    mcap.write_bytes(mcap.read_bytes()[:-100])
    before = snapshot(ws)
    r = invoke(ws, ws, *RUN_ARGS, "--run-id", "t")
    assert r.exit_code == 2
    one_line_error(r.stderr, "truncated", str(mcap))
    assert_unchanged(before, ws)


def test_missing_mcap(ws, store):
    (store / "sequence.mcap").unlink()
    before = snapshot(ws)
    r = invoke(ws, ws, *RUN_ARGS, "--run-id", "m")
    assert r.exit_code == 2
    one_line_error(r.stderr, "missing", "sequence.mcap")
    assert_unchanged(before, ws)


def test_info_with_a_broken_manifest(ws, store):
    (store / "manifest.json").write_text("{not json")
    before = snapshot(ws)
    r = invoke(ws, ws, "info")
    assert r.exit_code == 2
    one_line_error(r.stderr, "manifest.json")
    assert_unchanged(before, ws)


def test_check_unknown_sequence(ws):
    before = snapshot(ws)
    r = invoke(ws, ws, "check", "nope")
    assert r.exit_code == 2
    one_line_error(r.stderr, "nope")
    assert_unchanged(before, ws)


def test_manifest_frame_count_mismatch(ws, store):
    m = json.loads((store / "manifest.json").read_text())
    m["frames"] = m["frames"][:-1]
    (store / "manifest.json").write_text(json.dumps(m))
    before = snapshot(ws)
    r = invoke(ws, ws, *RUN_ARGS, "--run-id", "c")
    assert r.exit_code == 2
    one_line_error(r.stderr, "manifest.json", str(NUM_FRAMES))
    assert_unchanged(before, ws)
