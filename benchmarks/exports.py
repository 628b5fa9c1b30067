"""Export time and size per format for the demo's map (results: benchmarks/results/exports.md).

    python -m benchmarks.exports [--run RUN_FOLDER] [--work DIR] [--reps 3]

Without ``--run`` the demo run is built first in ``--work`` (default: a temporary folder):
``synthetic/room`` ingested with its defaults (100 frames, 320x240), then ``gsffkit run
--priors gt`` with the default preset (cpu on a CPU machine), as ``scripts/demo.sh`` does;
an existing ``demo`` run in ``--work`` is reused. Every format is exported ``--reps`` times
into a temporary folder (never into the run's exports/) after one untimed warm-up export;
the table gives the median wall time, the output size (all files of the format) and the size per Gaussian. The same-run
baseline is the standard 3DGS ``ply``. Prints a markdown table; a JSON line with everything
goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

FORMATS = ("ply", "ply-semantic", "glb", "gltf", "splat", "mesh", "mesh-semantic", "colmap", "exr", "mcap")


def ensure_demo_run(work: Path) -> Path:
    """The demo run in workspace ``work`` (built when missing): synthetic/room defaults, GT priors."""
    from gsffkit import pipeline
    from gsffkit.errors import WorkspaceError
    from gsffkit.workspace import Workspace

    ws = Workspace(work)
    try:
        return ws.resolve_run("demo").path
    except WorkspaceError:
        pass
    try:
        ws.resolve_sequence("synthetic/room")
    except WorkspaceError:
        pipeline.ingest("synthetic/room", workspace=ws)
    t0 = time.perf_counter()
    pipeline.run(workspace=ws, priors="gt", run_id="demo", evaluate=False)
    print(f"built the demo run in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return ws.resolve_run("demo").path


def _size(paths: list[Path]) -> int:
    return sum(p.stat().st_size for p in paths)


def measure(run: Path, reps: int) -> list[dict]:
    from gsffkit import export as ex
    from gsffkit.runinfo import read_run_info

    info = read_run_info(run)
    rows = []
    for fmt in FORMATS:
        times, size, files = [], 0, 0
        for rep in range(reps + 1):  # rep 0 warms up (imports, the renderer's first call) untimed
            with tempfile.TemporaryDirectory(prefix="gsffkit-bench-export-") as tmp:
                t0 = time.perf_counter()
                paths = ex.export(run, fmt, Path(tmp) / ex.FORMATS[fmt].default_name)
                if rep:
                    times.append(time.perf_counter() - t0)
                size, files = _size(paths), len(paths)
        rows.append({"format": fmt, "median_s": statistics.median(times), "times_s": times, "bytes": size,
                     "files": files, "bytes_per_gaussian": size / max(1, info.num_gaussians)})
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, default=None, help="run folder (default: build/reuse the demo run)")
    ap.add_argument("--work", type=Path, default=None, help="workspace for the demo run (default: temporary)")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args(argv)
    from benchmarks.machine import describe
    from gsffkit.runinfo import read_run_info

    with tempfile.TemporaryDirectory(prefix="gsffkit-bench-ws-") as tmp:
        run = args.run or ensure_demo_run(args.work or Path(tmp))
        info = read_run_info(run)
        rows = measure(run, args.reps)
    base = next(r for r in rows if r["format"] == "ply")
    print(f"machine: {describe()}")
    print(f"run: {info.sequence}, {len(info.frame_indices)} frames, {len(info.keyframe_indices)} keyframes, "
          f"{info.num_gaussians} Gaussians, resolution {info.extra.get('resolution')}")
    print("| format | files | size | bytes / Gaussian | median time (s) | time / ply | size / ply |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['format']} | {r['files']} | {r['bytes'] / 1e6:.2f} MB | {r['bytes_per_gaussian']:.1f} | "
              f"{r['median_s']:.3f} | {r['median_s'] / base['median_s']:.1f}x | {r['bytes'] / base['bytes']:.2f}x |")
    print(json.dumps({"machine": describe(), "run": str(run), "rows": rows}), file=sys.stderr)


if __name__ == "__main__":
    main()
