"""Map growth, the global scale regulariser, window optimisation and pruning."""

from __future__ import annotations

import math

import pytest
import torch

from gsffkit.engine import mapping
from gsffkit.engine.gaussians import GaussianMap
from gsffkit.engine.mapping import MappingConfig, View
from gsffkit.engine.render import RenderSettings
from gsffkit.errors import EngineError
from gsffkit.structures import Intrinsics

INTR = Intrinsics(40.0, 40.0, 16.0, 12.0, 32, 24)
SETTINGS = RenderSettings()  # auto: the compiled cpu backend when it builds


def plane(depth: float = 2.0) -> tuple[torch.Tensor, torch.Tensor]:
    H, W = INTR.height, INTR.width
    u = torch.arange(W, dtype=torch.float32)[None, :].expand(H, W) / W
    v = torch.arange(H, dtype=torch.float32)[:, None].expand(H, W) / H
    rgb = torch.stack([u, v, 0.5 * torch.ones_like(u)], -1)
    return rgb, torch.full((H, W), depth)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_growth_on_empty_map_backprojects_pixels():
    rgb, depth = plane(2.0)
    depth[0, 0] = 0.0  # invalid pixel: never grown
    cfg = MappingConfig(rho_pc=1.0)
    gmap, n = mapping.grow(GaussianMap.empty(4), rgb, depth, INTR, torch.eye(4), None, cfg, gen(), 0)
    assert n == INTR.width * INTR.height - 1 == len(gmap)
    # pixel (u=5, v=3) -> flat index 3 * 32 + 5 - 1 (pixel 0 skipped)
    i = 3 * 32 + 5 - 1
    expected = torch.tensor([(5.5 - 16.0) / 40.0 * 2.0, (3.5 - 12.0) / 40.0 * 2.0, 2.0])
    torch.testing.assert_close(gmap.means[i], expected)
    torch.testing.assert_close(gmap.colors[i], rgb[3, 5])
    assert float(gmap.log_scales[i].exp()) == pytest.approx(2.0 / 40.0)  # footprint z/f, rho 1
    assert torch.all(gmap.features == 0) and gmap.feature_dim == 4
    assert torch.all(gmap.opacity_logits == 0) and torch.all(gmap.created_at == 0)


def test_growth_respects_camera_pose():
    rgb, depth = plane(1.0)
    w2c = torch.eye(4)
    w2c[:3, 3] = torch.tensor([0.0, 0.0, -1.0])  # camera centre at z = +1 in the world
    gmap, _ = mapping.grow(GaussianMap.empty(0), rgb, depth, INTR, w2c, None, MappingConfig(rho_pc=1.0), gen(), 0)
    torch.testing.assert_close(gmap.means[:, 2], torch.full((len(gmap),), 2.0))


def test_downsampling_keeps_floor_n_rho_and_is_seeded():
    n = 1000
    a = mapping.random_subsample(n, 1 / 16, gen(1))
    b = mapping.random_subsample(n, 1 / 16, gen(1))
    c = mapping.random_subsample(n, 1 / 16, gen(2))
    assert len(a) == math.floor(n / 16) and torch.equal(a, b) and not torch.equal(a, c)
    assert len(set(a.tolist())) == len(a)
    o1 = mapping.random_subsample(n, 1 / 16, gen(1), "open3d")
    o2 = mapping.random_subsample(n, 1 / 16, gen(1), "open3d")
    assert len(o1) == len(a) and torch.equal(o1, o2) and len(set(o1.tolist())) == len(o1)


def test_second_growth_on_same_frame_adds_almost_nothing():
    rgb, depth = plane(2.0)
    cfg = MappingConfig(rho_pc=1.0)
    gmap, n1 = mapping.grow(GaussianMap.empty(0), rgb, depth, INTR, torch.eye(4), None, cfg, gen(), 0)
    out = mapping.render_map(gmap, INTR, torch.eye(4), SETTINGS)
    gmap2, n2 = mapping.grow(gmap, rgb, depth, INTR, torch.eye(4), out, cfg, gen(), 1)
    assert n1 == 32 * 24 and n2 <= 0.05 * n1  # borders may stay under alpha 0.5
    assert len(gmap2) == n1 + n2


