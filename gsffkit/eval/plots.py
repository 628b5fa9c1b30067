"""The report's figures, drawn with matplotlib's Agg canvas into PNG bytes (no display, no pyplot
state): one :class:`FigurePng` per figure, in the order the HTML report shows them.

    trajectory   estimated (after the headline ATE's alignment) and GT camera centres, from
                 above and from the side: the axes are the GT trajectory's principal axes
                 (largest two spread = "above", largest and smallest = "side"), since a
                 sequence's world frame does not say where gravity points
    ate          per-frame position error over time, keyframes marked
    render       PSNR and depth L1 of each evaluated frame
    images       GT vs rendered colour, depth and labels for the frames the evaluation kept
    iou          per-class IoU bars (global confusion matrix), mIoU as a line
    confusion    the confusion matrix, rows normalised by the GT pixel count
    quality      the tracker's depth inlier ratio and residual per frame, degraded frames marked
    timings      seconds per stage of the run, and the evaluation

A figure is drawn only when its data exist (``figures_for`` decides); matplotlib is the
``eval`` extra's dependency, :func:`draw_figures` raises :class:`MissingExtraError` without it.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from gsffkit.errors import require

DPI = 100
WIDTH_IN = 9.0  # every figure is 900 px wide
EST_COLOR, GT_COLOR, KF_COLOR, BAD_COLOR = "#d62728", "#1f77b4", "#2ca02c", "#d62728"


@dataclass(frozen=True)
class FigurePng:
    key: str  # stable id (the HTML element's id)
    section: str  # report section it belongs to
    title: str
    caption: str
    png: bytes


def quality_frames(info) -> list[dict[str, Any]]:
    """The per-frame tracking-quality records of run.json (``extra.tracking_quality``), or []."""
    q = (getattr(info, "extra", None) or {}).get("tracking_quality") or {}
    return [f for f in q.get("per_frame", []) if isinstance(f, dict)]


def figures_for(metrics, info) -> list[str]:
    """The keys of the figures :func:`draw_figures` draws for these inputs, in order."""
    keys = []
    td = metrics.details.trajectory if metrics.details else None
    if td is not None and len(td.est):
        keys.append("trajectory")
        if np.isfinite(td.error_m).any():
            keys.append("ate")
    if metrics.render is not None and metrics.render.frames:
        keys.append("render")
    if metrics.details and metrics.details.images:
        keys.append("images")
    if metrics.semantic is not None and metrics.semantic.per_class_iou:
        keys += ["iou", "confusion"]
    if quality_frames(info):
        keys.append("quality")
    if info.timings_s:
        keys.append("timings")
    return keys


def draw_figures(metrics, info, config: dict | None = None) -> list[FigurePng]:
    """Every figure of :func:`figures_for`, as PNG bytes."""
    require("matplotlib", "eval", "the HTML report's figures")
    draw = {"trajectory": _trajectory, "ate": _ate, "render": _render, "images": _images, "iou": _iou,
            "confusion": _confusion, "quality": _quality, "timings": _timings}
    return [draw[k](metrics, info, config or {}) for k in figures_for(metrics, info)]


# ----------------------------------------------------------------------------- helpers
def _figure(height_in: float, nrows: int = 1, ncols: int = 1, **kw):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(WIDTH_IN, height_in), dpi=DPI, layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axes


def _png(fig) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def _principal_axes(points: np.ndarray) -> np.ndarray:
    """[3, 3] rows = principal directions of ``points`` by decreasing spread (identity if degenerate)."""
    p = points[np.all(np.isfinite(points), axis=1)]
    if len(p) < 3:
        return np.eye(3)
    _, s, vt = np.linalg.svd(p - p.mean(0), full_matrices=True)
    return vt if s[0] > 0 else np.eye(3)


def label_colors(num_classes: int) -> np.ndarray:
    """[K, 3] palette: void (0) black, classes from tab20 (repeating)."""
    from matplotlib import colormaps

    tab = colormaps["tab20"].colors
    pal = np.array([tab[(c - 1) % len(tab)] for c in range(max(num_classes, 1))], dtype=np.float32)
    pal[0] = 0.0
    return pal


def _colorize_labels(labels: np.ndarray, num_classes: int) -> np.ndarray:
    pal = label_colors(max(num_classes, int(labels.max()) + 1 if labels.size else 1))
    return pal[np.clip(labels, 0, len(pal) - 1)]


# ----------------------------------------------------------------------------- figures
def _trajectory(m, info, config) -> FigurePng:
    td = m.details.trajectory
    have_gt = bool(np.isfinite(td.gt).all(axis=1).any())
    axes_rows = _principal_axes(td.gt if have_gt else td.est)
    centre = np.nanmean(td.gt if have_gt else td.est, axis=0)
    pe = (td.est - centre) @ axes_rows.T
    pg = (td.gt - centre) @ axes_rows.T
    fig, ax = _figure(4.2, 1, 2)
    for a, (i, j, name) in zip(ax[0], ((0, 1, "from above"), (0, 2, "from the side"))):
        if have_gt:
            a.plot(pg[:, i], pg[:, j], "-", color=GT_COLOR, lw=1.5, label="ground truth")
        a.plot(pe[:, i], pe[:, j], "--", color=EST_COLOR, lw=1.2, label="estimated")
        a.plot(pe[td.keyframe, i], pe[td.keyframe, j], "o", color=KF_COLOR, ms=3, label="keyframes")
        a.plot(pe[:1, i], pe[:1, j], "k^", ms=6, label="start")
        a.set_aspect("equal", adjustable="datalim")
        a.set_title(name)
        a.set_xlabel(f"principal axis {i + 1} (m)")
        a.set_ylabel(f"principal axis {j + 1} (m)")
        a.grid(alpha=0.3)
    ax[0][0].legend(loc="best", fontsize=8)
    cap = (f"Camera centres, {td.alignment}; axes: principal axes of the "
           f"{'ground-truth' if have_gt else 'estimated'} trajectory.")
    return FigurePng("trajectory", "trajectory", "Trajectory: estimated vs ground truth", cap, _png(fig))


def _ate(m, info, config) -> FigurePng:
    td = m.details.trajectory
    err = 100.0 * td.error_m
    fig, ax = _figure(3.2)
    a = ax[0][0]
    a.plot(td.frame_indices, err, "-", color=EST_COLOR, lw=1.2, label="position error")
    ok = td.keyframe & np.isfinite(err)
    a.plot(td.frame_indices[ok], err[ok], "o", color=KF_COLOR, ms=4, label="keyframes")
    if m.ate_rmse_cm is not None:
        a.axhline(m.ate_rmse_cm, color="k", ls=":", lw=1, label=f"RMSE {m.ate_rmse_cm:.3f} cm")
    a.set_xlabel("frame index")
    a.set_ylabel("error (cm)")
    a.ticklabel_format(axis="y", useOffset=False)
    a.grid(alpha=0.3)
    a.legend(loc="best", fontsize=8)
    n_bad = int((~np.isfinite(err)).sum())
    cap = f"|aligned estimate - ground truth| per processed frame ({td.alignment})" + (
        f"; {n_bad} frames without a valid GT pose are gaps" if n_bad else "") + "."
    return FigurePng("ate", "trajectory", "ATE per frame", cap, _png(fig))


def _render(m, info, config) -> FigurePng:
    fr = m.render.frames
    idx = np.array([f.index for f in fr])
    ps = np.array([f.psnr_db for f in fr], dtype=np.float64)
    dl = np.array([f.depth_l1_cm for f in fr], dtype=np.float64)
    fig, ax = _figure(4.0, 2, 1, sharex=True)
    fin = np.isfinite(ps)
    ax[0][0].plot(idx[fin], ps[fin], "o-", color=GT_COLOR, ms=3)
    if math.isfinite(m.render.psnr_db):
        ax[0][0].axhline(m.render.psnr_db, color="k", ls=":", lw=1)
    ax[0][0].set_ylabel("PSNR (dB)")
    ax[1][0].plot(idx[np.isfinite(dl)], dl[np.isfinite(dl)], "o-", color=EST_COLOR, ms=3)
    ax[1][0].set_ylabel("depth L1 (cm)")
    ax[1][0].set_xlabel("frame index")
    for a in ax[:, 0]:
        a.grid(alpha=0.3)
        a.ticklabel_format(axis="y", useOffset=False)
    notes = []
    if (~fin).any():
        notes.append(f"{int((~fin).sum())} frames with infinite PSNR (identical images) not drawn")
    if (~np.isfinite(dl)).any():
        notes.append(f"{int((~np.isfinite(dl)).sum())} frames without GT depth have no depth L1")
    cap = f"Evaluated frames: {m.render.frame_set}; dotted line: mean PSNR" + (
        "; " + "; ".join(notes) if notes else "") + "."
    return FigurePng("render", "rendering", "PSNR and depth L1 per evaluated frame", cap, _png(fig))


def _images(m, info, config) -> FigurePng:
    ims = m.details.images
    labels = any(f.labels is not None for f in ims)
    cols = ["GT colour", "rendered colour", "GT depth", "rendered depth"] + (
        ["GT labels", "rendered labels"] if labels else [])
    h, w = ims[0].gt_rgb.shape[:2]
    cell = WIDTH_IN / len(cols)
    fig, ax = _figure(max(1.5, len(ims) * (cell * h / w + 0.35)), len(ims), len(cols))
    k = max(int(info.num_classes), 2)
    for r, f in enumerate(ims):
        valid = f.gt_depth[f.gt_depth > 0]
        lo, hi = (float(valid.min()), float(valid.max())) if valid.size else (0.0, 1.0)
        row = [f.gt_rgb.clip(0, 1), f.rgb.clip(0, 1), f.gt_depth, f.depth]
        if labels:
            row += [_colorize_labels(f.gt_labels, k) if f.gt_labels is not None else np.zeros_like(f.gt_rgb),
                    _colorize_labels(f.labels, k) if f.labels is not None else np.zeros_like(f.gt_rgb)]
        for c, img in enumerate(row):
            a = ax[r][c]
            if img.ndim == 2:
                a.imshow(img, cmap="turbo", vmin=lo, vmax=hi if hi > lo else lo + 1e-6, interpolation="nearest")
            else:
                a.imshow(img, interpolation="nearest")
            a.set_xticks([])
            a.set_yticks([])
            if r == 0:
                a.set_title(cols[c], fontsize=9)
            if c == 0:
                a.set_ylabel(f"frame {f.index}", fontsize=9)
    cap = (f"{len(ims)} of the evaluated frames at {w}x{h} px, the images the evaluation compared; depth "
           "coloured over each frame's GT range (turbo), labels by class (void black).")
    return FigurePng("images", "rendering", "Ground truth vs rendered", cap, _png(fig))


def _class_names(s) -> list[str]:
    names = list(s.class_names)
    return [names[c] if c < len(names) and names[c] else str(c) for c in range(s.confusion.shape[0])]


def _iou(m, info, config) -> FigurePng:
    s = m.semantic
    names = _class_names(s)
    cls = sorted(s.per_class_iou)
    vals = [100.0 * s.per_class_iou[c] for c in cls]
    fig, ax = _figure(max(1.8, 0.28 * len(cls) + 1.0))
    a = ax[0][0]
    pal = label_colors(max(int(info.num_classes), max(cls) + 1))
    a.barh(range(len(cls)), vals, color=[pal[c] for c in cls], edgecolor="k", lw=0.5)
    a.set_yticks(range(len(cls)), [f"{c} {names[c]}" for c in cls], fontsize=8)
    a.invert_yaxis()
    a.axvline(100.0 * s.miou, color="k", ls=":", lw=1, label=f"mIoU {100 * s.miou:.2f} %")
    a.set_xlim(0, 100)
    a.set_xlabel("IoU (%)")
    a.legend(loc="lower right", fontsize=8)
    a.grid(axis="x", alpha=0.3)
    cap = f"Per-class IoU from the global confusion matrix ({s.protocol.describe()})."
    return FigurePng("iou", "semantics", "Per-class IoU", cap, _png(fig))


def _confusion(m, info, config) -> FigurePng:
    s = m.semantic
    cm = np.asarray(s.confusion, dtype=np.float64)
    K = cm.shape[0]
    keep = [c for c in range(K) if c != s.protocol.ignore_index]
    rows = cm[keep]
    cols = keep + [K]
    mat = rows[:, cols]
    with np.errstate(invalid="ignore", divide="ignore"):
        norm = np.where(rows.sum(1, keepdims=True) > 0, mat / rows.sum(1, keepdims=True), np.nan)
    names = _class_names(s)
    size = min(8.0, 2.0 + 0.35 * len(cols))
    fig, ax = _figure(size)
    a = ax[0][0]
    im = a.imshow(100.0 * norm, cmap="viridis", vmin=0, vmax=100)
    a.set_xticks(range(len(cols)), [names[c] if c < K else "other" for c in cols], rotation=60, ha="right",
                 fontsize=7)
    a.set_yticks(range(len(keep)), [names[c] for c in keep], fontsize=7)
    a.set_xlabel("predicted")
    a.set_ylabel("ground truth")
    if len(cols) <= 12:
        for i in range(len(keep)):
            for j in range(len(cols)):
                if np.isfinite(norm[i, j]):
                    a.text(j, i, f"{100 * norm[i, j]:.0f}", ha="center", va="center", fontsize=7,
                           color="w" if norm[i, j] < 0.6 else "k")
    fig.colorbar(im, ax=a, label="% of the GT class's pixels", shrink=0.8)
    cap = (f"Rows: GT class (id {s.protocol.ignore_index} not counted), columns: predicted class, 'other' = outside "
           f"[0, {K}); {s.num_pixels} pixels over {s.num_frames} frames.")
    return FigurePng("confusion", "semantics", "Confusion matrix", cap, _png(fig))


def _quality(m, info, config) -> FigurePng:
    frames = quality_frames(info)
    idx = np.array([f.get("index", f.get("position", i)) for i, f in enumerate(frames)])

    def col(key):
        return np.array([np.nan if f.get(key) is None else float(f[key]) for f in frames])

    ratio, res = col("inlier_ratio"), col("residual")
    bad = np.array([bool(f.get("degraded")) for f in frames])
    fig, ax = _figure(4.0, 2, 1, sharex=True)
    a, b = ax[0][0], ax[1][0]
    a.plot(idx, ratio, "-", color=GT_COLOR, lw=1.2, label="depth inlier ratio")
    thr = ((config.get("engine") or {}).get("tracking") or {}).get("quality_min_inliers")
    if isinstance(thr, (int, float)):
        a.axhline(thr, color="k", ls=":", lw=1, label=f"threshold {thr:g}")
    b.plot(idx, res, "-", color=EST_COLOR, lw=1.2, label="final tracking residual")
    if np.any(res[np.isfinite(res)] > 0):
        b.set_yscale("log")
    for ax_, y in ((a, ratio), (b, res)):
        if bad.any():
            ax_.plot(idx[bad], y[bad], "x", color=BAD_COLOR, ms=7, mew=2, label="degraded")
        ax_.grid(alpha=0.3)
        ax_.legend(loc="best", fontsize=8)
    a.set_ylabel("inlier ratio")
    b.set_ylabel("residual")
    b.set_xlabel("frame index")
    cap = (f"What the tracker saw, without ground truth: {len(frames)} frames, {int(bad.sum())} flagged degraded "
           "(rule under Tracking quality).")
    return FigurePng("quality", "quality", "Tracking quality per frame", cap, _png(fig))


def _timings(m, info, config) -> FigurePng:
    stages = {k: float(v) for k, v in info.timings_s.items() if k != "total"}
    stages["evaluation"] = float(m.eval_seconds)
    names = list(stages)
    fig, ax = _figure(max(2.0, 0.3 * len(names) + 1.0))
    a = ax[0][0]
    a.barh(range(len(names)), [stages[k] for k in names], color=GT_COLOR)
    a.set_yticks(range(len(names)), names, fontsize=8)
    a.invert_yaxis()
    a.set_xlabel("seconds")
    a.grid(axis="x", alpha=0.3)
    total = info.timings_s.get("total")
    cap = "Wall-clock seconds per stage of the run" + (f" (run total {float(total):.2f} s)" if total else "") + (
        f", and of this evaluation ({m.eval_seconds:.2f} s).")
    return FigurePng("timings", "timings", "Timings per stage", cap, _png(fig))
