"""Faults that need separate processes: two writers at once, SIGKILL at seeded random points of
ingest, run and export (rerun or --resume gives the uninterrupted result), a file-size limit
standing in for a full disk (``ulimit -f``), a read-only file system and missing permissions."""

from __future__ import annotations

import hashlib
import os
import random
import resource
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

from tests.helpers.cli_runner import invoke

from ._snapshot import (
    RUN_ARGS,
    STORE_OPTS,
    assert_unchanged,
    cli_proc,
    cli_run,
    kill_when,
    one_line_error,
    snapshot,
)

INGEST = ("ingest", "synthetic/room", *[a for k, v in STORE_OPTS.items() for a in ("-o", f"{k}={v}")])


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _fsize_limit(nbytes: int):
    def set_limit():  # runs in the child: writes past nbytes fail with EFBIG (Python ignores SIGXFSZ)
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
    return set_limit


def _temps(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp")) if folder.is_dir() else []


# ----------------------------------------------------------------------------- concurrent writers
def test_two_ingests_of_one_name_one_wins(tmp_path):
    ws = tmp_path / "w"
    a = cli_proc(ws, *INGEST[:2], "-o", "width=64", "-o", "height=48", "-o", "num_frames=40")
    b = cli_proc(ws, *INGEST[:2], "-o", "width=64", "-o", "height=48", "-o", "num_frames=41")
    (_, ea), (_, eb) = a.communicate(timeout=300), b.communicate(timeout=300)
    codes = sorted([a.returncode, b.returncode])
    assert codes == [0, 2], (ea, eb)
    loser_err = ea if a.returncode else eb
    line = one_line_error(loser_err, "sequences/synthetic/room")
    assert "another gsffkit process" in line or "already exists" in line
    import json

    frames = json.loads((ws / "sequences/synthetic/room/manifest.json").read_text())["info"]["num_frames"]
    assert frames == (40 if a.returncode == 0 else 41)  # the winner's store, not replaced
    assert _temps(ws / "sequences" / "synthetic") == []


# ----------------------------------------------------------------------------- SIGKILL
@pytest.mark.parametrize("seed", [1, 2])
def test_sigkill_during_ingest_then_rerun(base_ws, tmp_path, seed):
    ws = tmp_path / "w"
    parent = ws / "sequences" / "synthetic"
    p = cli_proc(ws, *INGEST)
    killed = kill_when(p, lambda: bool(_temps(parent)), random.Random(seed).uniform(0.0, 0.3))
    dest = parent / "room"
    if killed and not dest.exists():
        assert _temps(parent)  # the killed writer's temp store is left ...
    if not dest.exists():
        r = invoke(ws, ws, *INGEST)  # ... and the rerun removes it (its lock is free)
        assert r.exit_code == 0, r.stderr
    assert _temps(parent) == [] and not (parent / ".room.lock").exists()
    ref = base_ws / "sequences" / "synthetic" / "room"
    for f in ("sequence.mcap", "manifest.json"):
        assert _sha(dest / f) == _sha(ref / f), f


def test_sigkill_during_run_then_resume_is_identical(ws, run_dir):
    runs = run_dir.parent
    p = cli_proc(ws, *RUN_ARGS, "--run-id", "k")
    state = runs / ".k.partial" / "checkpoint" / "state.json"
    kill_when(p, state.is_file, random.Random(5).uniform(0.0, 1.0))
    if not (runs / "k").exists():
        assert (runs / ".k.partial" / "options.json").is_file()
        r = invoke(ws, ws, "run", "--resume", "--no-eval")
        assert r.exit_code == 0, r.stderr
    assert not (runs / ".k.partial").exists()
    for f in ("trajectory.txt", "checkpoint/map.safetensors"):
        assert _sha(runs / "k" / f) == _sha(run_dir / f), f


def test_sigkill_during_export_then_rerun(ws, run_dir):
    out = ws / "e" / "map.ply"
    out.parent.mkdir()
    p = cli_proc(ws, "export", "done", "--format", "ply", "--out", str(out))
    t0 = time.monotonic()
    kill_when(p, lambda: time.monotonic() - t0 > 0.5, random.Random(7).uniform(0.0, 2.5))
    if not out.exists():
        r = invoke(ws, ws, "export", "done", "--format", "ply", "--out", str(out))
        assert r.exit_code == 0, r.stderr
    assert _sha(out) == _sha(run_dir / "exports" / "map.ply")
    assert _temps(out.parent) == [] and not (out.parent / ".map.ply.lock").exists()


# ----------------------------------------------------------------------------- full disk
def test_ingest_past_the_file_size_limit(ws):
    before = snapshot(ws)
    r = cli_run(ws, *INGEST, "--name", "big", preexec_fn=_fsize_limit(4096))
    assert r.returncode == 2
    one_line_error(r.stderr, "file too large", "EFBIG", "sequences/synthetic/big")
    assert_unchanged(before, ws)


def test_export_past_the_file_size_limit(ws):
    out = ws / "runs" / "synthetic" / "room" / "done" / "exports" / "again.ply"
    before = snapshot(ws)
    r = cli_run(ws, "export", "done", "--format", "ply", "--out", str(out), preexec_fn=_fsize_limit(4096))
    assert r.returncode == 2
    one_line_error(r.stderr, "file too large", str(out))
    assert_unchanged(before, ws)


def test_run_past_the_file_size_limit(ws):
    """In-process: RLIMIT_FSIZE set around the command (SIGXFSZ is ignored by Python, so the
    write fails with EFBIG); the run is refused before it writes its options."""
    before = snapshot(ws)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (0, hard))
    try:
        r = invoke(ws, ws, *RUN_ARGS, "--run-id", "full")
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    assert r.exit_code == 2
    one_line_error(r.stderr, "file too large", "runs/synthetic/room")
    assert_unchanged(before, ws)


