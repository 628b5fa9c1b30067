"""Camera tracking: estimate one frame's world_to_cam against a frozen Gaussian map.

Two solvers share one objective family (paper eq. 6, :mod:`gsffkit.engine.losses`):

``adam`` -- the paper's / MonoGS's solver. A 6-vector twist ``tau = [rho, theta]`` enters the
    renderer as ``pose_delta`` (left-multiplied: ``se3_exp(tau) @ world_to_cam``), the loss of
    eq. 6 is back-propagated to it, one Adam step is taken (lr_trans for rho, lr_rot for theta,
    MonoGS ``cam_trans_delta`` / ``cam_rot_delta``), the step is folded into the pose and tau
    is reset to zero (Adam's moments persist), and the frame stops when ``||tau|| <
    converge_eps`` (MonoGS ``pose_utils.update_pose``) or after ``iters`` renders.

``gn`` -- our solver for machines without a GPU, where a render (+ backward) is the cost.
    It renders the map only a few times per frame (``gn_renders``) and between renders runs
    dense frame-to-model Gauss-Newton on the rendered images, with no renderer in the loop:

    1. Render at the current estimate ``T_k``: rgb, depth, alpha. Model depth is the rendered
       (un-normalised, MonoGS) depth where ``alpha > alpha_mask`` -- the quantity that mapping
       fits to the sensor depth, so the model's prediction of the observation -- giving a
       vertex map ``V`` in camera-k coordinates, normals ``n`` (cross product of central
       differences) and the grey image's Scharr gradients. Model pixels within
       ``gn_edge_dilate`` of a depth jump larger than ``gn_depth_edge`` x depth are dropped:
       splats blend foreground and background there.
    2. Estimate ``M``, the rigid motion from the observed camera to camera k (identity at
       start), by minimising over the observed pixels x with valid depth, with the observed
       points ``X = backproject(D_obs(x))`` and ``p = M X``, ``u = pi(p)``:

         (1 - lambda_t) * sum rho_H( n(u) . (p - V(u)) / gn_depth_sigma )        point-to-plane
         + lambda_t * sum m_e(x) rho_H( (I_hat(u) - I_obs(x)) / gn_color_sigma ) photometric

       (rho_H the Huber loss with threshold ``gn_huber`` in sigma units, solved by IRLS;
       geometry sampled at the nearest pixel -- projective data association, as in
       KinectFusion -- intensity and its gradient bilinearly). Analytic Jacobians for the
       left increment ``M <- se3_exp(delta) M``: d p / d delta = [I, -[p]x], so the
       point-to-plane row is ``[n, p x n]`` and the photometric row ``[a, p x a]`` with
       ``a = (d pi / d p)^T grad I_hat(u)``. Normal equations in float64 with
       Levenberg-Marquardt damping ``gn_damping * diag(H)``; coarse-to-fine over
       ``gn_levels`` 2x average-pooled levels, ``gn_iters`` iterations per level, stopping a
       level when ``||delta|| < converge_eps``.
    3. ``T_{k+1} = M^-1 T_k``; re-render and repeat until the whole correction of one render
       is below ``converge_eps`` (MonoGS's threshold, on the same 6-vector) or ``gn_renders``
       renders were done. Because the last render is taken at (nearly) the solution, the
       model images there match the observation and the bias of the fixed-render
       linearisation vanishes; each render cuts the error ~10x on a consistent map, so 3-4
       renders suffice for motions of a few cm.

``final_loss`` is eq. 6 at the last rendered pose for both solvers, so they can be compared.
All tensors follow the map's device and dtype; nothing random is drawn (deterministic on CPU).

Measured trade-off (benchmarks/results/tracking.md, 2-core CPU, compiled cpu renderer): on a
map that reproduces the observation exactly, gn recovers 2 cm / 1 deg to ~0.002 mm in 3-4
renders (adam: ~0.7 mm / 0.04 deg after 100 renders, limited by its fixed step size). On maps
built from one keyframe (back-projection or a few mapping iterations) the map itself is the
limit: sorted compositing renders slanted surfaces ~1 % too near and blurs colour edges, and
gn, whose geometric term trusts the rendered depth, is then less accurate than adam (e.g.
160x120 synthetic room, one mapped keyframe, 14 mm motion: adam 5.8 mm, gn 10.6 mm). Choose adam
where accuracy matters and renders are cheap (GPU, paper preset), gn where renders are the cost.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from gsffkit.engine.gaussians import GaussianMap
from gsffkit.engine.lie import invert_se3, se3_exp, se3_log
from gsffkit.engine.losses import edge_mask, image_gradient, tracking_loss
from gsffkit.engine.render.api import Camera, RenderOutput, RenderSettings, render
from gsffkit.errors import EngineError, where
from gsffkit.structures import Intrinsics

log = logging.getLogger(__name__)

Solver = Literal["adam", "gn"]
PoseInit = Literal["constant_velocity", "previous"]


@dataclass(frozen=True)
class TrackingConfig:
    """Tracking settings. Every default names its source."""

    solver: Solver = "gn"
    """"gn" (ours, 3-4 renders and no backward; the cpu preset) or "adam" (paper/MonoGS, up to
    ``iters`` renders with backward; more accurate on imperfect maps, see the module docstring).
    Default gn; the engine's presets choose (paper preset: adam)."""
    iters: int = 100
    """adam: renders (= Adam steps) per frame at most (MonoGS tracking_itr_num 100)."""
    lr_rot: float = 0.003
    """adam: learning rate of the rotation part theta (MonoGS cam_rot_delta 0.003)."""
    lr_trans: float = 0.001
    """adam: learning rate of the translation part rho (MonoGS cam_trans_delta 0.001)."""
    converge_eps: float = 1e-4
    """Stop when the norm of the 6-vector update [rho, theta] is below this (MonoGS 1e-4)."""
    lambda_t: float = 0.9
    """Colour weight of eq. 6 (paper silent; MonoGS alpha 0.9 TUM, 0.95 Replica; we pick 0.9)."""
    alpha_mask: float = 0.95
    """Visibility mask m_v: rendered alpha above this (MonoGS opacity > 0.95)."""
    rgb_boundary_threshold: float = 0.01
    """Colour term ignores observed pixels whose rgb sum is <= this (MonoGS 0.01)."""
    edge_threshold: float = 1.1
    """Edge mask m_e: gradient > edge_threshold x median (MonoGS 1.1 global on TUM; 4 per block
    on Replica)."""
    edge_mode: Literal["global", "block"] = "global"
    """Median over the whole image ("global", MonoGS's TUM rule, default) or per block
    ("block", MonoGS's Replica rule)."""
    edge_block_grid: int = 32
    """Blocks per side in "block" mode (MonoGS 32 x 32 blocks)."""
    use_edge_mask: bool = True
    """Apply m_e to the colour term (paper eq. 6, MonoGS). False: all pixels (our ablation)."""
    init: PoseInit = "constant_velocity"
    """Initial pose rule of :func:`initial_pose`: "constant_velocity" (SplaTAM forward_prop,
    here as an SE(3) composition) or "previous" (MonoGS)."""
    keep_best: bool = False
    """adam: return the rendered pose with the lowest loss instead of the last one (SplaTAM keeps
    the min-loss candidate; MonoGS keeps the last: default False)."""
    gn_renders: int = 4
    """gn: renders per frame at most (our measurement: each render cuts the error ~10x; 3-4
    reach the adam solver's accuracy from 2 cm / 1 deg)."""
    gn_iters: int = 10
    """gn: Gauss-Newton iterations per pyramid level and render (our measurement)."""
    gn_levels: int = 3
    """gn: pyramid levels (2x average pooling; levels coarser than gn_min_width are skipped)."""
    gn_min_width: int = 40
    """gn: a pyramid level narrower than this many pixels is not used (our choice)."""
    gn_damping: float = 1e-4
    """gn: Levenberg-Marquardt damping, times diag(H) (our choice; small, GN is well posed on a
    textured, multi-plane view)."""
    gn_depth_sigma: float = 0.01
    """gn: scale (m) of the point-to-plane residual (our choice, ~ depth noise at 1-2 m)."""
    gn_color_sigma: float = 0.05
    """gn: scale of the grey-intensity residual (our choice)."""
    gn_huber: float = 2.0
    """gn: Huber threshold in units of the residual scale (our choice)."""
    gn_max_depth_residual: float = 0.1
    """gn: point-to-plane correspondences farther than this (m) are rejected (our choice)."""
    gn_depth_edge: float = 0.05
    """gn: model pixels next to a depth jump larger than this fraction of the depth are not
    used (splats blend across depth edges; our measurement on the synthetic room). 0: off."""
    gn_edge_dilate: int = 1
    """gn: pixels by which the depth-edge band is widened (our measurement)."""
    gn_blur: int = 0
    """gn: passes of a [1, 2, 1] / 4 blur applied to both grey images before the photometric
    term (2 passes ~ sigma 1 px), against the pixel-scale splat detail that bilinear resampling
    of a fixed render does not predict. Default 0 (off): in our measurements 2 passes helped on
    raw back-projected maps and hurt on mapped ones."""
    gn_use_color: bool = True
    """gn: include the photometric term (False: depth only, an ablation)."""


