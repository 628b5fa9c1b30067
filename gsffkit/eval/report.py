"""The human-readable report of a run: ``report/report.md``, ``report/report.json`` and
``report/index.html``.

Contents: run summary (sequence, preset, device, backend, frames, keyframes, Gaussians),
config summary (the resolved config's top-level scalars and sections), timings per stage,
peak memory, and the metrics table where every number sits next to its protocol.
index.html (:mod:`gsffkit.eval.html`) holds the same tables plus the figures of
:mod:`gsffkit.eval.plots`, in one self-contained file.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from gsffkit.atomic import atomic_dir
from gsffkit.errors import MissingExtraError
from gsffkit.eval.html import ReportPage, render_page
from gsffkit.eval.plots import draw_figures
from gsffkit.eval.records import json_safe
from gsffkit.runinfo import RunPaths, read_run_info

log = logging.getLogger(__name__)


def _fmt(v, nd: int = 3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _cell(text) -> str:
    """Escape a markdown table cell (formulas such as |D_hat - D| contain pipes)."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def _flat(d, prefix: str = "", depth: int = 0, out=None, max_items: int = 60):
    out = [] if out is None else out
    if isinstance(d, dict):
        for k, v in d.items():
            if len(out) >= max_items:
                break
            _flat(v, f"{prefix}{k}.", depth + 1, out, max_items)
    else:
        out.append((prefix[:-1], d))
    return out


def metrics_table(m) -> list[tuple[str, str, str]]:
    """(metric, value, protocol) rows."""
    rows = []
    for a in m.ate:
        rows.append((f"ATE {a.protocol.stat.upper()} [{a.protocol.frames}]", f"{a.value_cm:.3f} cm",
                     f"{a.protocol.describe()}; {a.num_used} frames used, {a.num_invalid_gt} invalid GT skipped"))
    if m.rpe:
        r = m.rpe
        rows.append(("RPE trans RMSE", f"{100 * r.trans_rmse_m:.3f} cm", r.to_dict()["description"]))
        rows.append(("RPE rot RMSE", f"{r.rot_rmse_deg:.3f} deg", r.to_dict()["description"]))
    if m.rotation_scale is not None:
        rows.append(("Rotation scale", f"{m.rotation_scale:.3f}",
                     "the estimate's summed rotation over 15-frame steps (half the run under 31 frames) / the "
                     "ground truth's; 1 = unbiased, "
                     "under 1 = turns too little (e.g. colour read through the wrong focal length)"))
    if m.render:
        rd = m.render.to_dict()
        rows.append(("PSNR", f"{_fmt(m.render.psnr_db, 2)} dB", rd["protocols"]["psnr"] + f"; {rd['frame_set']}"))
        if m.render.ssim is not None:
            rows.append(("SSIM", _fmt(m.render.ssim, 4), rd["protocols"]["ssim"]))
        rows.append(("Depth L1", f"{_fmt(m.render.depth_l1_cm, 3)} cm", rd["protocols"]["depth_l1"]))
        rows.append(("Render fps", _fmt(m.render.render_fps, 2),
                     rd["protocols"]["render_fps"] + f" at {m.render.resolution[0]}x{m.render.resolution[1]}"
                     + (f", backend {m.render.backend}" if m.render.backend else "")))
    if m.semantic:
        s = m.semantic
        rows.append(("mIoU", f"{100 * s.miou:.2f} %", s.protocol.describe() + f"; {s.num_frames} frames"))
        rows.append(("Pixel accuracy", f"{100 * s.pixel_accuracy:.2f} %", "correct / labelled (non-void) pixels"))
    for u in m.unavailable:
        rows.append((u.name.upper() if u.name == "lpips" else u.name, "unavailable", u.reason))
    return rows


def summary_rows(m, info) -> list[tuple[str, str]]:
    """(field, value) rows of the run summary."""
    return [(k, str(v)) for k, v in (
        ("run", Path(m.run_dir).name), ("sequence", info.sequence), ("store", info.store_path),
        ("status", info.status), ("preset", info.preset or "n/a"), ("priors", info.priors),
        ("device", info.device), ("backend", info.backend or "n/a"),
        ("frames processed", m.num_frames), ("keyframes", m.num_keyframes),
        ("Gaussians", info.num_gaussians), ("feature dim", info.feature_dim),
        ("classes", info.num_classes), ("run fps", _fmt(info.fps, 2)),
        ("peak memory", f"{info.peak_memory_mb:.0f} MB"), ("gsffkit", info.version or "n/a"))]


def config_rows(config: dict | None) -> list[tuple[str, object]]:
    return _flat(config) if config else []


