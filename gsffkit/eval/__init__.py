"""Evaluation of a run against the sequence's ground truth. Every number carries its protocol.

``evaluate_run(run_dir, store)`` (what ``gsffkit eval`` and the run stage call) computes:

- ATE RMSE, SE(3) Umeyama, camera centres, over all processed frames, and again over the
  keyframes only (MonoGS's frame set), plus RPE over consecutive frames;
- PSNR / SSIM / depth L1 on every ``every``-th processed frame (positions 0, every, 2 every ...
  of the processed list, keyframes included), rendered from the final map at the estimated
  poses (world_to_cam = inverse of the trajectory's cam_to_world), rendered rgb clamped to
  [0, 1] (as MonoGS does); frame values are averaged over frames;
- mIoU / pixel accuracy / per-class IoU on the same frames when the run has semantics and the
  store has labels: labels decoded from the rendered feature map (:func:`decode_labels`);
- render fps: frames rendered per second of render calls over those frames (features included
  when the run is semantic);
- LPIPS: recorded as unavailable (no offline backbone weights here).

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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gsffkit.errors import EvalError, GsffError
from gsffkit.eval.align import Alignment, umeyama
from gsffkit.eval.render_metrics import (
    DEPTH_L1_DESCRIPTION, PSNR_DESCRIPTION, SSIM_DESCRIPTION, Unavailable, depth_l1_cm, lpips_unavailable,
    psnr, ssim,
)
from gsffkit.eval.semantic_metrics import (
    ConfusionAccumulator, SemanticProtocol, SemanticResult, confusion, decode_labels, semantic_metrics,
)
from gsffkit.eval.trajectory_metrics import AteProtocol, AteResult, RpeResult, ate, rpe

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrameRenderMetrics:
    index: int  # store frame index
    psnr_db: float
    ssim: float | None
    depth_l1_cm: float
    render_s: float


@dataclass(frozen=True)
class RenderEval:
    """Rendering metrics over a stated frame set."""

    psnr_db: float  # mean of per-frame PSNR
    ssim: float | None  # mean of per-frame SSIM (None when pytorch-msssim is missing)
    depth_l1_cm: float  # mean of per-frame depth L1
    render_fps: float
    frames: tuple[FrameRenderMetrics, ...]
    resolution: tuple[int, int]  # (W, H) rendered
    frame_set: str
    render_features: bool
    backend: str = ""
    frames_without_depth: int = 0  # GT depth all invalid: PSNR over all pixels, no depth L1

    def to_dict(self) -> dict:
        return {
            "frames_without_depth": self.frames_without_depth,
            "psnr_db": self.psnr_db, "ssim": self.ssim, "depth_l1_cm": self.depth_l1_cm,
            "render_fps": self.render_fps, "num_frames": len(self.frames), "resolution": list(self.resolution),
            "frame_set": self.frame_set, "render_features": self.render_features, "backend": self.backend,
            "protocols": {"psnr": PSNR_DESCRIPTION + "; mean over frames", "ssim": SSIM_DESCRIPTION,
                          "depth_l1": DEPTH_L1_DESCRIPTION,
                          "render_fps": "frames / seconds spent in render() over the evaluated frames"
                          + (" (rgb + depth + features)" if self.render_features else " (rgb + depth)")},
            "per_frame": [dataclasses.asdict(f) for f in self.frames],
        }


@dataclass(frozen=True)
class RunMetrics:
    """Everything ``evaluate_run`` measured; ``metrics.json`` is ``to_dict()``."""

    run_dir: str
    sequence: str
    num_frames: int  # processed frames
    num_keyframes: int
    ate: tuple[AteResult, ...]  # [all frames, keyframes only] (those computable)
    rpe: RpeResult | None
    render: RenderEval | None
    semantic: SemanticResult | None
    unavailable: tuple[Unavailable, ...]
    eval_seconds: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ate_rmse_cm(self) -> float | None:
        """The headline ATE: RMSE, SE(3), all frames, in cm (None without GT poses)."""
        for a in self.ate:
            if a.protocol == AteProtocol():
                return a.value_cm
        return None

    def to_dict(self) -> dict:
        return _finite({
            "run_dir": self.run_dir, "sequence": self.sequence, "num_frames": self.num_frames,
            "num_keyframes": self.num_keyframes,
            "ate": [a.to_dict() for a in self.ate],
            "ate_rmse_cm": self.ate_rmse_cm,
            "rpe": self.rpe.to_dict() if self.rpe else None,
            "render": self.render.to_dict() if self.render else None,
            "semantic": self.semantic.to_dict() if self.semantic else None,
            "unavailable": [u.to_dict() for u in self.unavailable],
            "eval_seconds": self.eval_seconds, "extra": self.extra,
        })


def _finite(x):
    """JSON-safe copy: non-finite floats become None (e.g. PSNR of identical images)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def run_resolution(info, store_size: tuple[int, int]) -> tuple[int, int]:
    """(W, H) the run processed frames at, from RunInfo.extra (``resolution`` [W, H], or
    ``width``/``height``, or ``downscale`` k -> round(W0 / k), round(H0 / k)), else the store's."""
    ex = info.extra or {}
    if ex.get("resolution"):
        w, h = ex["resolution"]
        return int(w), int(h)
    if ex.get("width") and ex.get("height"):
        return int(ex["width"]), int(ex["height"])
    if ex.get("downscale") and float(ex["downscale"]) != 1.0:
        k = float(ex["downscale"])
        return int(round(store_size[0] / k)), int(round(store_size[1] / k))
    return store_size