@dataclass
class TrackingResult:
    """Outcome of :func:`track` for one frame.

    world_to_cam: [4, 4] estimate (map's device/dtype, no grad).
    iterations: adam steps, or gn Gauss-Newton iterations summed over levels and renders.
    renders: renderer calls made.
    converged: the final update norm fell below ``converge_eps``.
    final_loss: eq. 6 at the last rendered pose (``render_world_to_cam``).
    seconds: wall time of the call.
    loss_history: eq. 6 at every render, in order.
    render: the last render (detached), e.g. for the keyframe rule's visibility.
    render_world_to_cam: the pose of ``render`` (equals ``world_to_cam`` up to the last, below-
        threshold update when converged).
    """

    world_to_cam: torch.Tensor
    iterations: int
    renders: int
    converged: bool
    final_loss: float
    seconds: float
    loss_history: list[float] = field(default_factory=list)
    render: RenderOutput | None = None
    render_world_to_cam: torch.Tensor | None = None


def initial_pose(prev_world_to_cams: Sequence[torch.Tensor], cfg: TrackingConfig = TrackingConfig()) -> torch.Tensor:
    """Initial world_to_cam for the next frame from the previous estimates (oldest first).

    "previous": the last pose (MonoGS). "constant_velocity": repeat the last relative motion,
    ``T_k = (T_{k-1} T_{k-2}^-1) T_{k-1}`` (SplaTAM's forward propagation, which SplaTAM
    applies to the quaternion and translation separately; here composed in SE(3)). With a
    single previous pose, both return it.

    Raises:
        EngineError: no previous pose, or a pose that is not [4, 4].
    """
    if len(prev_world_to_cams) == 0:
        raise EngineError("initial_pose needs at least one previous pose" + where(param="prev_world_to_cams"))
    for i, T in enumerate(prev_world_to_cams[-2:]):
        if tuple(T.shape) != (4, 4):
            raise EngineError(f"initial_pose: pose {i} has shape {tuple(T.shape)}, expected (4, 4)"
                              + where(param="prev_world_to_cams"))
    last = prev_world_to_cams[-1]
    if cfg.init == "previous" or len(prev_world_to_cams) < 2:
        return last.detach().clone()
    if cfg.init != "constant_velocity":
        raise EngineError(f"unknown tracking init {cfg.init!r} (constant_velocity | previous)" + where(param="init"))
    before = prev_world_to_cams[-2].to(last)
    motion = last @ invert_se3(before)
    out = motion @ last
    # Re-orthonormalise the rotation (two products of float32 matrices drift slightly).
    U, _, Vh = torch.linalg.svd(out[:3, :3])
    out = out.clone()
    out[:3, :3] = U @ Vh
    return out.detach()


