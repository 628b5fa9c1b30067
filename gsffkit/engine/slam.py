"""The SLAM loop: one deterministic pass over the observations with explicit state.

    for each observation (in order):
        track            pose of the frame (frame 0: identity; the world is the first camera)
        keyframe rule    visibility IoU with the last keyframe (eq. 7) + motion/interval guards
        if keyframe:
            grow         Gaussians for the unexplained pixels, downsampled at rho_pc
            map          optimise the window (+ replay) with colour/depth L1 + eq. 8 regulariser
            prune        transparent / oversized Gaussians
            features     feature-only pass on the labelled window views (eq. 9), if a prior
            checkpoint   map + state (+ RNG state) into checkpoint_dir

There are no threads and no globals: everything a frame needs is in :class:`SlamState`, and
every random draw comes from ``SlamState.generator`` (a torch.Generator seeded with
``cfg.seed``), which is checkpointed, so an interrupted run resumed from its last checkpoint
ends bit for bit where the uninterrupted run does. The engine never sees ground truth: it
takes :class:`gsffkit.structures.Observation` and a :class:`gsffkit.structures.PriorSource`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import resource
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence, Union

import numpy as np
import torch

from gsffkit.engine import checkpoint as ckpt
from gsffkit.engine import closure, mapping, quality, tracking
from gsffkit.engine import features as feat
from gsffkit.engine.config import SlamConfig
from gsffkit.engine.context import (
    NewKeyframe,
    RunContext,
    add_time,
    count,
    keyframe_view,
    load_images,
    mapping_colour,
    move_view,
)
from gsffkit.engine.keyframes import Keyframe, decide
from gsffkit.engine.lie import se3_exp, se3_log
from gsffkit.engine.state import SlamResult, SlamState, new_state
from gsffkit.errors import EngineError, where
from gsffkit.structures import Intrinsics, Observation, PriorSource

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- events
@dataclass(frozen=True)
class FrameTracked:
    """Sent after each frame's pose is known (and its keyframe decision made)."""

    position: int  # position in the processed sequence
    index: int  # Observation.index
    total: int  # frames to process
    world_to_cam: np.ndarray  # [4, 4] float64
    is_keyframe: bool
    num_keyframes: int
    num_gaussians: int
    tracking_iterations: int
    elapsed_s: float  # since the run (or resume) started
    fps: float  # frames processed in this session / elapsed_s


@dataclass(frozen=True)
class KeyframeAdded:
    position: int
    index: int
    keyframe_id: int
    reason: str  # "first" | "overlap" | "motion" | "interval"
    iou: float
    added: int  # Gaussians added by growth


@dataclass(frozen=True)
class MapUpdated:
    position: int
    index: int
    num_gaussians: int
    pruned: int
    mapping_loss: float
    feature_loss: float


SlamEvent = Union[FrameTracked, KeyframeAdded, MapUpdated]
EventFn = Callable[[SlamEvent], None]


