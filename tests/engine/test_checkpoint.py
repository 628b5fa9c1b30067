"""Checkpoint + resume: an interrupted and resumed run equals the uninterrupted one exactly."""

from __future__ import annotations

import numpy as np
import pytest

from gsffkit.engine import checkpoint as ckpt
from gsffkit.engine.slam import FrameTracked, run_slam
from gsffkit.errors import EngineError
from gsffkit.priors import build_priors
from tests.helpers.slam_config import tiny_config


class Kill(Exception):
    pass


@pytest.fixture(scope="module")
def room12():
    from gsffkit.io.synthetic import open_synthetic

    src = open_synthetic("room", width=80, height=60, num_frames=12)
    return src, [src[i].observation() for i in range(len(src))]


def test_resume_after_kill_equals_uninterrupted(room12, tmp_path):
    src, obs = room12
    # the gn solver (the cpu preset's) matches exposure, which keyframes then keep
    cfg = tiny_config(**{"keyframes.max_interval": 3, "tracking.solver": "gn"})
    full = run_slam(obs, build_priors("gt", src), cfg, checkpoint_dir=tmp_path / "a")

    def killer(ev):
        if isinstance(ev, FrameTracked) and ev.position == 6:
            raise Kill()

    with pytest.raises(Kill):
        run_slam(obs, build_priors("gt", src), cfg, callback=killer, checkpoint_dir=tmp_path / "b")
    assert ckpt.exists(tmp_path / "b")
    resumed = run_slam(obs, build_priors("gt", src), cfg, checkpoint_dir=tmp_path / "b", resume=True)
    assert np.array_equal(full.world_to_cam, resumed.world_to_cam)
    assert full.keyframe_indices == resumed.keyframe_indices and len(full.keyframe_indices) >= 3
    assert full.frame_indices == resumed.frame_indices
    for k, v in full.gmap.tensors().items():
        assert np.array_equal(v.numpy(), getattr(resumed.gmap, k).numpy()), k
    # the final checkpoint holds the final map
    from gsffkit.engine.gaussians import GaussianMap

    saved = GaussianMap.load(tmp_path / "b" / "map.safetensors")
    assert np.array_equal(saved.means.numpy(), full.gmap.means.numpy())
    # keyframes keep the exposure their colours were mapped with (resume re-reads their views)
    kfs = ckpt.load(tmp_path / "a", cfg, obs, "cpu").keyframes.keyframes
    assert kfs[0].exposure == (1.0, 0.0) and any(k.exposure != (1.0, 0.0) for k in kfs)


def test_resume_with_another_config_is_refused(room12, tmp_path):
    src, obs = room12
    run_slam(obs[:2], None, tiny_config(), checkpoint_dir=tmp_path)
    with pytest.raises(EngineError, match="another config"):
        run_slam(obs[:2], None, tiny_config(seed=1), checkpoint_dir=tmp_path, resume=True)
    with pytest.raises(EngineError, match="other frames"):
        run_slam(obs[:3], None, tiny_config(), checkpoint_dir=tmp_path, resume=True)


def test_resume_without_checkpoint_is_refused(room12, tmp_path):
    _, obs = room12
    with pytest.raises(EngineError, match="nothing to resume"):
        run_slam(obs[:2], None, tiny_config(), checkpoint_dir=tmp_path / "none", resume=True)


def test_loop_closures_survive_a_checkpoint(room12, tmp_path):
    from gsffkit.engine.loops import LoopClosure

    src, obs = room12
    cfg = tiny_config()
    run_slam(obs[:3], None, cfg, checkpoint_dir=tmp_path)
    state = ckpt.load(tmp_path, cfg, obs[:3], "cpu")
    closure = LoopClosure(2, 2, 0, 1, 0.031, 0.75, 0.93, 0, 1, tuple(float(x) for x in range(16)))
    state.loops.append(closure)
    ckpt.save(tmp_path, state, cfg, obs[:3])
    assert ckpt.load(tmp_path, cfg, obs[:3], "cpu").loops == [closure]
