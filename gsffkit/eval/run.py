"""Evaluation of a run against the sequence's ground truth. Every number carries its protocol.

``evaluate_run(run_dir, store)`` (what ``gsffkit eval`` and the run stage call) computes:
- ATE RMSE, SE(3) Umeyama, camera centres, over all processed frames, and again over the
  keyframes only (MonoGS's frame set), plus RPE over consecutive frames;
- PSNR / SSIM / depth L1 on every ``every``-th processed frame (positions 0, every, 2 every ...
  of the processed list, keyframes included), rendered from the final map at the estimated
  poses (world_to_cam = inverse of the trajectory's cam_to_world), rendered rgb clamped to
  [0, 1] (as MonoGS does); frame values are averaged over frames;
- mIoU / pixel accuracy / per-class IoU on the same frames when the run has semantics and the
  store has labels: labels decoded from the rendered feature map (:func:`decode_labels`); for
  a feature-prior run through the decoder and eq. 12 over its vocabulary, each entry mapped to
  the store's class id of the same name (:func:`gsffkit.engine.features.vocabulary_class_ids`);
- render fps: frames rendered per second of render calls over those frames (features included
  when the run is semantic);
- LPIPS: recorded as not computed, with the reason (:mod:`gsffkit.eval.lpips`: no weights
  given, torchvision missing, ...); a bad ``lpips_weights`` file fails before any work.

With ``write`` the run's ``report/`` (report.md, report.json, index.html) is written as well;
``report_frames`` evaluated frames (evenly spread) keep their GT and rendered images for it.

Frames stored at another resolution than the run used (``--downscale`` / ``--resolution``;
``RunInfo.extra["resolution"] = [W, H]``) are resized as the run resized them: rgb with
INTER_AREA, depth and labels with INTER_NEAREST, intrinsics with ``Intrinsics.resized``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch

from gsffkit.atomic import atomic_write_text
from gsffkit.config import from_dict
from gsffkit.engine.checkpoint import load_decoder, load_map
from gsffkit.engine.features import decode_vocabulary_labels, vocabulary_class_ids
from gsffkit.engine.render import Camera, RenderSettings, render
from gsffkit.errors import EvalError, GsffError
from gsffkit.eval.lpips import lpips_status, resolve_weights
from gsffkit.eval.records import (
    EvalDetails,
    FrameImages,
    FrameRenderMetrics,
    RenderEval,
    RunMetrics,
    TrajectoryDetails,
)
from gsffkit.eval.render_metrics import Unavailable, depth_l1_cm, psnr, rendered_depth, ssim
from gsffkit.eval.report import write_report
from gsffkit.eval.semantic_metrics import ConfusionAccumulator, SemanticProtocol, decode_labels
from gsffkit.eval.trajectory_metrics import AteProtocol, AteResult, ate, rotation_scale, rpe
from gsffkit.frames import resize_frame
from gsffkit.geometry import invert_se3
from gsffkit.log import report
from gsffkit.runinfo import RunPaths, read_run_info, run_resolution
from gsffkit.structures import FrameSource
from gsffkit.trajectory import read_tum

log = logging.getLogger(__name__)


def _run_engine_config(paths) -> dict:
    """The run's resolved engine config (config.json ``engine``), {} when it cannot be read."""
    try:
        engine = json.loads(paths.config.read_text())["engine"]
        if isinstance(engine, dict):
            return engine
        raise TypeError(f"engine is a {type(engine).__name__}")
    except (OSError, KeyError, TypeError, ValueError) as exc:
        log.debug("engine config not read from %s (%s); using defaults", paths.config, exc)
        return {}


def _run_render_settings(engine: dict, cls):
    """The RenderSettings the run used (``engine.render``), else the defaults."""
    try:
        return from_dict(cls, engine["render"])
    except (KeyError, TypeError, ValueError, GsffError) as exc:
        log.debug("render settings not in the run's config (%s); using defaults", exc)
        return cls()


