"""Engine ablations on 7-Scenes redkitchen: ATE over the first 100/150/.../N frames.

    python -m benchmarks.redkitchen_ablation N [--set key=value ...] [--tag NAME]
                                              [--intrinsics resized|benchmark] [--threads T]

The frames are loaded and resized exactly as in benchmarks/redkitchen.py (colour INTER_AREA,
depth INTER_NEAREST to 320x240) and fed to ``gsffkit.engine.slam.run_slam`` directly (no store,
no run folder), with the cpu preset plus ``--set`` overrides. Note that this calls the engine
below ``gsffkit.pipeline.run_source``, so the run layer's sequence adaptation (7-Scenes: tracking on depth
alone) is *not* applied: pass ``--set tracking.lambda_t=0`` to get it. ``--intrinsics
resized`` (default) scales the 640x480 intrinsics with the pixel-centre convention as the run
layer does (cx 159.75); ``benchmark`` uses redkitchen.py's plain halving (cx 160).

Prints one JSON line (ATE at every 50 frames, keyframes, Gaussians, stage timings) and appends
it to --log. Frames are cached in --cache after the first call.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks import redkitchen as rk
from gsffkit.config import apply_overrides
from gsffkit.engine.config import preset
from gsffkit.engine.slam import run_slam
from gsffkit.eval import ate
from gsffkit.structures import Intrinsics, Observation


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.redkitchen_ablation", description=__doc__.splitlines()[0])
    ap.add_argument("n", type=int)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--tag", default="")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--intrinsics", choices=["resized", "benchmark"], default="resized")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--data", type=Path, default=rk.DEFAULT_DATA)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/gsff-redkitchen-frames.npz"))
    ap.add_argument("--log", type=Path, default=Path("/tmp/gsff-redkitchen-ablation.jsonl"))
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    if not a.cache.exists():
        r, d, p = rk.load_frames(a.data, 300)
        np.savez(a.cache, r=r, d=d, p=p)
    z = np.load(a.cache)
    r, d, p = z["r"][: a.n], z["d"][: a.n], z["p"][: a.n]
    if a.intrinsics == "resized":
        intr = Intrinsics(rk.FX, rk.FY, rk.CX, rk.CY, 640, 480).resized(rk.W, rk.H)
    else:
        K = rk.intrinsics_matrix()
        intr = Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], rk.W, rk.H)
    obs = [Observation(i, i / 30.0, (r[i] / 255.0).astype(np.float32), (d[i] / 1000.0).astype(np.float32), intr)
           for i in range(a.n)]
    cfg = apply_overrides(preset(a.preset), a.set)
    t0 = time.perf_counter()
    res = run_slam(obs, None, cfg)
    wall = time.perf_counter() - t0
    est = np.linalg.inv(res.world_to_cam)
    out = {"tag": a.tag, "set": a.set, "intrinsics": a.intrinsics, "n": a.n, "wall_s": round(wall, 1),
           "keyframes": len(res.keyframe_positions), "gaussians": len(res.gmap)}
    for m in range(100, a.n + 1, 50):
        out[f"ate{m}_cm"] = round(ate(est[:m], p[:m]).value_cm, 3)
    out["timings_s"] = {k: round(v, 1) for k, v in res.timings.items()}
    print(json.dumps(out))
    with open(a.log, "a") as f:
        f.write(json.dumps(out) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