# ----------------------------------------------------------------------------- the loop
def run_slam(observations: Sequence[Observation], priors: PriorSource | None, cfg: SlamConfig, *,
             callback: EventFn | None = None, checkpoint_dir: str | Path | None = None, resume: bool = False,
             device: torch.device | str = "cpu") -> SlamResult:
    """Run the SLAM loop over ``observations`` (random access; keyframes are re-read from it).

    Args:
        observations: the frames in processing order (a list or a lazy sequence).
        priors: semantic supervision (kind "labels" / "none"), or None.
        cfg: the resolved config (presets in :mod:`gsffkit.engine.config`).
        callback: receives :class:`FrameTracked`, :class:`KeyframeAdded`, :class:`MapUpdated`;
            an exception raised there stops the run (the last checkpoint stays resumable).
        checkpoint_dir: where map + state are written at each keyframe (None: no checkpoints).
        resume: continue from the checkpoint in ``checkpoint_dir`` (fails if there is none,
            or if it was written with another config or sequence).
        device: torch device for the map and the images.
    """
    device = torch.device(device)
    num_classes = _check_priors(priors, cfg)
    prior_dim = int(priors.feature_dim) if priors is not None and priors.kind == "features" and cfg.features.enabled else 0
    run = RunContext(observations, priors, num_classes, cfg, callback, device, prior_dim)
    total = len(observations)
    if total == 0:
        raise EngineError("no observations to process" + where(param="frames"))
    if resume:
        if checkpoint_dir is None or not ckpt.exists(checkpoint_dir):
            raise EngineError("nothing to resume: no checkpoint" + where(path=checkpoint_dir))
        state = ckpt.load(checkpoint_dir, cfg, observations, device)
        log.info("resuming at frame position %d/%d (%d keyframes, %d Gaussians)", state.position, total,
                 len(state.keyframes), len(state.gmap))
    else:
        state = new_state(cfg, device)
    t_start = time.perf_counter()
    start_pos = state.position
    for pos in range(state.position, total):
        obs = observations[pos]
        rgb, depth = load_images(obs, device)
        t0 = time.perf_counter()
        trgb, tdepth, tintr = downscale_images(rgb, depth, obs.intrinsics, cfg.tracking_downscale)
        iters, residual, converged = 0, float("nan"), True
        exposure = (1.0, 0.0)
        rendered = None  # a render at the tracked pose, at the tracking resolution
        inliers = None  # its depth inlier ratio, where tracking already measured it
        if pos == 0:
            w2c = torch.eye(4, dtype=torch.float64)
        else:
            prev = torch.stack(state.world_to_cams)
            init = tracking.initial_pose(prev, cfg.tracking)
            try:
                res, inliers = _track(state, trgb, tdepth, tintr, init.to(device), cfg, int(obs.index))
                w2c = res.world_to_cam.detach().to("cpu", torch.float64)
                iters = int(res.iterations)
                residual, converged = float(res.final_loss), bool(res.converged)
                exposure = tuple(float(v) for v in res.exposure)
                if cfg.reuse_tracking_render and res.render is not None:
                    rendered = res.render
                else:
                    inliers = None  # measured on a render the quality record does not use
            except EngineError as exc:
                log.warning("tracking failed at frame %d (%s); keeping the initial pose", obs.index, exc)
                count(state, "tracking_failures")
                w2c = init.detach().to("cpu", torch.float64)
                converged = False
            if not bool(torch.isfinite(w2c).all()):
                raise EngineError("tracking produced a non-finite pose" + where(frame=obs.index))
        state.world_to_cams.append(w2c)
        state.frame_indices.append(int(obs.index))
        t0 = add_time(state, "tracking", t0)

        # keyframe rule on the visibility at the tracked pose
        w2c_dev = w2c.to(device, state.gmap.means.dtype)
        if rendered is None and len(state.gmap):
            with torch.no_grad():
                rendered = mapping.render_map(state.gmap, tintr, w2c_dev, cfg.render)
            count(state, "renders")
        visible = rendered.visible if rendered is not None else torch.zeros(0, dtype=torch.bool, device=device)
        if inliers is None:
            inliers = quality.inlier_ratio(rendered, tdepth, cfg.tracking.quality_depth_tol) if pos else float("nan")
        _record_quality(state, pos, int(obs.index), residual, inliers, iters, converged, cfg)
        last = state.keyframes.last
        valid = depth[depth > 0]
        median_depth = float(valid.median()) if valid.numel() else 1.0
        decision = decide(visible, w2c, last.visible if last else None, last.world_to_cam if last else None,
                          state.frames_since_keyframe + 1, median_depth, cfg.keyframes)
        t0 = add_time(state, "keyframes", t0)

        if decision.is_keyframe:
            _keyframe(state, NewKeyframe(pos, obs, rgb, depth, tintr, w2c, w2c_dev, rendered, decision, exposure),
                      run)
            state.frames_since_keyframe = 0
        else:
            state.frames_since_keyframe += 1
        state.position = pos + 1
        count(state, "frames")
        if decision.is_keyframe and checkpoint_dir is not None:
            t0 = time.perf_counter()
            ckpt.save(checkpoint_dir, state, cfg, observations)
            add_time(state, "checkpoint", t0)
        elapsed = time.perf_counter() - t_start
        if callback is not None:
            callback(FrameTracked(pos, obs.index, total, w2c.numpy().copy(), decision.is_keyframe,
                                  len(state.keyframes), len(state.gmap), iters, elapsed,
                                  (pos + 1 - start_pos) / max(elapsed, 1e-9)))
    state.timings["total"] = state.timings.get("total", 0.0) + (time.perf_counter() - t_start)
    degraded = [q for q in state.quality if q.degraded]
    if degraded:
        log.warning("tracking degraded on %d of %d frames (first at frame %d); the trajectory may be wrong from "
                    "there (run.json tracking_quality lists them)", len(degraded), len(state.quality),
                    degraded[0].index)
    if checkpoint_dir is not None:  # the final map + state (the run folder's checkpoint/)
        ckpt.save(checkpoint_dir, state, cfg, observations)
    kfs = state.keyframes.keyframes
    return SlamResult(
        world_to_cam=torch.stack(state.world_to_cams).numpy(),
        frame_indices=tuple(state.frame_indices),
        keyframe_positions=tuple(k.position for k in kfs),
        keyframe_indices=tuple(k.index for k in kfs),
        gmap=state.gmap,
        timings=dict(state.timings),
        peak_memory_mb=peak_memory_mb(device),
        counts=dict(state.counts),
        num_classes=num_classes,
        quality=tuple(state.quality),
        loops=tuple(state.loops),
        decoder=state.decoder,
    )


