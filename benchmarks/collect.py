"""Rebuild BENCHMARKS.md from benchmarks/results/: the summary (machine + goals table) first,
then every per-area results file in a fixed order, each under a marker naming its source.

    python -m benchmarks.collect            # writes BENCHMARKS.md at the repo root
"""

from __future__ import annotations

import argparse
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
ORDER = ("ingest", "readers", "synthetic", "render", "render_torch", "tracking", "slam", "redkitchen")


def build() -> str:
    parts = [(RESULTS / "summary.md").read_text().rstrip() + "\n"]
    names = list(ORDER) + sorted(p.stem for p in RESULTS.glob("*.md") if p.stem not in ORDER + ("summary",))
    for name in names:
        text = (RESULTS / f"{name}.md").read_text().rstrip()
        # each area file starts with a level-1 title; nested under the summary it becomes level 2
        if text.startswith("# "):
            text = "#" + text
        parts.append(f"<!-- from benchmarks/results/{name}.md -->\n{text}\n")
    return "\n\n".join(parts)


def main(argv=None) -> int:
    argparse.ArgumentParser(prog="python -m benchmarks.collect", description=__doc__,
                            formatter_class=argparse.RawDescriptionHelpFormatter).parse_args(argv)
    (ROOT / "BENCHMARKS.md").write_text(build())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
