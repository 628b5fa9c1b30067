"""How far gsplat's compiled rules (alpha clamp 0.999, no per-pixel 3-sigma cut, opacity-aware
extents) move a render away from the api's math, on scenes with SLAM-like opacities.

Runs gsplat 1.5.3's own ``rasterization()`` on CPU with its CUDA primitives swapped for CPU
ones (tests/helpers/gsplat_cpu.py, whose rasterizer follows the CUDA kernel's rules) and
compares it with the cpu backend on the same inputs. From the repository root:

    .venv/bin/python -m benchmarks.tools.gsplat_semantics [N] [WxH]
    .venv/bin/python -m benchmarks.tools.gsplat_semantics --run RUN_FOLDER

(--run: a finished run's final map, rendered from every 10th of its estimated poses at the
store's intrinsics.)
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import torch

from benchmarks.tools import asked_for_help


class _Patch:
    def setattr(self, obj, name, value):
        setattr(obj, name, value)


def _opacities(logits: torch.Tensor) -> str:
    op = torch.sigmoid(logits)
    return (f"opacity median {op.median():.3f}, {(op > 0.99).float().mean():.1%} above 0.99, "
            f"{(op < 0.353).float().mean():.1%} below 0.353")


def _compare(label: str, means, log_scales, logits, colors, camera) -> None:
    from gsffkit.engine.render import RenderSettings, render

    outs = {b: render(means, log_scales, logits, colors, camera,
                      settings=RenderSettings(backend=b)) for b in ("cpu", "gsplat")}
    a, g = outs["cpu"], outs["gsplat"]
    mse = float(((a.rgb - g.rgb) ** 2).mean())
    psnr = 10 * math.log10(1.0 / mse) if mse > 0 else float("inf")
    dd = (a.depth - g.depth).abs()
    da = (a.alpha - g.alpha).abs()
    frac = float(((a.rgb - g.rgb).abs().amax(-1) > 1 / 255).float().mean())
    print(f"{label}: rgb PSNR(cpu, gsplat) {psnr:.1f} dB, max |d rgb| "
          f"{float((a.rgb - g.rgb).abs().max()):.4f}, pixels off by > 1/255: {frac:.2%}; "
          f"max |d depth| {float(dd.max()):.4f} m (median depth {float(a.depth.median()):.2f}); "
          f"max |d alpha| {float(da.max()):.4f}")


def _run_views(folder: str) -> None:
    from safetensors.torch import load_file

    from gsffkit.engine.gaussians import GaussianMap
    from gsffkit.engine.render import Camera
    from gsffkit.io.store.reader import open_store

    run = Path(folder)
    gmap = GaussianMap.load(run / "checkpoint" / "map.safetensors")
    poses = load_file(str(run / "checkpoint" / "state.safetensors"))["world_to_cams"]
    store_path = json.loads((run / "run.json").read_text())["store_path"]
    with open_store(store_path) as store:
        k = store[0].intrinsics
    print(f"{run}: {len(gmap)} Gaussians, {k.width}x{k.height}; {_opacities(gmap.opacity_logits)}")
    for i in range(0, len(poses), 10):
        cam = Camera(k.fx, k.fy, k.cx, k.cy, k.width, k.height, poses[i].float())
        _compare(f"pose {i}", gmap.means, gmap.log_scales, gmap.opacity_logits, gmap.colors, cam)


def main() -> None:
    if asked_for_help(__doc__):
        return
    from benchmarks.render import surface_scene
    from tests.helpers.gsplat_cpu import patch_gsplat_for_cpu

    patch_gsplat_for_cpu(_Patch())
    if len(sys.argv) > 2 and sys.argv[1] == "--run":
        _run_views(sys.argv[2])
        return
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 5000
    w, h = (int(v) for v in (sys.argv[2] if len(sys.argv) > 2 else "160x120").split("x"))
    means, log_scales, logits, colors, camera = surface_scene(n, w, h)
    print(f"surface scene: {n} Gaussians, {w}x{h}; {_opacities(logits)}")
    for label, shift in (("as built", 0.0), ("opacities lowered (logit - 3)", -3.0)):
        _compare(label, means, log_scales, logits + shift, colors, camera)


if __name__ == "__main__":
    main()
