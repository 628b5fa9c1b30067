"""Tracking: both solvers recover a perturbed pose on a hand-built Gaussian scene.

The scene (tests/helpers/tracking_scene.py) is the inside of a room corner (back wall, left
wall, floor) covered by ~8k isotropic Gaussians with a smooth procedural texture, rendered at
64x48. The "observed" frame is the render at the true pose, so the true pose is the exact
minimiser of eq. 6 and tolerances can be tight (1 mm, 0.05 deg). Two details make the render a
smooth function of the pose, which the test needs: positions are jittered in 3D (exactly
coplanar, grid-aligned splats tie in depth and a tiny rotation flips their sort order, changing
pixels by up to 0.4), and the texture period (0.3-1 m) is long against the 4 cm spacing, so
neighbouring splats have similar colours.
"""

from __future__ import annotations

import math

import pytest
import torch

from gsffkit.engine.gaussians import GaussianMap
from gsffkit.engine.lie import se3_exp
from gsffkit.engine.tracking import TrackingConfig, initial_pose, track
from gsffkit.errors import EngineError
from tests.helpers.tracking_scene import (
    SETTINGS,
    K,
    backprojected_map,
    corner_scene,
    fit_depth,
    perturb,
    pose_error,
    true_pose,
)

pytest.importorskip("gsffkit.engine.render.backends")

@pytest.fixture(scope="module")
def scene():
    from gsffkit.engine.render.api import Camera, render

    gmap = corner_scene()
    T = true_pose()
    out = render(gmap.means, gmap.log_scales, gmap.opacity_logits, gmap.colors, Camera.from_intrinsics(K, T),
                 settings=SETTINGS)
    return gmap, T, out.rgb.detach(), out.depth.detach(), out.stats.get("backend")


def _cpu_backend() -> bool:
    from gsffkit.engine.render.backends import backend_available

    return backend_available("cpu", "cpu")[0]


# ----------------------------------------------------------------------------- initial pose


