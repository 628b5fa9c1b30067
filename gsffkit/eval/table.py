"""A results table in the layout of the paper's tables: one row per run, one column per metric.

``ResultsRow`` is one run's headline numbers (``ResultsRow.from_run(run_dir)`` reads them from
the run's ``metrics.json`` and ``run.json``); ``write_table(rows, out_dir)`` writes the same
table three ways into ``out_dir`` (atomically, a previous folder kept unless ``overwrite``):

    table.md     Markdown, values rounded as the paper prints them, best value per column in bold
    table.csv    full-precision values, empty cells where a metric was not computed
    table.html   one self-contained page (inline CSS, no scripts, no network)

Columns (``COLUMNS``): ATE RMSE (cm, SE(3), all frames), PSNR (dB), SSIM, depth L1 (cm),
mIoU (%), pixel accuracy (%), render fps (the paper's "Inference (fps)": frames rendered per
second during evaluation, features included on semantic runs) and SLAM fps (processed frames
per second of the whole run). Each metric keeps the protocol recorded in its metrics.json.
"""

from __future__ import annotations

import csv
import html
import io
import json
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Sequence

from gsffkit.atomic import atomic_dir
from gsffkit.errors import EvalError, where


@dataclass(frozen=True)
class Column:
    key: str  # ResultsRow field
    title: str
    digits: int  # decimals in Markdown / HTML
    higher_is_better: bool


COLUMNS: tuple[Column, ...] = (
    Column("ate_rmse_cm", "ATE RMSE (cm)", 3, False),
    Column("psnr_db", "PSNR (dB)", 2, True),
    Column("ssim", "SSIM", 3, True),
    Column("depth_l1_cm", "Depth L1 (cm)", 2, False),
    Column("miou_percent", "mIoU (%)", 2, True),
    Column("accuracy_percent", "Acc (%)", 2, True),
    Column("render_fps", "Render fps", 2, True),
    Column("slam_fps", "SLAM fps", 2, True),
)


