"""The per-frame tracking-quality signal: its rules on hand-made values, and on a real run
whose frames were shuffled (a broken sequence) against the same frames in order."""

from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest
import torch

from gsffkit.engine.quality import FrameQuality, assess, inlier_ratio, summary
from gsffkit.engine.render import RenderOutput
from gsffkit.engine.tracking import TrackingConfig

CFG = TrackingConfig()  # quality_min_inliers 0.5, quality_residual_jump 4, quality_depth_tol 0.05


def _render(depth: np.ndarray, alpha: np.ndarray) -> RenderOutput:
    d, a = torch.tensor(depth, dtype=torch.float32), torch.tensor(alpha, dtype=torch.float32)
    return RenderOutput(rgb=torch.zeros(*d.shape, 3), depth=d * a, alpha=a, features=None, visible=None,
                        touched=None, radii=None)


def test_inlier_ratio_counts_covered_pixels_only():
    observed = torch.tensor([[1.0, 1.0, 1.0, 0.0], [2.0, 2.0, 2.0, 2.0]])
    # rendered depth (already divided by alpha below), alpha: the last column is uncovered
    depth = np.array([[1.0, 1.04, 1.2, 1.0], [2.0, 2.0, 3.0, 2.0]])
    alpha = np.array([[1.0, 0.8, 1.0, 1.0], [0.6, 1.0, 1.0, 0.2]])
    # covered with valid depth: (0,0) (0,1) (0,2) (1,0) (1,1) (1,2); inliers (0,0) (0,1) (1,0) (1,1)
    assert inlier_ratio(_render(depth, alpha), observed, 0.05) == pytest.approx(4 / 6)
    assert math.isnan(inlier_ratio(None, observed, 0.05))
    assert math.isnan(inlier_ratio(_render(depth, np.zeros_like(alpha)), observed, 0.05))


def test_assess_flags_low_inliers_and_residual_jumps():
    hist = [FrameQuality(0, 0, float("nan"), float("nan"), 0, True)]
    hist += [FrameQuality(i, i, 0.01, 0.95, 3, True) for i in range(1, 5)]
    assert assess(hist, 5, 5, 0.039, 0.9, 3, True, CFG).degraded == ""  # < 4 x the median 0.01
    assert assess(hist, 5, 5, 0.041, 0.9, 3, True, CFG).degraded == "residual"
    assert assess(hist, 5, 5, 0.01, 0.49, 3, True, CFG).degraded == "inliers"
    assert assess(hist, 5, 5, 0.05, 0.3, 3, False, CFG).degraded == "inliers+residual"
    # no jump rule before MIN_HISTORY frames with a residual
    assert assess(hist[:3], 3, 3, 1.0, 0.9, 3, True, CFG).degraded == ""
    s = summary(hist + [assess(hist, 5, 7, 0.05, 0.3, 3, False, CFG)])
    assert (s["degraded_frames"], s["first_degraded_index"], s["not_converged"]) == (1, 7, 1)
    assert s["min_inlier_ratio"] == 0.3 and s["median_inlier_ratio"] == 0.95
    assert FrameQuality.from_dict(json.loads(json.dumps(s["per_frame"][0]))).index == 0  # nan -> None -> nan


@pytest.fixture(scope="module")
def room_frames():
    from gsffkit.io.synthetic import open_synthetic

    src = open_synthetic("room", width=160, height=120, num_frames=40)
    return src, [src[i] for i in range(0, 40, 4)]  # every 4th frame: ~4x the demo's motion


class _Frames:
    def __init__(self, info, frames):
        self.info, self.frames = info, frames

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        return self.frames[i]


FAST = ("mapping.iterations=20", "mapping.first_iterations=40")


def _run(tmp_path, name, source):
    from gsffkit.pipeline import run_source
    from gsffkit.runinfo import RunOptions, read_run_info

    out = run_source(source, tmp_path, RunOptions(priors="none", preset="cpu", overrides=FAST, evaluate=False,
                                                  run_id=name))
    return out, read_run_info(out.run_dir).extra["tracking_quality"]


def test_shuffled_frames_raise_the_signal(room_frames, tmp_path, caplog):
    src, frames = room_frames
    with caplog.at_level(logging.WARNING, logger="gsffkit.engine.slam"):
        ordered, q_ordered = _run(tmp_path, "ordered", _Frames(src.info, frames))
    assert q_ordered["degraded_frames"] == 0 and q_ordered["min_inlier_ratio"] > 0.7
    assert not [r for r in caplog.records if "degraded" in r.getMessage()]
    assert len(q_ordered["per_frame"]) == len(frames) == len(ordered.result.quality)

    order = np.random.default_rng(0).permutation(len(frames))
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="gsffkit.engine.slam"):
        _, q_shuffled = _run(tmp_path, "shuffled", _Frames(src.info, [frames[i] for i in order]))
    assert q_shuffled["degraded_frames"] >= 3, q_shuffled
    assert q_shuffled["median_inlier_ratio"] < q_ordered["median_inlier_ratio"]
    messages = [r.getMessage() for r in caplog.records]
    assert any(m.startswith("tracking degraded at frame") for m in messages)
    assert any(m.startswith("tracking degraded on") for m in messages)


def test_report_lists_tracking_quality(tmp_path):
    from gsffkit.eval.report import _quality_lines

    hist = [FrameQuality(0, 0, float("nan"), float("nan"), 0, True), FrameQuality(1, 4, 0.08, 0.2, 6, False,
                                                                                   "inliers")]
    text = "\n".join(_quality_lines(json.loads(json.dumps(summary(hist)))))
    assert "| degraded frames | 1 |" in text and "| 4 | inliers | 0.200 | 0.0800 | 6 |" in text