def _track(state: SlamState, rgb, depth, intr: Intrinsics, init: torch.Tensor, cfg: SlamConfig,
           index: int) -> tuple[tracking.TrackingResult, float | None]:
    """Track one frame; when the result is flagged (``tracking.recover``; the depth-inlier or
    the residual-jump test of gsffkit.engine.quality), track again with a wider search (one
    more, coarser pyramid level and twice the renders) from the previous pose, from the initial
    guess and from the previous pose solving for the turn first (``gn_rotation_first``), and
    keep the result with the most depth inliers (a residual-jump check alone cannot tell a hard
    frame from a lost one). Returns the result and its depth inlier ratio at ``result.render``
    (None when the recovery pass is off and nothing measured it)."""
    tc = cfg.tracking
    res = tracking.track(rgb, depth, intr, state.gmap, init, tc, cfg.render, frame=index)
    if not tc.recover:
        return res, None
    best = quality.inlier_ratio(res.render, depth, tc.quality_depth_tol)
    flagged = quality.assess(state.quality, len(state.quality), index, float(res.final_loss), best,
                             int(res.iterations), bool(res.converged), tc)
    if not (math.isfinite(best) and flagged.degraded):
        return res, best
    wide = dataclasses.replace(tc, gn_levels=tc.gn_levels + 1, gn_min_width=max(8, tc.gn_min_width // 2),
                               gn_renders=2 * tc.gn_renders, iters=2 * tc.iters)
    turn_first = dataclasses.replace(wide, gn_rotation_first=True)
    previous = state.world_to_cams[-1].to(init.device, init.dtype)
    recovered = False
    for start, how in ((previous, wide), (init, wide), (previous, turn_first)):
        try:
            cand = tracking.track(rgb, depth, intr, state.gmap, start, how, cfg.render, frame=index)
        except EngineError:
            continue
        ratio = quality.inlier_ratio(cand.render, depth, tc.quality_depth_tol)
        if math.isfinite(ratio) and ratio > best:
            res, best, recovered = cand, ratio, True
    count(state, "tracking_retries")
    if recovered:
        count(state, "tracking_recoveries")
        log.info("frame %d: tracking retried with a wider search; depth inlier ratio now %.2f", index, best)
    return res, best


WARN_FRAMES = 5
"""Degraded frames warned about one by one; the rest are counted in the final warning."""


def _record_quality(state: SlamState, pos: int, index: int, residual: float, inliers: float, iterations: int,
                    converged: bool, cfg: SlamConfig) -> None:
    q = quality.assess(state.quality, pos, index, residual, inliers, iterations, converged, cfg.tracking)
    state.quality.append(q)
    if q.degraded:
        count(state, "tracking_degraded")
        if state.counts["tracking_degraded"] <= WARN_FRAMES:
            log.warning("tracking degraded at frame %d (%s): depth inlier ratio %.2f, residual %.4g%s", index,
                        q.degraded, inliers, residual, "" if converged else ", not converged")


def _check_priors(priors: PriorSource | None, cfg: SlamConfig) -> int:
    if priors is None or priors.kind == "none" or not cfg.features.enabled:
        return 0
    feat.check_prior(priors.kind, priors.num_classes, cfg.feature_dim, int(getattr(priors, "feature_dim", 0) or 0))
    return int(priors.num_classes) if priors.kind == "labels" else 0


def downscale_images(rgb: torch.Tensor, depth: torch.Tensor, intr, factor: int):
    """Images for tracking at 1/factor resolution: rgb 2x2..kxk block means, depth the mean of
    a block whose pixels are all valid (0 otherwise, so depth edges do not blend), intrinsics
    via Intrinsics.resized (consistent with the pixel-centre convention)."""
    if factor <= 1:
        return rgb, depth, intr
    H, W = depth.shape
    h, w = H // factor, W // factor
    r = rgb[: h * factor, : w * factor].reshape(h, factor, w, factor, 3).mean(dim=(1, 3))
    d = depth[: h * factor, : w * factor].reshape(h, factor, w, factor)
    ok = (d > 0).all(dim=3).all(dim=1)
    d = torch.where(ok, d.mean(dim=(1, 3)), torch.zeros_like(ok, dtype=depth.dtype))
    cropped = dataclasses.replace(intr, width=w * factor, height=h * factor)  # drop the remainder rows/cols
    return r, d, cropped.resized(w, h)


def _keyframe(state: SlamState, new: NewKeyframe, run: RunContext) -> None:
    """Grow, map, prune and (with a label prior) train features for keyframe ``new``."""
    if run.cfg.loops.enabled:
        t0 = time.perf_counter()
        new = closure.close_loop(state, new, run)
        add_time(state, "loops", t0)
    cfg, callback, device, num_classes = run.cfg, run.callback, run.device, run.num_classes
    pos, obs, depth, rendered = new.position, new.obs, new.depth, new.rendered
    w2c_dev = new.world_to_cam_dev
    t0 = time.perf_counter()
    full = rendered if cfg.tracking_downscale == 1 else None  # growth needs the full resolution
    if full is None and len(state.gmap):
        with torch.no_grad():
            full = mapping.render_map(state.gmap, obs.intrinsics, w2c_dev, cfg.render)
        count(state, "renders")
    first = len(state.keyframes) == 0
    kid = len(state.keyframes)
    if first:
        valid = depth[depth > 0]
        max_depth = float(valid.max()) if valid.numel() else 0.0
        state.scene_radius = max_depth / cfg.mapping.scene_radius_depth_ratio
    rho = cfg.mapping.first_rho_pc if (first and cfg.mapping.first_rho_pc is not None) else cfg.mapping.rho_pc
    state.gmap, added = mapping.grow(state.gmap, mapping_colour(new.rgb, new.exposure, cfg), depth,
                                     obs.intrinsics, w2c_dev, full, cfg.mapping, state.generator, kid, rho)
    count(state, "added", added)
    t0 = add_time(state, "growth", t0)

    # window cutoff with the visibility seen before growth (refreshed after mapping below)
    seen = rendered.visible.clone() if rendered is not None else torch.zeros(0, dtype=torch.bool, device=device)
    state.keyframes.add(Keyframe(pos, int(obs.index), new.world_to_cam, seen, new.exposure), cfg.keyframes)
    if callback is not None:
        callback(KeyframeAdded(pos, int(obs.index), kid, new.decision.reason, new.decision.iou, added))

    ids = list(state.keyframes.window) + state.keyframes.replay(cfg.keyframes.replay, state.generator)
    views = [keyframe_view(state, state.keyframes.keyframes[i].position,
                           state.keyframes.keyframes[i].world_to_cam.to(device, torch.float32), run,
                           state.keyframes.keyframes[i].exposure)
             for i in ids]
    iters = cfg.mapping.first_iterations if first else cfg.mapping.iterations
    # the newest pose_window window keyframes (ids[0] is the new one) get their poses refined;
    # keyframe 0 fixes the world frame, replay views stay fixed (MonoGS)
    free = [j < cfg.mapping.pose_window and ids[j] != 0 for j in range(len(ids))]
    settled = _settled(state, pos, cfg.mapping.settled_age) if cfg.mapping.settled_step < 1 else None
    state.gmap, mstats = mapping.optimise(state.gmap, views, cfg.mapping, cfg.render, state.generator, iters,
                                          free_poses=free, settled=settled)
    count(state, "mapping_renders", mstats.renders)
    for j, kf_id in enumerate(ids):
        if free[j]:
            _move_keyframe(state, kf_id, mstats.world_to_cams[j], cfg.mapping.pose_correction)
    w2c_dev = state.keyframes.keyframes[kid].world_to_cam.to(device, w2c_dev.dtype)
    before = len(state.gmap)
    state.gmap, keep = mapping.prune(state.gmap, cfg.mapping, state.scene_radius)
    pruned = before - len(state.gmap)
    if pruned:
        state.keyframes.apply_keep(keep)
    count(state, "pruned", pruned)
    # refresh the new keyframe's visibility now that its own Gaussians exist (MonoGS updates
    # keyframe visibility during mapping)
    with torch.no_grad():
        out = mapping.render_map(state.gmap, new.tracking_intrinsics, w2c_dev, cfg.render)  # as frames
    state.keyframes.keyframes[kid].visible = out.visible.clone()
    count(state, "renders")
    t0 = add_time(state, "mapping", t0)

    fstats_loss = float("nan")
    if num_classes:
        lviews = [feat.LabelledView(v.intrinsics, v.world_to_cam, v.labels) for v in views if v.labels is not None]
        state.gmap, fstats = feat.optimise_features(state.gmap, lviews, num_classes, cfg.features, cfg.render,
                                                    state.generator)
        fstats_loss = fstats.final_loss
        count(state, "feature_renders", fstats.renders)
        add_time(state, "features", t0)
    elif run.prior_dim:  # a feature prior (eq. 11)
        state.gmap, state.decoder, fstats = feat.optimise_feature_priors(
            state.gmap, _decoder(state, run), _feature_views(state, ids, views, run), cfg.features, cfg.render,
            state.generator)
        fstats_loss = fstats.final_loss
        count(state, "feature_renders", fstats.renders)
        add_time(state, "features", t0)
    if not cfg.cache_keyframes:  # keep only the window's views; replay views are re-read
        keep_pos = {state.keyframes.keyframes[i].position for i in state.keyframes.window}
        state.views = {p: v for p, v in state.views.items() if p in keep_pos}
    if state.feature_views:  # HxWxM targets are large: only the window's are kept, replay ones re-read
        window_pos = {state.keyframes.keyframes[i].position for i in state.keyframes.window}
        state.feature_views = {p: v for p, v in state.feature_views.items() if p in window_pos}
    if callback is not None:
        callback(MapUpdated(pos, int(obs.index), len(state.gmap), pruned, mstats.final_loss, fstats_loss))


def _decoder(state: SlamState, run: RunContext) -> feat.FeatureDecoder:
    """The run's eq. 11 decoder, created at the first feature pass (seeded by cfg.seed)."""
    if state.decoder is None:
        vocab = getattr(run.priors, "vocabulary", None)
        if vocab is not None and vocab.dim != run.prior_dim:
            raise EngineError(f"the prior's vocabulary embeddings are {vocab.dim}-d but its features "
                              f"{run.prior_dim}-d" + where(param="vocabulary"))
        state.decoder = feat.FeatureDecoder.new(run.cfg.feature_dim, run.prior_dim, run.cfg.seed, device=run.device,
                                                dtype=state.gmap.features.dtype, vocabulary=vocab)
    return state.decoder


def _feature_views(state: SlamState, ids: list[int], views: list[mapping.View], run: RunContext) -> list[feat.FeatureView]:
    """The feature-prior views of keyframes ``ids`` (mapping ``views``, same order), at their
    current poses; keyframes whose frame has no prior (sparse priors) are left out."""
    out = []
    for kf_id, v in zip(ids, views, strict=True):
        kf = state.keyframes.keyframes[kf_id]
        if kf.position not in state.feature_views:
            pf = run.priors.get(kf.index)
            state.feature_views[kf.position] = None if pf is None else feat.feature_view(
                pf, v.intrinsics, v.world_to_cam, run.prior_dim, run.device)
        fv = state.feature_views[kf.position]
        if fv is not None:
            out.append(dataclasses.replace(fv, world_to_cam=v.world_to_cam))
    return out


def _settled(state: SlamState, position: int, age: int) -> torch.Tensor:
    """[N] bool: the Gaussians created by keyframes outside the window and at least ``age``
    frames before ``position`` (mapping.MappingConfig.settled_step)."""
    kfs = state.keyframes.keyframes
    old = torch.zeros(len(kfs), dtype=torch.bool, device=state.gmap.created_at.device)
    old[[k for k in state.keyframes.outside_window() if kfs[k].position <= position - age]] = True
    return old[state.gmap.created_at]


def _move_keyframe(state: SlamState, kf_id: int, world_to_cam: torch.Tensor,
                   rule: str = "reference") -> None:
    """Give keyframe ``kf_id`` a refined pose: its record, its cached view, its frame's
    trajectory entry, and the frames around it (``MappingConfig.pose_correction``):
    "reference": the frames tracked after it up to the next keyframe keep their pose relative
    to it (the keyframe is their reference, as in ORB-SLAM); "interpolate": a frame between
    this keyframe and a neighbouring one gets the fraction of the correction given by its
    position between them (1 at this keyframe, 0 at the neighbour; frames after the newest
    keyframe take all of it)."""
    kfs = state.keyframes.keyframes
    kf = kfs[kf_id]
    old = kf.world_to_cam
    new = world_to_cam.detach().to("cpu", torch.float64)
    kf.world_to_cam = new
    move_view(state, kf.position, world_to_cam)
    correction = torch.linalg.inv(old) @ new  # w2c_f <- w2c_f @ old^-1 @ new keeps w2c_f @ old^-1
    end = kfs[kf_id + 1].position if kf_id + 1 < len(kfs) else len(state.world_to_cams)
    state.world_to_cams[kf.position] = new
    if rule == "reference":
        for f in range(kf.position + 1, end):
            state.world_to_cams[f] = state.world_to_cams[f] @ correction
        return
    xi = se3_log(correction)
    start = kfs[kf_id - 1].position if kf_id > 0 else kf.position
    newest = kf_id + 1 == len(kfs)
    for f in range(start + 1, kf.position):  # after the previous keyframe: 0 -> 1
        state.world_to_cams[f] = state.world_to_cams[f] @ se3_exp((f - start) / (kf.position - start) * xi)
    for f in range(kf.position + 1, end):  # before the next keyframe: 1 -> 0
        frac = 1.0 if newest else (end - f) / (end - kf.position)
        state.world_to_cams[f] = state.world_to_cams[f] @ se3_exp(frac * xi)


def peak_memory_mb(device: torch.device | str) -> float:
    """Peak memory: torch.cuda.max_memory_allocated on CUDA, the process's max RSS on CPU."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    return rss / 1024.0 if not math.isnan(rss) else 0.0
