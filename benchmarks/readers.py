"""Dataset-reader costs on the shared real data, each with a same-run baseline.

    python -m benchmarks.readers [--data ../shared/data] [--repeats 5]

1. Constructor (eager validation: listing, pairing, pose parsing + rigidity) for 7-Scenes
   redkitchen (300 frames) and Replica office0 (4 frames, 2000-line traj.txt).
2. Per-frame ``reader[i]`` vs a bare baseline (``cv2.imread`` colour + depth and the same
   float conversions, no checks), 7-Scenes 640x480 and Replica 1200x680.
3. Association of 800 synthetic TUM-like stamps: ``tum20ms`` (windowed) vs a brute-force
   transcription of the benchmark's O(N*M) algorithm, and ``slam80ms``.
Prints a markdown table of medians.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from gsffkit.io.associate import associate_slam80ms, greedy_pairs, greedy_pairs_reference
from gsffkit.io.replica import ReplicaReader
from gsffkit.io.sevenscenes import SevenScenesReader


def median_time(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def paired(fa, fb, repeats: int) -> tuple[float, float]:
    """Medians of two functions timed alternately (shared-CPU noise hits both alike)."""
    ta, tb = [], []
    for _ in range(repeats):
        for fn, out in ((fa, ta), (fb, tb)):
            t = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t)
    return statistics.median(ta), statistics.median(tb)


def bare(color: Path, depth: Path, scale: float):
    rgb = cv2.imread(str(color), cv2.IMREAD_COLOR)[:, :, ::-1].astype(np.float32) / np.float32(255)
    d = cv2.imread(str(depth), cv2.IMREAD_UNCHANGED).astype(np.float32) / np.float32(scale)
    return rgb, d


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.readers")
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[1] / ".." / "shared" / "data")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    rows = []
    ks = a.data / "7scenes" / "redkitchen"
    rp = a.data / "replica" / "office0"
    rows.append(("7-Scenes constructor (300 frames)", median_time(lambda: SevenScenesReader(ks), a.repeats), None))
    rows.append(("Replica constructor (4 frames)", median_time(lambda: ReplicaReader(rp), a.repeats), None))
    for label, reader, scale in (("7-Scenes 640x480", SevenScenesReader(ks), 1000.0),
                                 ("Replica 1200x680", ReplicaReader(rp), 6553.5)):
        idx = list(range(0, len(reader), max(1, len(reader) // 20)))
        recs = reader.records
        ours, base = paired(lambda: [reader[i] for i in idx],
                            lambda: [bare(recs[i].color, recs[i].depth, scale) for i in idx], a.repeats)
        ours, base = ours / len(idx), base / len(idx)
        rows.append((f"{label} frame: reader[i]", ours, base))
    g = np.random.default_rng(0)
    rgb = np.cumsum(g.uniform(0.030, 0.037, 800))
    dep = rgb + g.uniform(-0.015, 0.015, 800)
    ours = median_time(lambda: greedy_pairs(rgb, dep, 0.02), a.repeats)
    base = median_time(lambda: greedy_pairs_reference(rgb.tolist(), dep.tolist(), 0.02), max(1, a.repeats // 2))
    assert list(zip(*[x.tolist() for x in greedy_pairs(rgb, dep, 0.02)])) == greedy_pairs_reference(rgb.tolist(), dep.tolist(), 0.02)
    rows.append(("tum20ms 800x800 stamps", ours, base))
    rows.append(("slam80ms 800x800 stamps", median_time(lambda: associate_slam80ms(rgb, dep), a.repeats), None))
    print("| operation | ours (median) | baseline (median) | ratio |")
    print("|---|---|---|---|")
    for name, ours, base in rows:
        b = "" if base is None else f"{base * 1e3:.2f} ms"
        r = "" if base is None else f"{ours / base:.2f}x"
        print(f"| {name} | {ours * 1e3:.2f} ms | {b} | {r} |")


if __name__ == "__main__":
    main()