def track(rgb, depth, camera_intrinsics: Intrinsics, gmap: GaussianMap, init_world_to_cam: torch.Tensor,
          cfg: TrackingConfig = TrackingConfig(), render_settings: RenderSettings = RenderSettings(), *,
          frame: int | None = None) -> TrackingResult:
    """Estimate the world_to_cam of one observed frame against ``gmap`` (frozen).

    Args:
        rgb: [H, W, 3] float in [0, 1] (tensor or NumPy array; moved to the map's device/dtype).
        depth: [H, W] metres, 0 = invalid.
        camera_intrinsics: the frame's pinhole intrinsics (width/height must match the images).
        gmap: the map; not modified and receives no gradients.
        init_world_to_cam: [4, 4] starting estimate (e.g. :func:`initial_pose`).
        cfg: solver and loss settings.
        render_settings: passed to the renderer (backend, cut-offs, background).
        frame: frame index, only for log and error messages.

    Raises:
        EngineError: bad shapes, an empty map, no valid pixel (map does not cover the view, or
            no valid depth), or a non-finite estimate.
    """
    t0 = time.perf_counter()
    dev, dt = gmap.means.device, gmap.means.dtype
    obs_rgb, obs_depth, T0 = _check_inputs(rgb, depth, camera_intrinsics, gmap, init_world_to_cam, frame, dev, dt)
    edge = None
    if cfg.use_edge_mask:
        edge = edge_mask(obs_rgb, cfg.edge_threshold, cfg.edge_mode, cfg.edge_block_grid)
    if cfg.solver == "adam":
        res = _track_adam(obs_rgb, obs_depth, edge, camera_intrinsics, gmap, T0, cfg, render_settings, frame)
    elif cfg.solver == "gn":
        res = _track_gn(obs_rgb, obs_depth, edge, camera_intrinsics, gmap, T0, cfg, render_settings, frame)
    else:
        raise EngineError(f"unknown tracking solver {cfg.solver!r} (adam | gn)" + where(frame=frame, param="solver"))
    if not bool(torch.isfinite(res.world_to_cam).all()):
        raise EngineError("tracking produced a non-finite pose" + where(frame=frame, param="world_to_cam"))
    res.seconds = time.perf_counter() - t0
    log.debug("frame %s: %s tracking %d renders, %d iterations, loss %.5f, converged %s, %.2f s", frame,
              cfg.solver, res.renders, res.iterations, res.final_loss, res.converged, res.seconds)
    return res


