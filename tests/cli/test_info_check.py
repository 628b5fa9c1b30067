"""`gsffkit info` and `gsffkit check` through click's CliRunner, and the last-ingested default."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from gsffkit.io.store import MANIFEST_NAME, MCAP_NAME
from gsffkit.workspace import Workspace
from tests.helpers import fixtures as fx
from tests.helpers.cli_runner import invoke, ok, opt_args


def _mb(folder: Path) -> str:
    return f"{sum(p.stat().st_size for p in folder.iterdir() if p.is_file()) / 1e6:.1f} MB"


@pytest.fixture
def ws_two(tmp_path):
    """A workspace with tum/fr3_office (pose) then scannet/scene0000_00 (labels, one NaN pose)."""
    root, ws = tmp_path / "data", tmp_path / "ws"
    tum = fx.write_tum(root, n=4)
    sc = fx.write_scannet(root, n=3, nan_pose_at=1)
    ok(invoke(ws, root, "ingest", str(tum.root), *opt_args(tum.options)))
    ok(invoke(ws, root, "ingest", str(sc.root), *opt_args(sc.options)))
    return ws, root, tum, sc


def test_info_system_reports_backends_and_auto_choice(tmp_path):
    from gsffkit.engine.render.backends import backend_available
    from gsffkit.system import system_report

    rep = system_report()
    by = {(b.name, b.device): b for b in rep.backends}
    assert by[("torch", "cpu")].available and by[("torch", "cpu")].reason == ""
    cpu_ok, cpu_reason = backend_available("cpu", "cpu")
    assert by[("cpu", "cpu")].available == cpu_ok and by[("cpu", "cpu")].reason == ("" if cpu_ok else cpu_reason)
    assert by[("cpu", "cpu")].detail.split()[0] in ("avx512", "avx2", "base")
    assert rep.auto["cpu"] == ("cpu" if cpu_ok else "torch")
    assert not by[("gsplat", "cpu")].available and "CUDA" in by[("gsplat", "cpu")].reason
    assert {m.name for m in rep.modules} >= {"open3d", "gsplat", "mcap"}
    r = ok(invoke(tmp_path / "ws", tmp_path, "info", "--system"))
    assert "render backend cpu on cpu: " in r.stdout and f"auto picks: cpu -> {rep.auto['cpu']}" in r.stdout
    assert not (tmp_path / "ws").exists()  # no workspace is created by the report


def test_info_on_an_empty_workspace(tmp_path):
    r = ok(invoke(tmp_path / "ws", tmp_path, "info"))
    assert r.stdout == f"no sequences in {tmp_path / 'ws'}; try: gsffkit ingest synthetic/room\n"


def test_info_lists_sequences_counts_flags_and_runs(ws_two, tmp_path):
    ws, root, _, _ = ws_two
    sem = fx.write_replica_semantic(tmp_path / "sem", n=2)
    own = fx.write_folder(tmp_path / "own", n=2, poses=None)
    ok(invoke(ws, root, "ingest", str(sem.root), *opt_args(sem.options)))
    ok(invoke(ws, root, "ingest", str(own.root)))
    run = ws / "runs" / "tum" / "fr3_office" / "r1"  # a run folder is recognised by its config.json
    run.mkdir(parents=True)
    (run / "config.json").write_text("{}")
    seq = ws / "sequences"
    r = ok(invoke(ws, root, "info"))
    assert r.stdout.splitlines() == [
        f"folder/capture: 2 frames 16x12 [rgbd] {_mb(seq / 'folder' / 'capture')}",
        f"replica-semantic/room0: 2 frames 16x12 [rgbd+pose+labels, 101 classes] "
        f"{_mb(seq / 'replica-semantic' / 'room0')}",
        f"scannet/scene0000_00: 3 frames 16x12 [rgbd+pose+labels, 41 classes, 1 invalid poses] "
        f"{_mb(seq / 'scannet' / 'scene0000_00')}",
        f"tum/fr3_office: 4 frames 16x12 [rgbd+pose] {_mb(seq / 'tum' / 'fr3_office')}",
        "    run r1",
    ]


def test_info_names_a_broken_manifest(ws_two):
    ws, root, _, _ = ws_two
    manifest = ws / "sequences" / "tum" / "fr3_office" / MANIFEST_NAME
    manifest.write_text("{ not json")
    r = invoke(ws, root, "info")
    assert r.exit_code == 2 and r.stdout == ""
    (line,) = r.stderr.splitlines()
    assert line.startswith("error: manifest is not valid JSON") and f"path={manifest}" in line


def test_check_ok_on_a_good_store(ws_two):
    ws, root, _, _ = ws_two
    r = ok(invoke(ws, root, "check", "tum/fr3_office"))
    assert r.stdout == "tum/fr3_office: ok, 4 frames\n" and r.stderr == ""
    r = ok(invoke(ws, root, "check", quiet=False))  # the default, with a progress bar on stderr
    assert r.stdout == "scannet/scene0000_00: ok, 3 frames\n" and "check" in r.stderr


def _check_fails(ws, root, spec, *needles):
    r = invoke(ws, root, "check", spec)
    assert r.exit_code == 2, (r.stdout, r.stderr)
    assert r.stdout == ""
    lines = r.stderr.splitlines()
    assert lines and all(ln.startswith(f"{spec}: ") for ln in lines), lines
    for n in needles:
        assert any(n in ln for ln in lines), (n, lines)
    return lines


def test_check_flipped_bytes(ws_two):
    ws, root, _, _ = ws_two
    mcap = ws / "sequences" / "tum" / "fr3_office" / MCAP_NAME
    data = bytearray(mcap.read_bytes())
    mid = len(data) // 2  # inside a compressed chunk (colour/depth records dominate the file)
    data[mid:mid + 8] = bytes(b ^ 0xFF for b in data[mid:mid + 8])
    mcap.write_bytes(bytes(data))
    _check_fails(ws, root, "tum/fr3_office", "sha256", "unreadable", str(mcap))
    ok(invoke(ws, root, "check", "scannet/scene0000_00"))  # the other store is unaffected


def test_check_truncated_mcap(ws_two):
    ws, root, _, _ = ws_two
    mcap = ws / "sequences" / "scannet" / "scene0000_00" / MCAP_NAME
    size = mcap.stat().st_size
    fx.truncate(mcap, 0.6)
    lines = _check_fails(ws, root, "scannet/scene0000_00", f"!= manifest {size}", "unreadable",
                         "frames, manifest lists 3")
    assert any(str(mcap) in ln for ln in lines)


def test_check_missing_mcap(ws_two):
    ws, root, _, _ = ws_two
    mcap = ws / "sequences" / "tum" / "fr3_office" / MCAP_NAME
    mcap.unlink()
    _check_fails(ws, root, "tum/fr3_office", "sequence.mcap is missing", str(mcap))


def test_check_manifest_frame_count_edited(ws_two):
    ws, root, _, _ = ws_two
    path = ws / "sequences" / "tum" / "fr3_office" / MANIFEST_NAME
    m = json.loads(path.read_text())
    m["frames"].pop()
    path.write_text(json.dumps(m))
    _check_fails(ws, root, "tum/fr3_office", "info.num_frames=4, 3 frame rows", "holds 4 frames, manifest lists 3")


def test_check_unknown_sequence(ws_two):
    ws, root, _, _ = ws_two
    r = invoke(ws, root, "check", "tum/fr9_none")
    assert r.exit_code == 2
    (line,) = r.stderr.splitlines()
    assert line == (f"error: no sequence 'tum/fr9_none' in workspace {ws} "
                    "(have: scannet/scene0000_00, tum/fr3_office)")


# ----------------------------------------------------------------------------- defaults


def test_later_commands_default_to_the_last_ingested_sequence(ws_two):
    ws, root, tum, _ = ws_two
    assert Workspace(ws).resolve_sequence().key == "scannet/scene0000_00"
    assert ok(invoke(ws, root, "check")).stdout == "scannet/scene0000_00: ok, 3 frames\n"
    ok(invoke(ws, root, "ingest", str(tum.root), "--overwrite", *opt_args(tum.options)))  # re-ingest = newest
    assert Workspace(ws).resolve_sequence().key == "tum/fr3_office"
    assert ok(invoke(ws, root, "check")).stdout == "tum/fr3_office: ok, 4 frames\n"
    assert ok(invoke(ws, root, "check", "scene0000_00")).stdout == "scannet/scene0000_00: ok, 3 frames\n"
    assert Workspace(ws).resolve_sequence().key == "tum/fr3_office"  # check does not move the default


def test_default_after_the_last_sequence_is_removed(ws_two):
    """The remembered sequence gone and two left: a clear error listing both; one left: that one."""
    ws, root, _, _ = ws_two
    sem = fx.write_replica_semantic(root / "sem", n=2)
    ok(invoke(ws, root, "ingest", str(sem.root), *opt_args(sem.options)))
    shutil.rmtree(ws / "sequences" / "replica-semantic")
    r = invoke(ws, root, "check")
    assert r.exit_code == 2
    (line,) = r.stderr.splitlines()
    assert line == "error: several sequences and no default; pick one of: scannet/scene0000_00, tum/fr3_office"
    shutil.rmtree(ws / "sequences" / "scannet")
    assert ok(invoke(ws, root, "check")).stdout == "tum/fr3_office: ok, 4 frames\n"


def test_check_on_an_empty_workspace(tmp_path):
    r = invoke(tmp_path / "ws", tmp_path, "check")
    assert r.exit_code == 2
    (line,) = r.stderr.splitlines()
    assert line == f"error: no sequences in workspace {tmp_path / 'ws'}; run 'gsffkit ingest' first"
