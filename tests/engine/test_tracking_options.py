"""The tracking options of the issue-14 ablation: exposure matching, the recovery pass and the
co-visibility keyframe window, each against a hand-built case."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from gsffkit.engine import slam, tracking
from gsffkit.engine.config import preset
from gsffkit.engine.keyframes import Keyframe, KeyframeConfig, KeyframeSet
from gsffkit.engine.render import RenderOutput
from gsffkit.engine.state import new_state
from gsffkit.engine.tracking.gn import NO_EXPOSURE, estimate_exposure
from gsffkit.structures import Intrinsics

CFG = tracking.TrackingConfig()


def _render(rgb: torch.Tensor, alpha: torch.Tensor) -> RenderOutput:
    h, w = alpha.shape
    return RenderOutput(rgb=rgb, depth=torch.ones(h, w), alpha=alpha, features=None, visible=None, touched=None,
                        radii=None)


def _scene(seed: int = 0, h: int = 48, w: int = 64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return 0.2 + 0.6 * torch.rand(h, w, 3, generator=g)


def test_exposure_recovers_a_known_gain_and_bias():
    model = _scene()
    gain, bias = 1.3, -0.05
    observed = (model - bias) / gain  # the camera saw the scene darker: model = gain * obs + bias
    est = estimate_exposure(observed, torch.ones(48, 64), _render(model, torch.ones(48, 64)), CFG)
    assert est.gain == pytest.approx(gain, abs=1e-3) and est.bias == pytest.approx(bias, abs=1e-3)


def test_exposure_uses_only_pixels_the_map_covers_and_the_sensor_measured():
    model = _scene()
    observed = model.clone()
    alpha = torch.ones(48, 64)
    alpha[:, :32] = 0.0  # the map does not cover the left half ...
    observed[:, :32] = 1.0 - observed[:, :32]  # ... where the observation is something else
    depth = torch.ones(48, 64)
    depth[:10] = 0.0
    observed[:10] = 0.0  # no depth there either: ignored too
    est = estimate_exposure(observed, depth, _render(model, alpha), CFG)
    assert est.gain == pytest.approx(1.0, abs=1e-6) and est.bias == pytest.approx(0.0, abs=1e-6)


def test_exposure_falls_back_when_too_few_pixels_are_shared():
    model = _scene()
    alpha = torch.zeros(48, 64)
    alpha[0, :10] = 1.0
    assert estimate_exposure(model * 0.5, torch.ones(48, 64), _render(model, alpha), CFG) == NO_EXPOSURE


def test_exposure_gain_is_clamped_to_a_plausible_range():
    model = _scene()
    est = estimate_exposure(model * 0.3, torch.ones(48, 64), _render(model, torch.ones(48, 64)), CFG)
    assert est.gain == 2.0  # 3.3 matched


def test_exposure_on_blocks_is_less_fooled_by_detail_the_map_lacks():
    """The camera image has pixel-scale detail that the map's splats do not render: on single
    pixels that reads as the render having lower contrast, a gain well under 1 at equal
    exposure; 4-pixel block means average the detail away and bring the gain near 1."""
    g = torch.Generator().manual_seed(3)
    coarse = torch.rand(1, 3, 6, 8, generator=g)
    scene = 0.2 + 0.6 * torch.nn.functional.interpolate(coarse, size=(48, 64), mode="bilinear", align_corners=False)
    detail = 0.4 * (torch.rand(1, 3, 48, 64, generator=g) - 0.5)
    observed, rendered = (scene + detail)[0].permute(1, 2, 0), scene[0].permute(1, 2, 0)
    ones = torch.ones(48, 64)
    per_pixel = estimate_exposure(observed, ones, _render(rendered, ones), dataclasses.replace(CFG, gn_exposure_block=1))
    blocks = estimate_exposure(observed, ones, _render(rendered, ones), CFG)
    assert CFG.gn_exposure_block == 4
    assert per_pixel.gain < 0.8 and blocks.gain > 0.9  # measured 0.76 and 0.91


def _kf(pos: int, visible: list[int], n: int = 10) -> Keyframe:
    v = torch.zeros(n, dtype=torch.bool)
    v[visible] = True
    return Keyframe(pos, pos, torch.eye(4, dtype=torch.float64), v)


def test_covisibility_window_takes_the_most_co_visible_keyframes_newest_first():
    cfg = KeyframeConfig(window_size=4, cutoff=0.4, window_rule="covisibility")
    ks = KeyframeSet()
    for pos, vis in enumerate([[0, 1, 2, 3], [4, 5], [0, 1, 2], [6, 7], [8, 9], [0, 1, 2, 3]]):
        ks.add(_kf(pos, vis), cfg)
    # new: 5, the one before: 4; then by overlap with {0,1,2,3}: 0 (1.0) and 2 (1.0); 1 and 3 share nothing
    assert ks.window == [5, 4, 2, 0]


def test_recency_window_is_unchanged_by_the_new_rule():
    cfg = KeyframeConfig(window_size=4, cutoff=0.4)
    ks = KeyframeSet()
    for pos, vis in enumerate([[0, 1, 2, 3], [4, 5], [0, 1, 2], [6, 7], [8, 9], [0, 1, 2, 3]]):
        ks.add(_kf(pos, vis), cfg)
    # MonoGS's rule prunes against each new keyframe: 0 and 2 left when 3 and 4 (sharing nothing)
    # came, so the revisit of keyframe 0's view is mapped without it
    assert ks.window == [5, 4]


def test_recovery_keeps_the_retry_with_more_depth_inliers(monkeypatch):
    """A frame that fails the inlier test is tracked again (wider search) from the previous pose,
    from the initial guess, and from the previous pose solving for the turn first; the retry with
    the most inliers is kept, and counted."""
    good, bad = torch.eye(4), torch.eye(4)
    bad[0, 3] = 0.5
    calls = []

    def fake_track(rgb, depth, intr, gmap, init, cfg, settings, frame=None):
        calls.append((init.clone(), cfg.gn_renders, cfg.gn_rotation_first))
        pose = good if torch.equal(init, good) else bad
        return tracking.TrackingResult(world_to_cam=pose, iterations=1, renders=1, converged=True, final_loss=0.0,
                                       seconds=0.0, render=pose)  # the "render" carries the pose

    monkeypatch.setattr(slam.tracking, "track", fake_track)
    monkeypatch.setattr(slam.quality, "inlier_ratio", lambda r, d, tol: 0.9 if torch.equal(r, good) else 0.1)
    base = preset("cpu")
    cfg = dataclasses.replace(base, tracking=dataclasses.replace(base.tracking, recover=True))
    state = new_state(cfg)
    state.world_to_cams.append(good.double())
    intr = Intrinsics(fx=50.0, fy=50.0, cx=32.0, cy=24.0, width=64, height=48)
    res, inliers = slam._track(state, None, torch.ones(48, 64), intr, bad, cfg, 7)
    assert torch.equal(res.world_to_cam, good)
    assert inliers == 0.9  # the kept retry's, handed on to the quality record
    assert [c[1] for c in calls] == [cfg.tracking.gn_renders] + [2 * cfg.tracking.gn_renders] * 3
    # the starts: previous pose, the initial guess, the previous pose turning first
    assert [c[2] for c in calls] == [False, False, False, True]
    assert state.counts == {"tracking_retries": 1, "tracking_recoveries": 1}
    # off: the first result stands and nothing is retried
    calls.clear()
    off = dataclasses.replace(base, tracking=dataclasses.replace(base.tracking, recover=False))
    state = new_state(off)
    state.world_to_cams.append(good.double())
    res, inliers = slam._track(state, None, torch.ones(48, 64), intr, bad, off, 7)
    assert torch.equal(res.world_to_cam, bad) and inliers is None
    assert len(calls) == 1 and state.counts == {}


def test_recovery_also_follows_a_residual_jump(monkeypatch):
    """A frame whose depth inliers pass (0.6 against 0.5) but whose residual jumps past 4x the
    median of the frames before it is retried too (the fast-rotation room that lost track at 0.53
    inliers), and one without a jump is not."""
    good, bad = torch.eye(4), torch.eye(4)
    bad[1, 3] = 0.3
    loss = {"first": 0.1}

    def fake_track(rgb, depth, intr, gmap, init, cfg, settings, frame=None):
        pose = good if torch.equal(init, good) else bad
        return tracking.TrackingResult(world_to_cam=pose, iterations=1, renders=1, converged=True,
                                       final_loss=0.01 if pose is good else loss["first"], seconds=0.0, render=pose)

    monkeypatch.setattr(slam.tracking, "track", fake_track)
    monkeypatch.setattr(slam.quality, "inlier_ratio", lambda r, d, tol: 0.9 if torch.equal(r, good) else 0.6)
    cfg = preset("cpu")
    assert cfg.tracking.recover  # the default
    intr = Intrinsics(fx=50.0, fy=50.0, cx=32.0, cy=24.0, width=64, height=48)

    def run(first_loss):
        loss["first"] = first_loss
        state = new_state(cfg)
        state.world_to_cams.append(good.double())
        state.quality.extend(slam.quality.FrameQuality(i, i, 0.01, 0.9, 1, True, "") for i in range(5))
        return slam._track(state, None, torch.ones(48, 64), intr, bad, cfg, 7)[0], state

    res, state = run(0.1)  # 10x the median: retried, the previous pose's retry wins
    assert torch.equal(res.world_to_cam, good)
    assert state.counts == {"tracking_retries": 1, "tracking_recoveries": 1}
    res, state = run(0.03)  # 3x: no jump, not retried
    assert torch.equal(res.world_to_cam, bad) and state.counts == {}
