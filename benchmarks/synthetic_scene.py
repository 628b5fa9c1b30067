"""Benchmark of the built-in synthetic scene (gsffkit/io/synthetic/).

1. Generation speed: construct synthetic/room and render its 100 frames at 320x240
   (median of --repeats), against a same-run baseline of the bare Open3D raycast of the
   same rays (what any raycast generator must pay).
2. Trackability: frame-to-frame Open3D RGB-D odometry (hybrid photometric + geometric
   term) and point-to-plane ICP over the sequence, chained from the first ground-truth
   pose, ATE RMSE after SE(3) Umeyama alignment; baseline: the same odometry on the first frames of real 7-Scenes
   redkitchen (Kinect v1, resized to 320x240) when ../shared/data is present.

    python -m benchmarks.synthetic_scene [--repeats 3] [--frames 100] [--skip-tracking]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np


def _umeyama_ate(est: np.ndarray, gt: np.ndarray) -> float:
    """ATE RMSE (m) of camera centres after the best rigid alignment (no scale)."""
    mu_e, mu_g = est.mean(0), gt.mean(0)
    E, G = est - mu_e, gt - mu_g
    U, _, Vt = np.linalg.svd(G.T @ E / len(est))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    t = mu_g - R @ mu_e
    return float(np.sqrt(np.mean(np.sum((est @ R.T + t - gt) ** 2, 1))))


def _odometry(colors, depths, K, gt_c2w, depth_trunc: float):
    import open3d as o3d

    intr = o3d.camera.PinholeCameraIntrinsic(colors[0].shape[1], colors[0].shape[0], K[0], K[1], K[2], K[3])
    opt = o3d.pipelines.odometry.OdometryOption()
    jac = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()

    def rgbd(c, d):
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(c)), o3d.geometry.Image(np.ascontiguousarray(d)),
            depth_scale=1.0, depth_trunc=depth_trunc, convert_rgb_to_intensity=True)

    imgs = [rgbd(c, d) for c, d in zip(colors, depths, strict=True)]
    est = [gt_c2w[0]]
    fails = 0
    t0 = time.perf_counter()
    for a, b in zip(imgs[:-1], imgs[1:]):
        ok, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(a, b, intr, np.eye(4), jac, opt)
        if not ok:
            fails += 1
            T = np.eye(4)
        est.append(est[-1] @ np.linalg.inv(T))  # T maps source-camera to target-camera points
    seconds = time.perf_counter() - t0
    est = np.stack(est)
    out = {"rgbd-odometry": (_umeyama_ate(est[:, :3, 3], gt_c2w[:, :3, 3]), fails, seconds)}
    # geometry only: point-to-plane ICP between consecutive back-projected depth maps
    clouds = []
    for d in depths:
        pc = o3d.geometry.PointCloud.create_from_depth_image(o3d.geometry.Image(np.ascontiguousarray(d)), intr,
                                                             depth_scale=1.0, depth_trunc=depth_trunc)
        pc.estimate_normals()
        clouds.append(pc)
    est = [gt_c2w[0]]
    t0 = time.perf_counter()
    crit = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=60)
    p2l = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    for a, b in zip(clouds[:-1], clouds[1:]):
        r = o3d.pipelines.registration.registration_icp(a, b, 0.05, np.eye(4), p2l, crit)
        est.append(est[-1] @ np.linalg.inv(r.transformation))
    seconds = time.perf_counter() - t0
    est = np.stack(est)
    out["icp-point-to-plane"] = (_umeyama_ate(est[:, :3, 3], gt_c2w[:, :3, 3]), 0, seconds)
    return out


def bench_generation(repeats: int, frames: int):
    import open3d as o3d

    from gsffkit.io.synthetic import open_synthetic

    total, build, raycast, cpu, cpu_ray, cpu_noaa = [], [], [], [], [], []
    for _ in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        src = open_synthetic("room", num_frames=frames, cache_frames=0)
        t1 = time.perf_counter()
        for i in range(len(src)):
            src[i]
        t2 = time.perf_counter()
        cpu.append(time.process_time() - c0)
        build.append(t1 - t0)
        total.append(t2 - t0)
        c0 = time.process_time()
        plain = open_synthetic("room", num_frames=frames, cache_frames=0, antialias=False)
        for i in range(len(plain)):
            plain[i]
        cpu_noaa.append(time.process_time() - c0)
        # baseline: the bare raycast of the same pixel-centre rays
        K = src.intrinsics
        u = (np.arange(K.width) + 0.5 - K.cx) / K.fx
        v = (np.arange(K.height) + 0.5 - K.cy) / K.fy
        t3 = time.perf_counter()
        c0 = time.process_time()
        for T in src.poses:
            R = T[:3, :3]
            d = (R[:, 0] * u[None, :, None] + R[:, 1] * v[:, None, None] + R[:, 2]).reshape(-1, 3)
            rays = np.concatenate([np.broadcast_to(T[:3, 3], d.shape), d], 1).astype(np.float32)
            src._scene.cast_rays(o3d.core.Tensor(rays))
        raycast.append(time.perf_counter() - t3)
        cpu_ray.append(time.process_time() - c0)
    med = statistics.median
    return src, dict(total=med(total), build=med(build), raycast=med(raycast), frames=frames,
                     cpu=med(cpu), cpu_ray=med(cpu_ray), cpu_noaa=med(cpu_noaa))


def bench_tracking(src, shared: Path, frames: int):
    out = {}
    fs = [src[i] for i in range(len(src))]
    colors = [(f.rgb * 255).round().astype(np.uint8) for f in fs]
    depths = [f.depth for f in fs]
    K = src.intrinsics
    # Open3D puts pixel centres at integers; gsffkit at integer + 0.5 (hence cx - 0.5)
    out["synthetic"] = _odometry(colors, depths, (K.fx, K.fy, K.cx - 0.5, K.cy - 0.5), src.poses, 6.0)
    kitchen = shared / "7scenes" / "redkitchen"
    if kitchen.is_dir():
        import cv2

        cols, deps, poses = [], [], []
        for i in range(frames):
            c = cv2.cvtColor(cv2.imread(str(kitchen / f"frame-{i:06d}.color.jpg")), cv2.COLOR_BGR2RGB)
            d = cv2.imread(str(kitchen / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
            d[d >= 65535] = 0
            cols.append(cv2.resize(c, (320, 240), interpolation=cv2.INTER_AREA))
            deps.append(cv2.resize(d / 1000.0, (320, 240), interpolation=cv2.INTER_NEAREST))
            poses.append(np.loadtxt(kitchen / f"frame-{i:06d}.pose.txt"))
        # 7-Scenes K (585, 320, 240) at integer pixel centres, halved: c' = (c + 0.5) / 2 - 0.5
        out["7scenes"] = _odometry(cols, deps, (585 / 2, 585 / 2, 159.75, 119.75), np.stack(poses), 4.0)
    return out


def main():
    ap = argparse.ArgumentParser(prog="python -m benchmarks.synthetic_scene")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--skip-tracking", action="store_true", help="generation timings only")
    ap.add_argument("--shared", type=Path, default=Path(__file__).resolve().parents[1] / ".." / "shared" / "data")
    args = ap.parse_args()
    src, g = bench_generation(args.repeats, args.frames)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, load avg {os.getloadavg()[0]:.1f}")
    print(f"generation ({g['frames']} frames 320x240, median of {args.repeats}): total {g['total']:.2f} s "
          f"(scene build {g['build']:.2f} s, {1000 * (g['total'] - g['build']) / g['frames']:.1f} ms/frame); "
          f"bare raycast baseline {1000 * g['raycast'] / g['frames']:.1f} ms/frame "
          f"-> full frame / raycast = {(g['total'] - g['build']) / g['raycast']:.1f}x")
    print(f"CPU time (all threads): scene + {g['frames']} frames {g['cpu']:.2f} s "
          f"({1000 * g['cpu'] / g['frames']:.0f} ms/frame); antialias=False {g['cpu_noaa']:.2f} s; "
          f"bare raycast {1000 * g['cpu_ray'] / g['frames']:.0f} ms/frame -> "
          f"frame / raycast = {g['cpu'] / g['cpu_ray']:.1f}x, antialias cost {g['cpu'] / g['cpu_noaa']:.2f}x")
    if args.skip_tracking:
        return
    for name, res in bench_tracking(src, args.shared.resolve(), args.frames).items():
        for method, (ate, fails, sec) in res.items():
            print(f"open3d {method} (frame to frame, chained), {name}: ATE RMSE {100 * ate:.2f} cm over "
                  f"{args.frames} frames, {fails} failed pairs, {1000 * sec / (args.frames - 1):.1f} ms/pair")


if __name__ == "__main__":
    main()
