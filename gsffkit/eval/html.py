"""``report/index.html``: the run report as one self-contained page.

Everything report.md says (run summary, every metric next to its protocol, per-class IoU,
tracking quality, timings, configuration) plus the figures of :mod:`gsffkit.eval.plots`,
embedded as PNG data URIs: the page fetches nothing (no external CSS, script, font or image),
so it can be mailed or archived as one file. A short inline script runs after load and records
on ``<body>`` how many figures decoded (``data-figures-ok``) and which did not
(``data-figures-broken``), and shows a warning above the report if any is broken.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from typing import Iterable, Sequence

from gsffkit.eval.plots import FigurePng

SECTIONS = (("summary", "Run"), ("metrics", "Metrics"), ("trajectory", "Trajectory"), ("rendering", "Rendering"),
            ("semantics", "Semantics"), ("quality", "Tracking quality"), ("timings", "Timings"),
            ("config", "Configuration"))
"""(id, heading) of every section, in page order (each is always present, saying when it has no data)."""

CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;margin:0 auto;max-width:960px;padding:1em 1.5em;
color:#222;line-height:1.4}
h1{font-size:1.5em}h2{border-bottom:2px solid #ddd;padding-bottom:.2em;margin-top:1.8em}
nav a{margin-right:.8em}
table{border-collapse:collapse;margin:.6em 0}th,td{padding:.25em .7em;border-bottom:1px solid #ddd;
text-align:left;vertical-align:top}th{background:#f3f3f3}
td.num{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
td.proto{color:#555;font-size:.9em}
figure{margin:1em 0}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{color:#555;font-size:.9em}
.note{color:#555;font-style:italic}.warn{background:#fee;border:1px solid #c33;padding:.5em}
"""

CHECK_SCRIPT = """
window.addEventListener("load", function () {
  var imgs = document.querySelectorAll("img.figure"), ok = 0, bad = [];
  for (var i = 0; i < imgs.length; i++) {
    if (imgs[i].complete && imgs[i].naturalWidth > 0) { ok++; } else { bad.push(imgs[i].id); }
  }
  document.body.setAttribute("data-figures-ok", String(ok));
  document.body.setAttribute("data-figures-broken", bad.join(" "));
  if (bad.length) {
    var w = document.getElementById("figure-warning");
    w.textContent = bad.length + " figure(s) could not be shown: " + bad.join(", ");
    w.hidden = false;
  }
});
"""


@dataclass(frozen=True)
class ReportPage:
    """What the page shows, already as table rows (built by :func:`gsffkit.eval.report.write_report`)."""

    title: str
    summary: Sequence[tuple[str, str]]  # (field, value)
    metrics: Sequence[tuple[str, str, str]]  # (metric, value, protocol)
    figures: Sequence[FigurePng] = ()
    per_class_iou: Sequence[tuple[str, str, str]] = ()  # (id, class, IoU %)
    quality_rule: str | None = None  # None: run.json has no tracking-quality signal
    quality_summary: Sequence[tuple[str, str]] = ()
    quality_columns: Sequence[str] = ()
    quality_rows: Sequence[Sequence[str]] = ()  # degraded frames
    quality_more: int = 0  # degraded frames not listed
    timings: Sequence[tuple[str, str]] = ()  # (stage, seconds)
    config: Sequence[tuple[str, str]] = ()  # (key, value)
    notes: dict[str, str] = field(default_factory=dict)  # section id -> which figure is missing and why
    figures_missing: str = ""  # why no figure was drawn at all (shown in every section)


def _e(x) -> str:
    return html.escape(str(x))


def _table(head: Sequence[str] | None, rows: Iterable[Sequence], num_cols: Sequence[int] = ()) -> str:
    out = ["<table>"]
    if head:
        out.append("<thead><tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr></thead>")
    out.append("<tbody>")
    for r in rows:
        out.append("<tr>" + "".join(f'<td class="num">{_e(v)}</td>' if i in num_cols else f"<td>{_e(v)}</td>"
                                    for i, v in enumerate(r)) + "</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def figure_html(f: FigurePng) -> str:
    data = base64.b64encode(f.png).decode("ascii")
    return (f'<figure id="fig-{_e(f.key)}"><img class="figure" id="img-{_e(f.key)}" alt="{_e(f.title)}" '
            f'src="data:image/png;base64,{data}"><figcaption><b>{_e(f.title)}.</b> {_e(f.caption)}'
            "</figcaption></figure>")


def render_page(page: ReportPage) -> str:
    """The page as one HTML string."""
    by_section: dict[str, list[FigurePng]] = {}
    for f in page.figures:
        by_section.setdefault(f.section, []).append(f)

    def figs(section: str) -> str:
        out = "".join(figure_html(f) for f in by_section.get(section, ()))
        note = page.figures_missing or page.notes.get(section, "")
        return out + (f'<p class="note">{_e(note)}</p>' if note else "")

    body: dict[str, str] = {
        "summary": _table(None, page.summary),
        "metrics": _table(("metric", "value", "protocol"), page.metrics, num_cols=(1,)),
        "trajectory": figs("trajectory"),
        "rendering": figs("rendering"),
        "semantics": (_table(("id", "class", "IoU %"), page.per_class_iou, num_cols=(0, 2))
                      if page.per_class_iou else "") + figs("semantics"),
    }
    if page.quality_rule is not None:
        qh = f"<p>{_e(page.quality_rule)}</p>" + _table(None, page.quality_summary, num_cols=(1,))
        if page.quality_rows:
            qh += _table(page.quality_columns, page.quality_rows, num_cols=(0, 2, 3, 4))
        if page.quality_more:
            qh += f'<p class="note">{page.quality_more} more degraded frames in run.json.</p>'
        body["quality"] = qh + figs("quality")
    else:
        body["quality"] = '<p class="note">run.json records no tracking-quality signal.</p>'
    body["timings"] = (_table(("stage", "seconds"), page.timings, num_cols=(1,)) + figs("timings")
                       if page.timings else '<p class="note">run.json records no timings.</p>')
    body["config"] = (_table(("key", "value"), page.config) if page.config
                      else '<p class="note">config.json is missing or unreadable.</p>')
    nav = "".join(f'<a href="#{sid}">{_e(h)}</a>' for sid, h in SECTIONS)
    sections = "".join(f'<section id="{sid}"><h2>{_e(h)}</h2>{body[sid]}</section>' for sid, h in SECTIONS)
    return ("<!DOCTYPE html>\n"
            '<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width">'
            f'<meta name="gsffkit-figures" content="{len(page.figures)}"><title>{_e(page.title)}</title>'
            f"<style>{CSS}</style></head>"
            f"<body><h1>{_e(page.title)}</h1><nav>{nav}</nav>"
            '<p id="figure-warning" class="warn" hidden></p>'
            f"{sections}<script>{CHECK_SCRIPT}</script></body></html>\n")
