"""The SLAM loop end to end on the tiny synthetic room (80x60, 15 frames)."""

from __future__ import annotations

import numpy as np
import pytest

from gsffkit.config import apply_overrides
from gsffkit.engine.config import PRESETS, SlamConfig, preset
from gsffkit.engine.slam import FrameTracked, KeyframeAdded, MapUpdated, run_slam
from gsffkit.errors import ConfigError, EngineError
from gsffkit.eval.trajectory_metrics import ate
from gsffkit.geometry import invert_se3
from gsffkit.priors import build_priors
from tests.helpers.slam_config import tiny_config


@pytest.fixture(scope="module")
def room():
    from gsffkit.io.synthetic import open_synthetic

    src = open_synthetic("room", width=80, height=60, num_frames=15)
    frames = [src[i] for i in range(len(src))]
    return src, frames


@pytest.fixture(scope="module")
def first_run(room):
    src, frames = room
    events = []
    res = run_slam([f.observation() for f in frames], build_priors("gt", src), tiny_config(), callback=events.append)
    return res, events


def test_presets_resolve():
    for name in PRESETS:
        cfg = preset(name)
        assert isinstance(cfg, SlamConfig)
    assert preset("paper").keyframes.overlap_tau == 0.95 and preset("speedup").keyframes.overlap_tau == 0.8
    assert preset("paper").mapping.rho_pc == 1 / 16 and preset("speedup").mapping.rho_pc == 1 / 64
    assert preset("paper").feature_dim == 128 and preset("paper").tracking.solver == "adam"
    assert preset("paper").tracking.iters == 100 and preset("paper").mapping.iterations == 150
    with pytest.raises(ConfigError, match="unknown preset"):
        preset("fast")


def test_loop_tracks_the_room_below_1cm(room, first_run):
    _, frames = room
    res, _ = first_run
    gt = np.stack([f.cam_to_world for f in frames])
    est = np.stack([invert_se3(T) for T in res.world_to_cam])
    np.testing.assert_allclose(res.world_to_cam[0], np.eye(4))  # the world is the first camera
    a = ate(est, gt)
    assert a.value_cm < 1.0, a.value_cm
    assert res.frame_indices == tuple(range(15))
    assert res.keyframe_indices[0] == 0 and len(res.keyframe_indices) >= 2
    assert len(res.gmap) > 0 and res.gmap.feature_dim == 16 and res.num_classes == 16
    assert {"tracking", "mapping", "features", "total"} <= set(res.timings)


def test_events_report_progress(first_run):
    res, events = first_run
    tracked = [e for e in events if isinstance(e, FrameTracked)]
    assert [e.position for e in tracked] == list(range(15))
    assert tracked[-1].num_gaussians == len(res.gmap) and tracked[-1].num_keyframes == len(res.keyframe_indices)
    assert [e.index for e in events if isinstance(e, KeyframeAdded)] == list(res.keyframe_indices)
    assert len([e for e in events if isinstance(e, MapUpdated)]) == len(res.keyframe_indices)


def test_semantics_are_learned(room, first_run):
    from gsffkit.engine import features, mapping

    _, frames = room
    res, _ = first_run
    f = frames[0]
    import torch

    out = mapping.render_map(res.gmap, f.intrinsics, torch.as_tensor(res.world_to_cam[0], dtype=torch.float32),
                             tiny_config().render, render_features=True)
    pred = features.decode_labels(out.features, res.num_classes).numpy()
    valid = f.labels > 0
    assert (pred[valid] == f.labels[valid]).mean() > 0.8


def test_two_runs_are_bit_identical(room, first_run):
    src, frames = room
    res, _ = first_run
    again = run_slam([f.observation() for f in frames], build_priors("gt", src), tiny_config())
    assert np.array_equal(res.world_to_cam, again.world_to_cam)
    assert res.keyframe_indices == again.keyframe_indices
    for k, v in res.gmap.tensors().items():
        assert np.array_equal(v.numpy(), getattr(again.gmap, k).numpy()), k


SHORT = {"tracking.iters": 20, "mapping.first_iterations": 40, "mapping.iterations": 8,
         "features.iterations": 4, "keyframes.max_interval": 2}


