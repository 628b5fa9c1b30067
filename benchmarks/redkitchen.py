"""Real-data benchmark: 7-Scenes redkitchen (300 frames) at 320x240, gsffkit vs Open3D.

    python -m benchmarks.redkitchen [--frames 300] [--skip-gsffkit] [--threads 2]
                                    [--out benchmarks/results/redkitchen.md]

In one script, on the same frames (colour INTER_AREA, depth INTER_NEAREST to 320x240,
intrinsics 585/585/320/240 halved; depth in mm with 0 and 65535 invalid):

(a) Open3D dense RGB-D SLAM: ``open3d.t.pipelines.slam.Model`` + ``Frame``, frame-to-model
    tracking against the raycast TSDF (VoxelBlockGrid) with integration of every frame, the
    loop and default parameters of Open3D's ``t_reconstruction_system/dense_slam.py``
    (voxel 3/512 m, 16^3 blocks, 40000 blocks, depth_min 0.1, depth_max 3.0, odometry distance
    threshold 0.07, truncation 8 voxels);
(b) Open3D frame-to-frame RGB-D odometry: ``o3d.pipelines.odometry.compute_rgbd_odometry`` with
    ``RGBDOdometryJacobianFromHybridTerm`` and default ``OdometryOption``, frame i against
    frame i-1 with an identity initial guess, poses chained (a failed pair keeps the previous
    pose and is counted);
(c) gsffkit: the frames are ingested into a sequence store in a temporary workspace and run with
    ``gsffkit.pipeline.run`` (preset cpu, --downscale 2, priors none: 7-Scenes has no
    labels); the run stage then calls ``gsffkit.eval.evaluate_run``.

ATE: RMSE with our SE(3) Umeyama (gsffkit.eval.ate) over all frames against the 7-Scenes
ground-truth cam_to_world. Time: seconds per frame of the algorithm only (images are decoded
and resized before the clock starts), median and mean, and the total wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = Path(os.environ.get("GSFFKIT_SHARED_DATA", ROOT.parent / "shared" / "data")) / "7scenes" / "redkitchen"
W, H = 320, 240
FX = FY = 585.0
CX, CY = 320.0, 240.0


def load_frames(folder: Path, n: int, start: int = 0):
    """Frames start .. start + n - 1: (rgb uint8 [n,H,W,3], depth uint16 mm [n,H,W] with
    invalid = 0, gt cam_to_world [n,4,4])."""
    import cv2

    rgbs, depths, poses = [], [], []
    for i in range(start, start + n):
        stem = folder / f"frame-{i:06d}"
        bgr = cv2.imread(str(stem) + ".color.jpg", cv2.IMREAD_COLOR)
        d = cv2.imread(str(stem) + ".depth.png", cv2.IMREAD_UNCHANGED)
        if bgr is None or d is None:
            raise SystemExit(f"missing frame {i} in {folder}")
        d = np.where(d == 65535, 0, d).astype(np.uint16)
        rgbs.append(cv2.resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), (W, H), interpolation=cv2.INTER_AREA))
        depths.append(cv2.resize(d, (W, H), interpolation=cv2.INTER_NEAREST))
        poses.append(np.loadtxt(str(stem) + ".pose.txt"))
    return np.stack(rgbs), np.stack(depths), np.stack(poses)


def intrinsics_matrix() -> np.ndarray:
    s = W / 640.0
    return np.array([[FX * s, 0, CX * s], [0, FY * s, CY * s], [0, 0, 1]], dtype=np.float64)


def run_dense_slam(rgbs, depths, K=None):
    """Open3D dense SLAM on uint8 rgb [n,H,W,3] and uint16 depth mm [n,H,W]; ``K`` 3x3 (default:
    7-Scenes at this benchmark's size). A frame whose tracking fails (Open3D raises on a singular
    system, e.g. on a low-texture view) keeps the last pose and is not fused; the count is in the
    returned info's ``tracking_failures``."""
    import open3d as o3d
    import open3d.core as o3c

    H, W = depths.shape[1:]
    dev = o3c.Device("CPU:0")
    K = o3c.Tensor(intrinsics_matrix() if K is None else K, o3c.Dtype.Float64)
    T = o3c.Tensor(np.identity(4))
    voxel_size, block_res, block_count = 3.0 / 512, 16, 40000
    depth_scale, depth_min, depth_max, dist_thr, trunc = 1000.0, 0.1, 3.0, 0.07, 8.0
    model = o3d.t.pipelines.slam.Model(voxel_size, block_res, block_count, T, dev)
    inp = o3d.t.pipelines.slam.Frame(H, W, K, dev)
    ray = o3d.t.pipelines.slam.Frame(H, W, K, dev)
    poses, times, cpu, failures = [], [], [], 0
    for i in range(len(rgbs)):
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depths[i][..., None])))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgbs[i])))
        t0, c0 = time.perf_counter(), time.process_time()
        inp.set_data_from_image("depth", depth)
        inp.set_data_from_image("color", color)
        lost = False
        if i > 0:
            try:
                res = model.track_frame_to_model(inp, ray, depth_scale, depth_max, dist_thr)
                T = T @ res.transformation
            except RuntimeError:  # "Singular 6x6 linear system": keep the last pose, do not fuse
                lost = True
                failures += 1
        poses.append(T.cpu().numpy())
        model.update_frame_pose(i, T)
        if not lost:
            model.integrate(inp, depth_scale, depth_max, trunc)
        model.synthesize_model_frame(ray, depth_scale, depth_min, depth_max, trunc, False)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return np.stack(poses), times, {"voxel_size_m": voxel_size, "block_count": block_count, "depth_max": depth_max,
                                    "odometry_distance_thr": dist_thr, "trunc_voxel_multiplier": trunc,
                                    "cpu_s_per_frame_mean": float(np.mean(cpu)), "tracking_failures": failures}