# ----------------------------------------------------------------------------- helpers


def _as_tensor(x) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach()
    return torch.from_numpy(np.array(x, copy=True))  # a copy: frames may be read-only arrays


def _check_inputs(rgb, depth, K: Intrinsics, gmap: GaussianMap, T0, frame, dev, dt):
    rgb_t = _as_tensor(rgb).to(device=dev, dtype=dt)
    depth_t = _as_tensor(depth).to(device=dev, dtype=dt)
    H, W = int(K.height), int(K.width)
    if tuple(rgb_t.shape) != (H, W, 3):
        raise EngineError(f"rgb has shape {tuple(rgb_t.shape)}, expected ({H}, {W}, 3) from the intrinsics"
                          + where(frame=frame, param="rgb"))
    if tuple(depth_t.shape) != (H, W):
        raise EngineError(f"depth has shape {tuple(depth_t.shape)}, expected ({H}, {W})" + where(frame=frame, param="depth"))
    if len(gmap) == 0:
        raise EngineError("cannot track against an empty map" + where(frame=frame, param="gmap"))
    T0 = torch.as_tensor(T0)
    if tuple(T0.shape) != (4, 4) or not bool(torch.isfinite(T0).all()):
        raise EngineError(f"init_world_to_cam must be a finite [4, 4] matrix, got shape {tuple(T0.shape)}"
                          + where(frame=frame, param="init_world_to_cam"))
    depth_t = torch.where(torch.isfinite(depth_t), depth_t, torch.zeros_like(depth_t))
    return rgb_t, depth_t, T0.detach().to(device=dev, dtype=dt)


def _render(gmap: GaussianMap, K: Intrinsics, T: torch.Tensor, settings: RenderSettings,
            pose_delta: torch.Tensor | None = None) -> RenderOutput:
    cam = Camera.from_intrinsics(K, T)
    return render(gmap.means.detach(), gmap.log_scales.detach(), gmap.opacity_logits.detach(),
                  gmap.colors.detach(), cam, pose_delta=pose_delta, render_features=False, settings=settings)


def _detached(out: RenderOutput) -> RenderOutput:
    return RenderOutput(rgb=out.rgb.detach(), depth=out.depth.detach(), alpha=out.alpha.detach(), features=None,
                        visible=out.visible, touched=out.touched, radii=out.radii, stats=out.stats)