def _rz(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_constant_velocity_repeats_the_last_motion():
    T0 = torch.eye(4, dtype=torch.float64)
    T1 = torch.eye(4, dtype=torch.float64)
    T1[:3, :3] = _rz(10.0)
    T1[:3, 3] = torch.tensor([0.1, 0.0, 0.0])
    # motion = T1 T0^-1 = T1, so T2 = T1 T1: R = Rz(20), t = Rz(10) t1 + t1
    expected_t = [0.1 + 0.1 * math.cos(math.radians(10)), 0.1 * math.sin(math.radians(10)), 0.0]
    T2 = initial_pose([T0, T1], TrackingConfig(init="constant_velocity"))
    assert torch.allclose(T2[:3, :3], _rz(20.0), atol=1e-12)
    assert torch.allclose(T2[:3, 3], torch.tensor(expected_t, dtype=torch.float64), atol=1e-12)
    assert T2.dtype == torch.float64
    # only the last two poses matter; a stacked [K, 4, 4] history works too (the SLAM loop's)
    assert torch.allclose(initial_pose([T1, T0, T1]), T2, atol=1e-12)
    assert torch.allclose(initial_pose(torch.stack([T0, T1])), T2, atol=1e-12)


def test_previous_and_single_pose_init_return_the_last_pose():
    T0, T1 = torch.eye(4), perturb(torch.eye(4), 0.1, 5.0)
    assert torch.equal(initial_pose([T0, T1], TrackingConfig(init="previous")), T1)
    assert torch.equal(initial_pose([T1]), T1)


def test_initial_pose_without_history_raises():
    with pytest.raises(EngineError, match="param=prev_world_to_cams"):
        initial_pose([])
    with pytest.raises(EngineError, match="param=prev_world_to_cams"):
        initial_pose([torch.eye(3), torch.eye(3)])


# ----------------------------------------------------------------------------- gn


@pytest.mark.parametrize("seed", [0, 1])
def test_gn_recovers_perturbed_pose(scene, seed):
    gmap, T, rgb, depth, _ = scene
    T0 = perturb(T, 0.02, 1.0, seed)
    assert pose_error(T0, T)[0] == pytest.approx(0.02, rel=1e-3)
    res = track(rgb, depth, K, gmap, T0, TrackingConfig(solver="gn"), SETTINGS)
    err_t, err_r = pose_error(res.world_to_cam, T)
    assert err_t < 1e-3 and err_r < 0.05, (err_t, err_r)
    assert res.renders <= TrackingConfig().gn_renders
    # convergence of the pose solver alone: the exposure re-matched at every render moves by
    # ~0.2 % between the last two here, which can keep the final step just over converge_eps
    fixed = track(rgb, depth, K, gmap, T0, TrackingConfig(solver="gn", gn_exposure=False), SETTINGS)
    assert fixed.converged and pose_error(fixed.world_to_cam, T)[0] < 1e-3
    assert res.loss_history[-1] < 0.1 * res.loss_history[0]
    assert res.final_loss == res.loss_history[-1]
    assert res.world_to_cam.dtype == gmap.means.dtype and not res.world_to_cam.requires_grad
    assert res.render is not None and res.render.visible.any()


def test_gn_rotation_only_level_keeps_the_camera_centre(scene):
    """The rotation-only solve (gn_rotation_first's first pass) turns the camera about its
    centre: after a level from a 2 deg / 1 cm start the centre has not moved (1e-9 m) while the
    full solve moves it; and a start off by a pure 3 deg turn is tracked back with it as
    closely as without it."""
    from gsffkit.engine.tracking import gn

    gmap, T, rgb, depth, _ = scene
    start = perturb(T, 0.01, 2.0, 7)
    levels, cfg = _gn_levels_at(scene, start, use_color=True)
    eye = torch.eye(4, dtype=torch.float64)
    M_rot, _ = gn._gn_level(levels[0], eye, cfg, rotation_only=True)
    M_full, _ = gn._gn_level(levels[0], eye, cfg)
    centre = lambda W: -(W[:3, :3].T @ W[:3, 3])  # noqa: E731 (camera centre of a world_to_cam)
    S = start.double()
    assert torch.allclose(centre(M_rot @ S), centre(S), atol=1e-9)
    assert not torch.allclose(M_rot[:3, :3], torch.eye(3, dtype=torch.float64), atol=1e-6)
    assert float((centre(M_full @ S) - centre(S)).norm()) > 1e-4
    turned = T.clone()
    c = centre(T.double()).to(T.dtype)
    turned[:3, :3] = _rz(3.0).to(T.dtype) @ T[:3, :3]
    turned[:3, 3] = -turned[:3, :3] @ c  # the same centre, turned 3 deg
    for first in (False, True):
        res = track(rgb, depth, K, gmap, turned, TrackingConfig(solver="gn", gn_rotation_first=first), SETTINGS)
        err_t, err_r = pose_error(res.world_to_cam, T)
        assert err_t < 1e-3 and err_r < 0.05, (first, err_t, err_r)


def test_gn_at_the_true_pose_converges_after_one_render(scene):
    gmap, T, rgb, depth, _ = scene
    res = track(rgb, depth, K, gmap, T, TrackingConfig(solver="gn"), SETTINGS)
    assert res.converged and res.renders == 1
    assert pose_error(res.world_to_cam, T)[0] < 1e-4
    assert res.final_loss == pytest.approx(0.0, abs=1e-6)


def test_gn_is_deterministic(scene):
    gmap, T, rgb, depth, _ = scene
    T0 = perturb(T, 0.02, 1.0, 3)
    a = track(rgb, depth, K, gmap, T0, TrackingConfig(solver="gn"), SETTINGS)
    b = track(rgb.numpy(), depth.numpy(), K, gmap, T0, TrackingConfig(solver="gn"), SETTINGS)  # NumPy input too
    assert torch.equal(a.world_to_cam, b.world_to_cam)
    assert a.loss_history == b.loss_history


def _gn_levels_at(scene, T_render, use_color: bool, noise_power: float = 0.0):
    from gsffkit.engine.losses import edge_mask
    from gsffkit.engine.render.api import Camera, render
    from gsffkit.engine.tracking import gn

    gmap, T, rgb, depth, _ = scene
    cfg = TrackingConfig(solver="gn", gn_use_color=use_color, gn_min_width=8,  # all 3 levels at 64x48
                         gn_depth_noise_power=noise_power)
    out = render(gmap.means, gmap.log_scales, gmap.opacity_logits, gmap.colors,
                 Camera.from_intrinsics(K, T_render), settings=SETTINGS)
    edge = edge_mask(rgb, cfg.edge_threshold, cfg.edge_mode, cfg.edge_block_grid) if cfg.use_edge_mask else None
    obs = gn._obs_levels(rgb, depth, edge, K, cfg)
    return gn._build_levels(obs, out, cfg), cfg


@pytest.mark.parametrize("use_color,noise_power", [(False, 0.0), (True, 0.0), (False, 2.0)])
def test_gn_native_normal_equations_match_torch(scene, use_color, noise_power):
    """The compiled kernel against the torch reference on every pyramid level, at the identity
    and at a 1 cm / 0.5 deg motion: A^T A within 1e-5 of its largest entry (float32 rows in
    both, summed in a different order; measured <= 3e-8), the same valid-row count; with and
    without the depth-noise whitening of the point-to-plane rows."""
    if not _cpu_backend():
        pytest.skip("compiled cpu extension not available")
    from gsffkit.engine.tracking import gn

    gmap, T, rgb, depth, _ = scene
    levels, cfg = _gn_levels_at(scene, perturb(T, 0.01, 0.5, 5), use_color, noise_power)
    assert len(levels) == 3
    for lv in levels:
        nl = gn._native_level(lv, cfg)
        assert nl is not None and nl.params.color == use_color
        for M in (torch.eye(4, dtype=torch.float64), se3_exp(torch.tensor([0.01, -0.004, 0.006, 0.004, -0.006, 0.002],
                                                                          dtype=torch.float64))):
            ref, n_ref = gn._normal_equations_torch(lv, M, cfg)
            got, n_got = gn._normal_equations_native(nl, M)
            assert n_got == n_ref and n_ref > 20
            scale = float(ref.abs().max())
            torch.testing.assert_close(got, ref, atol=1e-5 * scale, rtol=0)
            assert torch.equal(got, got.T)


@pytest.mark.parametrize("dilate,rel_jump", [(1, 0.05), (0, 0.02), (2, 0.0)])
def test_gn_native_model_geometry_matches_torch(scene, dilate, rel_jump):
    """Vertex map, normals and masks of every model level from the compiled pass against the
    torch reference, on a render with depth edges (the corner's walls and the image border):
    masks equal, vertices bit for bit (measured), normals to float32 rounding."""
    if not _cpu_backend():
        pytest.skip("compiled cpu extension not available")
    import dataclasses

    from gsffkit.engine.tracking import gn

    gmap, T, rgb, depth, _ = scene
    cfg = dataclasses.replace(TrackingConfig(solver="gn"), gn_edge_dilate=dilate, gn_depth_edge=rel_jump)
    ext = gn._extension(depth, cfg)
    assert ext is not None
    ol = gn._obs_levels(rgb, depth, None, K, cfg)[0]
    mz = torch.where(depth > 1.2, depth, torch.zeros_like(depth))  # a hole: invalid pixels inside
    valid = mz > 0
    ref = gn._model_geometry_torch(mz, valid, ol, cfg)
    got = gn._model_geometry_native(ext, mz, valid, ol, cfg)
    assert torch.equal(got[2], ref[2]) and torch.equal(got[3], ref[3])
    assert 0 < int(ref[2].sum()) < int(ref[3].sum()) < int(valid.sum()) or rel_jump == 0.0
    torch.testing.assert_close(got[0], ref[0], atol=1e-6, rtol=0)
    torch.testing.assert_close(got[1], ref[1], atol=1e-6, rtol=0)  # measured 1.2e-7


def test_gn_native_and_torch_paths_track_to_the_same_pose(scene):
    if not _cpu_backend():
        pytest.skip("compiled cpu extension not available")
    gmap, T, rgb, depth, _ = scene
    T0 = perturb(T, 0.02, 1.0, 4)
    a = track(rgb, depth, K, gmap, T0, TrackingConfig(solver="gn"), SETTINGS)
    b = track(rgb, depth, K, gmap, T0, TrackingConfig(solver="gn", gn_native=False), SETTINGS)
    dt_, dr = pose_error(a.world_to_cam, b.world_to_cam)
    assert dt_ < 1e-5 and dr < 1e-3, (dt_, dr)
    assert a.renders == b.renders


@pytest.mark.parametrize("solver", ["gn", "adam"])
def test_solvers_render_per_gaussian_outputs_once_when_they_are_not_free(scene, solver, monkeypatch):
    """With a backend whose visibility costs an extra pass (gsplat), the iterations skip it and
    one no-grad render at the returned render's pose supplies it: same pose, same visibility."""
    if solver == "adam" and not _cpu_backend():
        pytest.skip("100 Adam steps need the compiled cpu backend")
    from gsffkit.engine.tracking import adam, gn

    gmap, T, rgb, depth, _ = scene
    T0 = perturb(T, 0.01, 0.5, 6)
    cfg = TrackingConfig(solver=solver, iters=8)
    ref = track(rgb, depth, K, gmap, T0, cfg, SETTINGS)
    monkeypatch.setattr(adam if solver == "adam" else gn, "per_gaussian_is_free", lambda settings, device: False)
    res = track(rgb, depth, K, gmap, T0, cfg, SETTINGS)
    assert torch.equal(res.world_to_cam, ref.world_to_cam)
    assert torch.equal(res.render.visible, ref.render.visible) and torch.equal(res.render.touched, ref.render.touched)
    assert torch.equal(res.render.rgb, ref.render.rgb)
    assert res.renders == ref.renders + 1 == len(res.loss_history) + 1


# ----------------------------------------------------------------------------- adam


def test_adam_recovers_perturbed_pose(scene):
    if not _cpu_backend():
        pytest.skip("100 Adam steps need the compiled cpu backend (torch backend: ~150 s)")
    gmap, T, rgb, depth, _ = scene
    T0 = perturb(T, 0.02, 1.0, 0)
    res = track(rgb, depth, K, gmap, T0, TrackingConfig(solver="adam"), SETTINGS)
    err_t, err_r = pose_error(res.world_to_cam, T)
    assert err_t < 1e-3 and err_r < 0.05, (err_t, err_r)
    assert res.renders == res.iterations == len(res.loss_history) <= 100
    assert min(res.loss_history[-10:]) < 0.1 * res.loss_history[0]


def test_adam_steps_decrease_the_loss_and_report_no_convergence(scene):
    gmap, T, rgb, depth, _ = scene
    T0 = perturb(T, 0.02, 1.0, 0)
    res = track(rgb, depth, K, gmap, T0, TrackingConfig(solver="adam", iters=6), SETTINGS)
    assert res.renders == res.iterations == 6 and not res.converged
    assert res.loss_history[-1] < res.loss_history[0]
    assert pose_error(res.world_to_cam, T)[0] < pose_error(T0, T)[0]
    # the returned pose is one Adam step past the last render
    assert not torch.equal(res.world_to_cam, res.render_world_to_cam)


def test_adam_stops_when_the_update_is_below_converge_eps(scene):
    gmap, T, rgb, depth, _ = scene
    res = track(rgb, depth, K, gmap, perturb(T, 0.02, 1.0, 0),
                TrackingConfig(solver="adam", converge_eps=1.0), SETTINGS)
    assert res.converged and res.renders == 1


# ----------------------------------------------------------------------------- failures


def test_no_valid_pixels_raise_engine_error_naming_frame_and_param(scene):
    gmap, T, rgb, depth, _ = scene
    for solver in ("gn", "adam"):
        with pytest.raises(EngineError, match=r"frame=5, param=alpha_mask"):
            track(rgb, torch.zeros_like(depth), K, gmap, T, TrackingConfig(solver=solver), SETTINGS, frame=5)
    away = T.clone()
    away[:3, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))  # looking away from the corner
    with pytest.raises(EngineError, match="no valid pixel"):
        track(rgb, depth, K, gmap, away, TrackingConfig(solver="gn"), SETTINGS, frame=5)


