"""Tracking solvers side by side: pose error and time per frame, adam vs gn.

Two workloads:

* ``corner``: the hand-built room-corner Gaussian scene of the tracking tests
  (tests/helpers/tracking_scene.py) at 80x60 (~8k Gaussians); the observation is the render at
  the true pose (exact model), the start pose is perturbed by 2 cm and 1 deg in random
  directions (seeded).
* ``synthetic``: gsffkit's synthetic room at 80x60 (and the mapped case at 160x120). For frame pairs (k, k+gap), gap 1 (the
  SLAM case, ~1.5 cm) and 3, frame k+gap is tracked from frame k's pose against a map of frame
  k: "raw" = frame k back-projected (one Gaussian per pixel) with its depth fitted to frame k
  (2 passes), "mapped" = gsffkit.engine.mapping's growth (rho 1/4) + 150 iterations.

    python -m benchmarks.tracking [--trials 5] [--pairs 4] [--out benchmarks/results/tracking.md]

Prints a Markdown table and writes it (with the command and machine) to ``--out``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import torch

from benchmarks.machine import describe
from gsffkit.engine.render.api import Camera, RenderSettings, render
from gsffkit.engine.tracking import TrackingConfig, track
from gsffkit.structures import Intrinsics
from tests.helpers.tracking_scene import backprojected_map, corner_scene, fit_depth, perturb, pose_error, true_pose

ROOT = Path(__file__).resolve().parents[1]

SOLVERS = {
    "adam (paper/MonoGS, 100 it)": TrackingConfig(solver="adam"),
    "adam, keep_best (SplaTAM's min-loss pose)": TrackingConfig(solver="adam", keep_best=True),
    "gn (default)": TrackingConfig(solver="gn"),
    "gn, depth only": TrackingConfig(solver="gn", gn_use_color=False),
}


def _row(name, errs, secs, renders):
    t = [e[0] * 1000 for e in errs]
    r = [e[1] for e in errs]
    return (f"| {name} | {statistics.median(t):.3f} | {max(t):.3f} | {statistics.median(r):.4f} | "
            f"{statistics.median(secs):.2f} | {statistics.median(renders):.0f} |")


def bench_corner(trials: int, settings: RenderSettings) -> tuple[list[str], str]:
    K = Intrinsics(60.0, 60.0, 40.0, 30.0, 80, 60)
    gmap = corner_scene()
    T = true_pose()
    out = render(gmap.means, gmap.log_scales, gmap.opacity_logits, gmap.colors, Camera.from_intrinsics(K, T),
                 settings=settings)
    rgb, depth = out.rgb.detach(), out.depth.detach()
    rows = []
    for name, cfg in SOLVERS.items():
        errs, secs, renders = [], [], []
        for seed in range(trials):
            res = track(rgb, depth, K, gmap, perturb(T, 0.02, 1.0, seed), cfg, settings)
            errs.append(pose_error(res.world_to_cam, T))
            secs.append(res.seconds)
            renders.append(res.renders)
        rows.append(_row(name, errs, secs, renders))
        print(rows[-1], flush=True)
    return rows, f"corner scene, {len(gmap)} Gaussians, 80x60, {trials} perturbations of 2 cm / 1 deg"


def _mapped(frame, settings: RenderSettings):
    """Frame back-projected at rho 1/4 and optimised 150 iterations on that frame alone with
    gsffkit.engine.mapping (its defaults otherwise): what the SLAM loop's first keyframe gives."""
    from gsffkit.engine import mapping as mp
    from gsffkit.engine.gaussians import GaussianMap

    cfg = mp.MappingConfig()
    gen = torch.Generator().manual_seed(0)
    w2c = torch.linalg.inv(torch.from_numpy(frame.cam_to_world)).float()
    rgb, depth = torch.from_numpy(frame.rgb), torch.from_numpy(frame.depth)
    gmap, _ = mp.grow(GaussianMap.empty(0), rgb, depth, frame.intrinsics, w2c, None, cfg, gen, 0, rho=0.25)
    gmap, _ = mp.optimise(gmap, [mp.View(rgb, depth, frame.intrinsics, w2c)], cfg, settings, gen, iterations=150)
    return gmap


