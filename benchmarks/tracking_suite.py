"""Tracking across sequences the engine was not tuned on: gsffkit against Open3D's dense RGB-D
SLAM and RGB-D odometry, in one script, on the same frames.

    python -m benchmarks.tracking_suite                       # every sequence below
    python -m benchmarks.tracking_suite --only kitchen-b tum-rpy
    python -m benchmarks.tracking_suite --out benchmarks/results/tracking_suite.md

Sequences (real data from ../shared/data, synthetic rooms generated here):

    kitchen-a / kitchen-b / kitchen-all   7-Scenes redkitchen frames 0-299 / 300-599 / 0-599
    tum-rpy                               TUM fr1/rpy (fast rotation), the 100 frames in shared/
    room-s0                               the built-in room, seed 0 (the demo's scene), 100 frames
    room-s1-fast                          seed 1, twice the speed, 5 mm depth noise
    room-s2-faster                        seed 2, three times the speed
    handheld-fast, rpy-rotation,          the harder synthetic variants (fast jerky motion, fast
    office-lowtex-exposure,               rotation, low texture + auto exposure, Kinect noise +
    corridor-kinect-holes,                holes + edge dropout, clutter): SUITE_PRESETS of
    cluttered-mixed                       gsffkit.io.synthetic.stats, 100 frames each

Every sequence is ingested with gsffkit's own reader into a temporary workspace, read back
at 320x240 (colour INTER_AREA, depth INTER_NEAREST) and handed to all three methods: Open3D
gets uint8 colour and depth in millimetres with the frame's intrinsics; gsffkit runs the cpu
preset with ``--priors none`` (tracking does not use the labels). ATE: RMSE after SE(3)
Umeyama over the frames with a valid ground-truth pose (gsffkit.eval.ate). Rotation scale:
the estimate's summed rotation over 15-frame steps over the ground truth's
(gsffkit.eval.rotation_scale; under 1 = the trajectory turns too little).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchmarks.redkitchen import run_dense_slam, run_odometry
from gsffkit.io.synthetic.stats import SUITE_PRESETS

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
SIZE = (320, 240)


@dataclass(frozen=True)
class Sequence:
    name: str
    spec: str  # what gsffkit ingest takes
    options: dict = field(default_factory=dict)
    frames: str | None = None  # A:B over the stored frames


SEQUENCES = (
    Sequence("kitchen-a", str(DATA / "7scenes" / "redkitchen"), frames="0:300"),
    Sequence("kitchen-b", str(DATA / "7scenes" / "redkitchen"), frames="300:600"),
    Sequence("kitchen-all", str(DATA / "7scenes" / "redkitchen"), frames="0:600"),
    Sequence("tum-rpy", str(DATA / "tum" / "rgbd_dataset_freiburg1_rpy")),
    Sequence("room-s0", "synthetic/room", {"seed": 0}),
    Sequence("room-s1-fast", "synthetic/room", {"seed": 1, "speed": 2.0, "depth_noise_std": 0.005}),
    Sequence("room-s2-faster", "synthetic/room", {"seed": 2, "speed": 3.0}),
    # the harder variants of the synthetic scene (gsffkit.io.synthetic.stats.SUITE_PRESETS,
    # benchmarks/results/synthetic_variants.md): 100 frames each, like the rooms above
    *(Sequence(name, "synthetic/room", {**opts, "num_frames": 100}) for name, opts in SUITE_PRESETS.items()
      if name != "room-s0"),
)


def read_frames(store, positions):
    """uint8 rgb, uint16 depth (mm), gt cam_to_world (nan where invalid), intrinsics, indices."""
    from gsffkit.frames import ResizedSource, target_size

    view = ResizedSource(store, target_size(store.info.intrinsics, SIZE, None))
    rgbs, depths, poses, idx = [], [], [], []
    for p in positions:
        f = view[p]
        rgbs.append(np.clip(np.round(f.rgb * 255.0), 0, 255).astype(np.uint8))
        depths.append(np.clip(np.round(f.depth * 1000.0), 0, 65535).astype(np.uint16))
        ok = f.cam_to_world is not None and f.pose_valid
        poses.append(f.cam_to_world if ok else np.full((4, 4), np.nan))
        idx.append(f.index)
    return np.stack(rgbs), np.stack(depths), np.stack(poses), view.info.intrinsics, idx


def ate_cm(est, gt) -> float:
    from gsffkit.eval import ate

    ok = np.isfinite(gt).all(axis=(1, 2))
    return ate(est[ok], gt[ok]).value_cm


def rotation_scale(est, gt) -> float:
    from gsffkit.eval import rotation_scale as scale

    return scale(est, gt)  # frames whose ground truth is nan are skipped


@dataclass
class Prepared:
    """A sequence ingested into the benchmark's workspace and read back at SIZE."""

    ref: object  # gsffkit.workspace.SequenceRef
    frames: int
    gt: np.ndarray  # [n, 4, 4] cam_to_world, nan where invalid
    rgbs: np.ndarray
    depths: np.ndarray
    K: np.ndarray
    indices: tuple[int, ...] = ()  # the store's frame index of each position


def prepare(seq: Sequence, ws, stores: dict) -> Prepared:
    from gsffkit import pipeline
    from gsffkit.frames import parse_frames
    from gsffkit.io.store import SequenceStore

    key = (seq.spec, json.dumps(seq.options, sort_keys=True))
    if key not in stores:
        stores[key] = pipeline.ingest(seq.spec, workspace=ws, options=dict(seq.options), name=seq.name).sequence
    ref = stores[key]
    with SequenceStore(ref.path) as store:
        positions = parse_frames(seq.frames, len(store))
        rgbs, depths, gt, intr, indices = read_frames(store, positions)
    return Prepared(ref, len(positions), gt, rgbs, depths, intr.K, tuple(int(i) for i in indices))


