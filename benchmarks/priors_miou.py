"""mIoU of the feature field learned from each 2D prior, and text-query precision / recall.

Synthetic room (320x240), cpu preset, the first --frames frames, one run per prior through the
real run stage (``pipeline.run_source``: provider -> prior cache -> engine -> eval), in one
invocation (back to back, or --jobs runs at a time):

- ``gt``: the dataset's labels (the same-run baseline);
- ``noisy``: 30 % of the labelled pixels relabelled to another class (Semantic-NeRF's protocol);
- ``sparse``: labels on 10 % of the frames;
- ``oracle-text``: GT regions as detections with 10 % missed, 5 % label swaps and box jitter,
  embedded by the bundled MiniLM text encoder (384-d), learned through the 1x1 decoder (eq. 11)
  and decoded by eq. 12 over the vocabulary.

mIoU / pixel accuracy are eval's (every 5th processed frame, one confusion matrix, void ignored).
Text queries: every class name is queried (``gsffkit.query`` rules) on the gt and oracle-text
runs; precision / recall per class are pixel counts on every 10th processed frame, rendered at
the estimated poses: a pixel is predicted when the query's rule matches it
(:func:`gsffkit.query.pixel_scores`), and is positive when its GT label is that class.

    python -m benchmarks.priors_miou [--frames 100] [--priors gt,noisy,sparse,oracle-text] [--jobs 1]

With --jobs > 1 the runs share the cores (one torch thread each): their timings are not comparable
with a --jobs 1 run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

GOALS = {"noisy": 0.90, "sparse": 0.90, "oracle-text": 0.80}
"""mIoU goals of issue 15 (as a fraction of 1)."""

RESULTS = Path(__file__).parent / "results" / "priors_miou.md"


def _provider_options() -> dict[str, dict]:
    """The providers' default options (what the runs use), read from their option records."""
    import dataclasses

    from gsffkit.priors.labels import NoisyOptions, SparseOptions
    from gsffkit.priors.oracle import OracleOptions

    keep = {"noisy": ("ratio", "mode"), "sparse": ("frames", "pixels"), "oracle-text": ("missed", "swap", "jitter",
                                                                                         "min_area")}
    recs = {"noisy": NoisyOptions(), "sparse": SparseOptions(), "oracle-text": OracleOptions()}
    return {k: {f: getattr(recs[k], f) for f in keep[k] if f in {x.name for x in dataclasses.fields(recs[k])}}
            for k in recs}


def _query_pr(run_dir: Path, source, class_names, every: int = 10) -> list[dict]:
    """Per class: the query's Gaussians and pixel precision / recall against the GT labels."""
    import torch

    from gsffkit.engine.checkpoint import load_decoder, load_map
    from gsffkit.frames import resize_frame
    from gsffkit.geometry import invert_se3
    from gsffkit.priors.encoders import load_text_encoder
    from gsffkit.query import CANONICAL, QueryConfig, _encode, _render_settings, pixel_scores, query_run, render_view
    from gsffkit.runinfo import read_run_info
    from gsffkit.structures import Intrinsics
    from gsffkit.trajectory import read_tum

    info = read_run_info(run_dir)
    enc = load_text_encoder(None)
    names = [n for n in class_names[1:]]
    texts = [n.replace("_", " ") for n in names]
    res = query_run(run_dir, texts, encoder=enc, out=run_dir / "queries")
    gmap = load_map(run_dir / "checkpoint")
    decoder = load_decoder(run_dir / "checkpoint")
    cfg = QueryConfig()
    intr = Intrinsics.from_dict(info.extra["intrinsics"])
    settings = _render_settings(run_dir)
    traj = read_tum(run_dir / "trajectory.txt")
    q = _encode(enc, texts)
    canon = _encode(enc, list(CANONICAL))
    positions = list(range(0, len(info.frame_indices), every))
    renders = {}
    for k in positions:
        fr = resize_frame(source[info.frame_indices[k]], (intr.width, intr.height))
        renders[k] = (render_view(gmap, intr, invert_se3(traj.cam_to_world[k]), settings), np.asarray(fr.labels))
    rows = []
    for ci, (name, m) in enumerate(zip(names, res.results, strict=True)):
        cid = class_names.index(name)
        tp = fp = fn = 0
        for out, gt in renders.values():
            with torch.no_grad():
                _, match = pixel_scores(out, m.mode, q[ci], cfg, decoder=decoder, canon=canon,
                                        cls_id=m.matched_class_id, K=int(info.num_classes))
            pred = match.numpy()
            pos = gt == cid
            tp += int((pred & pos).sum())
            fp += int((pred & ~pos & (gt > 0)).sum())  # void GT pixels are not counted
            fn += int((~pred & pos).sum())
        rows.append({"class": name, "gaussians": m.count, "matched_class": m.matched_class,
                     "similarity": m.similarity, "gt_pixels": tp + fn,
                     "precision": tp / (tp + fp) if tp + fp else float("nan"),
                     "recall": tp / (tp + fn) if tp + fn else float("nan")})
    return rows