def bench_synthetic(pairs: int, settings: RenderSettings, gap: int, build: str,
                    size: tuple[int, int] = (80, 60)) -> tuple[list[str], str]:
    from gsffkit.io.synthetic import open_synthetic

    src = open_synthetic("room", width=size[0], height=size[1], num_frames=pairs * 5 + gap + 1)
    ks = [i * 5 for i in range(pairs)]
    maps = {}
    motion = []
    for k in ks:
        maps[k] = fit_depth(backprojected_map(src[k]), src[k]) if build == "raw" else _mapped(src[k], settings)
        motion.append(pose_error(torch.linalg.inv(torch.from_numpy(src[k].cam_to_world)).float(),
                                 torch.linalg.inv(torch.from_numpy(src[k + gap].cam_to_world)).float()))
    rows = []
    for name, cfg in SOLVERS.items():
        errs, secs, renders = [], [], []
        for k in ks:
            f, g = src[k], src[k + gap]
            T0 = torch.linalg.inv(torch.from_numpy(f.cam_to_world)).float()
            Tg = torch.linalg.inv(torch.from_numpy(g.cam_to_world)).float()
            res = track(g.rgb, g.depth, g.intrinsics, maps[k], T0, cfg, settings, frame=k + gap)
            errs.append(pose_error(res.world_to_cam, Tg))
            secs.append(res.seconds)
            renders.append(res.renders)
        rows.append(_row(name, errs, secs, renders))
        print(rows[-1], flush=True)
    mt = statistics.median(m[0] for m in motion) * 1000
    mr = statistics.median(m[1] for m in motion)
    what = ("frame k back-projected (1 Gaussian/pixel) + depth fit" if build == "raw" else
            "frame k grown at rho 1/4 + 150 mapping iterations (gsffkit.engine.mapping)")
    return rows, (f"synthetic room {size[0]}x{size[1]}, frame k -> k+{gap} for k in {ks} from frame k's pose (median motion "
                  f"{mt:.1f} mm, {mr:.2f} deg = the error without tracking); map = {what}")


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.tracking")
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "tracking.md"))
    args = ap.parse_args()
    settings = RenderSettings(backend=args.backend)
    probe = render(torch.zeros(1, 3) + torch.tensor([0.0, 0.0, 2.0]), torch.zeros(1) - 3, torch.zeros(1),
                   torch.ones(1, 3), Camera(10.0, 10.0, 4.0, 4.0, 8, 8, torch.eye(4)), settings=settings)
    backend = probe.stats.get("backend")
    header = ("| solver | median trans. err (mm) | max trans. err (mm) | median rot. err (deg) | "
              "median s/frame | median renders |\n|---|---|---|---|---|---|")
    t0 = time.perf_counter()
    sections = []
    jobs = [(bench_corner, (args.trials,)), (bench_synthetic, (args.pairs, 1, "raw")),
            (bench_synthetic, (args.pairs, 3, "raw")), (bench_synthetic, (args.pairs, 1, "mapped")),
            (bench_synthetic, (2, 1, "mapped", (160, 120)))]
    for fn, extra in jobs:
        print(f"== {fn.__name__} {extra}", flush=True)
        rows, title = fn(*extra[:1], settings, *extra[1:])
        sections.append(f"### {title}\n\n{header}\n" + "\n".join(rows))
    load = os.getloadavg()
    text = "\n".join([
        "## Tracking: adam (paper) vs gn (ours)",
        "",
        f"Command: `python -m benchmarks.tracking --trials {args.trials} --pairs {args.pairs} --backend {args.backend}`",
        f"Machine: {describe()}, no GPU, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads; renderer backend: **{backend}**. Load average at the end "
        f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}; compare the solvers within this run only. Total run time "
        f"{time.perf_counter() - t0:.0f} s.",
        "",
        *[s + "\n" for s in sections],
    ])
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