def resize_frame(rgb: np.ndarray, depth: np.ndarray, labels: np.ndarray | None, intrinsics, size):
    """Resize as the run stage does: rgb INTER_AREA, depth / labels INTER_NEAREST."""
    w, h = size
    if (intrinsics.width, intrinsics.height) == (w, h):
        return rgb, depth, labels, intrinsics
    import cv2

    rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
    if labels is not None:
        dt = labels.dtype
        labels = cv2.resize(labels.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST).astype(dt)
    return rgb, depth, labels, intrinsics.resized(w, h)


def _run_render_settings(paths, cls):
    """The RenderSettings the run used (config.json ``engine.render``), else the defaults."""
    from gsffkit.config import from_dict

    try:
        doc = json.loads(paths.config.read_text())
        return from_dict(cls, doc["engine"]["render"])
    except (OSError, KeyError, TypeError, ValueError, GsffError) as exc:
        log.debug("render settings not read from %s (%s); using defaults", paths.config, exc)
        return cls()


def _open_store(info):
    from gsffkit.io.store import SequenceStore  # noqa: PLC0415 (the io stage, only when needed)

    return SequenceStore(Path(info.store_path))


def evaluate_run(run_dir: str | Path, store=None, *, every: int = 5, render_settings=None,
                 device: str | None = None, backend: str | None = None, progress=None,
                 write: bool = True) -> RunMetrics:
    """Evaluate run folder ``run_dir`` against ``store`` (a FrameSource with ground truth;
    default: the store the run read, ``RunInfo.store_path``). Writes ``metrics.json`` and
    ``report/`` (report.md + report.json) atomically unless ``write`` is False.

    ``render_settings`` default: the run's own (config.json ``engine.render``), else
    RenderSettings(); ``backend`` replaces its backend. ``device`` default: cuda when the run
    used it and it is available, else cpu.
    """
    from gsffkit.runinfo import RunPaths, read_run_info
    from gsffkit.trajectory import read_tum

    t_start = time.perf_counter()
    run_dir = Path(run_dir)
    paths = RunPaths(run_dir)
    info = read_run_info(run_dir)
    if every < 1:
        raise EvalError(f"every must be >= 1, got {every} (param=every)")
    traj = read_tum(paths.trajectory)
    frame_idx = list(info.frame_indices)
    if len(traj) != len(frame_idx):
        raise EvalError(f"trajectory has {len(traj)} poses but run.json lists {len(frame_idx)} processed frames"
                        f" (path={paths.trajectory})")
    if not frame_idx:
        raise EvalError(f"run processed no frame (path={paths.info})")
    opened = store is None
    if opened:
        store = _open_store(info)
    try:
        return _evaluate(run_dir, paths, info, traj, store, every, render_settings, device, backend, progress,
                         write, t_start)
    finally:
        if opened and hasattr(store, "close"):
            store.close()


def _evaluate(run_dir, paths, info, traj, store, every, render_settings, device, backend, progress, write,
              t_start):
    import torch

    from gsffkit.engine.gaussians import GaussianMap
    from gsffkit.geometry import invert_se3
    from gsffkit.log import report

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

    # ---------------------------------------------------------------- rendering
    render_eval, sem = None, None
    if not paths.map.is_file():
        unavailable.append(Unavailable("render", f"no map checkpoint at {paths.map}"))
    else:
        from gsffkit.engine.render import Camera, RenderSettings, render

        settings = render_settings or _run_render_settings(paths, RenderSettings)
        if backend:
            settings = dataclasses.replace(settings, backend=backend)
        if device is None:
            device = "cuda" if str(info.device).startswith("cuda") and torch.cuda.is_available() else "cpu"
        gmap = GaussianMap.load(paths.map, device=device)
        K = int(info.num_classes)
        semantic = K >= 2 and gmap.feature_dim >= K and bool(store.info.has_labels)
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
            rgb, depth, labels, intr = resize_frame(fr.rgb, fr.depth, fr.labels, fr.intrinsics, size)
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
            dl1 = depth_l1_cm(out.depth.float(), gt_depth) if bool(mask.any()) else float("nan")
            rows.append(FrameRenderMetrics(int(frame_idx[k]), p, s, dl1, dt))
            if acc is not None and labels is not None:
                pred_lab = decode_labels(out.features, K).cpu().numpy()
                acc.update(pred_lab, labels)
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
        )
        if acc is not None:
            try:
                sem = acc.result(SemanticProtocol(), class_names=info.class_names)
            except EvalError as exc:
                unavailable.append(Unavailable("semantic", str(exc)))
    unavailable.append(lpips_unavailable())
    metrics = RunMetrics(
        run_dir=str(run_dir), sequence=info.sequence, num_frames=len(frame_idx), num_keyframes=len(kf_pos),
        ate=tuple(ates), rpe=rpe_res, render=render_eval, semantic=sem, unavailable=tuple(unavailable),
        eval_seconds=time.perf_counter() - t_start,
    )
    if write:
        from gsffkit.atomic import atomic_write_text
        from gsffkit.eval.report import write_report

        atomic_write_text(paths.metrics, json.dumps(metrics.to_dict(), indent=2, allow_nan=False) + "\n")
        write_report(run_dir, metrics)
    log.info("evaluated %s: ATE %.3f cm", run_dir, metrics.ate_rmse_cm if metrics.ate_rmse_cm is not None
             else float("nan"))
    return metrics


__all__ = [
    "Alignment", "AteProtocol", "AteResult", "ConfusionAccumulator", "FrameRenderMetrics", "RenderEval",
    "RpeResult", "RunMetrics", "SemanticProtocol", "SemanticResult", "Unavailable", "ate", "confusion",
    "decode_labels", "depth_l1_cm", "evaluate_run", "psnr", "resize_frame", "rpe", "run_resolution",
    "semantic_metrics", "ssim", "umeyama",
]
