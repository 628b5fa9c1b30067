"""The ablation behind the engine's tracking defaults: each variant is a set of ``--set``
overrides of the cpu preset, run on the same frames as Open3D's dense RGB-D SLAM (run once per
sequence in the same script), so every row has its baseline beside it.

    python -m benchmarks.tracking_ablation --only kitchen-b                  # the variants below
    python -m benchmarks.tracking_ablation --only kitchen-a kitchen-b \\
        --variant base: --variant it100:mapping.iterations=100
    python -m benchmarks.tracking_ablation --out benchmarks/results/tracking_ablation.md

Sequences are those of :mod:`benchmarks.tracking_suite` (same ingest, 320x240 read-back and
ATE). A variant is ``NAME:key=value,key=value`` (``NAME:`` alone is the preset as it is); a
key ``reader.OPTION`` is a reader option of the ingest instead of a ``--set``
(``reader.register_color=true``: 7-Scenes colour resampled into the depth camera).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.tracking_suite import SEQUENCES, emit, prepare, run_gsffkit, run_open3d

VARIANTS = (
    "base:",
    "previous-defaults:tracking.gn_depth_noise_power=0,mapping.pose_correction=reference,tracking.gn_exposure=false,"
    "tracking.gn_exposure_block=1,mapping.exposure_compensation=false,loops.enabled=false",
    "no-loops:loops.enabled=false",
    "no-depth-noise:tracking.gn_depth_noise_power=0",
    "depth-noise-1.5:tracking.gn_depth_noise_power=1.5",
    "depth-noise-2:tracking.gn_depth_noise_power=2",
    "reference-correction:mapping.pose_correction=reference",
    "no-exposure:tracking.gn_exposure=false",
    "per-pixel-exposure:tracking.gn_exposure_block=1",
    "no-exposure-compensation:mapping.exposure_compensation=false",
    "per-pixel-no-compensation:tracking.gn_exposure_block=1,mapping.exposure_compensation=false",
    "loop-floor-2cm:loops.min_correction=0.02",
    "loop-no-rotation-cap:loops.max_rotation_deg=180",
    "loop-fitness-0.5:loops.min_fitness=0.5",
    "colour-registered:reader.register_color=true",
    "colour-registered-fitness-0.5:reader.register_color=true,loops.min_fitness=0.5",
    "lambda_m-0.5:mapping.lambda_m=0.5",
    "pose-window-8:mapping.pose_window=8",
    "renders-6:tracking.gn_renders=6",
    "mapping-iters-100:mapping.iterations=100",
    "covisibility:keyframes.window_rule=covisibility",
    "recover:tracking.recover=true",
    # alpha-normalised depth (on by data for exact / constant-noise depth; forced on elsewhere),
    # the columns of tracking_ablation.md's table ("W" opacity weight, "A" the mask)
    "unnormalised-depth:mapping.normalised_depth=false,tracking.normalised_depth=false",
    "normalised-depth:mapping.normalised_depth=true,tracking.normalised_depth=true",
    "normalised-w0.05-a0.95:mapping.normalised_depth=true,tracking.normalised_depth=true,mapping.opacity_weight=0.05,"
    "tracking.normalised_alpha_mask=0.95",
    "normalised-a0.95:mapping.normalised_depth=true,tracking.normalised_depth=true,tracking.normalised_alpha_mask=0.95",
    "normalised-w1-a0.95:mapping.normalised_depth=true,tracking.normalised_depth=true,mapping.opacity_weight=1.0,"
    "tracking.normalised_alpha_mask=0.95",
    "normalised-both-a0.5:mapping.normalised_depth=true,tracking.normalised_depth=true,tracking.alpha_mask=0.5,"
    "tracking.normalised_alpha_mask=0.5",
    "normalised-both-a0.8:mapping.normalised_depth=true,tracking.normalised_depth=true,tracking.alpha_mask=0.8",
)


def parse_variant(text: str) -> tuple[str, tuple[str, ...]]:
    name, _, sets = text.partition(":")
    if not name:
        raise SystemExit(f"variant {text!r}: expected NAME:key=value,...")
    return name, tuple(s for s in sets.split(",") if s)


def split_reader(sets: tuple[str, ...]) -> tuple[dict, tuple[str, ...]]:
    """``reader.KEY=VALUE`` entries (ingest options, values parsed as ``-o`` parses them) and the rest."""
    from gsffkit.config import parse_value, split_override

    opts, rest = {}, []
    for s in sets:
        key, raw = split_override(s)
        if key.startswith("reader."):
            opts[key[len("reader."):]] = parse_value(raw)
        else:
            rest.append(s)
    return opts, tuple(rest)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.tracking_ablation", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", help="sequence names of benchmarks.tracking_suite (default: all)")
    ap.add_argument("--variant", action="append", help="NAME:key=value,... (repeatable; default: VARIANTS)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="write the Markdown table here")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    from benchmarks.machine import describe
    from gsffkit.workspace import Workspace

    variants = [parse_variant(v) for v in (args.variant or VARIANTS)]
    chosen = [s for s in SEQUENCES if not args.only or s.name in args.only]
    machine = describe()
    results: dict[str, dict] = {}
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gsff-ablation-") as tmp:
        ws = Workspace(Path(tmp) / "ws")
        stores: dict = {}
        for seq in chosen:
            if not seq.spec.startswith("synthetic/") and not Path(seq.spec).exists():
                print(f"{seq.name}: {seq.spec} not found, skipped", flush=True)
                continue
            prep = prepare(seq, ws, stores)
            row = {"frames": prep.frames, **run_open3d(prep), "variants": {}}
            for name, sets in variants:
                reader, engine = split_reader(sets)
                vseq = (dataclasses.replace(seq, name=f"{seq.name}-{name}", options={**seq.options, **reader})
                        if reader else seq)  # a store of its own
                vprep = prepare(vseq, ws, stores) if reader else prep
                r = run_gsffkit(vseq, vprep, ws, args.threads, engine, run_id="ablation")
                row["variants"][name] = {**r, "sets": list(sets)}
                print(f"{seq.name} {name}: {r['ate_cm']:.2f} cm (Open3D dense {row['open3d_dense']['ate_cm']:.2f})",
                      flush=True)
            results[seq.name] = row
    names = list(results)
    lines = ["| variant | --set | " + " | ".join(f"{n} ATE cm (/ dense)" for n in names) + " |",
             "|---|---|" + "---|" * len(names)]
    lines.append("| Open3D dense SLAM | | " + " | ".join(f"{results[n]['open3d_dense']['ate_cm']:.2f}" for n in names)
                 + " |")
    for name, sets in variants:
        cells = []
        for n in names:
            g, d = results[n]["variants"][name]["ate_cm"], results[n]["open3d_dense"]["ate_cm"]
            cells.append(f"{g:.2f} ({g / d:.2f})")
        lines.append(f"| {name} | `{' '.join(sets)}` | " + " | ".join(cells) + " |")
    cmd = " ".join(["python -m benchmarks.tracking_ablation", *(sys.argv[1:] if argv is None else argv)])
    text = "\n".join([f"Command: `{cmd}`", f"Machine: {machine}; total {time.perf_counter() - t_all:.0f} s", "",
                      *lines])
    emit(text, args.out, args.json, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
