"""Evaluation: metrics of a run against ground truth, each with its protocol (the modules below
hold the code; this package re-exports their public names).

    align                 Umeyama alignment
    trajectory_metrics    ATE / RPE
    render_metrics        PSNR / SSIM / depth L1
    lpips                 LPIPS weights (--lpips-weights) and the reason when it is not computed
    semantic_metrics      confusion matrix, mIoU, pixel accuracy, label decoding
    records               RunMetrics and its parts (metrics.json)
    run                   evaluate_run: a run folder + its sequence store -> RunMetrics
    report                report/: report.md, metrics JSON and index.html
    plots, html           the report's figures (matplotlib) and its self-contained HTML page
    table                 the comparison table of several runs (gsffkit eval A B, batch)
"""

from gsffkit.eval.align import Alignment, umeyama
from gsffkit.eval.records import FrameRenderMetrics, RenderEval, RunMetrics
from gsffkit.eval.render_metrics import Unavailable, depth_l1_cm, psnr, ssim
from gsffkit.eval.run import evaluate_run
from gsffkit.eval.semantic_metrics import (
    ConfusionAccumulator,
    SemanticProtocol,
    SemanticResult,
    confusion,
    decode_labels,
    semantic_metrics,
)
from gsffkit.eval.trajectory_metrics import (
    AteProtocol,
    AteResult,
    RpeResult,
    ate,
    nearest_rotation,
    rotation_angle_deg,
    rotation_scale,
    rpe,
    translation_scale,
)

__all__ = [
    "Alignment", "AteProtocol", "AteResult", "ConfusionAccumulator", "FrameRenderMetrics", "RenderEval",
    "RpeResult", "RunMetrics", "SemanticProtocol", "SemanticResult", "Unavailable", "ate", "confusion",
    "decode_labels", "depth_l1_cm", "evaluate_run", "nearest_rotation", "psnr", "rotation_angle_deg", "rotation_scale", "rpe",
    "semantic_metrics", "ssim", "translation_scale", "umeyama",
]