def render_markdown(m, info, config: dict | None) -> str:
    lines = [f"# gsffkit run report: {info.sequence}", ""]
    lines += ["| | |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in summary_rows(m, info)]
    lines += ["", "## Metrics", "", "| metric | value | protocol |", "|---|---|---|"]
    lines += [f"| {_cell(a)} | {_cell(b)} | {_cell(c)} |" for a, b, c in metrics_table(m)]
    if m.semantic and m.semantic.per_class_iou:
        names = m.semantic.class_names
        lines += ["", "### Per-class IoU (global confusion matrix)", "", "| id | class | IoU % |", "|---|---|---|"]
        for c, v in m.semantic.per_class_iou.items():
            nm = names[c] if c < len(names) else ""
            lines.append(f"| {c} | {nm} | {100 * v:.2f} |")
    lines += _quality_lines((info.extra or {}).get("tracking_quality"))
    if info.timings_s:
        lines += ["", "## Timings", "", "| stage | seconds |", "|---|---|"]
        lines += [f"| {k} | {v:.2f} |" for k, v in info.timings_s.items()]
        lines.append(f"| evaluation | {m.eval_seconds:.2f} |")
    if config:
        lines += ["", "## Configuration (summary)", "", "| key | value |", "|---|---|"]
        lines += [f"| {_cell(k)} | {_cell(v)} |" for k, v in config_rows(config)]
    return "\n".join(lines) + "\n"


def write_report(run_dir: str | Path, metrics) -> Path:
    """Write ``<run>/report/`` atomically (replacing a previous report): report.md, report.json
    and index.html (without figures, and saying so, when matplotlib is missing). Returns the folder."""
    paths = RunPaths(Path(run_dir))
    info = read_run_info(run_dir)
    config = None
    if paths.config.is_file():
        try:
            config = json.loads(paths.config.read_text())
        except json.JSONDecodeError:
            config = None
    md = render_markdown(metrics, info, config)
    doc = {"run": info.to_dict(), "config": config, "metrics": metrics.to_dict(),
           "table": [{"metric": a, "value": b, "protocol": c} for a, b, c in metrics_table(metrics)]}
    try:
        figures, missing = draw_figures(metrics, info, config), ""
    except MissingExtraError as exc:
        log.warning("report without figures: %s", exc)
        figures, missing = [], str(exc)
    page = render_page(html_page(metrics, info, config, figures, figures_missing=missing))
    with atomic_dir(paths.report, overwrite=True, what="report") as tmp:
        (tmp / "report.md").write_text(md)
        (tmp / "report.json").write_text(json.dumps(json_safe(doc), indent=2, allow_nan=False, default=str) + "\n")
        (tmp / "index.html").write_text(page, encoding="utf-8")
    return paths.report


QUALITY_COLUMNS = ("frame", "why", "inlier ratio", "residual", "iterations")
MAX_DEGRADED_ROWS = 50


def quality_tables(q: dict | None) -> tuple[list[tuple[str, str]], list[tuple[str, ...]], int]:
    """The tracking-quality summary (field, value) rows, the degraded frames' rows
    (QUALITY_COLUMNS, at most MAX_DEGRADED_ROWS) and how many degraded frames were left out."""
    if not q:
        return [], [], 0
    summary = [("frames tracked", str(q.get("frames"))), ("degraded frames", str(q.get("degraded_frames"))),
               ("median depth inlier ratio", _fmt(q.get("median_inlier_ratio"), 3)),
               ("lowest depth inlier ratio", _fmt(q.get("min_inlier_ratio"), 3)),
               ("not converged", str(q.get("not_converged")))]
    bad = [f for f in q.get("per_frame", []) if f.get("degraded")]
    rows = [(str(f["index"]), str(f["degraded"]), _fmt(f["inlier_ratio"], 3), _fmt(f["residual"], 4),
             str(f["iterations"])) for f in bad[:MAX_DEGRADED_ROWS]]
    return summary, rows, max(0, len(bad) - MAX_DEGRADED_ROWS)


def _quality_lines(q: dict | None) -> list[str]:
    """The run's tracking-quality summary (gsffkit.engine.quality), degraded frames listed."""
    if not q:
        return []
    summary, rows, more = quality_tables(q)
    lines = ["", "## Tracking quality (no ground truth needed)", "", q.get("rule", ""), "",
             "| | |", "|---|---|"] + [f"| {k} | {v} |" for k, v in summary]
    if rows:
        lines += ["", "| " + " | ".join(QUALITY_COLUMNS) + " |", "|---|---|---|---|---|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        if more:
            lines.append(f"| ... | {more} more in run.json | | | |")
    return lines


def html_page(m, info, config: dict | None, figures, figures_missing: str = "") -> ReportPage:
    """The content of index.html: report.md's tables and ``figures``."""
    def reason(name: str, default: str) -> str:  # "ate" also finds "ate[all]"
        return next((u.reason for u in m.unavailable if u.name == name or u.name.startswith(name + "[")), default)

    per_class = []
    if m.semantic and m.semantic.per_class_iou:
        names = m.semantic.class_names
        per_class = [(str(c), names[c] if c < len(names) else "", f"{100 * v:.2f}")
                     for c, v in m.semantic.per_class_iou.items()]
    q = (info.extra or {}).get("tracking_quality") or None
    q_summary, q_rows, q_more = quality_tables(q)
    timings = [(k, f"{float(v):.2f}") for k, v in (info.timings_s or {}).items()]
    if timings:
        timings.append(("evaluation", f"{m.eval_seconds:.2f}"))
    keys = {f.key for f in figures}
    notes = {}
    if "ate" not in keys:
        notes["trajectory"] = "No ATE per frame: " + reason("ate", "no ground-truth pose") + "."
    if "render" not in keys:
        notes["rendering"] = "No rendering figure: " + reason("render", "no render metrics") + "."
    if "iou" not in keys:
        why = reason("render", "no rendering") if m.render is None else "the run has no semantic classes"
        notes["semantics"] = "No semantic figure: " + reason("semantic", why) + "."
    return ReportPage(
        title=f"gsffkit run report: {info.sequence}", summary=summary_rows(m, info), metrics=metrics_table(m),
        figures=tuple(figures), per_class_iou=per_class, quality_rule=q.get("rule", "") if q else None,
        quality_summary=q_summary, quality_columns=QUALITY_COLUMNS, quality_rows=q_rows, quality_more=q_more,
        timings=timings, config=[(k, str(v)) for k, v in config_rows(config)], notes=notes,
        figures_missing=figures_missing)