def _short_run(room, backend="cpu", device="cpu"):
    """The first 6 frames with ``backend`` on ``device``: (result, ATE cm)."""
    src, frames = room
    obs, priors = [f.observation() for f in frames[:6]], build_priors("gt", src)
    res = run_slam(obs, priors, tiny_config(**SHORT, **{"render.backend": backend}), device=device)
    gt = np.stack([f.cam_to_world for f in frames[:6]])
    return res, ate(np.stack([invert_se3(T) for T in res.world_to_cam]), gt).value_cm


@pytest.fixture(scope="module")
def short_ref(room):
    """_short_run with the cpu backend on CPU: the reference of the backend / device runs."""
    return _short_run(room)


def _short_runs(room, short_ref, backend, device="cpu"):
    """(reference, result, [ATE cm of each]) for ``backend`` on ``device``."""
    (ref, ref_err), (res, err) = short_ref, _short_run(room, backend, device)
    return ref, res, [ref_err, err]


def test_loop_runs_through_gsplats_front_end(room, short_ref, gsplat_on_cpu):
    """render.backend=gsplat, as on a GPU (per-Gaussian outputs only where the loop asks for
    them, features in a pass of their own), through gsplat's rasterization() on CPU
    (tests/helpers/gsplat_cpu.py): the same map and trajectory as the cpu backend up to the
    differences of gsplat's rules (its alpha clamp and no 3-sigma cut: 0.83 against 0.86 cm
    of ATE when written)."""
    ref, res, errs = _short_runs(room, short_ref, "gsplat")
    assert res.keyframe_indices == ref.keyframe_indices and len(res.keyframe_indices) >= 3
    assert abs(errs[1] - errs[0]) < 0.2 and errs[1] < 2.0, errs
    assert abs(len(res.gmap) - len(ref.gmap)) <= 0.02 * len(ref.gmap)
    assert res.counts["feature_renders"] == ref.counts["feature_renders"] > 0


@pytest.mark.gpu
@pytest.mark.parametrize("backend", ["torch", "auto"])  # auto: gsplat where it imports
def test_loop_on_cuda_matches_cpu(room, short_ref, backend):
    """The loop with the map and images on CUDA (device handling end to end), against the
    cpu backend's run on CPU."""
    ref, res, errs = _short_runs(room, short_ref, backend, device="cuda")
    assert res.gmap.means.device.type == "cuda"
    assert len(res.keyframe_indices) >= 3
    assert abs(errs[1] - errs[0]) < 0.3 and errs[1] < 2.0, errs
    assert abs(len(res.gmap) - len(ref.gmap)) <= 0.05 * len(ref.gmap)


def test_no_priors_skips_feature_pass(room):
    src, frames = room
    res = run_slam([f.observation() for f in frames[:3]], build_priors("none", src), tiny_config())
    assert res.num_classes == 0 and "features" not in res.timings
    assert float(res.gmap.features.abs().sum()) == 0.0


def test_too_many_classes_for_feature_dim(room):
    src, frames = room
    with pytest.raises(EngineError, match="feature_dim"):
        run_slam([f.observation() for f in frames[:2]], build_priors("gt", src), tiny_config(feature_dim=8))


def test_mismatched_intrinsics_is_an_error(room):
    import dataclasses

    src, frames = room
    obs = frames[0].observation()
    bad = dataclasses.replace(obs, intrinsics=obs.intrinsics.resized(40, 30))
    with pytest.raises(EngineError, match="intrinsics"):
        run_slam([bad], None, tiny_config())


def test_tracking_downscale_images_hand_computed():
    import torch

    from gsffkit.engine.slam import downscale_images
    from gsffkit.structures import Intrinsics

    rgb = torch.arange(4 * 6 * 3, dtype=torch.float32).reshape(4, 6, 3)
    depth = torch.full((4, 6), 2.0)
    depth[0, 0] = 0.0  # one invalid pixel invalidates its block only
    r, d, intr = downscale_images(rgb, depth, Intrinsics(10.0, 12.0, 3.0, 2.0, 6, 4), 2)
    torch.testing.assert_close(r[0, 0], rgb[:2, :2].reshape(-1, 3).mean(0))
    assert d.tolist() == [[0.0, 2.0, 2.0], [2.0, 2.0, 2.0]]
    # pixel centres stay consistent: coarse (u + 0.5) / fx' == fine (2u + 1) / fx
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height) == (5.0, 6.0, 1.5, 1.0, 3, 2)


