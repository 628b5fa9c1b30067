"""The run stage: options, frame selection, resizing, the run folder, resume."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gsffkit.engine.config import hint_resolution, resolve_device
from gsffkit.errors import ConfigError, WorkspaceError
from gsffkit.frames import parse_frames, parse_resolution, resize_frame, target_size
from gsffkit.pipeline import run_source
from gsffkit.runinfo import RunOptions
from gsffkit.structures import Frame, Intrinsics

TINY = ("mapping.rho_pc=0.25", "mapping.iterations=5", "mapping.first_iterations=20", "features.iterations=3")


class Kill(Exception):
    pass


@pytest.fixture(scope="module")
def room():
    from gsffkit.io.synthetic import open_synthetic

    return open_synthetic("room", width=80, height=60, num_frames=6)


def test_parse_frames():
    assert parse_frames(None, 5) == [0, 1, 2, 3, 4]
    assert parse_frames("1:4", 10) == [1, 2, 3]
    assert parse_frames("::3", 10) == [0, 3, 6, 9]
    assert parse_frames("5:", 7) == [5, 6]
    for bad in ("3", "a:b", "1:2:0", "8:9"):
        with pytest.raises(ConfigError, match="frames"):
            parse_frames(bad, 5)


def test_target_size_and_resolution():
    intr = Intrinsics(500, 500, 320, 240, 640, 480)
    assert target_size(intr, None, None) is None
    assert target_size(intr, (320, 240), None) == (320, 240)
    assert target_size(intr, None, 2) == (320, 240)
    assert target_size(intr, (640, 480), None) is None
    assert parse_resolution("320x240") == (320, 240)
    with pytest.raises(ConfigError, match="not both"):
        target_size(intr, (320, 240), 2)
    with pytest.raises(ConfigError, match="WxH"):
        parse_resolution("320")


def test_cpu_preset_above_its_resolution_warns(caplog):
    with caplog.at_level("WARNING", logger="gsffkit.engine.config"):
        hint_resolution((320, 240), "cpu", "cpu")
        hint_resolution((640, 480), "paper", "cpu")
        hint_resolution((640, 480), "cpu", "cuda:0")
        assert not caplog.records
        hint_resolution((640, 480), "cpu", "cpu")
    assert len(caplog.records) == 1
    msg = caplog.records[0].getMessage()
    assert "640x480" in msg and "4.0x the pixels of 320x240" in msg and "--resolution 320x240" in msg


def test_resolve_device():
    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type in ("cpu", "cuda")
    with pytest.raises(ConfigError, match="device"):
        resolve_device("tpu")


def test_resize_frame_area_and_nearest():
    rgb = np.zeros((4, 4, 3), np.float32)
    rgb[:2, :2] = 1.0
    depth = np.arange(16, dtype=np.float32).reshape(4, 4)
    labels = np.arange(16, dtype=np.int32).reshape(4, 4)
    f = Frame(0, 0.0, rgb, depth, Intrinsics(4, 4, 2, 2, 4, 4), labels=labels)
    r = resize_frame(f, (2, 2))
    np.testing.assert_allclose(r.rgb[..., 0], [[1.0, 0.0], [0.0, 0.0]])  # area average of 2x2 blocks
    assert set(r.depth.reshape(-1).tolist()) <= set(depth.reshape(-1).tolist())  # nearest: no new values
    assert r.labels.dtype == np.int32 and set(r.labels.reshape(-1).tolist()) <= set(range(16))
    assert (r.intrinsics.fx, r.intrinsics.cx, r.intrinsics.width) == (2, 1, 2)


def test_run_folder_layout_and_resume(room, tmp_path):
    from gsffkit.engine.gaussians import GaussianMap
    from gsffkit.runinfo import RunPaths, read_run_info
    from gsffkit.trajectory import read_tum

    opts = RunOptions(priors="gt", preset="cpu", overrides=TINY, run_id="a", frames="0:4")
    out = run_source(room, tmp_path, opts, sequence="synthetic/room")
    p = RunPaths(out.run_dir)
    for f in (p.config, p.info, p.trajectory, p.map, p.checkpoint / "state.json"):
        assert f.is_file(), f
    assert not (tmp_path / ".a.partial").exists()
    info = read_run_info(out.run_dir)
    assert info.frame_indices == tuple(range(4)) and info.num_classes == 16 and info.status == "complete"
    assert info.extra["resolution"] == [80, 60] and info.preset == "cpu" and info.peak_memory_mb > 0
    cfg = json.loads(p.config.read_text())
    assert cfg["engine"]["mapping"]["iterations"] == 5 and cfg["run"]["priors"] == "gt"
    traj = read_tum(p.trajectory)
    np.testing.assert_allclose(traj.timestamps, [room[i].timestamp for i in range(4)], atol=1e-6)
    np.testing.assert_allclose(traj.cam_to_world[0], np.eye(4), atol=1e-12)
    assert len(GaussianMap.load(p.map)) == info.num_gaussians
    if out.metrics is not None:  # evaluation present: metrics.json written
        assert p.metrics.is_file()

    with pytest.raises(WorkspaceError, match="already exists"):
        run_source(room, tmp_path, opts)

    # interrupted run: the partial folder stays; --resume finishes it identically
    def killer(ev):
        if getattr(ev, "position", -1) == 3 and type(ev).__name__ == "FrameTracked":
            raise Kill()

    opts_b = RunOptions(priors="gt", preset="cpu", overrides=TINY + ("keyframes.max_interval=2",), run_id="b",
                        evaluate=False)
    with pytest.raises(Kill):
        run_source(room, tmp_path, opts_b, callback=killer)
    assert (tmp_path / ".b.partial" / "options.json").is_file() and not (tmp_path / "b").exists()
    resumed = run_source(room, tmp_path, RunOptions(resume=True, evaluate=False))
    assert resumed.run_dir.name == "b" and not (tmp_path / ".b.partial").exists()
    # (resume == uninterrupted bit for bit is checked in tests/engine/test_checkpoint.py)
    assert len(read_tum(RunPaths(resumed.run_dir).trajectory)) == 6
    info_b = read_run_info(resumed.run_dir)
    assert info_b.extra["resumed"] is True and info_b.extra["counts"]["frames"] == 6
    with pytest.raises(WorkspaceError, match="no interrupted run"):
        run_source(room, tmp_path, RunOptions(resume=True))


def test_prior_providers(room):
    from gsffkit.errors import PriorError
    from gsffkit.priors import build_priors

    gt = build_priors("gt", room)
    assert gt.kind == "labels" and gt.num_classes == 16
    pf = gt.get(2)
    assert pf.index == 2 and np.array_equal(pf.labels, room[2].labels)
    none = build_priors("none", room)
    assert none.kind == "none" and none.get(0) is None
    with pytest.raises(PriorError, match="unknown prior provider"):
        build_priors("clip", room)

    class NoLabels:
        info = room.info.__class__(**{**room.info.__dict__, "has_labels": False})

        def __len__(self):
            return 0

    with pytest.raises(PriorError, match="no ground-truth labels"):
        build_priors("gt", NoLabels())