def _loss(out: RenderOutput, obs_rgb, obs_depth, edge, cfg: TrackingConfig, frame):
    return tracking_loss(out.rgb, out.depth, out.alpha, obs_rgb, obs_depth, edge, lambda_t=cfg.lambda_t,
                         alpha_mask=cfg.alpha_mask, rgb_boundary_threshold=cfg.rgb_boundary_threshold, frame=frame)


# ----------------------------------------------------------------------------- adam


def _track_adam(obs_rgb, obs_depth, edge, K, gmap, T0, cfg: TrackingConfig, settings, frame) -> TrackingResult:
    dev, dt = T0.device, T0.dtype
    rho = torch.zeros(3, device=dev, dtype=dt, requires_grad=True)
    theta = torch.zeros(3, device=dev, dtype=dt, requires_grad=True)
    opt = torch.optim.Adam([{"params": [rho], "lr": cfg.lr_trans}, {"params": [theta], "lr": cfg.lr_rot}])
    T = T0.clone()
    history: list[float] = []
    best = (math.inf, T0, None)
    converged = False
    last_out, last_T = None, T
    steps = 0
    for _ in range(max(1, cfg.iters)):
        out = _render(gmap, K, T, settings, pose_delta=torch.cat([rho, theta]))
        loss = _loss(out, obs_rgb, obs_depth, edge, cfg, frame)
        value = float(loss.total.detach())
        history.append(value)
        last_out, last_T = out, T
        if cfg.keep_best and value < best[0]:
            best = (value, T, _detached(out))
        opt.zero_grad(set_to_none=False)
        loss.total.backward()
        opt.step()
        steps += 1
        with torch.no_grad():
            tau = torch.cat([rho, theta])
            T = se3_exp(tau) @ T
            rho.zero_()
            theta.zero_()
        if float(tau.norm()) < cfg.converge_eps:
            converged = True
            break
    if cfg.keep_best:
        final_loss, T_out, out = best
        render_T = T_out
    else:
        T_out, out, render_T = T, last_out, last_T
        final_loss = history[-1]
    return TrackingResult(world_to_cam=T_out.detach(), iterations=steps, renders=len(history), converged=converged,
                          final_loss=final_loss, seconds=0.0, loss_history=history, render=_detached(out),
                          render_world_to_cam=render_T.detach())


# ----------------------------------------------------------------------------- gn


@dataclass
class _Level:
    """One pyramid level: observation and the rendered model (camera-k) at scale 2^-l."""

    fx: float
    fy: float
    cx: float
    cy: float
    obs_pts: torch.Tensor  # [P, 3] observed points (camera of the observed frame), valid depth only
    obs_grey: torch.Tensor  # [P] observed intensity at those pixels
    obs_color_ok: torch.Tensor  # [P] bool: edge mask and rgb boundary at those pixels
    vert: torch.Tensor  # [h, w, 3] model vertex map (camera k), 0 where invalid
    normal: torch.Tensor  # [h, w, 3] model normals (unit, facing the camera), 0 where invalid
    geo_ok: torch.Tensor  # [h, w] bool, vertex and normal valid
    grey_grad: torch.Tensor | None  # [1, 3, h, w] model intensity, d/du, d/dv (grid_sample); None: no colour term
    color_ok: torch.Tensor | None  # [1, 1, h, w] float: 1 where model intensity (and neighbours) valid


