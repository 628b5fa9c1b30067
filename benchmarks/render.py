"""Renderer benchmark: compiled cpu backend against the torch backend, same run, same scenes.

Sweep: image 160x120 and 320x240; 10k, 30k, 100k Gaussians; 4, 20, 132 channels (RGB+D,
+16 features, +128 features). The scene is a SLAM-like map: Gaussians on the surfaces of a box
room in front of the camera (floor, walls, ceiling, two boxes), with world scales that give a
screen sigma of 0.7-1.6 px at 320x240 (3-sigma radius of about 3-6 px; half that at 160x120),
opacities sigmoid(N(1.5, 1)). Each (config, backend) runs in its own subprocess so that the
peak-memory figure (peak RSS, VmHWM reset through /proc/self/clear_refs before the first
render, minus the RSS then) is that config's alone.

Usage:
    python -m benchmarks.render                      # full sweep, prints a table
    python -m benchmarks.render --write benchmarks/results/render.md
    python -m benchmarks.render --quick              # 320x240 / 30k / 4 channels only
    python -m benchmarks.render --worker --res 320x240 --n 30000 --channels 4 --backend cpu

Flop bound: ~30 flops per evaluated (Gaussian, pixel) pair (Mahalanobis distance, exp,
alpha, transmittance, 4-channel blend), against the measured sgemm rate of torch.mm (the
practical peak of this CPU for float32) and the nominal peak from /proc/cpuinfo.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

FLOPS_PER_PAIR = 30
RESOLUTIONS = ((160, 120), (320, 240))
COUNTS = (10_000, 30_000, 100_000)
CHANNELS = (4, 20, 132)
# The torch backend is skipped where one forward+backward takes far too long (or ~>10 GB);
# measured once: 320x240 100k already ~40 s per iteration with 132 channels.
TORCH_SKIP = {((320, 240), 100_000, 132), ((320, 240), 100_000, 20), ((160, 120), 100_000, 132)}


def surface_scene(n: int, width: int, height: int, seed: int = 0):
    """Gaussians on a box room's surfaces, seen by a camera at the origin (identity pose)."""
    import numpy as np
    import torch

    from gsffkit.engine.render import Camera

    rng = np.random.default_rng(seed)
    f_ref = 0.9 * 320  # the map's scales are fixed in world units, set for 320x240
    fx = fy = 0.9 * width
    cx, cy = 0.5 * width, 0.5 * height
    # Rays through (slightly beyond) the image, intersected with axis-aligned planes.
    un = rng.uniform(-0.55, 0.55, n) * 320 / f_ref
    vn = rng.uniform(-0.55, 0.55, n) * 240 / f_ref
    d = np.stack([un, vn, np.ones(n)], 1)
    planes = [(2, 4.0), (1, 1.2), (1, -1.4), (0, -2.0), (0, 2.3)]  # (axis, coordinate)
    t = np.full(n, np.inf)
    for axis, c in planes:
        with np.errstate(divide="ignore"):
            ti = c / d[:, axis]
        t = np.where((ti > 0) & (ti < t), ti, t)
    # Two boxes on the floor: their front faces at z = 2.5 and 3.2.
    for (x0, x1, y0, z0) in ((-1.2, -0.3, 0.4, 2.5), (0.5, 1.4, 0.1, 3.2)):
        ti = z0 / d[:, 2]
        x, y = d[:, 0] * ti, d[:, 1] * ti
        hit = (x > x0) & (x < x1) & (y > y0) & (y < 1.2) & (ti < t)
        t = np.where(hit, ti, t)
    pts = d * t[:, None]
    pts += rng.normal(scale=0.003, size=pts.shape)
    z = pts[:, 2]
    sigma_px = rng.uniform(0.7, 1.6, n)
    log_scales = np.log(z * sigma_px / f_ref)
    f32 = torch.float32
    camera = Camera(fx, fy, cx, cy, width, height, torch.eye(4, dtype=f32))
    return (torch.tensor(pts, dtype=f32), torch.tensor(log_scales, dtype=f32),
            torch.tensor(rng.normal(1.5, 1.0, n), dtype=f32),
            torch.tensor(rng.uniform(size=(n, 3)), dtype=f32), camera)


