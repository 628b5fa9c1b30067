"""eval and export: unknown runs and formats, damaged checkpoints, what is in the way and a
second writer give one line, exit 2, and leave the workspace as it was."""

from __future__ import annotations

import shutil

from tests.helpers.cli_runner import invoke

from ._snapshot import LockHolder, assert_unchanged, one_line_error, snapshot


def _cli(ws, *args):
    return invoke(ws, ws, *args)


def test_eval_unknown_run(ws):
    before = snapshot(ws)
    r = _cli(ws, "eval", "nope")
    assert r.exit_code == 2
    one_line_error(r.stderr, "nope")
    assert_unchanged(before, ws)


def test_eval_when_the_store_is_gone(ws, store):
    shutil.rmtree(store)
    before = snapshot(ws)
    r = _cli(ws, "eval", str(ws / "runs" / "synthetic" / "room" / "done"))
    assert r.exit_code == 2
    one_line_error(r.stderr, "store is gone", "--store")
    assert_unchanged(before, ws)


def test_eval_with_a_flipped_map(ws, run_dir):
    m = run_dir / "checkpoint" / "map.safetensors"
    b = bytearray(m.read_bytes())
    b[len(b) // 2] ^= 0x01
    m.write_bytes(bytes(b))
    before = snapshot(ws)
    r = _cli(ws, "eval", "done")
    assert r.exit_code == 2
    one_line_error(r.stderr, "map.safetensors", "damaged")
    assert_unchanged(before, ws)


def test_eval_with_a_store_that_is_not_one(ws, tmp_path):
    before = snapshot(ws)
    r = _cli(ws, "eval", "done", "--store", str(tmp_path))
    assert r.exit_code == 2
    one_line_error(r.stderr, "manifest.json", str(tmp_path))
    assert_unchanged(before, ws)


def test_export_unknown_format(ws):
    before = snapshot(ws)
    r = _cli(ws, "export", "--format", "nope")
    assert r.exit_code == 2
    one_line_error(r.stderr, "nope", "param=--format")
    assert_unchanged(before, ws)


def test_export_existing_output_is_kept(ws, run_dir):
    before = snapshot(ws)
    r = _cli(ws, "export", "done", "--format", "ply")
    assert r.exit_code == 2
    one_line_error(r.stderr, "output exists", str(run_dir / "exports" / "map.ply"))
    assert_unchanged(before, ws)


def test_export_truncated_checkpoint(ws, run_dir):
    m = run_dir / "checkpoint" / "map.safetensors"
    m.write_bytes(m.read_bytes()[: m.stat().st_size // 2])
    before = snapshot(ws)
    r = _cli(ws, "export", "done", "--format", "ply", "--out", str(ws / "x.ply"))
    assert r.exit_code == 2
    one_line_error(r.stderr, "map.safetensors", "--resume cannot continue")
    assert_unchanged(before, ws)


def test_export_into_a_file_path_component(ws):
    f = ws / "afile"
    f.write_text("x")
    before = snapshot(ws)
    r = _cli(ws, "export", "done", "--format", "trajectory-tum", "--out", str(f / "t.txt"))
    assert r.exit_code == 2
    one_line_error(r.stderr, "a part of the path is a file, not a folder", str(f))
    assert_unchanged(before, ws)


def test_second_exporter_of_a_file_fails_at_once(ws, tmp_path):
    out = ws / "out" / "map.ply"
    out.parent.mkdir()
    with LockHolder(out):
        before = snapshot(ws)
        r = _cli(ws, "export", "done", "--format", "ply", "--out", str(out))
        assert r.exit_code == 2
        one_line_error(r.stderr, "another gsffkit process", "export", str(out))
        assert_unchanged(before, ws)


def test_export_of_a_folder_that_is_not_a_run(ws, tmp_path):
    before = snapshot(ws)
    r = _cli(ws, "export", str(tmp_path), "--format", "ply")
    assert r.exit_code == 2
    one_line_error(r.stderr, str(tmp_path.name))
    assert_unchanged(before, ws)
