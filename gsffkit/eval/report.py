"""The human-readable report of a run: ``report/report.md`` + ``report/report.json``.

Contents: run summary (sequence, preset, device, backend, frames, keyframes, Gaussians),
config summary (the resolved config's top-level scalars and sections), timings per stage,
peak memory, and the metrics table where every number sits next to its protocol.
"""

from __future__ import annotations

import json
from pathlib import Path

from gsffkit.atomic import atomic_dir
from gsffkit.eval.records import json_safe
from gsffkit.runinfo import RunPaths, read_run_info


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


def render_markdown(m, info, config: dict | None) -> str:
    lines = [f"# gsffkit run report: {info.sequence}", ""]
    lines += ["| | |", "|---|---|"]
    for k, v in (("run", Path(m.run_dir).name), ("sequence", info.sequence), ("store", info.store_path),
                 ("status", info.status), ("preset", info.preset or "n/a"), ("priors", info.priors),
                 ("device", info.device), ("backend", info.backend or "n/a"),
                 ("frames processed", m.num_frames), ("keyframes", m.num_keyframes),
                 ("Gaussians", info.num_gaussians), ("feature dim", info.feature_dim),
                 ("classes", info.num_classes), ("run fps", _fmt(info.fps, 2)),
                 ("peak memory", f"{info.peak_memory_mb:.0f} MB"), ("gsffkit", info.version or "n/a")):
        lines.append(f"| {k} | {v} |")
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
        lines += [f"| {_cell(k)} | {_cell(v)} |" for k, v in _flat(config)]
    return "\n".join(lines) + "\n"


def write_report(run_dir: str | Path, metrics) -> Path:
    """Write ``<run>/report/`` atomically (replacing a previous report). Returns the folder."""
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
    with atomic_dir(paths.report, overwrite=True, what="report") as tmp:
        (tmp / "report.md").write_text(md)
        (tmp / "report.json").write_text(json.dumps(json_safe(doc), indent=2, allow_nan=False, default=str) + "\n")
    return paths.report


def _quality_lines(q: dict | None) -> list[str]:
    """The run's tracking-quality summary (gsffkit.engine.quality), degraded frames listed."""
    if not q:
        return []
    lines = ["", "## Tracking quality (no ground truth needed)", "", q.get("rule", ""), "",
             "| | |", "|---|---|",
             f"| frames tracked | {q.get('frames')} |",
             f"| degraded frames | {q.get('degraded_frames')} |",
             f"| median depth inlier ratio | {_fmt(q.get('median_inlier_ratio'), 3)} |",
             f"| lowest depth inlier ratio | {_fmt(q.get('min_inlier_ratio'), 3)} |",
             f"| not converged | {q.get('not_converged')} |"]
    bad = [f for f in q.get("per_frame", []) if f.get("degraded")]
    if bad:
        lines += ["", "| frame | why | inlier ratio | residual | iterations |", "|---|---|---|---|---|"]
        lines += [f"| {f['index']} | {f['degraded']} | {_fmt(f['inlier_ratio'], 3)} | {_fmt(f['residual'], 4)} "
                  f"| {f['iterations']} |" for f in bad[:50]]
        if len(bad) > 50:
            lines.append(f"| ... | {len(bad) - 50} more in run.json | | | |")
    return lines