def _status_mb(key: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return float(line.split()[1]) / 1024.0
    return math.nan


def _reset_peak_rss() -> float:
    """Reset the kernel's peak-RSS counter (VmHWM, Linux >= 4.0); returns the current RSS."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return _status_mb("VmRSS")
    except OSError:  # not Linux: fall back to ru_maxrss (can under-report)
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _peak_rss_mb() -> float:
    value = _status_mb("VmHWM") if Path("/proc/self/status").exists() else math.nan
    if math.isnan(value):
        value = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return value


def worker(res: tuple[int, int], n: int, channels: int, backend: str, reps: int,
           max_seconds: float, device: str = "cpu") -> dict:
    import torch

    from gsffkit.engine.render import Camera, RenderSettings, render

    width, height = res
    means, log_scales, opac, colors, camera = surface_scene(n, width, height)
    n_feat = channels - 4
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(n, max(n_feat, 1), generator=g) if n_feat else None
    target_rgb = torch.rand(height, width, 3, generator=g)
    target_d = torch.rand(height, width, generator=g) * 4
    target_f = torch.randn(height, width, n_feat, generator=g) if n_feat else None
    # --device cuda (torch / gsplat backends on a GPU): the same data moved there; timings
    # synchronise the device, peak memory is torch's peak allocation there.
    dev = torch.device(device)
    cuda = dev.type == "cuda"
    to = (lambda t: None if t is None else t.to(dev))
    means, log_scales, opac, colors, feats = map(to, (means, log_scales, opac, colors, feats))
    target_rgb, target_d, target_f = map(to, (target_rgb, target_d, target_f))
    camera = Camera(camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height,
                    camera.world_to_cam.to(dev))
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    settings = RenderSettings(backend=backend)
    leaves = [t.clone().requires_grad_(True) for t in (means, log_scales, opac, colors)]
    fleaf = feats.clone().requires_grad_(True) if n_feat else None
    xi = torch.zeros(6, requires_grad=True, device=dev)
    if backend == "cpu":  # build/load outside the timed region
        from gsffkit.engine import native

        native.extension()

    def clear_grads():
        for t in (*leaves, fleaf, xi):
            if t is not None:
                t.grad = None

    def run(backward: bool):
        with torch.set_grad_enabled(backward):
            out = render(*leaves, camera, features=fleaf, pose_delta=xi,
                         render_features=bool(n_feat), settings=settings)
            if backward:
                loss = (out.rgb - target_rgb).abs().mean() + (out.depth - target_d).abs().mean()
                if n_feat:
                    loss = loss + (out.features - target_f).abs().mean()
                loss.backward()
        sync()
        return out

    rss0 = _reset_peak_rss()
    if cuda:
        torch.cuda.reset_peak_memory_stats(dev)
    fwd, both, both_cpu = [], [], []
    start = time.perf_counter()
    out = run(False)  # warm-up
    stats = dict(out.stats)
    comp = []
    for _ in range(reps):
        t0 = time.perf_counter()
        o = run(False)
        fwd.append(time.perf_counter() - t0)
        if "kernel_ms" in o.stats:
            comp.append(o.stats["kernel_ms"]["composite"])
        if time.perf_counter() - start > max_seconds and len(fwd) >= 2:
            break
    kernel_ms = None
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        out = run(True)
        both.append(time.perf_counter() - t0)
        both_cpu.append(time.process_time() - c0)
        clear_grads()
        kernel_ms = out.stats.get("kernel_ms")
        if time.perf_counter() - start > 2 * max_seconds and len(both) >= 2:
            break
    # before the renderer-only loop below
    peak_mb = torch.cuda.max_memory_allocated(dev) / 2**20 if cuda else _peak_rss_mb() - rss0
    # The renderer alone: forward and backward from fixed upstream gradients, without the
    # loss's elementwise ops (which dominate with 128 feature channels, see render.md).
    ups = [torch.randn(height, width, 3, generator=g), torch.randn(height, width, generator=g)]
    if n_feat:
        ups.append(torch.randn(height, width, n_feat, generator=g))
    ups = [u.to(dev) for u in ups]
    render_only = []
    for _ in range(reps):
        t0 = time.perf_counter()
        o = render(*leaves, camera, features=fleaf, pose_delta=xi, render_features=bool(n_feat),
                   settings=settings)
        torch.autograd.backward([o.rgb, o.depth] + ([o.features] if n_feat else []), ups)
        sync()
        render_only.append(time.perf_counter() - t0)
        clear_grads()
        if time.perf_counter() - start > 3 * max_seconds and len(render_only) >= 2:
            break
    return {
        "res": f"{width}x{height}", "n": n, "channels": channels, "backend": backend,
        "fwd_ms": 1e3 * statistics.median(fwd), "fwdbwd_ms": 1e3 * statistics.median(both),
        "fwdbwd_cpu_ms": 1e3 * statistics.median(both_cpu),
        "render_fwdbwd_ms": 1e3 * statistics.median(render_only),
        "reps": [len(fwd), len(both)], "peak_mb": peak_mb,
        "pairs": stats.get("pairs"), "lanes": stats.get("lanes"),
        "blended": int(out.touched.sum()), "kernel_ms": kernel_ms,
        "composite_ms": statistics.median(comp) if comp else None,
        "threads": torch.get_num_threads(), "device": str(dev),
    }


def sgemm_gflops() -> float:
    import torch

    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    torch.mm(a, b)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        torch.mm(a, b)
        times.append(time.perf_counter() - t0)
    return 2 * 2048 ** 3 / statistics.median(times) / 1e9


def nominal_gflops() -> tuple[float, str]:
    """cores x MHz x fp32 lanes x 2 (FMA) x 2 FMA ports, from /proc/cpuinfo."""
    mhz, flags = 0.0, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("cpu MHz") and not mhz:
                mhz = float(line.split(":")[1])
            if line.startswith("flags") and not flags:
                flags = set(line.split(":")[1].split())
    except OSError:
        return math.nan, "unknown"
    lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
    cores = os.cpu_count() or 1
    return cores * mhz * 1e-3 * lanes * 2 * 2, f"{cores} cores x {mhz:.0f} MHz x {lanes} lanes x 2 FMA x 2 ports"


def _spawn(res, n, channels, backend, reps, max_seconds) -> dict | None:
    cmd = [sys.executable, "-m", "benchmarks.render", "--worker", "--res", f"{res[0]}x{res[1]}", "--n", str(n),
           "--channels", str(channels), "--backend", backend, "--reps", str(reps),
           "--max-seconds", str(max_seconds)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    if proc.returncode != 0:
        print(f"worker failed: {' '.join(cmd)}\n{proc.stderr[-2000:]}", file=sys.stderr)
        return None
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.render", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--res", default="320x240")
    ap.add_argument("--n", type=int, default=30_000)
    ap.add_argument("--channels", type=int, default=4)
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--device", default="cpu", help="worker only: cpu, or cuda for the torch / gsplat backends")
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--torch-reps", type=int, default=3)
    ap.add_argument("--max-seconds", type=float, default=20.0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-torch", action="store_true")
    ap.add_argument("--write", type=Path)
    args = ap.parse_args()
    if args.worker:
        w, h = (int(x) for x in args.res.split("x"))
        print(json.dumps(worker((w, h), args.n, args.channels, args.backend, args.reps,
                                args.max_seconds, args.device)))
        return

    peak_mm = sgemm_gflops()
    peak_nom, nom_desc = nominal_gflops()
    # --quick: the headline config, plus 160x120 with the same scene and N (cpu only) for
    # the per-pixel scaling line.
    configs = ([((320, 240), 30_000, 4), ((160, 120), 30_000, 4)] if args.quick else
               [(r, n, c) for r in RESOLUTIONS for n in COUNTS for c in CHANNELS])
    rows = []
    for res, n, c in configs:
        cpu = _spawn(res, n, c, "cpu", args.reps, args.max_seconds)
        ref = None
        quick_extra = args.quick and res != (320, 240)
        if not args.no_torch and not quick_extra and (res, n, c) not in TORCH_SKIP:
            ref = _spawn(res, n, c, "torch", args.torch_reps, args.max_seconds)
        rows.append((cpu, ref))
        _print_row(cpu, ref, peak_mm)
    header = _header(peak_mm, peak_nom, nom_desc)
    table = _table(rows, peak_mm)
    scaling = _pixel_scaling(rows)
    print(header + "\n" + table + "\n\n" + scaling)
    if args.write:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text(header + "\n" + table + "\n\n" + scaling + "\n")


def _pixel_scaling(rows) -> str:
    """Per-pixel cost of the cpu backend at 160x120 vs 320x240 (same scene, same N and
    channels): a ratio <= 1 means the cost grows no faster than linearly in pixels. "fwd+bwd"
    includes the benchmark's L1 loss; "renderer fwd+bwd" is the render call and its backward
    from fixed upstream gradients."""
    by_key = {}
    for cpu, _ in rows:
        if cpu is not None:
            by_key[(cpu["res"], cpu["n"], cpu["channels"])] = cpu
    lines = ["Per-pixel cost, cpu backend, 160x120 -> 320x240 (same scene, N, channels; "
             "ns per pixel, ratio = 320x240 / 160x120):", "",
             "| N | ch | fwd ns/px | fwd+bwd ns/px | fwd ratio | fwd+bwd ratio | "
             "renderer fwd+bwd ns/px | renderer fwd+bwd ratio | lanes/px |",
             "|---|---|---|---|---|---|---|---|---|"]
    for (res, n, c), big in sorted(by_key.items()):
        small = by_key.get(("160x120", n, c))
        if res != "320x240" or small is None:
            continue
        px_b, px_s = 320 * 240, 160 * 120
        f_b, f_s = big["fwd_ms"] * 1e6 / px_b, small["fwd_ms"] * 1e6 / px_s
        b_b, b_s = big["fwdbwd_ms"] * 1e6 / px_b, small["fwdbwd_ms"] * 1e6 / px_s
        r_b, r_s = big["render_fwdbwd_ms"] * 1e6 / px_b, small["render_fwdbwd_ms"] * 1e6 / px_s
        lanes = f"{small['lanes'] / px_s:.0f} -> {big['lanes'] / px_b:.0f}"
        lines.append(f"| {n // 1000}k | {c} | {f_s:.0f} -> {f_b:.0f} | {b_s:.0f} -> {b_b:.0f} | "
                     f"{f_b / f_s:.2f} | {b_b / b_s:.2f} | {r_s:.0f} -> {r_b:.0f} | {r_b / r_s:.2f} | "
                     f"{lanes} |")
    return "\n".join(lines)


def _header(peak_mm, peak_nom, nom_desc) -> str:
    import torch

    from benchmarks.machine import describe

    return (f"machine: {describe()}, torch {torch.__version__}, "
            f"{torch.get_num_threads()} threads; sgemm (torch.mm 2048^2) {peak_mm:.0f} GFLOP/s; "
            f"nominal {peak_nom:.0f} GFLOP/s ({nom_desc}); flop model {FLOPS_PER_PAIR}/pair\n")


def _row_cells(cpu, ref, peak_mm):
    comp_ms = cpu.get("composite_ms")
    pairs_s = cpu["pairs"] / (comp_ms or cpu["fwd_ms"]) * 1e3
    def gflops_of(count):
        return count * FLOPS_PER_PAIR / (comp_ms * 1e-3) / 1e9 if comp_ms else math.nan

    gflops = gflops_of(cpu["lanes"])
    # The same rate counting only the candidate pairs (inside the 3-sigma rectangles): the
    # lanes outside them are evaluated too (whole 16-pixel tile rows), but do no useful work.
    gflops_pairs = gflops_of(cpu["pairs"])
    cells = [cpu["res"], f"{cpu['n'] // 1000}k", str(cpu["channels"]),
             f"{cpu['fwd_ms']:.1f}", f"{cpu['fwdbwd_ms']:.1f}", f"{cpu['fwdbwd_cpu_ms']:.1f}",
             f"{cpu['peak_mb']:.0f}",
             f"{cpu['pairs'] / 1e6:.2f}",
             f"{cpu['lanes'] / 1e6:.2f} ({100 * cpu['blended'] / max(cpu['lanes'], 1):.0f}%)",
             f"{pairs_s / 1e6:.0f}", f"{peak_mm / gflops:.1f}x", f"{peak_mm / gflops_pairs:.1f}x"]
    if ref:
        cells += [f"{ref['fwd_ms']:.0f}", f"{ref['fwdbwd_ms']:.0f}", f"{ref['peak_mb']:.0f}",
                  f"{ref['fwd_ms'] / cpu['fwd_ms']:.0f}x", f"{ref['fwdbwd_ms'] / cpu['fwdbwd_ms']:.0f}x"]
    else:
        cells += ["skipped"] * 3 + ["-", "-"]
    return cells


def _table(rows, peak_mm) -> str:
    head = ["res", "N", "ch", "cpu fwd ms", "cpu fwd+bwd ms", "cpu fwd+bwd CPU-time ms",
            "cpu peak MB", "cand. pairs M", "lanes M (blended %)",
            "pairs/s M (fwd)", "composite vs sgemm", "composite vs sgemm, cand. pairs", "torch fwd ms", "torch fwd+bwd ms",
            "torch peak MB", "speed-up fwd", "speed-up fwd+bwd"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for cpu, ref in rows:
        if cpu is None:
            continue
        lines.append("| " + " | ".join(_row_cells(cpu, ref, peak_mm)) + " |")
    return "\n".join(lines)


def _print_row(cpu, ref, peak_mm) -> None:
    if cpu is None:
        return
    print(" | ".join(_row_cells(cpu, ref, peak_mm)), "| kernel ms", cpu.get("kernel_ms"),
          flush=True)


if __name__ == "__main__":
    main()
