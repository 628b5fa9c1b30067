"""run: bad settings are refused before anything is created; an existing run is kept; resume
picks only what was really interrupted; a damaged partial checkpoint is one line."""

from __future__ import annotations

import json
import shutil

import pytest

from tests.helpers.cli_runner import invoke

from ._snapshot import RUN_ARGS, LockHolder, assert_unchanged, one_line_error, snapshot

BAD_RUNS = [
    (("--set", "mapping.iterations=-1"), "mapping.iterations"),
    (("--set", "keyframes.overlap_tau=2"), "keyframes.overlap_tau"),
    (("--set", "keyframes.window_size=0"), "keyframes.window_size"),
    (("--set", "mapping=3"), "mapping"),
    (("--set", "nope.key=1"), "nope"),
    (("--frames", "0:50"), "--frames"),
    (("--downscale", "0"), "downscale"),
    (("--resolution", "100000x100000"), "resolution"),
    (("--resolution", "abc"), "resolution"),
]


@pytest.mark.parametrize("args,name", BAD_RUNS, ids=[" ".join(a) for a, _ in BAD_RUNS])
def test_bad_setting_is_refused_and_creates_nothing(ws, args, name):
    before = snapshot(ws)
    r = invoke(ws, ws, *RUN_ARGS, "--run-id", "x", *args)
    assert r.exit_code == 2
    one_line_error(r.stderr, name)
    assert_unchanged(before, ws)


def test_existing_run_is_kept_without_overwrite(ws, run_dir):
    before = snapshot(ws)
    r = invoke(ws, ws, *RUN_ARGS, "--run-id", "done")
    assert r.exit_code == 2
    one_line_error(r.stderr, "already exists", str(run_dir))
    assert_unchanged(before, ws)


def test_unknown_sequence(ws):
    before = snapshot(ws)
    r = invoke(ws, ws, *RUN_ARGS, "synthetic/nope")
    assert r.exit_code == 2
    one_line_error(r.stderr, "synthetic/nope")
    assert_unchanged(before, ws)


def test_resume_with_nothing_interrupted(ws):
    before = snapshot(ws)
    r = invoke(ws, ws, "run", "--resume", "--no-eval")
    assert r.exit_code == 2
    one_line_error(r.stderr, "no interrupted run")
    assert_unchanged(before, ws)


def _fake_partial(runs, run_id, options):
    p = runs / f".{run_id}.partial"
    p.mkdir()
    (p / "options.json").write_text(json.dumps(options))
    return p


def test_resume_skips_a_partial_that_a_live_process_writes(ws, run_dir):
    """Two partial folders: the newer one belongs to a run in progress (its lock is held by
    another process), so --resume continues the older, really interrupted one (Python API:
    which partial is picked, without running the engine)."""
    from gsffkit.errors import WorkspaceError
    from gsffkit.runinfo import find_partial

    runs = run_dir.parent
    opts = json.loads((run_dir / "config.json").read_text())["run"]
    old = _fake_partial(runs, "old", {**opts, "run_id": "old"})
    live = _fake_partial(runs, "live", {**opts, "run_id": "live"})
    with LockHolder(runs / "live"):
        p, o = find_partial(runs, None)
        assert p == old and o.run_id == "old"
        with pytest.raises(WorkspaceError, match="still being written by another gsffkit process"):
            find_partial(runs, "live")
    p, _ = find_partial(runs, None)  # the holder is gone: the newest interrupted one again
    assert p == live


def test_resume_of_a_run_in_progress_is_refused(ws, run_dir):
    runs = run_dir.parent
    opts = json.loads((run_dir / "config.json").read_text())["run"]
    _fake_partial(runs, "busy", {**opts, "run_id": "busy"})
    with LockHolder(runs / "busy"):
        before = snapshot(ws)
        r = invoke(ws, ws, "run", "--resume", "--run-id", "busy", "--no-eval")
        assert r.exit_code == 2
        one_line_error(r.stderr, "another gsffkit process", ".busy.partial")
        assert_unchanged(before, ws)


def test_second_writer_of_a_run_id_fails_at_once(ws, run_dir):
    with LockHolder(run_dir.parent / "r2"):
        before = snapshot(ws)
        r = invoke(ws, ws, *RUN_ARGS, "--run-id", "r2")
        assert r.exit_code == 2
        one_line_error(r.stderr, "another gsffkit process", "is writing this run", str(run_dir.parent / "r2"))
        assert_unchanged(before, ws)


def test_damaged_partial_checkpoint_cannot_be_resumed(ws, run_dir):
    runs = run_dir.parent
    opts = json.loads((run_dir / "config.json").read_text())["run"]
    p = _fake_partial(runs, "cut", {**opts, "run_id": "cut"})
    shutil.copytree(run_dir / "checkpoint", p / "checkpoint")
    m = p / "checkpoint" / "map.safetensors"
    b = bytearray(m.read_bytes())
    b[-8] ^= 0x40
    m.write_bytes(bytes(b))
    before = snapshot(ws)
    r = invoke(ws, ws, "run", "--resume", "--no-eval")
    assert r.exit_code == 2
    one_line_error(r.stderr, "map.safetensors", "--resume cannot continue")
    assert_unchanged(before, ws)


def test_unreadable_partial_options(ws, run_dir):
    p = run_dir.parent / ".bad.partial"
    p.mkdir()
    (p / "options.json").write_text("{not json")
    before = snapshot(ws)
    r = invoke(ws, ws, "run", "--resume", "--run-id", "bad", "--no-eval")
    assert r.exit_code == 2
    one_line_error(r.stderr, "options.json", "--resume cannot continue")
    assert_unchanged(before, ws)