def _run_one(name: str, frames: int, root: str, threads: int) -> tuple[dict, list[dict] | None]:
    """One prior's run (+ its queries for gt and oracle-text): the row of the table."""
    import torch

    from gsffkit.io.synthetic import CLASS_NAMES, open_synthetic
    from gsffkit.pipeline import run_source
    from gsffkit.runinfo import RunOptions

    if threads:
        torch.set_num_threads(threads)
    src = open_synthetic("room", num_frames=frames)
    t0 = time.perf_counter()
    out = run_source(src, Path(root) / name, RunOptions(priors=name, preset="cpu", device="cpu", run_id=name))
    wall = time.perf_counter() - t0
    sem = out.metrics.semantic if out.metrics is not None else None
    row = {"miou": sem.miou if sem else float("nan"), "acc": sem.pixel_accuracy if sem else float("nan"),
           "ate_cm": out.metrics.ate_rmse_cm, "psnr": out.metrics.render.psnr_db,
           "features_s": out.result.timings.get("features", float("nan")),
           "engine_s": out.result.timings.get("total", float("nan")), "wall_s": wall,
           "gaussians": len(out.result.gmap), "keyframes": len(out.result.keyframe_indices),
           "decoder": list(out.info.extra.get("feature_prior", {}).get("decoder", []))}
    queries = _query_pr(out.run_dir, src, list(CLASS_NAMES)) if name in ("gt", "oracle-text") else None
    return row, queries


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--priors", default="gt,noisy,sparse,oracle-text")
    ap.add_argument("--jobs", type=int, default=1, help="runs in parallel processes, one torch thread each")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)

    from benchmarks.machine import describe

    machine = describe()
    names = [p.strip() for p in args.priors.split(",") if p.strip()]
    rows, queries = {}, {}
    with tempfile.TemporaryDirectory(prefix="gsffkit-priors-bench-") as tmp:
        if args.jobs <= 1:
            done = {n: _run_one(n, args.frames, tmp, 0) for n in names}
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(args.jobs, mp_context=mp.get_context("spawn")) as ex:
                futs = {n: ex.submit(_run_one, n, args.frames, tmp, 1) for n in names}
                done = {n: f.result() for n, f in futs.items()}
    for n in names:
        rows[n], q = done[n]
        if q is not None:
            queries[n] = q
        print(f"{n}: mIoU {100 * rows[n]['miou']:.1f} %, engine {rows[n]['engine_s']:.0f} s", flush=True)
    _write(args, machine, rows, queries)
    return 0


def _fmt(v, pct=True):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{100 * v:.1f}" if pct else f"{v:.3f}"


def _write(args, machine, rows, queries) -> None:
    opts = _provider_options()
    base = rows.get("gt", {}).get("miou")
    lines = ["# Priors: mIoU per 2D prior, text-query precision / recall", "",
             f"Command: `python -m benchmarks.priors_miou --frames {args.frames} --priors {args.priors} --jobs {args.jobs}`",
             "",
             f"Machine: {machine}", "",
             f"Synthetic room 320x240, cpu preset, {args.frames} frames, one run per prior in one invocation, "
             f"{args.jobs} at a time (the run stage: provider -> prior cache -> engine -> eval). mIoU: eval's, every 5th processed frame, one "
             "confusion matrix, void ignored; feature priors decoded by eq. 12 over the vocabulary.", "",
             f"Provider options (their defaults): `{json.dumps(opts)}`", "",
             "| prior | mIoU % | pixel acc % | vs gt | goal | ATE cm | PSNR dB | Gaussians | keyframes | feature pass s | "
             "engine s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        ratio = f"{r['miou'] / base:.3f}x" if base else "-"
        goal = GOALS.get(name)
        goal_s = (f">= {100 * goal:.0f} %: {'met' if r['miou'] >= goal else 'not met'}" if goal else "baseline")
        lines.append(f"| {name}{' (decoder ' + 'x'.join(map(str, r['decoder'])) + ')' if r['decoder'] else ''} | "
                     f"{_fmt(r['miou'])} | {_fmt(r['acc'])} | {ratio} | {goal_s} | {r['ate_cm']:.2f} | "
                     f"{r['psnr']:.2f} | {r['gaussians']} | {r['keyframes']} | {r['features_s']:.1f} | {r['engine_s']:.0f} |")
    for name, qrows in queries.items():
        lines += ["", f"Text queries on the {name} run (every class name; pixels on every 10th processed frame, "
                      "void GT not counted):", "",
                  "| query | Gaussians | matched class | similarity | GT pixels | precision % | recall % |",
                  "|---|---|---|---|---|---|---|"]
        for q in qrows:
            lines.append(f"| {q['class']} | {q['gaussians']} | {q['matched_class'] or '-'} | "
                         f"{_fmt(q['similarity'], pct=False)} | {q['gt_pixels']} | {_fmt(q['precision'])} | "
                         f"{_fmt(q['recall'])} |")
        have = [q for q in qrows if q["gt_pixels"] > 0]
        if have:
            lines.append(f"| median over {len(have)} classes in view | | | | | "
                         f"{_fmt(statistics.median(q['precision'] for q in have if np.isfinite(q['precision'])))} | "
                         f"{_fmt(statistics.median(q['recall'] for q in have))} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    raise SystemExit(main())