def run_odometry(rgbs, depths, K=None):
    """Open3D frame-to-frame RGB-D odometry on the same inputs as :func:`run_dense_slam`."""
    import open3d as o3d

    H, W = depths.shape[1:]
    K = intrinsics_matrix() if K is None else K
    intr = o3d.camera.PinholeCameraIntrinsic(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    option = o3d.pipelines.odometry.OdometryOption()
    jac = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()

    def rgbd(i):
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgbs[i])), o3d.geometry.Image(np.ascontiguousarray(depths[i])),
            depth_scale=1000.0, depth_trunc=4.0, convert_rgb_to_intensity=True)

    images = [rgbd(i) for i in range(len(rgbs))]
    poses, times, cpu, failures = [np.eye(4)], [0.0], [], 0
    for i in range(1, len(rgbs)):
        t0, c0 = time.perf_counter(), time.process_time()
        ok, T_src_to_tgt, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
            images[i], images[i - 1], intr, np.eye(4), jac, option)
        if not ok:
            failures += 1
            T_src_to_tgt = np.eye(4)
        poses.append(poses[-1] @ T_src_to_tgt)  # cam_i -> cam_{i-1} -> world
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return np.stack(poses), times[1:], {"failures": failures, "init": "identity",
                                        "cpu_s_per_frame_mean": float(np.mean(cpu)),
                                        "jacobian": "hybrid", "option": str(option).replace("\n", " ")}


def run_gsffkit(data: Path, n: int, start: int = 0):
    """Ingest + pipeline.run (cpu preset, downscale 2) on frames start .. start + n - 1.
    Returns (cam_to_world, per-frame s, info)."""
    from gsffkit import pipeline
    from gsffkit.runinfo import RunOptions
    from gsffkit.trajectory import read_tum
    from gsffkit.workspace import Workspace

    with tempfile.TemporaryDirectory(prefix="gsff-redkitchen-") as tmp:
        ws = Workspace(Path(tmp) / "ws")
        t0 = time.perf_counter()
        ing = pipeline.ingest(str(data), workspace=ws, fmt="auto", name="redkitchen")
        t_ingest = time.perf_counter() - t0
        opts = RunOptions(priors="none", preset="cpu", downscale=2.0, frames=f"{start}:{start + n}", device="cpu",
                          run_id="bench")
        t0 = time.perf_counter()
        out = pipeline.run(ing.sequence.key, workspace=ws, options=opts)
        wall = time.perf_counter() - t0
        traj = read_tum(out.run_dir / "trajectory.txt")
        metrics = json.loads((out.run_dir / "metrics.json").read_text()) if (out.run_dir / "metrics.json").is_file() else {}
        info = {"ingest_s": t_ingest, "run_wall_s": wall, "timings_s": out.info.timings_s,
                "keyframes": len(out.info.keyframe_indices), "gaussians": out.info.num_gaussians,
                "backend": out.info.backend, "resolution": out.info.extra.get("resolution"),
                "psnr_db": (metrics.get("render") or {}).get("psnr_db"),
                "depth_l1_cm": (metrics.get("render") or {}).get("depth_l1_cm"),
                "ate_rmse_cm_eval": metrics.get("ate_rmse_cm"),
                "frame_indices": list(out.info.frame_indices),
                "tracking_quality": {k: v for k, v in out.info.extra["tracking_quality"].items()
                                     if k not in ("per_frame", "rule")}}
        engine_s = float(out.info.timings_s.get("total", wall))
        info["engine_s"] = engine_s
        per_frame = [engine_s / len(traj)] * len(traj)  # the engine reports stage totals, not per-frame times
        return traj.cam_to_world, per_frame, info


