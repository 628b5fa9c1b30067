"""``gsffkit priors`` / ``run --priors`` / ``info`` / ``check`` on a stored synthetic room: the
cache is built once and found again, --priors gt through the cache trains on the same labels as
the direct path (bit-identical trajectory and map), auto resolves to gt, a 101-class layout
raises feature_dim, and bad input exits 2 with one line and nothing written."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from gsffkit import pipeline
from gsffkit.io.store import SequenceStore
from gsffkit.runinfo import RunOptions, RunPaths
from gsffkit.workspace import Workspace
from tests.helpers.cli_runner import invoke, ok

TINY = ("mapping.rho_pc=0.25", "mapping.iterations=3", "mapping.first_iterations=5", "tracking.iters=5",
        "features.iterations=2")


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    root = tmp_path_factory.mktemp("ws")
    ok(invoke(root, root, "ingest", "synthetic/room", "-o", "width=64", "-o", "height=48", "-o", "num_frames=6"))
    return root


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_priors_command_builds_then_finds_the_cache(ws):
    r = ok(invoke(ws, ws, "priors", "--priors", "noisy", "-o", "ratio=0.3"))
    assert "6 frames computed" in r.stdout
    r2 = ok(invoke(ws, ws, "priors", "--priors", "noisy", "-o", "ratio=0.3"))
    assert "cached" in r2.stdout
    res = pipeline.priors(kind="noisy", options=("ratio=0.3",), workspace=Workspace(ws))
    assert res.cached and res.frames_computed == 0 and res.seconds < 1.0
    info = ok(invoke(ws, ws, "info")).stdout
    assert f"priors {res.cache.name}: 6 prior frames, labels" in info
    chk = ok(invoke(ws, ws, "check"))
    assert f"priors {res.cache.name} ok, 6 prior frames" in chk.stdout
    f = res.cache / "frames" / "000002.npz"
    data = f.read_bytes()
    f.write_bytes(data[:100] + bytes([data[100] ^ 1]) + data[101:])
    bad = invoke(ws, ws, "check")
    assert bad.exit_code == 2 and "000002.npz: sha256 differs" in bad.stderr
    f.write_bytes(data)


def test_gt_through_the_cache_is_bit_identical(ws, tmp_path):
    ref = Workspace(ws).resolve_sequence(None)
    opts = RunOptions(priors="gt", preset="cpu", overrides=TINY, run_id="x", resolution=(32, 24), frames="0:3",
                      evaluate=False)
    with SequenceStore(ref.path) as store:
        direct = pipeline.run_source(store, tmp_path / "direct", opts)
        cached = pipeline.run_source(store, tmp_path / "cached", opts, priors_dir=tmp_path / "priors")
    assert any((tmp_path / "priors").iterdir())
    a, b = RunPaths(direct.run_dir), RunPaths(cached.run_dir)
    assert _sha(a.trajectory) == _sha(b.trajectory) and _sha(a.map) == _sha(b.map)


def test_run_auto_uses_gt_and_records_it(ws):
    r = ok(invoke(ws, ws, "run", "--preset", "cpu", "--no-eval", "--frames", "0:3", "--run-id", "auto1",
                  *[a for o in TINY for a in ("--set", o)]))
    assert "priors: gt (auto: the sequence has labels)" in r.stdout
    run = Workspace(ws).resolve_run("auto1")
    assert json.loads((run.path / "run.json").read_text())["priors"] == "gt"


def test_many_classes_raise_feature_dim(tmp_path):
    from gsffkit.io.synthetic import open_synthetic

    room = open_synthetic("room", width=32, height=24, num_frames=2)

    class Wide:  # the room's labels with a 101-class layout (Replica's), as a FrameSource
        info = room.info.__class__(**{**room.info.__dict__, "num_classes": 101, "class_names": ()})

        def __len__(self):
            return len(room)

        def __getitem__(self, i):
            return room[i]

        def __iter__(self):
            return iter(room[i] for i in range(len(room)))

    out = pipeline.run_source(Wide(), tmp_path, RunOptions(priors="gt", preset="cpu", overrides=TINY,
                                                           evaluate=False))
    cfg = json.loads(RunPaths(out.run_dir).config.read_text())
    assert cfg["engine"]["feature_dim"] == 101 and out.info.feature_dim == 101


@pytest.mark.parametrize("args,match", [
    (("--priors", "noisy", "-o", "ratio=2"), "ratio"),
    (("--priors", "text", "-o", "detector=/nonexistent/gdino", "-o", "segmenter=/nonexistent/sam"), "does not exist"),
    (("--priors", "features"), "-o path=FOLDER"),
    (("--priors", "oracle-text", "-o", "vocab=nope"), "unknown vocabulary"),
])
def test_bad_input_exits_2_with_one_line(ws, args, match):
    before = sorted(p.relative_to(ws) for p in ws.rglob("*"))
    r = invoke(ws, ws, "priors", *args)
    assert r.exit_code == 2 and match in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert sorted(p.relative_to(ws) for p in ws.rglob("*")) == before


def test_a_cache_of_another_sequence_is_refused(ws, tmp_path):
    other = tmp_path / "ws2"
    ok(invoke(other, other, "ingest", "synthetic/room", "-o", "width=64", "-o", "height=48", "-o", "num_frames=6",
              "-o", "seed=3"))
    res = pipeline.priors(kind="gt", workspace=Workspace(other))
    r = invoke(ws, ws, "run", "--priors", str(res.cache), "--no-eval", "--run-id", "foreign")
    assert r.exit_code == 2 and "prior cache was built for sequence" in r.stderr and r.stderr.count("\n") == 1
    assert not (Workspace(ws).runs_dir("synthetic", "room") / "foreign").exists()
    labels = np.asarray(SequenceStore(Workspace(ws).resolve_sequence(None).path)[0].labels)
    assert labels.size


def test_ingest_class_names_file(tmp_path):
    names = ["void"] + [f"thing {i}" for i in range(1, 16)]
    f = tmp_path / "names.txt"
    f.write_text("\n".join(names) + "\n")
    ws = tmp_path / "ws"
    small = ("-o", "width=32", "-o", "height=24", "-o", "num_frames=2")
    ok(invoke(ws, ws, "ingest", "synthetic/room", *small, "-o", f"class_names={f}"))
    with SequenceStore(Workspace(ws).resolve_sequence(None).path) as store:
        assert store.info.class_names == tuple(names)
    short = tmp_path / "short.txt"
    short.write_text("void\nwall\n")
    r = invoke(ws, ws, "ingest", "synthetic/room", *small, "-o", f"class_names={short}", "--name", "b")
    assert r.exit_code == 2 and "2 class names for 16 class ids" in r.stderr
    assert not Workspace(ws).sequence_dir("synthetic", "b").exists()


def test_run_on_a_cache_folder(ws):
    res = pipeline.priors(kind="sparse", options=("frames=0.5",), workspace=Workspace(ws))
    r = ok(invoke(ws, ws, "run", "--priors", str(res.cache), "--preset", "cpu", "--no-eval", "--frames", "0:2",
                  *[a for o in TINY for a in ("--set", o)]))
    assert f"priors: {res.cache}" in r.stdout
    run = [x for x in Workspace(ws).runs() if x.run_id.startswith(f"cpu-{res.cache.name}-")]
    assert len(run) == 1