def run_open3d(prep: Prepared) -> dict:
    """Open3D's dense RGB-D SLAM and its RGB-D odometry on the prepared frames."""
    row = {}
    for name, fn in (("open3d_dense", run_dense_slam), ("open3d_odometry", run_odometry)):
        est, times, info = fn(prep.rgbs, prep.depths, prep.K)
        lost = info.get("tracking_failures", info.get("failures", 0))
        row[name] = {"ate_cm": ate_cm(est, prep.gt), "rotation_scale": rotation_scale(est, prep.gt),
                     "s_per_frame": float(np.mean(times)), "lost_frames": lost}
    return row


def run_engine(seq: Sequence, prep: Prepared, ws, threads: int, overrides: tuple[str, ...] = (),
               run_id: str = "suite"):
    """gsffkit's cpu preset (``--priors none``, ``--set`` ``overrides``) on the same frames;
    returns the stage's RunOutcome."""
    import torch

    from gsffkit import pipeline
    from gsffkit.runinfo import RunOptions

    torch.set_num_threads(threads)
    opts = RunOptions(priors="none", preset="cpu", resolution=SIZE, frames=seq.frames, evaluate=False,
                      run_id=run_id, overwrite=True, overrides=tuple(overrides))
    return pipeline.run(prep.ref.key, workspace=ws, options=opts)


def run_gsffkit(seq: Sequence, prep: Prepared, ws, threads: int, overrides: tuple[str, ...] = (),
                run_id: str = "suite") -> dict:
    """:func:`run_engine`, summarised: ATE, rotation scale, speed and the tracking quality."""
    from gsffkit.trajectory import read_tum

    t0 = time.perf_counter()
    out = run_engine(seq, prep, ws, threads, overrides, run_id)
    wall = time.perf_counter() - t0
    est = read_tum(out.run_dir / "trajectory.txt").cam_to_world
    q = out.info.extra["tracking_quality"]
    return {"ate_cm": ate_cm(est, prep.gt), "rotation_scale": rotation_scale(est, prep.gt),
            "s_per_frame": out.info.timings_s["total"] / len(est),
            "wall_s": wall, "keyframes": len(out.info.keyframe_indices),
            "degraded_frames": q["degraded_frames"], "median_inlier_ratio": q["median_inlier_ratio"]}


def run_one(seq: Sequence, ws, stores: dict, threads: int) -> dict:
    prep = prepare(seq, ws, stores)
    row = {"frames": prep.frames, **run_open3d(prep)}
    row["gsffkit"] = run_gsffkit(seq, prep, ws, threads)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.tracking_suite", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", help="sequence names (default: all)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="write the Markdown table here")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    from benchmarks.machine import describe
    from gsffkit.workspace import Workspace

    chosen = [s for s in SEQUENCES if not args.only or s.name in args.only]
    machine = describe()
    rows, stores = {}, {}
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gsff-suite-") as tmp:
        ws = Workspace(Path(tmp) / "ws")
        for seq in chosen:
            if not seq.spec.startswith("synthetic/") and not Path(seq.spec).exists():
                print(f"{seq.name}: {seq.spec} not found, skipped", flush=True)
                continue
            rows[seq.name] = r = run_one(seq, ws, stores, args.threads)
            print(f"{seq.name}: gsffkit {r['gsffkit']['ate_cm']:.2f} cm, Open3D dense {r['open3d_dense']['ate_cm']:.2f} "
                  f"cm, odometry {r['open3d_odometry']['ate_cm']:.2f} cm", flush=True)
    lines = ["| sequence | frames | gsffkit ATE cm | Open3D dense SLAM ATE cm | Open3D odometry ATE cm "
             "| gsffkit / dense | rotation scale gsffkit / dense | gsffkit s/frame | dense s/frame "
             "| degraded frames | median inlier ratio |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        g, d, o = r["gsffkit"], r["open3d_dense"], r["open3d_odometry"]
        lost = f" ({d['lost_frames']} lost)" if d.get("lost_frames") else ""
        lines.append(f"| {name} | {r['frames']} | {g['ate_cm']:.2f} | {d['ate_cm']:.2f}{lost} | {o['ate_cm']:.2f} "
                     f"| {g['ate_cm'] / d['ate_cm']:.2f} | {g['rotation_scale']:.3f} / {d['rotation_scale']:.3f} "
                     f"| {g['s_per_frame']:.3f} | {d['s_per_frame']:.3f} "
                     f"| {g['degraded_frames']} | {g['median_inlier_ratio']:.3f} |")
    ratios = [r["gsffkit"]["ate_cm"] / r["open3d_dense"]["ate_cm"] for r in rows.values()]
    cmd = " ".join(["python -m benchmarks.tracking_suite", *(sys.argv[1:] if argv is None else argv)])
    text = "\n".join([f"Command: `{cmd}`",
                      f"Machine: {machine}; total {time.perf_counter() - t_all:.0f} s", "", *lines, "",
                      f"gsffkit / Open3D dense SLAM ATE: median {statistics.median(ratios):.2f}, "
                      f"worst {max(ratios):.2f}" if ratios else ""])
    emit(text, args.out, args.json, rows)
    return 0


def emit(text: str, out: Path | None, json_path: Path | None, data: dict) -> None:
    """Print the Markdown, and write it and the raw rows where asked."""
    print(text)
    if out:
        out.write_text(text + "\n")
    if json_path:
        json_path.write_text(json.dumps(data, indent=1))


if __name__ == "__main__":
    raise SystemExit(main())