def test_growth_adds_only_where_depth_is_in_front():
    rgb, depth = plane(2.0)
    cfg = MappingConfig(rho_pc=1.0)
    gmap, _ = mapping.grow(GaussianMap.empty(0), rgb, depth, INTR, torch.eye(4), None, cfg, gen(), 0)
    out = mapping.render_map(gmap, INTR, torch.eye(4), SETTINGS)
    near = depth.clone()
    near[8:16, 10:20] = 1.0  # an object 1 m in front of the mapped wall
    mask = mapping.unexplained_mask(near, out, cfg)
    inner = torch.zeros_like(mask)
    inner[8:16, 10:20] = True
    assert torch.all(mask[inner])  # the whole object is unexplained
    interior = torch.zeros_like(mask)
    interior[3:-3, 3:-3] = True
    assert not torch.any(mask[interior & ~inner])  # the wall away from the borders is explained


def test_global_scale_reg_hand_computed():
    s = torch.tensor([0.1, 0.2, 0.6])
    # mean 0.3; |s - 0.3| = 0.2, 0.1, 0.3 -> mean 0.2
    assert float(mapping.global_scale_reg(s.log())) == pytest.approx(0.2)
    assert float(mapping.global_scale_reg(torch.full((5,), -2.0))) == pytest.approx(0.0)


def test_global_scale_reg_gradient_pulls_towards_the_mean():
    ls = torch.tensor([0.1, 0.2, 0.6]).log().requires_grad_(True)
    mapping.global_scale_reg(ls).backward()
    g = ls.grad
    assert g[0] < 0 and g[2] > 0  # the small one grows, the big one shrinks


def test_prune_removes_transparent_and_oversized():
    n = 6
    gmap = GaussianMap(
        means=torch.zeros(n, 3), log_scales=torch.full((n,), math.log(0.01)),
        opacity_logits=torch.zeros(n), colors=torch.zeros(n, 3), features=torch.zeros(n, 2),
        created_at=torch.arange(n),
    )
    gmap.opacity_logits[1] = torch.logit(torch.tensor(0.001))  # below 0.005
    gmap.log_scales[3] = math.log(0.5)  # > 0.1 * radius 1.0 and > 4 x median
    gmap.means[4, 0] = float("nan")
    pruned, keep = mapping.prune(gmap, MappingConfig(), scene_radius=1.0)
    assert keep.tolist() == [True, False, True, False, False, True]
    assert pruned.created_at.tolist() == [0, 2, 5]


def test_prune_keeps_uniformly_large_low_resolution_maps():
    n = 4
    gmap = GaussianMap(torch.zeros(n, 3), torch.full((n,), math.log(0.2)), torch.zeros(n), torch.zeros(n, 3),
                       torch.zeros(n, 0), torch.arange(n))
    _, keep = mapping.prune(gmap, MappingConfig(), scene_radius=1.0)
    assert keep.all()  # all exceed 0.1 x radius but none is oversize relative to the map


def test_optimise_fits_colours_of_a_view():
    rgb, depth = plane(2.0)
    cfg = MappingConfig(rho_pc=1.0, lr_colors=0.1, lr_means=0.0, lr_scales=0.0, lr_opacity=0.0, lambda_r=0.0)
    gmap, _ = mapping.grow(GaussianMap.empty(0), rgb, depth, INTR, torch.eye(4), None, cfg, gen(), 0)
    gmap.colors.fill_(0.2)
    view = View(rgb, depth, INTR, torch.eye(4))
    before = float(mapping.view_loss(mapping.render_map(gmap, INTR, torch.eye(4), SETTINGS), view, cfg))
    new, stats = mapping.optimise(gmap, [view], cfg, SETTINGS, gen(), iterations=12)
    after = float(mapping.view_loss(mapping.render_map(new, INTR, torch.eye(4), SETTINGS), view, cfg))
    assert stats.renders == 12 and after < 0.3 * before
    assert torch.equal(new.means, gmap.means)  # lr 0: untouched