def test_refined_keyframe_moves_the_frames_it_references():
    """A keyframe's refined pose carries the frames tracked after it (up to the next keyframe)
    along, keeping their pose relative to it; earlier and later frames stay put."""
    import torch

    from gsffkit.engine.keyframes import Keyframe
    from gsffkit.engine.lie import se3_exp
    from gsffkit.engine.slam import _move_keyframe, new_state

    cfg = tiny_config()
    state = new_state(cfg)
    poses = [se3_exp(torch.tensor([0.01 * i, 0.0, 0.002 * i, 0.0, 0.01 * i, 0.0], dtype=torch.float64))
             for i in range(7)]
    state.world_to_cams = [p.clone() for p in poses]
    for pos in (0, 2, 5):  # keyframes at frame positions 0, 2 and 5
        state.keyframes.add(Keyframe(pos, pos, poses[pos].clone(), torch.zeros(0, dtype=torch.bool)), cfg.keyframes)
    moved = se3_exp(torch.tensor([0.003, -0.002, 0.001, 0.004, 0.0, -0.002], dtype=torch.float64)) @ poses[2]
    _move_keyframe(state, 1, moved)
    assert torch.equal(state.keyframes.keyframes[1].world_to_cam, moved)
    torch.testing.assert_close(state.world_to_cams[2], moved, rtol=0, atol=1e-12)
    for f in (3, 4):  # frames referenced by keyframe 1: relative pose preserved
        rel_before = poses[f] @ torch.linalg.inv(poses[2])
        rel_after = state.world_to_cams[f] @ torch.linalg.inv(moved)
        torch.testing.assert_close(rel_after, rel_before, rtol=0, atol=1e-12)
    for f in (0, 1, 5, 6):  # before it, and from the next keyframe on
        assert torch.equal(state.world_to_cams[f], poses[f])


def test_settled_gaussians_are_those_of_old_keyframes_outside_the_window():
    """Keyframes at frames 0, 10, ..., 50 with a window of the newest two: a Gaussian is
    settled when its keyframe left the window and, with an age, is that many frames old."""
    import torch

    from gsffkit.engine.gaussians import GaussianMap
    from gsffkit.engine.keyframes import Keyframe
    from gsffkit.engine.slam import _settled, new_state

    cfg = tiny_config()
    state = new_state(cfg)
    for k in range(6):
        state.keyframes.add(Keyframe(10 * k, 10 * k, torch.eye(4, dtype=torch.float64),
                                     torch.zeros(0, dtype=torch.bool)), cfg.keyframes)
    state.keyframes.window = [5, 4]
    created = torch.tensor([0, 1, 2, 3, 4, 5, 5, 0])
    state.gmap = GaussianMap(torch.zeros(8, 3), torch.zeros(8), torch.zeros(8), torch.zeros(8, 3),
                             torch.zeros(8, 0), created)
    assert _settled(state, 50, 0).tolist() == [True, True, True, True, False, False, False, True]
    assert _settled(state, 50, 25).tolist() == [True, True, True, False, False, False, False, True]


def test_interpolated_correction_blends_between_the_neighbouring_keyframes():
    """pose_correction="interpolate": a frame between two keyframes gets the part of the moved
    keyframe's correction given by its position (a hand-computed fraction: 1/2 before it, 2/3
    and 1/3 after it); the keyframe takes its refined pose and the other keyframes stay put."""
    import torch

    from gsffkit.engine.keyframes import Keyframe
    from gsffkit.engine.lie import se3_exp, se3_log
    from gsffkit.engine.slam import _move_keyframe, new_state

    cfg = tiny_config()
    state = new_state(cfg)
    poses = [se3_exp(torch.tensor([0.01 * i, 0.0, 0.002 * i, 0.0, 0.01 * i, 0.0], dtype=torch.float64))
             for i in range(7)]
    state.world_to_cams = [p.clone() for p in poses]
    for pos in (0, 2, 5):
        state.keyframes.add(Keyframe(pos, pos, poses[pos].clone(), torch.zeros(0, dtype=torch.bool)), cfg.keyframes)
    moved = se3_exp(torch.tensor([0.003, -0.002, 0.001, 0.004, 0.0, -0.002], dtype=torch.float64)) @ poses[2]
    xi = se3_log(torch.linalg.inv(poses[2]) @ moved)
    _move_keyframe(state, 1, moved, "interpolate")
    torch.testing.assert_close(state.world_to_cams[2], moved, rtol=0, atol=1e-12)
    for f, frac in ((1, 0.5), (3, 2 / 3), (4, 1 / 3)):
        torch.testing.assert_close(state.world_to_cams[f], poses[f] @ se3_exp(frac * xi), rtol=0, atol=1e-12)
    for f in (0, 5, 6):
        assert torch.equal(state.world_to_cams[f], poses[f])