def _pool_masked(x: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """2x average pooling of [H, W, C] over valid pixels; a coarse pixel is valid only if all
    four fine pixels are (avoids averaging across depth edges and holes)."""
    H, W = valid.shape
    H2, W2 = H // 2, W // 2
    x = x[: 2 * H2, : 2 * W2]
    v = valid[: 2 * H2, : 2 * W2]
    xs = x.reshape(H2, 2, W2, 2, -1)
    vs = v.reshape(H2, 2, W2, 2)
    ok = vs.all(dim=3).all(dim=1)
    return xs.mean(dim=(1, 3)), ok


def _backproject(z: torch.Tensor, fx, fy, cx, cy) -> torch.Tensor:
    """[h, w] depth -> [h, w, 3] camera points at pixel centres (u + 0.5, v + 0.5)."""
    h, w = z.shape
    u = torch.arange(w, device=z.device, dtype=z.dtype) + 0.5
    v = torch.arange(h, device=z.device, dtype=z.dtype) + 0.5
    x = (u[None, :] - cx) / fx * z
    y = (v[:, None] - cy) / fy * z
    return torch.stack([x, y, z], dim=-1)


def _normals(vert: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Normals of a vertex map from central differences, oriented towards the camera."""
    dx = torch.zeros_like(vert)
    dy = torch.zeros_like(vert)
    dx[:, 1:-1] = vert[:, 2:] - vert[:, :-2]
    dy[1:-1] = vert[2:] - vert[:-2]
    ok = torch.zeros_like(valid)
    ok[1:-1, 1:-1] = valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1]
    n = torch.cross(dx, dy, dim=-1)
    norm = n.norm(dim=-1, keepdim=True)
    ok = ok & (norm[..., 0] > 0)
    n = n / norm.clamp_min(1e-12)
    flip = (n * vert).sum(-1, keepdim=True) > 0
    n = torch.where(flip, -n, n)
    return n * ok[..., None], ok


def _blur(img: torch.Tensor, passes: int) -> torch.Tensor:
    """``passes`` x separable binomial [1, 2, 1] / 4 blur of an [h, w] image (reflect border)."""
    if passes <= 0:
        return img
    k = torch.tensor([0.25, 0.5, 0.25], dtype=img.dtype, device=img.device)
    x = img[None, None]
    for _ in range(passes):
        x = F.conv2d(F.pad(x, (1, 1, 0, 0), mode="reflect"), k.view(1, 1, 1, 3))
        x = F.conv2d(F.pad(x, (0, 0, 1, 1), mode="reflect"), k.view(1, 1, 3, 1))
    return x[0, 0]


def _smooth_depth(z: torch.Tensor, valid: torch.Tensor, rel_jump: float, dilate: int) -> torch.Tensor:
    """[h, w] bool: no 4-neighbour depth differs by more than ``rel_jump`` x depth, with the
    failing pixels dilated by ``dilate`` pixels. Splatting blends foreground and background
    over a band of ~1-2 pixels at depth edges (and the un-normalised depth there is a mix),
    so the model is only trusted away from them. ``rel_jump <= 0`` disables the test."""
    if rel_jump <= 0:
        return valid
    zz = torch.where(valid, z, torch.zeros_like(z))
    jump = torch.zeros_like(z)
    jump[:, 1:] = torch.maximum(jump[:, 1:], (zz[:, 1:] - zz[:, :-1]).abs())
    jump[:, :-1] = torch.maximum(jump[:, :-1], (zz[:, 1:] - zz[:, :-1]).abs())
    jump[1:] = torch.maximum(jump[1:], (zz[1:] - zz[:-1]).abs())
    jump[:-1] = torch.maximum(jump[:-1], (zz[1:] - zz[:-1]).abs())
    bad = (jump > rel_jump * zz.clamp_min(1e-6)) & valid
    if dilate > 0:
        k = 2 * dilate + 1
        bad = F.max_pool2d(bad.to(z.dtype)[None, None], k, stride=1, padding=dilate)[0, 0] > 0.5
    return valid & ~bad


@dataclass
class _ObsLevel:
    """The observation's part of a pyramid level (fixed for the frame, built once)."""

    fx: float
    fy: float
    cx: float
    cy: float
    pts: torch.Tensor  # [P, 3] observed points, valid depth only
    grey: torch.Tensor  # [P] observed intensity at those pixels
    color_ok: torch.Tensor  # [P] bool: edge mask and rgb boundary at those pixels


def _uses_color(cfg: TrackingConfig) -> bool:
    return bool(cfg.gn_use_color and cfg.lambda_t > 0)


def _obs_levels(obs_rgb, obs_depth, edge, K: Intrinsics, cfg: TrackingConfig) -> list[_ObsLevel]:
    """Observation pyramid, fine to coarse (it does not depend on the render, so a frame
    builds it once for all its renders)."""
    obs_ok = obs_depth > 0
    col_ok = obs_rgb.sum(-1) > cfg.rgb_boundary_threshold
    if edge is not None:
        col_ok = col_ok & edge
    fx, fy, cx, cy = float(K.fx), float(K.fy), float(K.cx), float(K.cy)
    o_stack = torch.stack([obs_depth, obs_rgb.mean(-1), col_ok.to(obs_depth.dtype)], -1)
    o_valid = obs_ok
    levels = []
    for lvl in range(max(1, cfg.gn_levels)):
        if lvl > 0:
            if o_stack.shape[1] // 2 < cfg.gn_min_width:
                break
            o_stack, o_valid = _pool_masked(o_stack, o_valid)
            # The colour mask survives pooling if any fine pixel had it (edges are thin).
            o_stack[..., 2] = (o_stack[..., 2] > 0).to(o_stack.dtype)
            fx, fy, cx, cy = fx / 2, fy / 2, cx / 2, cy / 2
        pts = _backproject(o_stack[..., 0], fx, fy, cx, cy)[o_valid]
        grey = _blur(o_stack[..., 1], cfg.gn_blur)[o_valid] if _uses_color(cfg) else pts.new_zeros(0)
        levels.append(_ObsLevel(fx, fy, cx, cy, pts, grey, (o_stack[..., 2] > 0.5)[o_valid]))
    return levels


def _build_levels(obs: list[_ObsLevel], out: RenderOutput, cfg: TrackingConfig) -> list[_Level]:
    """The pyramid for one render: the model's vertex / normal maps (and, with the photometric
    term, its intensity and gradients) at each level of ``obs``; coarse to fine."""
    alpha = out.alpha.detach()
    model_ok = alpha > cfg.alpha_mask
    # Un-normalised rendered depth, as in eq. 6: mapping fits exactly this quantity to the
    # sensor depth, so it is the model's prediction of the observation.
    model_z = torch.where(model_ok, out.depth.detach(), torch.zeros_like(alpha))
    m_stack = torch.stack([model_z, out.rgb.detach().mean(-1)], -1)
    m_valid = model_ok
    levels = []
    for lvl, ol in enumerate(obs):
        if lvl > 0:
            m_stack, m_valid = _pool_masked(m_stack, m_valid)
        mz = torch.where(m_valid, m_stack[..., 0], torch.zeros_like(m_stack[..., 0]))
        smooth = m_valid & _smooth_depth(mz, m_valid, cfg.gn_depth_edge, cfg.gn_edge_dilate)
        vert = _backproject(mz, ol.fx, ol.fy, ol.cx, ol.cy)
        normal, geo_ok = _normals(vert, smooth)
        grey_grad = color_ok = None
        if _uses_color(cfg):
            g = _blur(m_stack[..., 1], cfg.gn_blur)
            gx, gy = image_gradient(g, dark_eps=0.0)
            # Photometric samples need the blur + gradient stencil inside valid model pixels.
            mv = smooth.to(g.dtype)[None, None]
            r = 1 + 2 * max(0, cfg.gn_blur)
            color_ok = (F.max_pool2d(1.0 - mv, 2 * r + 1, stride=1, padding=r) < 0.5).to(g.dtype)
            grey_grad = torch.stack([g, gx, gy])[None]
        levels.append(_Level(
            fx=ol.fx, fy=ol.fy, cx=ol.cx, cy=ol.cy, obs_pts=ol.pts, obs_grey=ol.grey,
            obs_color_ok=ol.color_ok, vert=vert, normal=normal, geo_ok=geo_ok,
            grey_grad=grey_grad, color_ok=color_ok))
    return levels[::-1]  # coarse to fine


def _huber_weight(r: torch.Tensor, k: float) -> torch.Tensor:
    a = r.abs()
    return torch.where(a <= k, torch.ones_like(a), k / a.clamp_min(1e-12))


def _gn_level(lv: _Level, M: torch.Tensor, cfg: TrackingConfig) -> tuple[torch.Tensor, int]:
    """Gauss-Newton iterations on one level; returns the updated M (float64) and the count."""
    h, w = lv.geo_ok.shape
    X = lv.obs_pts
    dt = X.dtype
    n_it = 0
    wd = (1.0 - cfg.lambda_t) / cfg.gn_depth_sigma ** 2
    wc = cfg.lambda_t / cfg.gn_color_sigma ** 2
    for _ in range(max(1, cfg.gn_iters)):
        n_it += 1
        R, t = M[:3, :3].to(dt), M[:3, 3].to(dt)
        p = X @ R.T + t
        z = p[:, 2]
        zs = z.clamp_min(1e-6)
        u = lv.fx * p[:, 0] / zs + lv.cx
        v = lv.fy * p[:, 1] / zs + lv.cy
        inside = (z > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        # --- point-to-plane (nearest pixel association)
        flat = v.clamp(0, h - 1).long() * w + u.clamp(0, w - 1).long()
        ok_g = inside & lv.geo_ok.reshape(-1).index_select(0, flat)
        nrm = lv.normal.reshape(-1, 3).index_select(0, flat)
        vtx = lv.vert.reshape(-1, 3).index_select(0, flat)
        r_g = (nrm * (p - vtx)).sum(-1)
        ok_g = ok_g & (r_g.abs() < cfg.gn_max_depth_residual)
        Jg = torch.cat([nrm, torch.cross(p, nrm, dim=-1)], -1)
        wg = _huber_weight(r_g / cfg.gn_depth_sigma, cfg.gn_huber) * ok_g * wd
        # Rows [J | r] scaled by sqrt(weight): one small product A^T A gives H and g together.
        rows = [torch.cat([Jg, r_g[:, None]], -1) * wg.sqrt()[:, None]]
        # --- photometric (bilinear)
        if _uses_color(cfg):
            grid = torch.stack([2 * u / w - 1, 2 * v / h - 1], -1)[None, None]
            smp = F.grid_sample(lv.grey_grad, grid, mode="bilinear", padding_mode="border", align_corners=False)[0, :, 0]
            cok = F.grid_sample(lv.color_ok, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0, 0, 0]
            ok_c = inside & lv.obs_color_ok & (cok > 0.999)
            r_c = smp[0] - lv.obs_grey
            gu, gvv = smp[1], smp[2]
            a = torch.stack([gu * lv.fx / zs, gvv * lv.fy / zs,
                             -(gu * lv.fx * p[:, 0] + gvv * lv.fy * p[:, 1]) / (zs * zs)], -1)
            Jc = torch.cat([a, torch.cross(p, a, dim=-1)], -1)
            wcol = _huber_weight(r_c / cfg.gn_color_sigma, cfg.gn_huber) * ok_c * wc
            rows.append(torch.cat([Jc, r_c[:, None]], -1) * wcol.sqrt()[:, None])
        A = torch.cat(rows, 0).double()
        AtA = A.T @ A
        Hm, gv = AtA[:6, :6], AtA[:6, 6]
        if int(ok_g.sum()) < 6:
            break
        Hd = Hm + cfg.gn_damping * torch.diag(torch.diagonal(Hm)) + 1e-12 * torch.eye(6, dtype=Hm.dtype, device=Hm.device)
        try:
            delta = -torch.linalg.solve(Hd, gv)
        except RuntimeError:  # singular: degenerate view (e.g. one plane, no texture)
            break
        if not bool(torch.isfinite(delta).all()):
            break
        M = se3_exp(delta) @ M
        if float(delta.norm()) < cfg.converge_eps:
            break
    return M, n_it


def _track_gn(obs_rgb, obs_depth, edge, K, gmap, T0, cfg: TrackingConfig, settings, frame) -> TrackingResult:
    T = T0.double()
    history: list[float] = []
    iters = 0
    converged = False
    out, render_T = None, T0
    obs = _obs_levels(obs_rgb, obs_depth, edge, K, cfg)
    for _ in range(max(1, cfg.gn_renders)):
        render_T = T.to(T0.dtype)
        with torch.no_grad():
            out = _render(gmap, K, render_T, settings)
            history.append(float(_loss(out, obs_rgb, obs_depth, edge, cfg, frame).total))
            levels = _build_levels(obs, out, cfg)
            M = torch.eye(4, dtype=torch.float64, device=T0.device)
            for lv in levels:
                M, n = _gn_level(lv, M, cfg)
                iters += n
            T = invert_se3(M) @ T
            step = float(se3_log(M).norm())
        log.debug("frame %s: gn render %d loss %.6f step %.3g", frame, len(history), history[-1], step)
        if step < cfg.converge_eps:
            converged = True
            break
    return TrackingResult(world_to_cam=T.to(T0.dtype), iterations=iters, renders=len(history), converged=converged,
                          final_loss=history[-1], seconds=0.0, loss_history=history, render=_detached(out),
                          render_world_to_cam=render_T.detach())