def test_choose_views_keeps_current_keyframe():
    g = gen(0)
    for _ in range(5):
        c = mapping._choose_views(6, 2, g)
        assert c[0] == 0 and len(c) == 2 and 1 <= c[1] < 6
    assert mapping._choose_views(3, 0, g) == [0, 1, 2]


def test_optimise_refines_a_free_pose_towards_the_true_one():
    # the tracking tests' textured room corner, observed exactly from the true pose; the
    # keyframe's pose starts 2 cm / 1 deg off and the map is frozen, so only the pose can move
    from tests.helpers.tracking_scene import K, corner_scene, perturb, pose_error, true_pose

    gmap, T = corner_scene(), true_pose()
    with torch.no_grad():
        out = mapping.render_map(gmap, K, T, SETTINGS)
    start = perturb(T, 0.02, 1.0, 0)
    view = View(out.rgb, out.depth, K, start)
    frozen = dict(lr_colors=0.0, lr_means=0.0, lr_scales=0.0, lr_opacity=0.0, lambda_r=0.0)
    cfg = MappingConfig(lr_pose_trans=0.001, lr_pose_rot=0.003, **frozen)  # the tracking rates
    new, stats = mapping.optimise(gmap, [view], cfg, SETTINGS, gen(), iterations=100, free_poses=[True])
    err_t, err_r = pose_error(stats.world_to_cams[0], T)
    assert err_t < 2e-3 and err_r < 0.1, (err_t, err_r)  # from 20 mm / 1 deg
    assert torch.equal(new.means, gmap.means)  # map frozen: only the pose moved
    _, fixed = mapping.optimise(gmap, [view], cfg, SETTINGS, gen(), iterations=5, free_poses=[False])
    assert torch.equal(fixed.world_to_cams[0], start)  # a fixed pose comes back untouched


def test_optimise_rejects_mismatched_free_poses():
    rgb, depth = plane(2.0)
    gmap, _ = mapping.grow(GaussianMap.empty(0), rgb, depth, INTR, torch.eye(4), None, MappingConfig(rho_pc=1.0),
                           gen(), 0)
    with pytest.raises(EngineError, match="free_poses"):
        mapping.optimise(gmap, [View(rgb, depth, INTR, torch.eye(4))], MappingConfig(), SETTINGS, gen(),
                         iterations=1, free_poses=[True, False])


def test_exposure_compensation_maps_colour_into_the_map_exposure():
    """gain * rgb + bias, clipped to [0, 1], by hand; (1, 0) returns the very tensor."""
    from gsffkit.engine.mapping import compensate_exposure

    rgb = torch.tensor([[[0.2, 0.5, 0.9]]])
    assert compensate_exposure(rgb, (1.0, 0.0)) is rgb
    torch.testing.assert_close(compensate_exposure(rgb, (1.25, -0.05)), torch.tensor([[[0.2, 0.575, 1.0]]]))


def test_normalised_depth_loss_hand_computed():
    """mapping.normalised_depth: the depth term is |D / alpha - D_obs| where alpha is over
    alpha_threshold, plus opacity_weight x |1 - alpha| on valid depth (masked means)."""
    from gsffkit.engine.render.types import RenderOutput

    H, W = 2, 2
    alpha = torch.tensor([[0.9, 0.4], [1.0, 0.8]])
    depth = torch.tensor([[1.8, 0.4], [3.0, 2.0]])
    obs = torch.tensor([[2.1, 1.0], [3.0, 0.0]])  # last pixel: no depth
    out = RenderOutput(rgb=torch.zeros(H, W, 3), depth=depth, alpha=alpha, features=None, visible=None,
                       touched=None, radii=None)
    view = View(torch.zeros(H, W, 3), obs, INTR, torch.eye(4))
    cfg = MappingConfig(lambda_m=0.0, normalised_depth=True, opacity_weight=0.5)
    # covered with depth: (0,0) |2.0 - 2.1| and (1,0) |3.0 - 3.0|; alpha term on three valid pixels
    expected = 0.1 / 4 + 0.5 * (0.1 + 0.6 + 0.0) / 4
    assert float(mapping.view_loss(out, view, cfg)) == pytest.approx(expected, rel=1e-6)
    plain = MappingConfig(lambda_m=0.0)
    assert float(mapping.view_loss(out, view, plain)) == pytest.approx((0.3 + 0.6 + 0.0) / 4, rel=1e-6)