def _run_normalised_depth(engine: dict) -> bool:
    """Whether the run's mapping fitted the rendered depth divided by alpha
    (``engine.mapping.normalised_depth``); False when the config does not say."""
    mapping = engine.get("mapping")
    return bool(mapping.get("normalised_depth", False)) if isinstance(mapping, dict) else False


def _vocabulary_classes(names, seq_info, unavailable: list) -> tuple[int, np.ndarray | None]:
    """(K, class id per vocabulary entry) of a feature-prior run, matched by name against the
    store's class names (:func:`gsffkit.engine.features.vocabulary_class_ids`); (0, None) and
    an Unavailable entry when no name matches."""
    class_names = tuple(seq_info.class_names)
    K = int(seq_info.num_classes) or len(class_names)
    ids = vocabulary_class_ids(names, class_names)
    if not class_names or not bool((ids >= 1).any()):
        unavailable.append(Unavailable("semantic", "no vocabulary name of the feature prior matches a class name "
                                                   "of the sequence"))
        return 0, None
    return K, ids


def evaluate_run(run_dir: str | Path, store: FrameSource, *, every: int = 5, render_settings=None,
                 device: str | None = None, backend: str | None = None, progress=None,
                 write: bool = True, lpips_weights: str | Path | None = None,
                 report_frames: int = 4) -> RunMetrics:
    """Evaluate run folder ``run_dir`` against ``store`` (a FrameSource with ground truth:
    the sequence store the run read; :func:`gsffkit.pipeline.evaluate` finds it). Writes
    ``metrics.json`` and ``report/`` (report.md + report.json) atomically unless ``write`` is False.

    ``render_settings`` default: the run's own (config.json ``engine.render``), else
    RenderSettings(); ``backend`` replaces its backend. ``device`` default: cuda when the run
    used it and it is available, else cpu.
    """
    t_start = time.perf_counter()
    run_dir = Path(run_dir)
    paths = RunPaths(run_dir)
    info = read_run_info(run_dir)
    if every < 1:
        raise EvalError(f"every must be >= 1, got {every} (param=every)")
    if report_frames < 0:
        raise EvalError(f"report_frames must be >= 0, got {report_frames} (param=report_frames)")
    weights = resolve_weights(lpips_weights)
    traj = read_tum(paths.trajectory)
    frame_idx = list(info.frame_indices)
    if len(traj) != len(frame_idx):
        raise EvalError(f"trajectory has {len(traj)} poses but run.json lists {len(frame_idx)} processed frames"
                        f" (path={paths.trajectory})")
    if not frame_idx:
        raise EvalError(f"run processed no frame (path={paths.info})")
    return _evaluate(run_dir, paths, info, traj, store, every, render_settings, device, backend, progress,
                     write, t_start, weights, report_frames)


