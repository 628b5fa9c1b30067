"""SLAM engine benchmarks on the synthetic room (results: benchmarks/results/slam.md).

    python -m benchmarks.slam quality  [--frames 100] [--set key=value ...]
        (1) default synthetic scene (320x240), cpu preset, GT priors: ATE RMSE, PSNR, mIoU,
            wall time, through gsffkit.pipeline.run_source + gsffkit.eval.evaluate_run.
    python -m benchmarks.slam solvers  [--frames 30]
        (3a) tracking solvers in the full loop (cpu preset, tracking.solver adam vs gn):
             ATE and tracking time per frame.
    python -m benchmarks.slam presets  [--frames 10]
        (3b) paper vs cpu presets on a short frame range (paper is very slow on CPU).
    python -m benchmarks.slam redkitchen [--frames 300]
        (2, engine side only) 7-Scenes redkitchen at 320x240 (--downscale 2), cpu preset,
        priors none, ATE against its ground truth; the Open3D baselines in the same script
        are benchmarks/redkitchen.py (eval engineer).

Each prints one markdown table row per configuration (copy into the results file); a JSON
line with everything measured goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path


def run_one(frames: int, preset: str, overrides: list[str], width: int, height: int, priors: str = "gt",
            evaluate: bool = True, source=None, downscale: float | None = None) -> dict:
    from gsffkit.io.synthetic import open_synthetic
    from gsffkit.pipeline import run_source
    from gsffkit.runinfo import RunOptions

    src = source or open_synthetic("room", width=width, height=height, num_frames=frames)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        out = run_source(src, tmp, RunOptions(priors=priors, preset=preset, overrides=tuple(overrides),
                                              run_id="bench", evaluate=evaluate, downscale=downscale,
                                              frames=f"0:{frames}"), sequence="bench")
        wall = time.perf_counter() - t0
    res, m = out.result, out.metrics
    row = {"preset": preset, "overrides": overrides, "frames": frames, "size": [width, height],
           "wall_s": wall, "engine_s": res.timings.get("total", 0.0), "timings_s": res.timings,
           "keyframes": len(res.keyframe_indices), "gaussians": len(res.gmap), "counts": res.counts,
           "peak_memory_mb": res.peak_memory_mb}
    if m is not None:
        d = m.to_dict()
        row["ate_cm"] = m.ate_rmse_cm
        r = d.get("render") or {}
        row["psnr_db"] = r.get("psnr_db", r.get("psnr"))
        row["depth_l1_cm"] = r.get("depth_l1_cm")
        s = d.get("semantic") or {}
        row["miou"] = s.get("miou", s.get("mean_iou"))
        row["acc"] = s.get("pixel_accuracy", s.get("accuracy"))
        row["metrics"] = d
    return row


def fmt(v, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.slam")
    ap.add_argument("what", choices=["quality", "solvers", "presets", "redkitchen"])
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes"
                    / "redkitchen")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    a = ap.parse_args()
    print(f"# {a.what} on {platform.machine()} ({platform.processor() or 'cpu'}), {a.width}x{a.height}")
    rows = []
    if a.what == "quality":
        rows.append(run_one(a.frames or 100, "cpu", a.overrides, a.width, a.height))
    elif a.what == "solvers":
        for solver in ("adam", "gn"):
            rows.append(run_one(a.frames or 30, "cpu", [f"tracking.solver={solver}", *a.overrides], a.width, a.height))
    elif a.what == "redkitchen":
        from gsffkit.io.sevenscenes import SevenScenesReader

        rows.append(run_one(a.frames or 300, "cpu", a.overrides, 320, 240, priors="none",
                            source=SevenScenesReader(a.data), downscale=2.0))
    else:
        for p in ("cpu", "paper"):
            rows.append(run_one(a.frames or 10, p, a.overrides, a.width, a.height))
    print("| config | frames | ATE cm | PSNR dB | depth L1 cm | mIoU | acc | keyframes | Gaussians | "
          "tracking s/frame | wall s | peak MB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        name = r["preset"] + (" " + " ".join(r["overrides"]) if r["overrides"] else "")
        tpf = r["timings_s"].get("tracking", 0.0) / max(1, r["frames"] - 1)
        print(f"| {name} | {r['frames']} | {fmt(r.get('ate_cm'))} | {fmt(r.get('psnr_db'), '.2f')} | "
              f"{fmt(r.get('depth_l1_cm'), '.2f')} | {fmt(r.get('miou'), '.4f')} | {fmt(r.get('acc'), '.4f')} | "
              f"{r['keyframes']} | {r['gaussians']} | {tpf:.2f} | {r['wall_s']:.0f} | {r['peak_memory_mb']:.0f} |")
        print(json.dumps({k: v for k, v in r.items() if k != "metrics"}), file=sys.stderr)


if __name__ == "__main__":
    main()