@pytest.mark.parametrize("normalised", [False, True])
def test_normalised_depth_keeps_a_translucent_surface_on_the_observation(normalised):
    """A plane seen at alpha ~0.8 with only the means free: the un-normalised depth term (eq. 8)
    pushes the surface behind the observation until alpha x depth matches it; the normalised
    term keeps the surface (rendered depth / alpha) on it."""
    rgb, depth = plane(2.0)
    cfg = MappingConfig(rho_pc=1.0, lambda_m=0.0, lambda_r=0.0, lr_colors=0.0, lr_scales=0.0, lr_opacity=0.0,
                        lr_means=0.01, normalised_depth=normalised, opacity_weight=0.0)
    gmap, _ = mapping.grow(GaussianMap.empty(0), rgb, depth, INTR, torch.eye(4), None, cfg, gen(), 0)
    gmap.opacity_logits.fill_(-1.2)  # overlapping splats of opacity 0.1 leave alpha ~0.8
    view = View(rgb, depth, INTR, torch.eye(4))
    new, _ = mapping.optimise(gmap, [view], cfg, SETTINGS, gen(), iterations=60)
    out = mapping.render_map(new, INTR, torch.eye(4), SETTINGS)
    inner = (slice(4, -4), slice(4, -4))
    a = out.alpha.detach()[inner]
    surface = float((out.depth.detach()[inner] / a).median())
    assert 0.6 < float(a.median()) < 0.95
    if normalised:
        assert surface == pytest.approx(2.0, abs=0.01)
    else:
        assert surface > 2.0 + 0.5 * (1 - float(a.median())) * 2.0


def _shifted_plane_map():
    """A map grown on a plane at 2.0 m, optimised against a view of the plane at 2.1 m (so its
    means move), and a settled mask over its first half."""
    rgb, depth = plane(2.0)
    cfg = MappingConfig(rho_pc=1.0, lambda_r=0.0)
    gmap, _ = mapping.grow(GaussianMap.empty(0), rgb, depth, INTR, torch.eye(4), None, cfg, gen(), 0)
    settled = torch.arange(len(gmap)) < len(gmap) // 2
    return gmap, View(rgb, torch.full_like(depth, 2.1), INTR, torch.eye(4)), settled


def test_settled_gaussians_stay_where_they_are_at_step_zero():
    gmap, view, settled = _shifted_plane_map()
    cfg = MappingConfig(lambda_r=0.0, settled_step=0.0)
    new, _ = mapping.optimise(gmap, [view], cfg, SETTINGS, gen(), iterations=5, settled=settled)
    assert torch.equal(new.means[settled], gmap.means[settled])
    assert float((new.means[~settled] - gmap.means[~settled]).abs().max()) > 1e-4


def test_settled_step_scales_the_position_step_of_settled_gaussians_only():
    """One Adam step: the same gradients either way, so a settled row's step at 0.5 is half
    its step at 1 (to float32 rounding) and the other rows' steps are the same."""
    gmap, view, settled = _shifted_plane_map()
    steps = {}
    for s in (1.0, 0.5):
        cfg = MappingConfig(lambda_r=0.0, settled_step=s)
        new, _ = mapping.optimise(gmap, [view], cfg, SETTINGS, gen(), iterations=1, settled=settled)
        steps[s] = new.means - gmap.means
    assert float(steps[1.0][settled].abs().max()) > 1e-5
    # float32 means near 2 m: the steps are resolved to ~2.4e-7 m
    assert torch.allclose(steps[0.5][settled], 0.5 * steps[1.0][settled], rtol=0, atol=5e-7)
    assert torch.equal(steps[0.5][~settled], steps[1.0][~settled])