def test_unregistered_colour_tracks_on_depth_alone_unless_overridden():
    import dataclasses

    from gsffkit.engine.config import adapt_to_sequence
    from gsffkit.structures import Intrinsics, SequenceInfo

    info = SequenceInfo("7scenes", "redkitchen", 3, Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480), True, False,
                        1000.0, rgb_depth_registered=False)
    cfg = preset("cpu")
    assert adapt_to_sequence(cfg, info).tracking.lambda_t == 0.0
    assert adapt_to_sequence(cfg, dataclasses.replace(info, rgb_depth_registered=True)) == cfg
    user = apply_overrides(cfg, ["tracking.lambda_t=0.3"])
    assert adapt_to_sequence(user, info, ["tracking.lambda_t=0.3"]).tracking.lambda_t == 0.3


def test_depth_without_range_noise_normalises_rendered_depth_unless_overridden():
    """Rendered or constant-noise depth turns on the alpha-normalised depth in mapping and
    tracking together; Kinect-like (quadratic) and unknown depth leave both off; a --set of
    one component's key wins for that component only."""
    import dataclasses

    from gsffkit.engine.config import adapt_to_sequence
    from gsffkit.structures import Intrinsics, SequenceInfo

    info = SequenceInfo("replica", "office0", 3, Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680), True, False,
                        6553.5, depth_noise="none")
    for p in ("cpu", "paper"):
        cfg = preset(p)
        assert not cfg.mapping.normalised_depth and not cfg.tracking.normalised_depth
        for kind in ("none", "constant"):
            out = adapt_to_sequence(cfg, dataclasses.replace(info, depth_noise=kind))
            assert out.mapping.normalised_depth and out.tracking.normalised_depth
            assert out == dataclasses.replace(cfg, mapping=dataclasses.replace(cfg.mapping, normalised_depth=True),
                                              tracking=dataclasses.replace(cfg.tracking, normalised_depth=True))
        for kind in ("quadratic", "unknown"):
            out = adapt_to_sequence(cfg, dataclasses.replace(info, depth_noise=kind))
            assert not out.mapping.normalised_depth and not out.tracking.normalised_depth
    user = apply_overrides(preset("cpu"), ["tracking.normalised_depth=false"])
    out = adapt_to_sequence(user, info, ["tracking.normalised_depth=false"])
    assert out.mapping.normalised_depth and not out.tracking.normalised_depth


def test_quadratic_depth_noise_weights_far_depth_less_unless_overridden():
    """Depth from a structured-light sensor (the reader says "quadratic") turns on the depth-
    noise scale of the gn tracker (power 1); exact, constant or unknown depth leaves it off; a
    --set of the key wins."""
    import dataclasses

    from gsffkit.engine.config import adapt_to_sequence
    from gsffkit.structures import Intrinsics, SequenceInfo

    info = SequenceInfo("tum", "fr1_rpy", 3, Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480), True, False,
                        5000.0, depth_noise="quadratic")
    cfg = preset("cpu")
    assert cfg.tracking.gn_depth_noise_power == 0.0
    assert adapt_to_sequence(cfg, info).tracking.gn_depth_noise_power == 1.0
    for kind in ("none", "constant", "unknown"):
        assert adapt_to_sequence(cfg, dataclasses.replace(info, depth_noise=kind)).tracking.gn_depth_noise_power == 0.0
    assert adapt_to_sequence(preset("paper"), info) == preset("paper")  # a gn-only knob; paper tracks with adam
    user = apply_overrides(cfg, ["tracking.gn_depth_noise_power=0"])
    assert adapt_to_sequence(user, info, ["tracking.gn_depth_noise_power=0"]).tracking.gn_depth_noise_power == 0.0
