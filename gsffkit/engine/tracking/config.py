"""Tracking configuration and result records (see :mod:`gsffkit.engine.tracking`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch

from gsffkit.config import bounded, check_fields
from gsffkit.engine.render.api import RenderOutput

Solver = Literal["adam", "gn"]
PoseInit = Literal["constant_velocity", "previous"]


@dataclass(frozen=True)
class TrackingConfig:
    """Tracking settings. Every default names its source. Ranges (``bounded``): weights and
    ratios in [0, 1], rates and tolerances >= 0, scales > 0; render, iteration and level counts
    >= 1 (our bound: the solvers always make one, 0 used to act as 1)."""

    solver: Solver = "gn"
    """"gn" (ours, 3-4 renders and no backward; the cpu preset) or "adam" (paper/MonoGS, up to
    ``iters`` renders with backward; more accurate on imperfect maps, see the module docstring).
    Default gn; the engine's presets choose (paper preset: adam)."""
    iters: int = bounded(100, ge=1)
    """adam: renders (= Adam steps) per frame at most (MonoGS tracking_itr_num 100)."""
    lr_rot: float = bounded(0.003, ge=0)
    """adam: learning rate of the rotation part theta (MonoGS cam_rot_delta 0.003)."""
    lr_trans: float = bounded(0.001, ge=0)
    """adam: learning rate of the translation part rho (MonoGS cam_trans_delta 0.001)."""
    converge_eps: float = bounded(1e-4, ge=0)
    """Stop when the norm of the 6-vector update [rho, theta] is below this (MonoGS 1e-4)."""
    lambda_t: float = bounded(0.9, ge=0, le=1)
    """Colour weight of eq. 6 (paper silent; MonoGS alpha 0.9 TUM, 0.95 Replica; we pick 0.9)."""
    alpha_mask: float = bounded(0.95, ge=0, le=1)
    """Visibility mask m_v: rendered alpha above this (MonoGS opacity > 0.95)."""
    rgb_boundary_threshold: float = bounded(0.01, ge=0)
    """Colour term ignores observed pixels whose rgb sum is <= this (MonoGS 0.01)."""
    edge_threshold: float = bounded(1.1, ge=0)
    """Edge mask m_e: gradient > edge_threshold x median (MonoGS 1.1 global on TUM; 4 per block
    on Replica)."""
    edge_mode: Literal["global", "block"] = "global"
    """Median over the whole image ("global", MonoGS's TUM rule, default) or per block
    ("block", MonoGS's Replica rule)."""
    edge_block_grid: int = bounded(32, ge=1)
    """Blocks per side in "block" mode (MonoGS 32 x 32 blocks)."""
    use_edge_mask: bool = True
    """Apply m_e to the colour term (paper eq. 6, MonoGS). False: all pixels (our ablation)."""
    init: PoseInit = "constant_velocity"
    """Initial pose rule of :func:`initial_pose`: "constant_velocity" (SplaTAM forward_prop,
    here as an SE(3) composition) or "previous" (MonoGS)."""
    keep_best: bool = False
    """adam: return the rendered pose with the lowest loss instead of the last one (SplaTAM keeps
    the min-loss candidate; MonoGS keeps the last: default False)."""
    gn_renders: int = bounded(4, ge=1)
    """gn: renders per frame at most (our measurement: each render cuts the error ~10x; 3-4
    reach the adam solver's accuracy from 2 cm / 1 deg)."""
    gn_iters: int = bounded(10, ge=1)
    """gn: Gauss-Newton iterations per pyramid level and render (our measurement)."""
    gn_levels: int = bounded(3, ge=1)
    """gn: pyramid levels (2x average pooling; levels coarser than gn_min_width are skipped)."""
    gn_min_width: int = bounded(40, ge=1)
    """gn: a pyramid level narrower than this many pixels is not used (our choice)."""
    gn_damping: float = bounded(1e-4, ge=0)
    """gn: Levenberg-Marquardt damping, times diag(H) (our choice; small, GN is well posed on a
    textured, multi-plane view)."""
    gn_depth_sigma: float = bounded(0.01, gt=0)
    """gn: scale (m) of the point-to-plane residual (our choice, ~ depth noise at 1-2 m)."""
    gn_depth_noise_power: float = bounded(0.0, ge=0)
    """gn: the depth-noise scale of an observed point grows as (z / gn_depth_ref)^power: its
    point-to-plane row is divided by that factor (residual and Jacobian, so the weight falls as
    its square and the Huber threshold widens with it). Structured-light and stereo depth
    (Kinect v1: Khoshelham & Elberink 2012; Nguyen et al. 2012) has noise growing as z^2.
    Default 0 (every depth alike); the run sets 1 when the reader reports such a sensor
    (gsffkit.engine.config.adapt_to_sequence, where the measurements are)."""
    gn_depth_ref: float = bounded(1.5, gt=0)
    """gn: the depth (m) at which a point's noise scale is gn_depth_sigma (our choice: the
    middle of indoor RGB-D range, 1-2 m)."""
    gn_color_sigma: float = bounded(0.05, gt=0)
    """gn: scale of the grey-intensity residual (our choice)."""
    gn_huber: float = bounded(2.0, gt=0)
    """gn: Huber threshold in units of the residual scale (our choice)."""
    gn_max_depth_residual: float = bounded(0.1, gt=0)
    """gn: point-to-plane correspondences farther than this (m) are rejected (our choice)."""
    gn_depth_edge: float = bounded(0.05, ge=0)
    """gn: model pixels next to a depth jump larger than this fraction of the depth are not
    used (splats blend across depth edges; our measurement on the synthetic room). 0: off."""
    gn_edge_dilate: int = bounded(1, ge=0)
    """gn: pixels by which the depth-edge band is widened (our measurement)."""
    gn_blur: int = bounded(0, ge=0)
    """gn: passes of a [1, 2, 1] / 4 blur applied to both grey images before the photometric
    term (2 passes ~ sigma 1 px), against the pixel-scale splat detail that bilinear resampling
    of a fixed render does not predict. Default 0 (off): in our measurements 2 passes helped on
    raw back-projected maps and hurt on mapped ones."""
    gn_exposure: bool = True
    """gn: estimate the frame's affine exposure (gain, bias) against the map at every render
    and apply it to the observed intensities of the photometric term (MonoGS optimises a
    per-frame (a, b) in tracking; here it is matched in closed form, see
    :func:`gsffkit.engine.tracking.gn.estimate_exposure`). No effect without colour. Default on
    (ours, benchmarks/results/tracking_ablation.md, with interpolated keyframe corrections):
    synthetic scenes with auto exposure, low-texture office 2.05 -> 1.13 cm and clutter 0.55 ->
    0.44; a fixed-exposure room pays 0.39 -> 0.43 and TUM fr1/rpy 2.79 -> 2.81. Most RGB-D
    cameras expose automatically."""
    gn_exposure_block: int = bounded(4, ge=1)
    """gn_exposure: match the exposure on the means of square blocks of this many pixels (at
    the tracking resolution), blocks at least 90 % shared; 1 = single pixels. Block means of
    the image are as smooth as the render's, so the render's own smoothness no longer reads as
    lower contrast: on fixed-exposure synthetic scenes the matched gain's 90th-percentile error
    |gain - 1| falls from 0.031 to 0.010 (room) and from 0.167 to 0.088 (Kinect-like depth
    holes). Default 4 (ours, benchmarks/results/tracking_ablation.md): room 0.43 -> 0.38 cm,
    the other scenes within their spread; with ``mapping.exposure_compensation`` it is what
    keeps the fixed-exposure scenes under 0.5 cm."""
    normalised_depth: bool = False
    """The model's depth is the rendered depth divided by alpha, as mapping fits it with
    ``mapping.normalised_depth`` (the two go together). Default off (eq. 6: un-normalised); the
    run turns it on for depth whose noise does not grow with range
    (gsffkit.engine.config.adapt_to_sequence)."""
    normalised_alpha_mask: float = bounded(0.8, ge=0, le=1)
    """gn with ``normalised_depth``: the depth term's model pixels are those with rendered alpha
    over this, not ``alpha_mask`` (the colour term and the exposure match keep that): the
    normalised depth holds on partly covered surface too, and MonoGS's 0.95 left a fast,
    low-resolution run too few pixels (the synthetic room at 160x120, every 4th frame, lost
    track from its third frame). Ours (benchmarks/results/tracking_ablation.md): 0.8 keeps
    that run on track and gives the rooms 0.37 / 0.31 / 0.24 cm against 0.32 / 0.28 / 0.23 at
    0.95; 0.5 (for both terms) room-s0 0.43."""
    gn_use_color: bool = True
    """gn: include the photometric term (False: depth only, an ablation)."""
    quality_depth_tol: float = bounded(0.05, gt=0)
    """Tracking quality (gsffkit.engine.quality): a pixel is a depth inlier when the map's depth
    there is within this many metres of the observed (ours: 5 cm, well above Kinect noise at
    1-3 m; a wrong pose moves most surfaces farther)."""
    quality_min_inliers: float = bounded(0.5, ge=0, le=1)
    """Tracking quality: a frame whose depth inlier ratio falls below this is flagged (ours:
    well-tracked frames measured 0.95 on the synthetic room and at least 0.77 on both 7-Scenes
    redkitchen windows; the room's frames shuffled 0.15-0.50)."""
    quality_residual_jump: float = bounded(4.0, gt=0)
    """Tracking quality: a frame whose final residual exceeds this times the median of the
    frames before it is flagged (ours)."""
    recover: bool = True
    """When a tracked frame is flagged by the tracking-quality check (its depth inlier ratio under
    ``quality_min_inliers``, or its residual over ``quality_residual_jump`` times the median
    before it), track it again with a wider search from the previous pose, from the initial
    guess and from the previous pose solving for the turn first (``gn_rotation_first``), and
    keep the result with the most depth inliers (gsffkit.engine.slam; ours: the anchors'
    tracking-failure check, re-initialising from the previous pose). Default on (ours,
    benchmarks/results/tracking_ablation.md): the fast-rotation synthetic room at seeds 21 / 22 /
    23 / 31 lost track without it (75.8 / 10.1 / 3.56 / 12.2 cm: residual jumps at 0.51-0.53
    inliers, which an inlier test alone lets through, and starts a fast turn off, from which the
    full solve slides sideways), 0.15 / 0.15 / 0.16 / 0.18 cm with it; TUM fr1/rpy 2.78 -> 2.65
    cm (10 frames flagged); the sequences where no frame is flagged (redkitchen, the suite's
    synthetic scenes) do not change."""
    gn_rotation_first: bool = False
    """gn: on the first render, solve for the rotation alone (the camera turning about its
    centre) through the pyramid before the full solve. Where the start is off by a fast turn, the
    full solve can settle on a sideways slide that explains the far surfaces as well (ours). The
    recovery pass (``recover``) tries it as one of its starts; default off for the first pass."""
    gn_native: bool = True
    """gn: build the normal equations with the compiled kernel on CPU when it is available
    (same math as the torch code, which runs otherwise and is its test reference; ours:
    tracking ~2x faster on the 7-Scenes benchmark, benchmarks/results/tracking.md)."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass
class TrackingResult:
    """Outcome of :func:`track` for one frame.

    world_to_cam: [4, 4] estimate (map's device/dtype, no grad).
    iterations: adam steps, or gn Gauss-Newton iterations summed over levels and renders.
    renders: renderer calls made (with a backend whose per-Gaussian outputs cost an extra pass,
        gsplat, one more no-grad render gives the returned ``render`` its visibility).
    converged: the final update norm fell below ``converge_eps``.
    final_loss: eq. 6 at the last rendered pose (``render_world_to_cam``); gn: with the
        observation in its matched ``exposure``.
    seconds: wall time of the call.
    loss_history: eq. 6 at every render, in order.
    render: the last render (detached), e.g. for the keyframe rule's visibility.
    render_world_to_cam: the pose of ``render`` (equals ``world_to_cam`` up to the last, below-
        threshold update when converged).
    exposure: the (gain, bias) the gn solver matched the observation to the map with
        (``gn_exposure``; (1, 0) otherwise).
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
    exposure: tuple[float, float] = (1.0, 0.0)