@dataclass(frozen=True)
class ResultsRow:
    """One run's headline metrics; None where the metric was not computed."""

    label: str  # what the first column shows (e.g. dataset/name/run-id)
    ate_rmse_cm: float | None = None
    psnr_db: float | None = None
    ssim: float | None = None
    depth_l1_cm: float | None = None
    miou_percent: float | None = None
    accuracy_percent: float | None = None
    render_fps: float | None = None
    slam_fps: float | None = None
    source: str = ""  # the run folder the numbers come from (CSV only)

    @classmethod
    def from_metrics(cls, label: str, metrics: dict[str, Any], *, slam_fps: float | None = None,
                     source: str = "") -> "ResultsRow":
        """A row from a metrics.json document (:meth:`RunMetrics.to_dict`)."""
        render = metrics.get("render") or {}
        sem = metrics.get("semantic") or {}
        return cls(label=label, ate_rmse_cm=_num(metrics.get("ate_rmse_cm")), psnr_db=_num(render.get("psnr_db")),
                   ssim=_num(render.get("ssim")), depth_l1_cm=_num(render.get("depth_l1_cm")),
                   miou_percent=_num(sem.get("miou_percent")),
                   accuracy_percent=_num(sem.get("pixel_accuracy_percent")),
                   render_fps=_num(render.get("render_fps")), slam_fps=_num(slam_fps), source=source)

    @classmethod
    def from_run(cls, run_dir: str | Path, label: str | None = None) -> "ResultsRow":
        """A row from an evaluated run folder (its metrics.json; SLAM fps from run.json).
        A run without metrics.json is an :class:`EvalError` naming the file."""
        run_dir = Path(run_dir)
        mpath = run_dir / "metrics.json"
        if not mpath.is_file():
            raise EvalError("the run has no metrics.json; run `gsffkit eval` on it first" + where(mpath))
        try:
            metrics = json.loads(mpath.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise EvalError(f"metrics.json is not readable JSON ({exc})" + where(mpath)) from None
        if not isinstance(metrics, dict):
            raise EvalError("metrics.json does not hold an object" + where(mpath))
        fps = None
        ipath = run_dir / "run.json"
        if ipath.is_file():
            try:
                fps = json.loads(ipath.read_text()).get("fps")
            except (OSError, json.JSONDecodeError, AttributeError):
                fps = None
        if label is None:
            label = "/".join(run_dir.resolve().parts[-3:])
        return cls.from_metrics(label, metrics, slam_fps=fps, source=str(run_dir))

    def value(self, key: str) -> float | None:
        return getattr(self, key)


@dataclass(frozen=True)
class TablePaths:
    folder: Path
    markdown: Path
    csv: Path
    html: Path


def _num(v) -> float | None:
    if v is None or isinstance(v, bool):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def best_values(rows: Sequence, columns: Sequence[Column] = COLUMNS) -> dict[str, float]:
    """Column key -> best value, for columns where at least two rows have a value (rows: anything
    with ``value(key)``, e.g. :class:`ResultsRow` or a batch row)."""
    out = {}
    for c in columns:
        vals = [r.value(c.key) for r in rows if r.value(c.key) is not None]
        if len(vals) >= 2:
            out[c.key] = max(vals) if c.higher_is_better else min(vals)
    return out


def format_value(v: float | None, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def html_value_cells(row, columns: Sequence[Column], best: dict[str, float]) -> str:
    """The ``<td>`` cells of ``row``'s values, the best of each column marked."""
    tds = []
    for c in columns:
        v = row.value(c.key)
        cls = "num best" if v is not None and best.get(c.key) == v else "num"
        tds.append(f'<td class="{cls}">{format_value(v, c.digits)}</td>')
    return "".join(tds)


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _arrow(c: Column) -> str:
    return "↑" if c.higher_is_better else "↓"


def render_markdown(rows: Sequence[ResultsRow], title: str = "") -> str:
    best = best_values(rows)
    lines = [f"# {title}", ""] if title else []
    lines.append("| run | " + " | ".join(f"{c.title} {_arrow(c)}" for c in COLUMNS) + " |")
    lines.append("|---|" + "---:|" * len(COLUMNS))
    for r in rows:
        cells = []
        for c in COLUMNS:
            v = r.value(c.key)
            s = format_value(v, c.digits)
            cells.append(f"**{s}**" if v is not None and best.get(c.key) == v else s)
        lines.append(f"| {_md_cell(r.label)} | " + " | ".join(cells) + " |")
    lines += ["", "Best value per column in bold; - = not computed (the run's report says why).", ""]
    return "\n".join(lines)


def render_csv(rows: Sequence[ResultsRow]) -> str:
    buf = io.StringIO()
    names = [f.name for f in fields(ResultsRow)]
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    for r in rows:
        w.writerow(["" if getattr(r, n) is None else (repr(getattr(r, n)) if isinstance(getattr(r, n), float)
                                                      else getattr(r, n)) for n in names])
    return buf.getvalue()


TABLE_CSS = ("body{font-family:system-ui,sans-serif;margin:1.5em;color:#222}"
             "table{border-collapse:collapse}th,td{padding:.3em .8em;border-bottom:1px solid #ccc}"
             "th{background:#f2f2f2}td.num{text-align:right;font-variant-numeric:tabular-nums}"
             "td.best{font-weight:bold}caption{caption-side:bottom;padding-top:.5em;color:#555;text-align:left}")


def render_html_table(rows: Sequence[ResultsRow]) -> str:
    """The ``<table>`` element alone (the HTML report embeds it as well)."""
    best = best_values(rows)
    head = "".join(f"<th>{html.escape(c.title)} {_arrow(c)}</th>" for c in COLUMNS)
    body = [f"<tr><td>{html.escape(r.label)}</td>{html_value_cells(r, COLUMNS, best)}</tr>" for r in rows]
    return (f'<table class="results"><thead><tr><th>run</th>{head}</tr></thead><tbody>{"".join(body)}</tbody>'
            "<caption>Best value per column in bold; - = not computed (the run's report says why).</caption>"
            "</table>")


def render_html(rows: Sequence[ResultsRow], title: str = "gsffkit results") -> str:
    t = html.escape(title)
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{t}</title>'
            f"<style>{TABLE_CSS}</style></head><body><h1>{t}</h1>{render_html_table(rows)}</body></html>\n")


def write_table(rows: Sequence[ResultsRow], out_dir: str | Path, *, title: str = "", overwrite: bool = False
                ) -> TablePaths:
    """Write table.md, table.csv and table.html into ``out_dir`` (created atomically; an
    existing folder is an error unless ``overwrite``). Returns the paths."""
    rows = list(rows)
    if not rows:
        raise EvalError("a results table needs at least one row (param=rows)")
    labels = [r.label for r in rows]
    dup = next((lab for lab in labels if labels.count(lab) > 1), None)
    if dup is not None:
        raise EvalError(f"row '{dup}' appears twice in the table (param=rows)")
    out_dir = Path(out_dir)
    with atomic_dir(out_dir, overwrite=overwrite, what="results table") as tmp:
        (tmp / "table.md").write_text(render_markdown(rows, title), encoding="utf-8")
        (tmp / "table.csv").write_text(render_csv(rows), encoding="utf-8")
        (tmp / "table.html").write_text(render_html(rows, title or "gsffkit results"), encoding="utf-8")
    return TablePaths(out_dir, out_dir / "table.md", out_dir / "table.csv", out_dir / "table.html")


@dataclass(frozen=True)
class Comparison:
    """What ``gsffkit eval A B ...`` wrote: one row per run, in the order given."""

    rows: tuple[ResultsRow, ...]
    runs: tuple[Path, ...]
    paths: TablePaths


def compare_runs(run_dirs: Sequence[str | Path], out_dir: str | Path, *, labels: Sequence[str] | None = None,
                 title: str = "", overwrite: bool = False) -> Comparison:
    """The results table of evaluated runs (their metrics.json; nothing is re-evaluated) in
    ``out_dir``. A run given twice, or one without metrics.json, is an :class:`EvalError`
    raised before anything is written."""
    runs = [Path(r) for r in run_dirs]
    if not runs:
        raise EvalError("no run to compare (param=RUN)")
    if labels is not None and len(labels) != len(runs):
        raise EvalError(f"{len(labels)} labels for {len(runs)} runs (param=labels)")
    seen: dict[Path, int] = {}
    for k, r in enumerate(runs):
        key = r.resolve()
        if key in seen:
            raise EvalError(f"run given twice (arguments {seen[key] + 1} and {k + 1})" + where(path=r, param="RUN"))
        seen[key] = k
    rows = tuple(ResultsRow.from_run(r, None if labels is None else labels[k]) for k, r in enumerate(runs))
    paths = write_table(rows, out_dir, title=title or f"gsffkit: {len(rows)} runs compared", overwrite=overwrite)
    return Comparison(rows, tuple(runs), paths)