def _evaluate(run_dir, paths, info, traj, store, every, render_settings, device, backend, progress, write,
              t_start, weights=None, report_frames=4):
    frame_idx = list(info.frame_indices)
    n_store = len(store)
    bad = [i for i in frame_idx if not 0 <= i < n_store]
    if bad:
        raise EvalError(f"run frame {bad[0]} is not in the store ({n_store} frames) (frame={bad[0]})")
    est = traj.cam_to_world
    unavailable: list[Unavailable] = []

    # ---------------------------------------------------------------- trajectory
    gt = np.full((len(frame_idx), 4, 4), np.nan)
    eval_pos = list(range(0, len(frame_idx), every))
    eval_frames = {}
    total = len(frame_idx) + len(eval_pos)
    for k, i in enumerate(frame_idx):
        fr = store[i]
        if fr.cam_to_world is not None and fr.pose_valid:
            gt[k] = fr.cam_to_world
        if k % every == 0:
            eval_frames[k] = fr  # keep the frames we render later (already decoded)
        report(progress, "eval", k + 1, total, step="poses")
    kf_set = set(info.keyframe_indices)
    kf_pos = np.array([k for k, i in enumerate(frame_idx) if i in kf_set], dtype=np.int64)
    ates: list[AteResult] = []
    rpe_res = None
    rot_scale = None
    if np.all(np.isnan(gt)):
        unavailable.append(Unavailable("ate", "the sequence has no valid ground-truth pose"))
    else:
        for proto in (AteProtocol(), AteProtocol(frames="keyframes")):
            try:
                ates.append(ate(est, gt, keyframes=kf_pos, protocol=proto))
            except EvalError as exc:
                unavailable.append(Unavailable(f"ate[{proto.frames}]", str(exc)))
        try:
            rpe_res = rpe(est, gt, delta=1)
        except EvalError as exc:
            unavailable.append(Unavailable("rpe", str(exc)))
        try:  # 15-frame steps (half the run on runs under 31 frames)
            rot_scale = rotation_scale(est, gt, delta=min(15, max(1, (len(est) - 1) // 2)))
        except EvalError as exc:
            unavailable.append(Unavailable("rotation_scale", str(exc)))
    traj_details = _trajectory_details(est, gt, frame_idx, kf_pos, ates)
    keep_images = set(np.unique(np.linspace(0, len(eval_pos) - 1, min(report_frames, len(eval_pos)))
                                .round().astype(int)).tolist()) if report_frames else set()
    images: list[FrameImages] = []

    # ---------------------------------------------------------------- rendering
    render_eval, sem = None, None
    if not paths.map.is_file():
        unavailable.append(Unavailable("render", f"no map checkpoint at {paths.map}"))
    else:
        engine = _run_engine_config(paths)
        settings = render_settings or _run_render_settings(engine, RenderSettings)
        normalised = _run_normalised_depth(engine)
        if backend:
            settings = dataclasses.replace(settings, backend=backend)
        if device is None:
            device = "cuda" if str(info.device).startswith("cuda") and torch.cuda.is_available() else "cpu"
        gmap = load_map(paths.checkpoint, device=device)
        K = int(info.num_classes)
        decoder = load_decoder(paths.checkpoint, device=device)
        class_ids = None  # feature-prior run: vocabulary index -> dataset class id
        if decoder is not None and decoder.vocabulary is not None:
            K, class_ids = _vocabulary_classes(decoder.vocabulary.names, store.info, unavailable)
        semantic = K >= 2 and (class_ids is not None or gmap.feature_dim >= K) and bool(store.info.has_labels)
        if K >= 2 and not semantic:
            reason = ("the store has no labels" if not store.info.has_labels
                      else f"map features ({gmap.feature_dim}) < num_classes ({K})")
            unavailable.append(Unavailable("semantic", reason))
        acc = ConfusionAccumulator(K) if semantic else None
        size = run_resolution(info, store.info.intrinsics.size)
        have_ssim = True
        rows: list[FrameRenderMetrics] = []
        render_time = 0.0
        used_backend = ""
        for n, k in enumerate(eval_pos):
            fr = eval_frames[k]
            fr = resize_frame(fr, size)
            rgb, depth, labels, intr = fr.rgb, fr.depth, fr.labels, fr.intrinsics
            w2c = torch.as_tensor(invert_se3(est[k]), dtype=gmap.means.dtype, device=gmap.means.device)
            cam = Camera.from_intrinsics(intr, w2c)
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            with torch.no_grad():
                out = render(gmap.means, gmap.log_scales, gmap.opacity_logits, gmap.colors, cam,
                             features=gmap.features if semantic else None, render_features=semantic,
                             settings=settings)
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            dt = time.perf_counter() - t0
            render_time += dt
            if isinstance(out.stats, dict):
                used_backend = str(out.stats.get("backend", used_backend))
            gt_rgb = torch.as_tensor(rgb, dtype=torch.float32, device=out.rgb.device)
            gt_depth = torch.as_tensor(depth, dtype=torch.float32, device=out.rgb.device)
            pred = out.rgb.clamp(0.0, 1.0).float()
            mask = gt_depth > 0
            p = psnr(pred, gt_rgb, mask) if bool(mask.any()) else psnr(pred, gt_rgb)
            s = None
            if have_ssim:
                try:
                    s = ssim(pred, gt_rgb)
                except ImportError as exc:  # MissingExtraError: record once, carry on
                    have_ssim = False
                    unavailable.append(Unavailable("ssim", str(exc)))
            # the depth the map predicts: as its mapping fitted it (un-normalised, or / alpha)
            pred_depth = rendered_depth(out, normalised).float()
            dl1 = depth_l1_cm(pred_depth, gt_depth) if bool(mask.any()) else float("nan")
            rows.append(FrameRenderMetrics(int(frame_idx[k]), p, s, dl1, dt))
            pred_lab = None
            if acc is not None and labels is not None:
                if class_ids is not None:  # eq. 12 over the vocabulary, mapped to class ids
                    pred_lab = decode_vocabulary_labels(decoder(out.features), decoder.vocabulary.embeddings,
                                                        class_ids).cpu().numpy()
                else:
                    pred_lab = decode_labels(out.features, K).cpu().numpy()
                acc.update(pred_lab, labels)
            if write and n in keep_images:
                images.append(FrameImages.capture(frame_idx[k], gt_rgb, pred, gt_depth, pred_depth,
                                                  labels if pred_lab is not None else None, pred_lab))
            report(progress, "eval", len(frame_idx) + n + 1, total, step="render", psnr=p)
        psnrs = [r.psnr_db for r in rows]
        render_eval = RenderEval(
            psnr_db=float(np.mean(psnrs)),
            ssim=float(np.mean([r.ssim for r in rows])) if have_ssim else None,
            depth_l1_cm=float(np.nanmean([r.depth_l1_cm for r in rows])) if any(
                math.isfinite(r.depth_l1_cm) for r in rows) else float("nan"),
            render_fps=len(rows) / render_time if render_time > 0 else float("inf"),
            frames=tuple(rows), resolution=tuple(size),
            frame_set=f"every {every}th processed frame from position 0 ({len(rows)} of {len(frame_idx)}), keyframes included",
            render_features=semantic, backend=used_backend,
            frames_without_depth=sum(not math.isfinite(r.depth_l1_cm) for r in rows),
            depth_normalised=normalised,
        )
        if acc is not None:
            try:
                sem = acc.result(SemanticProtocol(), class_names=info.class_names or store.info.class_names)
            except EvalError as exc:
                unavailable.append(Unavailable("semantic", str(exc)))
    unavailable.append(lpips_status(weights))
    metrics = RunMetrics(
        run_dir=str(run_dir), sequence=info.sequence, num_frames=len(frame_idx), num_keyframes=len(kf_pos),
        ate=tuple(ates), rpe=rpe_res, rotation_scale=rot_scale, render=render_eval, semantic=sem,
        unavailable=tuple(unavailable),
        eval_seconds=time.perf_counter() - t_start, details=EvalDetails(traj_details, tuple(images)),
    )
    if write:
        atomic_write_text(paths.metrics, json.dumps(metrics.to_dict(), indent=2, allow_nan=False) + "\n")
        write_report(run_dir, metrics)
    log.info("evaluated %s: ATE %.3f cm", run_dir, metrics.ate_rmse_cm if metrics.ate_rmse_cm is not None
             else float("nan"))
    return metrics


def _trajectory_details(est, gt, frame_idx, kf_pos, ates) -> TrajectoryDetails:
    """Camera centres after the headline ATE's alignment and the error of each frame."""
    head = next((a for a in ates if a.protocol == AteProtocol()), None)
    pe = est[:, :3, 3]
    pg = gt[:, :3, 3]
    kf = np.zeros(len(frame_idx), dtype=bool)
    kf[kf_pos] = True
    if head is None:
        return TrajectoryDetails(np.asarray(frame_idx), kf, pe.copy(), pg.copy(), np.full(len(pe), np.nan),
                                 "not aligned: no ground truth")
    aligned = head.alignment.apply_points(pe)
    valid = np.all(np.isfinite(gt.reshape(len(gt), -1)), axis=1)
    err = np.where(valid, np.linalg.norm(aligned - np.where(valid[:, None], pg, 0.0), axis=1), np.nan)
    return TrajectoryDetails(np.asarray(frame_idx), kf, aligned, pg.copy(), err, head.protocol.describe())