def test_bad_inputs_raise_engine_error(scene):
    gmap, T, rgb, depth, _ = scene
    with pytest.raises(EngineError, match="frame=2, param=rgb"):
        track(rgb[:-1], depth, K, gmap, T, frame=2)
    with pytest.raises(EngineError, match="param=depth"):
        track(rgb, depth[:, :-1], K, gmap, T)
    with pytest.raises(EngineError, match="param=init_world_to_cam"):
        track(rgb, depth, K, gmap, torch.full((4, 4), float("nan")))
    with pytest.raises(EngineError, match="param=gmap"):
        track(rgb, depth, K, GaussianMap.empty(0), T)
    with pytest.raises(EngineError, match="param=solver"):
        track(rgb, depth, K, gmap, T, TrackingConfig(solver="lm"))


# ----------------------------------------------------------------------------- synthetic room


def test_synthetic_room_frame_pair():
    synthetic = pytest.importorskip("gsffkit.io.synthetic")
    pytest.importorskip("open3d")
    src = synthetic.open_synthetic("room", width=80, height=60, num_frames=4)
    f0, f3 = src[0], src[3]
    gmap = fit_depth(backprojected_map(f0), f0)
    T0 = torch.linalg.inv(torch.from_numpy(f0.cam_to_world)).float()
    T3 = torch.linalg.inv(torch.from_numpy(f3.cam_to_world)).float()
    e0 = pose_error(T0, T3)
    assert e0[0] > 0.03  # ~4 cm and ~1.5 deg of motion between the frames
    res = track(f3.rgb, f3.depth, f3.intrinsics, gmap, T0, TrackingConfig(solver="gn", gn_use_color=False),
                SETTINGS, frame=3)
    err_t, err_r = pose_error(res.world_to_cam, T3)
    # Measured 3.0 mm / 0.09 deg (depth-only gn; the raw map's colours are biased the same way
    # as its depth, and the default colour+depth gn reaches 5.8 mm / 0.44 deg).
    assert err_t < 4.5e-3 and err_r < 0.15, (err_t, err_r)
    res_c = track(f3.rgb, f3.depth, f3.intrinsics, gmap, T0, TrackingConfig(solver="gn"), SETTINGS, frame=3)
    assert pose_error(res_c.world_to_cam, T3)[0] < 0.3 * e0[0]


