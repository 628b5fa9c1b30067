"""Where a run's trajectory error lies, and how far each loop edge it closed is from the
ground truth: the diagnosis behind the loop-closure rows of tracking_ablation.md.

    python -m benchmarks.loop_edges --only kitchen-all
    python -m benchmarks.loop_edges --only kitchen-all kitchen-b --set loops.icp_voxel=0.01
    python -m benchmarks.loop_edges --only kitchen-all --open3d --ground-truth-edges

For each sequence of :mod:`benchmarks.tracking_suite` (same ingest, 320x240 read-back and
cpu preset with ``--priors none``), gsffkit runs once with the ``--set`` overrides, then:

- **Error profile**: the position error of every frame after the SE(3) Umeyama alignment of
  the whole trajectory (the ATE's), as RMS and maximum over blocks of ``--block`` frames, and
  each block's translation scale (``gsffkit.eval.translation_scale`` over 15-frame steps: how
  far the estimate travels for each metre of the ground truth's).
- **Loop edges**: for each closure in run.json, the relative pose ICP measured between the new
  keyframe and its anchor (``LoopClosure.relative``) against the ground truth's relative pose of
  the same two frames: translation (cm) and rotation (deg) of the difference, beside the
  registration's fitness and the correction the closure applied; where the closure recorded
  its ICP's information (``loops.information``), the difference split along the information's
  eigenvectors: its size along the two loosest directions and the largest along the other four,
  and those two directions' eigenvalues as shares of the largest.
- ``--open3d``: Open3D's dense SLAM and its RGB-D odometry on the same frames, their error
  profiles beside gsffkit's.
- ``--ground-truth-edges``: the ceiling of loop closure as it is. Every registration the loop
  check makes keeps ICP's verdict (accepted or not, at its fitness) but measures the ground
  truth's relative pose of the two frames instead of ICP's, so the closures are the ones the
  engine takes and their edges are exact.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.redkitchen import run_dense_slam, run_odometry
from benchmarks.tracking_suite import SEQUENCES, ate_cm, emit, prepare, run_engine


def error_profile(est: np.ndarray, gt: np.ndarray, block: int, indices: list[int]) -> list[dict]:
    """Per-block RMS / max position error (cm) after the SE(3) alignment of all valid frames;
    blocks are named by the frame indices (``indices[p]``: the index of position p) they span."""
    from gsffkit.errors import EvalError
    from gsffkit.eval import translation_scale
    from gsffkit.eval.align import umeyama

    ok = np.isfinite(gt).all(axis=(1, 2))
    align = umeyama(est[ok, :3, 3], gt[ok, :3, 3])
    err = np.full(len(est), np.nan)
    err[ok] = np.linalg.norm(align.apply_points(est[ok, :3, 3]) - gt[ok, :3, 3], axis=1) * 100.0
    rows = []
    for a in range(0, len(est), block):
        e = err[a:a + block]
        e = e[np.isfinite(e)]
        if e.size:
            try:
                scale = translation_scale(est[a:a + block], gt[a:a + block], delta=15, valid=ok[a:a + block])
            except EvalError:  # under two 15-frame steps of valid ground truth in the block
                scale = None
            rows.append({"start": indices[a], "end": indices[min(a + block, len(est)) - 1],
                         "rms_cm": float(np.sqrt((e ** 2).mean())), "max_cm": float(e.max()),
                         "translation_scale": scale})
    return rows


def along_information(diff: np.ndarray, information: list[float], rotation_scale: float) -> dict:
    """The error twist log(diff) = [rho, theta] (rotation as ``rotation_scale`` metres per
    radian, the graph's units) split along the eigenvectors of a loop edge's normalised
    information: cm along the two loosest, the largest |component| of the other four, and the
    two loosest eigenvalues (shares of the largest, which the normalisation makes 1)."""
    import torch

    from gsffkit.engine.lie import se3_log

    xi = se3_log(torch.from_numpy(diff)).numpy()
    xi[3:] *= rotation_scale
    w, V = np.linalg.eigh(np.array(information, dtype=np.float64).reshape(6, 6))
    c = V.T @ xi * 100.0
    return {"loose_cm": [float(c[0]), float(c[1])], "firm_max_cm": float(np.abs(c[2:]).max()),
            "loose_share": [float(w[0]), float(w[1])]}


def edge_errors(closures: list[dict], gt: np.ndarray, indices: list[int], rotation_scale: float = 1.0) -> list[dict]:
    """Each closure's loop edge (anchor <- new keyframe, camera-to-world) against the ground
    truth's; a closure's frame indices are looked up in ``indices`` (the run's, by position)."""
    from gsffkit.eval import nearest_rotation, rotation_angle_deg  # 7-Scenes' poses are not quite orthonormal

    position = {index: p for p, index in enumerate(indices)}
    rows = []
    for c in closures:
        measured = np.array(c["relative"], dtype=np.float64).reshape(4, 4)
        a, n = gt[position[c["anchor_index"]]], gt[position[c["index"]]]
        if not (np.isfinite(a).all() and np.isfinite(n).all()):
            continue
        diff = np.linalg.inv(np.linalg.inv(a) @ n) @ measured
        row = {"index": c["index"], "anchor_index": c["anchor_index"], "fitness": c["fitness"],
               "correction_cm": 100.0 * c["correction_m"], "correction_deg": c["correction_deg"],
               "error_cm": float(np.linalg.norm(diff[:3, 3]) * 100.0),
               "error_deg": float(rotation_angle_deg(diff[:3, :3])[0])}
        if len(c.get("information", ())) == 36:
            diff[:3, :3] = nearest_rotation(diff[None, :3, :3])[0]
            row.update(along_information(diff, c["information"], rotation_scale))
        rows.append(row)
    return rows


@contextlib.contextmanager
def ground_truth_edges(prep):
    """Within it, each registration of the loop check (gsffkit.engine.closure) that ICP accepts
    reports the ground truth's relative pose of its two frames, at ICP's fitness."""
    from unittest import mock

    import torch

    from gsffkit.engine import closure, loops
    from gsffkit.eval import nearest_rotation

    pose = {index: prep.gt[p] for p, index in enumerate(prep.indices) if np.isfinite(prep.gt[p]).all()}
    icp = closure._register

    def register(state, new, source, k, run):
        reg = icp(state, new, source, k, run)
        a, n = pose.get(state.keyframes.keyframes[k].index), pose.get(int(new.obs.index))
        if reg is None or a is None or n is None:
            return reg
        rel = np.linalg.inv(a) @ n
        rel[:3, :3] = nearest_rotation(rel[None, :3, :3])[0]  # 7-Scenes' rotations are not quite orthonormal
        # ICP's information stays: only where the edge lands changes, not how firmly it holds
        return loops.Registration(torch.from_numpy(rel), reg.fitness, 0.0, reg.information)

    with mock.patch.object(closure, "_register", register):
        yield


def run_one(seq, ws, stores: dict, threads: int, overrides: tuple[str, ...], block: int,
            open3d: bool = False, exact_edges: bool = False) -> dict:
    from gsffkit.trajectory import read_tum

    prep = prepare(seq, ws, stores)
    with ground_truth_edges(prep) if exact_edges else contextlib.nullcontext():
        out = run_engine(seq, prep, ws, threads, overrides, run_id="loop-edges")
    est = read_tum(out.run_dir / "trajectory.txt").cam_to_world
    indices = [int(i) for i in out.info.frame_indices]
    ok = np.isfinite(prep.gt).all(axis=(1, 2))
    row = {"ate_cm": ate_cm(est, prep.gt), "valid_frames": int(ok.sum()),
           "profile": error_profile(est, prep.gt, block, indices),
           "edges": edge_errors(out.info.extra.get("loop_closures", []), prep.gt, indices,
                                _rotation_scale(out.run_dir))}
    if open3d:
        for name, fn in (("open3d_dense", run_dense_slam), ("open3d_odometry", run_odometry)):
            other, _, _ = fn(prep.rgbs, prep.depths, prep.K)
            row[name] = {"ate_cm": ate_cm(other, prep.gt),
                         "profile": error_profile(other, prep.gt, block, list(prep.indices))}
    return row


def _rotation_scale(run_dir: Path) -> float:
    """The pose graph's metres per radian (``loops.rotation_scale``) as the run resolved it
    (its config.json: preset, sequence adjustments and ``--set`` applied)."""
    from gsffkit.runinfo import RunPaths

    return float(json.loads(RunPaths(run_dir).config.read_text())["engine"]["loops"]["rotation_scale"])


def profile_rows(label: str, profile: list[dict]) -> list[str]:
    """The RMS, max and translation-scale rows of an error profile, each named ``label`` + the
    statistic."""
    rows = [f"| {label}{name} cm | " + " | ".join(f"{p[key]:.2f}" for p in profile) + " |"
            for name, key in (("RMS", "rms_cm"), ("max", "max_cm"))]
    scales = ("-" if p.get("translation_scale") is None else f"{p['translation_scale']:.3f}" for p in profile)
    return rows + [f"| {label}translation scale | " + " | ".join(scales) + " |"]


def table(name: str, r: dict) -> list[str]:
    dense, odometry = r.get("open3d_dense"), r.get("open3d_odometry")
    peers = [f"{label} {p['ate_cm']:.2f}" for label, p in (("Open3D dense SLAM", dense), ("RGB-D odometry", odometry)) if p]
    title = f"### {name}: ATE {r['ate_cm']:.2f} cm" + (f" ({', '.join(peers)})" if peers else "")
    lines = [title, "",
             "| frames | " + " | ".join(f"{p['start']}-{p['end']}" for p in r["profile"]) + " |",
             "|---|" + "---|" * len(r["profile"]),
             *profile_rows("", r["profile"])]
    if dense:
        lines += profile_rows("Open3D dense SLAM, ", dense["profile"])
    if odometry:
        lines += profile_rows("Open3D RGB-D odometry, ", odometry["profile"])
    lines.append("")
    if r["edges"]:
        lines += ["| new keyframe (frame) | anchor (frame) | ICP fitness | correction applied cm / deg "
                  "| loop edge vs ground truth cm / deg | along the two loosest directions cm (their share "
                  "of the firmest) | largest along the other four cm |", "|---|---|---|---|---|---|---|"]
        for e in r["edges"]:
            loose = firm = "-"
            if "loose_cm" in e:
                loose = (f"{e['loose_cm'][0]:+.2f}, {e['loose_cm'][1]:+.2f} "
                         f"({100 * e['loose_share'][0]:.1f} %, {100 * e['loose_share'][1]:.1f} %)")
                firm = f"{e['firm_max_cm']:.2f}"
            lines.append(f"| {e['index']} | {e['anchor_index']} | {e['fitness']:.2f} | {e['correction_cm']:.1f} / "
                         f"{e['correction_deg']:.2f} | {e['error_cm']:.2f} / {e['error_deg']:.2f} | {loose} | {firm} |")
    else:
        lines.append("No loop closed.")
    return lines + [""]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.loop_edges", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", default=["kitchen-all"], help="sequence names of benchmarks.tracking_suite")
    ap.add_argument("--set", nargs="*", default=[], dest="overrides", help="engine overrides KEY=VALUE")
    ap.add_argument("--block", type=int, default=50, help="frames per row of the error profile")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--open3d", action="store_true",
                    help="also profile Open3D's dense SLAM and RGB-D odometry on the same frames")
    ap.add_argument("--ground-truth-edges", action="store_true",
                    help="loop edges measured from the ground truth (ICP still decides which closures pass)")
    ap.add_argument("--out", type=Path, default=None, help="write the Markdown here")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    from benchmarks.machine import describe
    from gsffkit.workspace import Workspace

    machine = describe()
    rows, stores, lines = {}, {}, []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gsff-loop-edges-") as tmp:
        ws = Workspace(Path(tmp) / "ws")
        for seq in (s for s in SEQUENCES if s.name in args.only):
            if not seq.spec.startswith("synthetic/") and not Path(seq.spec).exists():
                print(f"{seq.name}: {seq.spec} not found, skipped", flush=True)
                continue
            rows[seq.name] = run_one(seq, ws, stores, args.threads, tuple(args.overrides), args.block,
                                     args.open3d, args.ground_truth_edges)
            lines += table(seq.name, rows[seq.name])
    cmd = " ".join(["python -m benchmarks.loop_edges", *(sys.argv[1:] if argv is None else argv)])
    text = "\n".join([f"Command: `{cmd}`", f"Machine: {machine}; total {time.perf_counter() - t0:.0f} s", "", *lines])
    emit(text, args.out, args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
