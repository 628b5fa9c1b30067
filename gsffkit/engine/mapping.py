"""Mapping (paper eq. 8-9): map growth from a keyframe's unexplained pixels, window
optimisation with colour/depth L1 plus the global scale regulariser, and pruning.

Choices written down here:

- *Unexplained pixels* (SplaTAM's rule): valid depth and either rendered alpha below
  ``alpha_threshold`` (0.5), or the observed depth well in front of the map: observed <
  rendered and |observed - rendered| > ``depth_error_factor`` (50) x the median error over
  the covered pixels. The rendered depth is normalised by alpha there (the renderer's depth
  is the unnormalised sum of z * alpha * T, MonoGS).
- *Downsampling* at ``rho_pc``: keep floor(n * rho_pc) points picked uniformly without
  replacement, exactly Open3D's ``PointCloud.random_down_sample(rho_pc)`` (MonoGS). Open3D's
  sampler is seedable (``open3d.utility.random.seed``, checked on 0.20), so
  ``downsample="open3d"`` seeds it from the run's torch.Generator before each call;
  ``downsample="torch"`` draws the same kind of sample with ``torch.randperm`` on the
  generator and avoids the host round trip (default: both are deterministic).
- *Initial scale*: the pixel footprint z / f (SplaTAM) widened by 1 / sqrt(rho_pc), the
  spacing of the kept points, times ``init_scale_factor``.
- *Initial opacity*: logit ``init_opacity_logit`` (0 = 0.5, MonoGS/SplaTAM); colour = the
  pixel's RGB; features zero.
- *Optimiser*: a fresh Adam per mapping round (3DGS/MonoGS learning rates). Restarting the
  moments each round keeps the state small and makes checkpoints at keyframes exact.
- *Pruning*: opacity < ``min_opacity`` (SplaTAM 0.005) and scale > ``max_scale_fraction``
  (0.1, SplaTAM) x the scene radius (max depth of the first frame / 3, SplaTAM).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal, Sequence

import torch

from gsffkit.config import bounded, check_fields
from gsffkit.engine.gaussians import GaussianMap
from gsffkit.engine.lie import se3_exp
from gsffkit.engine.losses import masked_l1
from gsffkit.engine.render import Camera, RenderOutput, RenderSettings, render, surface_depth
from gsffkit.errors import EngineError
from gsffkit.structures import Intrinsics

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MappingConfig:
    """Map growth, window optimisation and pruning."""

    iterations: int = bounded(150, ge=0)
    """Optimisation iterations per keyframe (MonoGS mapping_itr_num 150, single-thread)."""
    first_iterations: int = bounded(150, ge=0)
    """Iterations on the first keyframe (MonoGS init_itr_num is 1050; we default to the
    per-keyframe count, raise it for a better start)."""
    views_per_iteration: int = bounded(0, ge=0)
    """Views rendered per iteration: 0 = the whole window plus replay (MonoGS); k > 0 = the
    current keyframe plus k - 1 drawn at random from the rest (our CPU saving)."""
    lambda_m: float = bounded(0.95, ge=0, le=1)
    """Colour weight of eq. 8 (MonoGS alpha 0.95; the depth term gets 1 - lambda_m)."""
    lambda_r: float = bounded(10.0, ge=0)
    """Weight of the global scale regulariser of eq. 8 (paper value unstated; MonoGS uses 10
    for its isotropy term on the same activated scales)."""
    rho_pc: float = bounded(1.0 / 16.0, gt=0, le=1)
    """Fraction of unexplained pixels kept as new Gaussians (paper 1/16; speedup 1/64)."""
    first_rho_pc: float | None = bounded(None, gt=0, le=1)
    """rho_pc for the first keyframe (None = rho_pc; MonoGS uses a denser 1/32 vs 1/64)."""
    downsample: Literal["open3d", "torch"] = "torch"
    """Sampler for rho_pc (see the module docstring; both seeded and deterministic)."""
    alpha_threshold: float = bounded(0.5, ge=0, le=1)
    """Pixels with rendered alpha below this are unexplained (SplaTAM silhouette 0.5)."""
    depth_error_factor: float = bounded(50.0, gt=0)
    """Pixels whose depth is in front of the map by more than this x the median error are
    unexplained (SplaTAM 50)."""
    init_scale_factor: float = bounded(1.0, gt=0)
    """Multiplier on the initial pixel-footprint scale (our knob; 1 = footprint/sqrt(rho))."""
    init_opacity_logit: float = bounded(0.0)
    """Initial opacity logit (0 = opacity 0.5, MonoGS/SplaTAM)."""
    lr_means: float = bounded(0.00016 * 6.0, ge=0)
    """Adam lr of the means (MonoGS/3DGS position_lr_init 1.6e-4 x spatial_lr_scale 6)."""
    lr_colors: float = bounded(0.0025, ge=0)
    """Adam lr of the RGB colours (SplaTAM rgb 2.5e-3; 3DGS f_dc 2.5e-3)."""
    lr_opacity: float = bounded(0.05, ge=0)
    """Adam lr of the opacity logits (3DGS/MonoGS/SplaTAM 0.05)."""
    lr_scales: float = bounded(0.001, ge=0)
    """Adam lr of the log-scales (3DGS/MonoGS/SplaTAM 0.001)."""
    rgb_boundary_threshold: float = bounded(0.01, ge=0)
    """Pixels with summed RGB below this are left out of the colour loss (MonoGS 0.01)."""
    min_opacity: float = bounded(0.005, ge=0, le=1)
    """Prune Gaussians less opaque than this after a round (SplaTAM / MonoGS init 0.005)."""
    max_scale_fraction: float = bounded(0.1, gt=0)
    """Prune Gaussians larger than this x the scene radius (SplaTAM remove_big 0.1)."""
    oversize_factor: float = bounded(4.0, gt=0)
    """...and larger than this x the median scale of the map (our guard, see prune())."""
    scene_radius_depth_ratio: float = bounded(3.0, gt=0)
    """Scene radius = max depth of the first frame / this (SplaTAM 3 Replica, 2 TUM)."""
    pose_window: int = bounded(3, ge=0)
    """Refine the poses of the newest this-many window keyframes jointly with the map, the
    first keyframe of the run excepted (it fixes the world frame) (MonoGS pose_window: 3 TUM,
    5 Replica; 0 = poses fixed)."""
    pose_correction: Literal["reference", "interpolate"] = "interpolate"
    """How a refined keyframe pose moves the frames around it: "reference" (the frames tracked
    after it, up to the next keyframe, keep their pose relative to it, as ORB-SLAM's frames
    follow their reference keyframe) or "interpolate" (each frame between two keyframes gets
    the geodesic blend of the corrections of both, by its position between them, so a
    refinement does not leave a step at the keyframe). Default interpolate (ours,
    benchmarks/results/tracking_ablation.md): per-frame RPE on redkitchen 300-599 3.24 -> 2.66
    mm and 0.146 -> 0.108 deg, 0-299 3.07 -> 2.54 mm and 0.167 -> 0.123 deg, ATE unchanged
    (4.17 -> 4.21, 1.73 -> 1.72 cm)."""
    normalised_depth: bool = False
    """Fit the rendered depth divided by alpha (the surface's own depth) to the observation
    where alpha > ``alpha_threshold``, plus ``opacity_weight`` x |1 - alpha| on valid depth (so
    the division is not met by thinning the surface), instead of the un-normalised rendered
    depth (eq. 8, MonoGS). The un-normalised fit settles a surface seen at alpha < 1 a share
    (1 - alpha) of its depth behind the observation, which differs from view to view at range.
    Tracking reads the same quantity (``tracking.normalised_depth``). Default off; the run
    turns both on for depth whose noise does not grow with range, such as rendered depth
    (gsffkit.engine.config.adapt_to_sequence)."""
    opacity_weight: float = bounded(0.2, ge=0)
    """``normalised_depth``: weight of the |1 - alpha| term, relative to the depth term (ours,
    benchmarks/results/tracking_ablation.md: at 0.05 the low-texture office's surfaces thin
    out and tracking is lost from frame 6; at 1.0 the rooms give 0.48 / 0.36 / 0.32 cm
    against 0.32 / 0.28 / 0.23 at 0.2, both with the depth term's mask at 0.95)."""
    exposure_compensation: bool = True
    """Map a keyframe's colours through the exposure tracking matched it with (gain * rgb +
    bias, clipped to [0, 1]) before growth and the colour loss, so that keyframes taken at
    different exposures agree on the map's colours (MonoGS optimises a per-keyframe (a, b) in
    mapping; here it comes from tracking, gn_exposure). No effect where tracking matched no
    exposure (no colour term, e.g. 7-Scenes, or gn_exposure off). Default on (ours,
    benchmarks/results/tracking_ablation.md, with ``tracking.gn_exposure_block`` 4): the
    synthetic auto-exposure scenes office 1.13 -> 0.66 cm and clutter 0.45 -> 0.30, TUM
    fr1/rpy 2.74 -> 2.78; on fixed exposure it costs a little (corridor 0.39 -> 0.46, handheld
    0.24 -> 0.27), within the 0.5 cm goal. Switching it on only once the exposure is seen to
    change (a brightness-ratio test) was tried: TUM fr1/rpy 5.0-16 cm, whichever way the
    earlier keyframes were treated."""
    settled_step: float = bounded(1.0, ge=0, le=1)
    """Scale of the position step of Gaussians created by keyframes outside the window (1:
    every Gaussian moves alike; 0: only those of the window's keyframes move), so that drifted
    new keyframes re-seeing an old place do not bend the map already built there. Ours
    (benchmarks/results/tracking_ablation.md): at 0.5 / 0.1 / 0, redkitchen 300-599 3.06 ->
    2.84 / 2.69 / 2.82 cm, but 0-299 1.72 -> 1.77 / 2.00 / 1.85 and 0-599 2.81 -> 3.09 / 2.98 /
    2.59 (at 0, seed 1: 0-299 1.77 -> 1.86, 300-599 3.05 -> 2.70, 0-599 2.77 -> 2.65; TUM
    fr1/rpy 2.78 -> 2.87), so the default is 1."""
    settled_age: int = bounded(0, ge=0)
    """Frames: a Gaussian counts as settled (``settled_step``) once the keyframe that created
    it is outside the window and at least this many frames older than the new keyframe. Ours:
    at 75 or 150 with ``settled_step`` 0.1, redkitchen 0-299 1.90 / 1.95 cm (2.00 at 0), and at
    150 300-599 loses the gain (3.05)."""
    lr_pose_rot: float = bounded(0.003 * 0.5, ge=0)
    """Adam lr of a keyframe's rotation delta (MonoGS cam_rot_delta 0.003 x 0.5 in mapping)."""
    lr_pose_trans: float = bounded(0.001 * 0.5, ge=0)
    """Adam lr of a keyframe's translation delta (MonoGS cam_trans_delta 0.001 x 0.5 in mapping)."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class View:
    """A keyframe as mapping sees it (tensors on the map's device)."""

    rgb: torch.Tensor  # [H, W, 3]
    depth: torch.Tensor  # [H, W]
    intrinsics: Intrinsics
    world_to_cam: torch.Tensor  # [4, 4]
    labels: torch.Tensor | None = None  # [H, W] int64, 0 = void


@dataclass(frozen=True)
class MappingStats:
    iterations: int
    renders: int
    final_loss: float
    num_gaussians: int
    world_to_cams: tuple[torch.Tensor, ...] = ()
    """The views' poses after the round, in the order of ``views`` (refined where free)."""


def camera(view_intr: Intrinsics, world_to_cam: torch.Tensor) -> Camera:
    return Camera.from_intrinsics(view_intr, world_to_cam)


def render_map(gmap: GaussianMap, intr: Intrinsics, world_to_cam: torch.Tensor, settings: RenderSettings,
               render_features: bool = False) -> RenderOutput:
    """Render the whole map (no gradients wanted by the caller unless tensors require them)."""
    return render(gmap.means, gmap.log_scales, gmap.opacity_logits, gmap.colors, camera(intr, world_to_cam),
                  features=gmap.features if render_features else None, render_features=render_features,
                  settings=settings)


# ----------------------------------------------------------------------------- growth
def unexplained_mask(depth: torch.Tensor, rendered: RenderOutput | None, cfg: MappingConfig) -> torch.Tensor:
    """[H, W] bool: pixels with valid depth that the map does not explain (module docstring)."""
    valid = depth > 0
    if rendered is None:
        return valid
    alpha = rendered.alpha.detach()
    low = alpha < cfg.alpha_threshold
    covered = valid & ~low
    mask = valid & low
    if bool(covered.any()):
        dnorm = surface_depth(rendered.depth.detach(), alpha)
        err = (depth - dnorm).abs()
        med = err[covered].median()
        front = covered & (depth < dnorm) & (err > cfg.depth_error_factor * med)
        mask = mask | front
    return mask


def backproject(depth: torch.Tensor, intr: Intrinsics, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera-frame points [M, 3] of the masked pixels (pixel centres) and their flat indices."""
    H, W = depth.shape
    idx = mask.reshape(-1).nonzero().reshape(-1)
    v = torch.div(idx, W, rounding_mode="floor")
    u = idx - v * W
    z = depth.reshape(-1)[idx]
    x = (u.to(z.dtype) + 0.5 - intr.cx) / intr.fx * z
    y = (v.to(z.dtype) + 0.5 - intr.cy) / intr.fy * z
    return torch.stack([x, y, z], -1), idx


def random_subsample(n: int, rho: float, generator: torch.Generator, method: str = "torch") -> torch.Tensor:
    """Indices of floor(n * rho) of n items drawn without replacement, sorted; deterministic
    for a given generator state (Open3D's random_down_sample semantics)."""
    k = int(math.floor(n * rho))
    if rho >= 1.0:
        return torch.arange(n)
    if k <= 0:
        return torch.zeros(0, dtype=torch.int64)
    if method == "open3d":
        import numpy as np
        import open3d as o3d

        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator))
        o3d.utility.random.seed(seed)
        # carry the item index in the x coordinate so the sample can be mapped back
        pts = np.zeros((n, 3))
        pts[:, 0] = np.arange(n)
        sub = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).random_down_sample(rho)
        sel = np.asarray(sub.points)[:, 0].astype(np.int64)
        return torch.from_numpy(np.sort(sel))
    if method != "torch":
        raise EngineError(f"unknown downsample method {method!r} (param=mapping.downsample)")
    return torch.randperm(n, generator=generator)[:k].sort().values


def grow(gmap: GaussianMap, rgb: torch.Tensor, depth: torch.Tensor, intr: Intrinsics, world_to_cam: torch.Tensor,
         rendered: RenderOutput | None, cfg: MappingConfig, generator: torch.Generator, keyframe_id: int,
         rho: float | None = None) -> tuple[GaussianMap, int]:
    """Add Gaussians for the unexplained pixels of a keyframe; returns (map, number added)."""
    mask = unexplained_mask(depth, rendered, cfg)
    pts, idx = backproject(depth, intr, mask)
    rho = cfg.rho_pc if rho is None else rho
    sel = random_subsample(pts.shape[0], rho, generator, cfg.downsample).to(pts.device)
    pts, idx = pts[sel], idx[sel]
    if pts.shape[0] == 0:
        return gmap, 0
    cam_to_world = torch.linalg.inv(world_to_cam.double()).to(pts.dtype)
    means = pts @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]
    f = 0.5 * (intr.fx + intr.fy)
    scale = pts[:, 2] / f / math.sqrt(max(rho, 1e-12)) * cfg.init_scale_factor
    dev, dt = gmap.means.device, gmap.means.dtype
    new = GaussianMap(
        means=means.to(dev, dt),
        log_scales=scale.log().to(dev, dt),
        opacity_logits=torch.full((pts.shape[0],), cfg.init_opacity_logit, device=dev, dtype=dt),
        colors=rgb.reshape(-1, 3)[idx].to(dev, dt).clamp(0.0, 1.0),
        features=torch.zeros(pts.shape[0], gmap.feature_dim, device=dev, dtype=dt),
        created_at=torch.full((pts.shape[0],), keyframe_id, dtype=torch.int64, device=dev),
    )
    return gmap.cat(new), int(pts.shape[0])


def compensate_exposure(rgb: torch.Tensor, exposure: tuple[float, float]) -> torch.Tensor:
    """``rgb`` in the map's exposure: gain * rgb + bias, clipped to [0, 1] (unchanged for (1, 0))."""
    gain, bias = exposure
    if gain == 1.0 and bias == 0.0:
        return rgb
    return (rgb * gain + bias).clamp(0.0, 1.0)


# ----------------------------------------------------------------------------- losses
def global_scale_reg(log_scales: torch.Tensor) -> torch.Tensor:
    """Paper eq. 8 regulariser: (1/N) sum_i |s_i - mean(s)| over all Gaussians, on the
    activated scales s = exp(log_scale) (metres). Distinct from MonoGS's per-Gaussian
    anisotropy term |s - mean over axes(s)|, which is zero for isotropic Gaussians."""
    if log_scales.numel() == 0:
        return log_scales.sum()
    s = log_scales.reshape(-1).exp()
    return (s - s.mean()).abs().mean()


def view_loss(out: RenderOutput, view: View, cfg: MappingConfig) -> torch.Tensor:
    """lambda_m * colour L1 + (1 - lambda_m) * depth L1 (MonoGS's masked means)."""
    l_c = masked_l1(out.rgb, view.rgb, view.rgb.sum(-1) > cfg.rgb_boundary_threshold)
    valid = view.depth > 0
    if cfg.normalised_depth:
        covered = valid & (out.alpha.detach() > cfg.alpha_threshold)
        l_d = masked_l1(surface_depth(out.depth, out.alpha), view.depth, covered)
        l_d = l_d + cfg.opacity_weight * masked_l1(out.alpha, torch.ones_like(out.alpha), valid)
    else:
        l_d = masked_l1(out.depth, view.depth, valid)
    return cfg.lambda_m * l_c + (1.0 - cfg.lambda_m) * l_d


def optimise(gmap: GaussianMap, views: Sequence[View], cfg: MappingConfig, settings: RenderSettings,
             generator: torch.Generator, iterations: int | None = None,
             free_poses: Sequence[bool] | None = None,
             settled: torch.Tensor | None = None) -> tuple[GaussianMap, MappingStats]:
    """Optimise means, scales, opacities and colours on ``views`` (views[0] is the current
    keyframe) with a fresh Adam. Features are untouched. ``settled`` [N] bool marks the
    Gaussians whose position step is scaled by ``cfg.settled_step``.

    ``free_poses[i]`` True also optimises view i's pose: a left se(3) delta through the
    renderer's ``pose_delta`` (MonoGS's joint keyframe-pose refinement), folded into the pose
    at the end of the round; the refined poses are ``stats.world_to_cams``."""
    iterations = cfg.iterations if iterations is None else iterations
    poses = tuple(v.world_to_cam for v in views)
    if len(gmap) == 0 or iterations <= 0 or not views:
        return gmap, MappingStats(0, 0, float("nan"), len(gmap), poses)
    free = list(free_poses) if free_poses is not None else [False] * len(views)
    if len(free) != len(views):
        raise EngineError(f"free_poses has {len(free)} entries for {len(views)} views (param=free_poses)")
    means = gmap.means.detach().clone().requires_grad_(True)
    log_scales = gmap.log_scales.detach().clone().requires_grad_(True)
    opac = gmap.opacity_logits.detach().clone().requires_grad_(True)
    colors = gmap.colors.detach().clone().requires_grad_(True)
    groups = [
        {"params": [means], "lr": cfg.lr_means},
        {"params": [log_scales], "lr": cfg.lr_scales},
        {"params": [opac], "lr": cfg.lr_opacity},
        {"params": [colors], "lr": cfg.lr_colors},
    ]
    # one (rho, theta) pair per free view; a view not rendered in an iteration gets no
    # gradient and Adam leaves it (and its moments) alone
    deltas: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
    for i, f in enumerate(free):
        if f:
            rho = means.new_zeros(3, requires_grad=True)
            theta = means.new_zeros(3, requires_grad=True)
            deltas[i] = (rho, theta)
            groups += [{"params": [rho], "lr": cfg.lr_pose_trans}, {"params": [theta], "lr": cfg.lr_pose_rot}]
    opt = torch.optim.Adam(groups, eps=1e-15)
    # Adam's step does not scale with the gradient, so the settled rows' step is scaled after it
    damp = settled.to(means.device) if settled is not None and cfg.settled_step < 1 and bool(settled.any()) else None
    renders = 0
    loss_val = float("nan")
    for _ in range(iterations):
        chosen = _choose_views(len(views), cfg.views_per_iteration, generator)
        loss = means.new_zeros(())
        for i in chosen:
            v = views[i]
            delta = torch.cat(deltas[i]) if i in deltas else None
            out = render(means, log_scales, opac, colors, camera(v.intrinsics, v.world_to_cam), pose_delta=delta,
                         per_gaussian=False, settings=settings)
            loss = loss + view_loss(out, v, cfg)
            renders += 1
        loss = loss / len(chosen) + cfg.lambda_r * global_scale_reg(log_scales)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        before = means.detach()[damp] if damp is not None else None  # boolean indexing copies
        opt.step()
        with torch.no_grad():
            colors.clamp_(0.0, 1.0)
            if damp is not None:
                means[damp] = before + cfg.settled_step * (means[damp] - before)
        loss_val = float(loss.detach())
    if deltas:
        poses = tuple(_fold(views[i].world_to_cam, deltas[i]) if i in deltas else views[i].world_to_cam
                      for i in range(len(views)))
    new = GaussianMap(means.detach(), log_scales.detach(), opac.detach(), colors.detach(),
                      gmap.features, gmap.created_at)
    return new, MappingStats(iterations, renders, loss_val, len(new), poses)


def _fold(world_to_cam: torch.Tensor, delta: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """se3_exp(delta) @ world_to_cam in float64, returned in the pose's dtype."""
    tau = torch.cat(delta).detach().double()
    return (se3_exp(tau) @ world_to_cam.double()).to(world_to_cam.dtype)


def _choose_views(n: int, k: int, generator: torch.Generator) -> list[int]:
    if k <= 0 or k >= n:
        return list(range(n))
    rest = torch.randperm(n - 1, generator=generator)[: k - 1] + 1
    return [0] + [int(i) for i in rest]


# ----------------------------------------------------------------------------- pruning
def prune(gmap: GaussianMap, cfg: MappingConfig, scene_radius: float) -> tuple[GaussianMap, torch.Tensor]:
    """Drop transparent, oversized and non-finite Gaussians; returns (map, keep mask)."""
    opacity = torch.sigmoid(gmap.opacity_logits)
    scale = gmap.log_scales.exp()
    keep = opacity >= cfg.min_opacity
    if scene_radius > 0 and math.isfinite(scene_radius) and scale.numel():
        # our guard: at low resolutions the initial pixel footprint alone can exceed the
        # SplaTAM limit, so a Gaussian must also be oversize_factor x the median scale
        big = (scale > cfg.max_scale_fraction * scene_radius) & (scale > cfg.oversize_factor * scale.median())
        keep &= ~big
    keep &= torch.isfinite(gmap.means).all(-1) & torch.isfinite(gmap.log_scales) & torch.isfinite(gmap.colors).all(-1)
    if bool(keep.all()):
        return gmap, keep
    return gmap.select(keep), keep
