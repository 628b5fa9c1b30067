"""One-off measurement tools behind BENCHMARKS.md's notes, run as modules from the repository
root (``python -m benchmarks.tools.NAME``); composite_ab/ is the render kernel A/B harness
(``bash benchmarks/tools/composite_ab/ab.sh``)."""

from __future__ import annotations

import sys


def asked_for_help(doc: str | None) -> bool:
    """True (after printing ``doc``) when the command line's first argument is -h or --help:
    the tools here read sys.argv by position, without argparse."""
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(doc)
        return True
    return False
