"""The results table of a batch: one row per job, the paper's metric columns plus peak memory
and wall time, as CSV, Markdown and HTML (``batches/<name>/results/results.{csv,md,html}``).

The metric columns, their rounding and the row record are :mod:`gsffkit.eval.table`'s (the
table ``gsffkit eval A B`` writes); a batch adds its job columns: state, peak memory of the
run, wall time of the job, and the run folder, error and log in the CSV.
"""

from __future__ import annotations

import csv
import html
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from gsffkit.atomic import atomic_dir
from gsffkit.batch.jobs import BatchDir, JobContext, JobRecord, run_dir_of
from gsffkit.batch.plan import Job
from gsffkit.eval.table import COLUMNS, TABLE_CSS, Column, ResultsRow, best_values, format_value, html_value_cells

EXTRA_COLUMNS: tuple[Column, ...] = (
    Column("peak_memory_mb", "Peak memory (MB)", 0, False),
    Column("wall_s", "Wall time (s)", 1, False),
)
ALL_COLUMNS = COLUMNS + EXTRA_COLUMNS


@dataclass(frozen=True)
class BatchRow:
    job: str  # the job key
    sequence: str
    options: str  # the option set, readable
    status: str
    metrics: ResultsRow  # the metric columns (all None before the job is evaluated)
    peak_memory_mb: float | None = None
    wall_s: float | None = None
    run_id: str = ""
    run_dir: str = ""
    error: str = ""
    log: str = ""

    def value(self, key: str) -> float | None:
        return getattr(self, key) if key in ("peak_memory_mb", "wall_s") else self.metrics.value(key)


def collect_rows(jobs: Sequence[Job], ctx: JobContext, records: dict[str, JobRecord] | None = None) -> list[BatchRow]:
    """A row per job, plan order, from the workspace (metrics.json, run.json, the job record)."""
    bdir = BatchDir(Path(ctx.batch_dir))
    rows = []
    for job in jobs:
        rec = (records or {}).get(job.key) or bdir.read_record(job)
        run_dir = run_dir_of(ctx, job)
        label = f"{job.sequence_key} {job.options.label()}"
        metrics = ResultsRow(label)
        peak = None
        if (run_dir / "metrics.json").is_file():
            try:
                metrics = ResultsRow.from_run(run_dir, label=label)
            except Exception:  # a damaged metrics.json leaves the metric cells empty
                metrics = ResultsRow(label)
        if (run_dir / "run.json").is_file():
            try:
                peak = float(json.loads((run_dir / "run.json").read_text()).get("peak_memory_mb"))
            except (ValueError, TypeError, json.JSONDecodeError, OSError):
                peak = None
        rows.append(BatchRow(job.key, job.sequence_key, job.options.label(), rec.status, metrics, peak,
                             rec.wall_s if rec.wall_s else None, job.run_id,
                             str(run_dir) if (run_dir / "config.json").is_file() else "", rec.error, rec.log))
    return rows


def _cells(r: BatchRow, best: dict[str, float], bold) -> list[str]:
    out = []
    for c in ALL_COLUMNS:
        v = r.value(c.key)
        s = format_value(v, c.digits)
        out.append(bold(s) if v is not None and best.get(c.key) == v else s)
    return out


def render_markdown(rows: Sequence[BatchRow], title: str = "") -> str:
    best = best_values(rows, ALL_COLUMNS)
    lines = [f"# {title}", ""] if title else []
    lines.append("| sequence | options | state | " + " | ".join(c.title for c in ALL_COLUMNS) + " |")
    lines.append("|---|---|---|" + "---:|" * len(ALL_COLUMNS))
    for r in rows:
        cells = _cells(r, best, lambda s: f"**{s}**")
        lines.append(f"| {_md(r.sequence)} | {_md(r.options)} | {r.status} | " + " | ".join(cells) + " |")
    lines += ["", "Best value per column in bold; - = not computed yet or not available (see the run's report).", ""]
    return "\n".join(lines)


def _md(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def render_text(rows: Sequence[BatchRow]) -> str:
    """A plain fixed-width table for the terminal (``gsffkit batch --status``)."""
    head = ["sequence", "options", "state"] + [c.title for c in ALL_COLUMNS]
    body = [[r.sequence, r.options, r.status] + _cells(r, {}, str) for r in rows]
    widths = [max(len(x[i]) for x in [head] + body) for i in range(len(head))]
    fmt = "  ".join(f"{{:<{w}}}" if i < 3 else f"{{:>{w}}}" for i, w in enumerate(widths))
    return "\n".join(fmt.format(*x) for x in [head] + body)


CSV_FIELDS = ("job", "sequence", "options", "status") + tuple(c.key for c in ALL_COLUMNS) + (
    "run_id", "run_dir", "error", "log")


def render_csv(rows: Sequence[BatchRow]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_FIELDS)
    for r in rows:
        vals = []
        for k in CSV_FIELDS:
            v = r.value(k) if k in {c.key for c in ALL_COLUMNS} else getattr(r, k)
            vals.append("" if v is None else repr(v) if isinstance(v, float) else v)
        w.writerow(vals)
    return buf.getvalue()


def render_html(rows: Sequence[BatchRow], title: str) -> str:
    best = best_values(rows, ALL_COLUMNS)
    t = html.escape(title)
    head = "".join(f"<th>{html.escape(c.title)}</th>" for c in ALL_COLUMNS)
    body = []
    for r in rows:
        tds = html_value_cells(r, ALL_COLUMNS, best)
        err = f' title="{html.escape(r.error)}"' if r.error else ""
        body.append(f"<tr><td>{html.escape(r.sequence)}</td><td>{html.escape(r.options)}</td>"
                    f"<td{err}>{html.escape(r.status)}</td>{tds}</tr>")
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{t}</title>'
            f"<style>{TABLE_CSS}</style></head><body><h1>{t}</h1>"
            f'<table class="results"><thead><tr><th>sequence</th><th>options</th><th>state</th>{head}</tr></thead>'
            f"<tbody>{''.join(body)}</tbody><caption>Best value per column in bold; - = not computed yet or not "
            "available (see the run's report).</caption></table></body></html>\n")


@dataclass(frozen=True)
class ResultPaths:
    csv: Path
    markdown: Path
    html: Path


def write_results(rows: Sequence[BatchRow], folder: Path, title: str) -> ResultPaths:
    """results.csv / .md / .html into ``folder``, replaced as one (atomically) on every call."""
    with atomic_dir(folder, overwrite=True, what="batch results") as tmp:
        (tmp / "results.csv").write_text(render_csv(rows), encoding="utf-8")
        (tmp / "results.md").write_text(render_markdown(rows, title), encoding="utf-8")
        (tmp / "results.html").write_text(render_html(rows, title), encoding="utf-8")
    return ResultPaths(folder / "results.csv", folder / "results.md", folder / "results.html")
