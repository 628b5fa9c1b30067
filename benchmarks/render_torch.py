"""Time the pure-torch render backend on a SLAM-like scene (forward, forward+backward).

    python -m benchmarks.render_torch --width 320 --height 240 --n 30000 --threads 1

The scene is a depth-map-like cloud: Gaussians back-projected from random pixels at 1-4 m with
the pixel-footprint scale a MonoGS-style initialisation gives (1-3 px sigma on screen), random
colours and opacities. Baseline in the same run: the same backend compositing in the API's
16 px tiles (``COMPOSITE_TILE=None``, tile_size 16) instead of its own 4 px tiles. Reports
medians of wall time and of process CPU time (CPU time is the steadier number on a shared
machine).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from gsffkit.engine.render import Camera, RenderSettings, render, torch_backend


def make_scene(n: int, width: int, height: int, seed: int = 0, dtype=torch.float32, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    fx = fy = 0.8 * width
    cx, cy = width / 2, height / 2
    u = torch.rand(n, generator=g) * width
    v = torch.rand(n, generator=g) * height
    z = 1.0 + 3.0 * torch.rand(n, generator=g)
    means = torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], 1)
    log_scales = torch.log(z / fx * (1.0 + 2.0 * torch.rand(n, generator=g)))
    t = lambda x: x.to(dtype=dtype, device=device)  # noqa: E731
    return (t(means), t(log_scales), t(torch.randn(n, generator=g)), t(torch.rand(n, 3, generator=g)),
            Camera(fx, fy, cx, cy, width, height, t(torch.eye(4))))


def time_backend(scene, reps: int, n_features: int, composite_tile):
    means, log_scales, logits, colors, cam = scene
    feats = torch.randn(means.shape[0], n_features, dtype=means.dtype, device=means.device) \
        if n_features else None
    settings = RenderSettings(backend="torch")
    old = torch_backend.COMPOSITE_TILE
    torch_backend.COMPOSITE_TILE = composite_tile
    rows = {"fwd_wall": [], "fwd_cpu": [], "fb_wall": [], "fb_cpu": []}
    try:
        for i in range(reps + 1):  # the first run is a warm-up
            params = [x.clone().requires_grad_(True) for x in (means, log_scales, logits, colors)]
            w0, c0 = time.perf_counter(), time.process_time()
            with torch.no_grad():
                out = render(*params, cam, features=feats, render_features=bool(n_features),
                             settings=settings)
            w1, c1 = time.perf_counter(), time.process_time()
            out = render(*params, cam, features=feats, render_features=bool(n_features),
                         settings=settings)
            (out.rgb.sum() + out.depth.sum()).backward()
            w2, c2 = time.perf_counter(), time.process_time()
            if i:
                rows["fwd_wall"].append(w1 - w0)
                rows["fwd_cpu"].append(c1 - c0)
                rows["fb_wall"].append(w2 - w1)
                rows["fb_cpu"].append(c2 - c1)
    finally:
        torch_backend.COMPOSITE_TILE = old
    med = {k: statistics.median(v) for k, v in rows.items()}
    return med, out.stats


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.render_torch", description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--n", type=int, default=30000)
    ap.add_argument("--features", type=int, default=0, help="feature channels (0: RGB+D only)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave as is)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    scene = make_scene(args.n, args.width, args.height, device=args.device)
    print(f"# torch backend, {args.width}x{args.height}, {args.n} Gaussians, features={args.features}, "
          f"device={args.device}, threads={torch.get_num_threads()}, median of {args.reps}")
    results = {}
    for label, tile in (("torch backend (4 px composite tiles)", 4),
                        ("baseline: same, API 16 px tiles", None)):
        med, stats = time_backend(scene, args.reps, args.features, tile)
        results[label] = med
        print(f"{label}: forward {med['fwd_wall'] * 1e3:.0f} ms wall / {med['fwd_cpu'] * 1e3:.0f} ms cpu; "
              f"forward+backward {med['fb_wall'] * 1e3:.0f} ms wall / {med['fb_cpu'] * 1e3:.0f} ms cpu; "
              f"pairs {stats['pairs']}, tile pairs {stats['tile_pairs']}")
    a, b = results.values()
    print(f"speed-up over baseline (cpu time): forward {b['fwd_cpu'] / a['fwd_cpu']:.2f}x, "
          f"forward+backward {b['fb_cpu'] / a['fb_cpu']:.2f}x")


if __name__ == "__main__":
    main()
