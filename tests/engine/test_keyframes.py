"""Keyframe rule (eq. 7) and window bookkeeping on hand-built visibility sets."""

from __future__ import annotations

import math

import pytest
import torch

from gsffkit.engine.keyframes import (
    Keyframe,
    KeyframeConfig,
    KeyframeSet,
    decide,
    overlap_coefficient,
    relative_motion,
    visibility_iou,
)


def vis(n: int, on: list[int]) -> torch.Tensor:
    v = torch.zeros(n, dtype=torch.bool)
    v[on] = True
    return v


def pose(tx: float = 0.0, yaw_deg: float = 0.0) -> torch.Tensor:
    """world_to_cam of a camera at (tx, 0, 0) rotated by yaw about y."""
    a = math.radians(yaw_deg)
    R = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ torch.tensor([tx, 0.0, 0.0], dtype=torch.float64)
    return T


def test_iou_hand_computed():
    a = vis(10, [0, 1, 2, 3])
    b = vis(10, [2, 3, 4, 5, 6, 7])
    assert visibility_iou(a, b) == pytest.approx(2 / 8)
    assert overlap_coefficient(a, b) == pytest.approx(2 / 4)


def test_iou_pads_shorter_vector_with_false():
    # the last keyframe was recorded before 4 Gaussians were added; they count as unseen then
    last = vis(6, [0, 1, 2, 3])
    now = vis(10, [0, 1, 2, 3, 6, 7, 8, 9])
    assert visibility_iou(now, last) == pytest.approx(4 / 8)
    assert visibility_iou(vis(0, []), vis(0, [])) == 1.0


def test_relative_motion():
    d, ang = relative_motion(pose(0.1, 0.0), pose(-0.2, 30.0))
    assert d == pytest.approx(0.3)
    assert math.degrees(ang) == pytest.approx(30.0)


def test_first_frame_is_keyframe():
    dec = decide(vis(0, []), pose(), None, None, 0, 2.0, KeyframeConfig())
    assert dec.is_keyframe and dec.reason == "first"


def test_low_iou_with_motion_makes_keyframe():
    cfg = KeyframeConfig(overlap_tau=0.95, min_translation=0.02, max_translation=0.5, max_interval=0)
    last, now = vis(100, list(range(100))), vis(100, list(range(90)))  # IoU 0.9 < 0.95
    dec = decide(now, pose(0.05), last, pose(), 3, 2.0, cfg)  # 5 cm > 0.02 * 2 m
    assert dec.is_keyframe and dec.reason == "overlap" and dec.iou == pytest.approx(0.9)


def test_low_iou_without_motion_is_not_keyframe():
    cfg = KeyframeConfig(overlap_tau=0.95, min_translation=0.02, min_rotation_deg=5.0, max_interval=0)
    last, now = vis(100, list(range(100))), vis(100, list(range(50)))
    dec = decide(now, pose(0.01, 1.0), last, pose(), 3, 2.0, cfg)  # 1 cm < 4 cm, 1 deg < 5 deg
    assert not dec.is_keyframe and dec.iou == pytest.approx(0.5)


def test_rotation_counts_as_motion():
    cfg = KeyframeConfig(overlap_tau=0.95, min_rotation_deg=5.0, max_interval=0)
    dec = decide(vis(10, [0]), pose(0.0, 10.0), vis(10, [0, 1]), pose(), 3, 2.0, cfg)
    assert dec.is_keyframe and dec.reason == "overlap"


def test_high_iou_is_not_keyframe_until_max_interval():
    cfg = KeyframeConfig(overlap_tau=0.8, max_translation=1.0, max_interval=10)
    same = vis(10, list(range(10)))
    assert not decide(same, pose(0.05), same, pose(), 9, 2.0, cfg).is_keyframe
    dec = decide(same, pose(0.05), same, pose(), 10, 2.0, cfg)
    assert dec.is_keyframe and dec.reason == "interval"


def test_large_motion_forces_keyframe_and_min_interval_gates():
    cfg = KeyframeConfig(overlap_tau=0.5, max_translation=0.04, min_interval=2, max_interval=0)
    same = vis(10, list(range(10)))
    dec = decide(same, pose(0.1), same, pose(), 2, 2.0, cfg)  # 10 cm > 0.04 * 2 m
    assert dec.is_keyframe and dec.reason == "motion"
    assert not decide(same, pose(0.1), same, pose(), 1, 2.0, cfg).is_keyframe


def test_window_cutoff_and_size():
    cfg = KeyframeConfig(window_size=3, cutoff=0.4)
    ks = KeyframeSet()
    ks.add(Keyframe(0, 0, pose(), vis(20, list(range(0, 10)))), cfg)
    ks.add(Keyframe(1, 1, pose(), vis(20, list(range(5, 15)))), cfg)
    ks.add(Keyframe(2, 2, pose(), vis(20, list(range(10, 20)))), cfg)
    # kf 0 overlaps kf 2 not at all -> dropped (the 2 newest always stay)
    assert ks.window == [2, 1]
    ks.add(Keyframe(3, 3, pose(), vis(20, list(range(10, 20)))), cfg)
    ks.add(Keyframe(4, 4, pose(), vis(20, list(range(10, 20)))), cfg)
    assert ks.window == [4, 3, 2]  # window_size 3


def test_apply_keep_realigns_visibility():
    ks = KeyframeSet()
    ks.add(Keyframe(0, 0, pose(), vis(4, [1, 3])), KeyframeConfig())
    keep = torch.tensor([True, False, True, True, False, True])  # map grew to 6, then pruned
    ks.apply_keep(keep)
    assert ks.keyframes[0].visible.tolist() == [False, False, True, False]


def test_replay_draws_outside_window_deterministically():
    cfg = KeyframeConfig(window_size=2, cutoff=0.0)
    ks = KeyframeSet()
    for i in range(6):
        ks.add(Keyframe(i, i, pose(), vis(4, [0])), cfg)
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    r1, r2 = ks.replay(2, g1), ks.replay(2, g2)
    assert r1 == r2 and len(r1) == 2 and not set(r1) & set(ks.window)