def test_depth_noise_scale_follows_the_power_law():
    """1 / (z / gn_depth_ref)^p by hand: 1 at the reference depth, 1/2 and 1/4 at twice it for
    p = 1 and 2; no scales at all (None) for p = 0."""
    from gsffkit.engine.tracking import gn

    pts = torch.tensor([[0.0, 0.0, 1.5], [0.1, 0.0, 3.0], [0.0, 0.2, 0.75]])
    assert gn._depth_inv_scale(pts, TrackingConfig(gn_depth_noise_power=0.0)) is None
    for p, want in ((1.0, [1.0, 0.5, 2.0]), (2.0, [1.0, 0.25, 4.0])):
        got = gn._depth_inv_scale(pts, TrackingConfig(gn_depth_noise_power=p, gn_depth_ref=1.5))
        torch.testing.assert_close(got, torch.tensor(want), rtol=1e-6, atol=0)



@pytest.mark.parametrize("normalised", [False, True])
def test_gn_normalised_depth_reads_the_surface_of_a_translucent_map(scene, normalised):
    """A map rendered at alpha ~0.99, observed with the depth of its surface (rendered depth /
    alpha): read as depth / alpha (``normalised_depth``, as mapping fits it then) the true pose
    is where the tracker stays; read un-normalised (eq. 6), the map looks 1 % nearer than the
    observation and the tracker moves the camera (by 3-4 cm here)."""
    from gsffkit.engine.render.api import Camera, render

    gmap, T, rgb, _, _ = scene
    thin = GaussianMap(means=gmap.means, log_scales=gmap.log_scales,
                       opacity_logits=torch.full_like(gmap.opacity_logits, 0.5), colors=gmap.colors,
                       features=gmap.features, created_at=gmap.created_at)
    out = render(thin.means, thin.log_scales, thin.opacity_logits, thin.colors, Camera.from_intrinsics(K, T),
                 settings=SETTINGS)
    a = out.alpha.detach()
    inner = a > 0.95
    assert 0.95 < float(a[inner].median()) < 0.995 and float(inner.float().mean()) > 0.8
    surface = torch.where(inner, out.depth.detach() / a.clamp_min(1e-6), torch.zeros_like(a))
    cfg = TrackingConfig(solver="gn", gn_use_color=False, normalised_depth=normalised)
    res = track(out.rgb.detach(), surface, K, thin, T, cfg, SETTINGS)
    err_t = pose_error(res.world_to_cam, T)[0]
    if normalised:
        assert err_t < 2e-4, err_t
    else:
        assert err_t > 5e-3, err_t