# ----------------------------------------------------------------------------- permissions
def _readonly_wrap(root: Path) -> list[str]:
    """Run a command in a private mount namespace where ``root`` is a read-only bind mount."""
    if shutil.which("unshare") is None:
        pytest.skip("needs unshare (util-linux) for a read-only mount")
    probe = subprocess.run(["unshare", "-rm", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"unprivileged mount namespaces are not available: {probe.stderr.decode().strip()}")
    script = 'mount --bind "$1" "$1" && mount -o remount,bind,ro "$1" && shift && exec "$@"'
    return ["unshare", "-rm", "sh", "-c", script, "sh", str(root)]


def test_ingest_into_a_read_only_workspace(ws):
    before = snapshot(ws)
    r = cli_run(ws, *INGEST, "--name", "ro", wrap=_readonly_wrap(ws))
    assert r.returncode == 2
    one_line_error(r.stderr, "read-only file system", str(ws))
    assert_unchanged(before, ws)


def test_export_into_a_read_only_workspace(ws):
    before = snapshot(ws)
    r = cli_run(ws, "export", "done", "--format", "trajectory-tum", wrap=_readonly_wrap(ws))
    assert r.returncode == 2
    one_line_error(r.stderr, "read-only file system", str(ws))
    assert_unchanged(before, ws)


def test_ingest_without_write_permission(base_ws):
    """The workspace belongs to someone else: as root the CLI runs as nobody (setpriv), else
    the folder is made read-only for its owner."""
    top = Path(tempfile.mkdtemp(prefix="gsff-perm-"))
    try:
        ws = top / "w"
        shutil.copytree(base_ws, ws)
        wrap: list[str] = []
        if os.geteuid() == 0:
            if shutil.which("setpriv") is None:
                pytest.skip("running as root and setpriv (util-linux) is missing: cannot drop privileges")
            for p in [top, *ws.rglob("*"), ws]:
                p.chmod(0o755 if p.is_dir() else 0o644)
            wrap = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]
        else:
            for p in [ws, *ws.rglob("*")]:
                if p.is_dir():
                    p.chmod(0o555)
        before = snapshot(ws)
        r = cli_run(ws, *INGEST, "--name", "p", wrap=wrap, env={"HOME": str(top)})
        assert r.returncode == 2
        one_line_error(r.stderr, "permission denied", str(ws))
        assert_unchanged(before, ws)
    finally:
        for p in [top, *top.rglob("*")]:
            if p.is_dir():
                p.chmod(0o755)
        shutil.rmtree(top, ignore_errors=True)