def ate_cm(est, gt):
    from gsffkit.eval import ate

    return ate(est, gt).value_cm


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.redkitchen", description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--start", type=int, default=0, help="first frame (e.g. 300 for the second 300-frame window)")
    ap.add_argument("--skip-gsffkit", action="store_true")
    ap.add_argument("--threads", type=int, default=2, help="torch/open3d threads (2-core machine)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "redkitchen.md")
    ap.add_argument("--json", type=Path, default=None, help="also write the raw numbers here")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    t_all = time.perf_counter()
    load_avg = os.getloadavg()[0]
    rgbs, depths, gt = load_frames(args.data, args.frames, args.start)
    t_load = time.perf_counter() - t_all
    rows = {}
    for name, fn in (("Open3D dense RGB-D SLAM (frame-to-model, TSDF)", run_dense_slam),
                     ("Open3D RGB-D odometry (frame-to-frame, hybrid)", run_odometry)):
        t0 = time.perf_counter()
        est, times, extra = fn(rgbs, depths)
        rows[name] = {"ate_cm": ate_cm(est, gt), "s_per_frame_median": statistics.median(times),
                      "s_per_frame_mean": float(np.mean(times)), "wall_s": time.perf_counter() - t0,
                      "frames": len(est), "extra": extra}
        print(f"{name}: ATE {rows[name]['ate_cm']:.2f} cm, {rows[name]['s_per_frame_mean']:.3f} s/frame", flush=True)
    if not args.skip_gsffkit:
        import torch

        torch.set_num_threads(args.threads)
        t0 = time.perf_counter()
        g = run_gsffkit(args.data, args.frames, args.start)
        if g is not None:
            est, times, extra = g
            idx = np.asarray(extra.pop("frame_indices")) - args.start
            rows["gsffkit (cpu preset)"] = {"ate_cm": ate_cm(est, gt[idx]), "s_per_frame_median": statistics.median(times),
                                            "s_per_frame_mean": float(np.mean(times)),
                                            "wall_s": time.perf_counter() - t0, "frames": len(est), "extra": extra}
            print(f"gsffkit: ATE {rows['gsffkit (cpu preset)']['ate_cm']:.2f} cm", flush=True)
    total = time.perf_counter() - t_all
    write_markdown(args, rows, t_load, total, (load_avg, os.getloadavg()[0]))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2, default=str))
    return 0


def write_markdown(args, rows, t_load, total, load=(0.0, 0.0)) -> None:
    import open3d

    from benchmarks.machine import describe

    cmd = "python -m benchmarks.redkitchen " + " ".join(sys.argv[1:])
    lines = [
        "# 7-Scenes redkitchen: gsffkit vs Open3D (real data)", "",
        f"Command: `{cmd.strip()}`  ", f"Machine: {describe()}, no GPU, "
        f"Python {platform.python_version()}, open3d {open3d.__version__}; 1-min load average {load[0]:.1f} at the "
        f"start, {load[1]:.1f} at the end (cpu_s_per_frame, process CPU time over all threads, is less sensitive "
        "to load than wall time).  ",
        f"Data: {args.frames} frames of 7-Scenes redkitchen (frame-{args.start:06d}..), 640x480 resized to {W}x{H} "
        "(colour INTER_AREA, depth INTER_NEAREST), depth mm with 0/65535 invalid, fx=fy=292.5, cx=160, cy=120.  ",
        "ATE: RMSE over all frames after SE(3) Umeyama alignment (gsffkit.eval.ate), camera centres, against the "
        "7-Scenes ground-truth cam_to_world.  ",
        "Time: algorithm only (images decoded and resized beforehand, "
        f"{t_load:.1f} s for all frames); s/frame median and mean; wall = the method's total.", "",
        "| method | ATE RMSE (cm) | s/frame median | s/frame mean | wall (s) | frames |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['ate_cm']:.2f} | {r['s_per_frame_median']:.3f} | {r['s_per_frame_mean']:.3f} "
                     f"| {r['wall_s']:.1f} | {r['frames']} |")
    lines += ["", "Details:", ""]
    for name, r in rows.items():
        lines.append(f"- {name}: {json.dumps(r['extra'], default=str)}")
    if "gsffkit (cpu preset)" not in rows:
        lines.append("- gsffkit: not run (--skip-gsffkit or the run stage was unavailable).")
    lines.append(f"\nTotal script wall time: {total:.1f} s.")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
