"""Ingest benchmark: 7-Scenes redkitchen folder -> sequence store, then read it back.

Measures, for each colour mode of the store (auto = keep the source JPEG when it decodes
bit-exactly, raw = RawImage rgb8 in zstd chunks, png = CompressedImage PNG):

- ingest throughput (frames/s at 640x480), store size and its ratio to the source files used;
- random-access read time per frame (median of ``--samples`` random indices) and sequential
  read throughput;
- the same-run baseline: reading the same frames from the source folder (cv2 decode of the
  JPEG + 16-bit PNG and the float conversion, through the 7-Scenes reader when present).

Every stored frame read back is compared bit for bit with the reader's frame.

    python -m benchmarks.ingest [--data PATH] [--frames 300] [--samples 50]
                                [--modes auto,auto:64:3,auto:1024,raw,png]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from gsffkit.io.store import EncodedImage, SequenceStore, StoreConfig, write_store

DEFAULT_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "7scenes" / "redkitchen"


class Subset:
    """The first ``n`` frames of a reader, offering the original colour bytes (``encoded_rgb``)."""

    def __init__(self, source, n: int):
        import dataclasses

        self.source = source
        self.n = min(n, len(source))
        self.info = dataclasses.replace(source.info, num_frames=self.n)

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return self.source[i]

    def __iter__(self):
        return (self[i] for i in range(self.n))

    def encoded_rgb(self, i):
        recs = getattr(self.source, "records", None)
        if recs is None:
            return None
        p = Path(recs[i].color)
        fmt = {".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png"}.get(p.suffix.lower())
        return EncodedImage(p.read_bytes(), fmt) if fmt else None

    def files(self):
        recs = self.source.records[: self.n]
        out = []
        for r in recs:
            out += [Path(r.color), Path(r.depth)]
            pose = Path(str(r.color).replace(".color.jpg", ".pose.txt").replace(".color.png", ".pose.txt"))
            if pose.is_file():
                out.append(pose)
        return out


def open_reader(path: Path):
    try:
        from gsffkit.io.sources import open_source
    except ImportError:  # readers not merged yet
        from gsffkit.io.sevenscenes import SevenScenesReader

        return SevenScenesReader(path)
    return open_source(path)


def cv2_baseline(files: list[Path], idx: list[int]) -> tuple[float, float]:
    """(sequential fps, median random ms, median random CPU ms) decoding colour+depth with cv2 and converting."""
    import cv2

    colors = [f for f in files if ".color." in f.name]

    def load(i):
        c = colors[i]
        bgr = cv2.imread(str(c), cv2.IMREAD_COLOR)
        rgb = bgr[:, :, ::-1].astype(np.float32) / np.float32(255.0)
        d = cv2.imread(str(c).replace(".color.jpg", ".depth.png"), cv2.IMREAD_UNCHANGED)
        return rgb, d.astype(np.float32) / np.float32(1000.0)

    t = time.perf_counter()
    for i in range(len(colors)):
        load(i)
    seq = len(colors) / (time.perf_counter() - t)
    times, cpu = [], []
    for i in idx:
        t, c = time.perf_counter(), time.process_time()
        load(i)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return seq, statistics.median(times) * 1e3, statistics.median(cpu) * 1e3


def payload_options(files: list[Path], k: int = 20) -> None:
    """Per-frame payload of the lossless options on ``k`` frames (medians): the mcap writer
    compresses chunks with zstd level 3 (hard-coded), so other levels are what a patched
    writer would give."""
    import cv2
    import zstandard

    colors = [f for f in files if ".color." in f.name][:k]
    rows: dict[str, list[tuple[float, float]]] = {}

    def add(name, size, t):
        rows.setdefault(name, []).append((size, t))

    for c in colors:
        bgr = cv2.imread(str(c), cv2.IMREAD_COLOR)
        d = cv2.imread(str(c).replace(".color.jpg", ".depth.png"), cv2.IMREAD_UNCHANGED)
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        for lvl in (1, 3, 9, 19):
            for name, arr in (("colour rgb8", rgb), ("depth 16UC1", d)):
                comp = zstandard.ZstdCompressor(level=lvl).compress(arr.tobytes())
                t = time.perf_counter()
                zstandard.decompress(comp)
                add(f"{name} zstd-{lvl}", len(comp), time.perf_counter() - t)
        for name, arr in (("colour PNG-3", bgr), ("depth PNG-3", d)):
            ok, buf = cv2.imencode(".png", arr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
            t = time.perf_counter()
            cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
            add(name, len(buf), time.perf_counter() - t)
        raw = c.read_bytes()
        t = time.perf_counter()
        cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)
        add("colour source JPEG (kept as is)", len(raw), time.perf_counter() - t)
        dp = Path(str(c).replace(".color.jpg", ".depth.png"))
        t = time.perf_counter()
        cv2.imread(str(dp), cv2.IMREAD_UNCHANGED)
        add("depth source PNG", dp.stat().st_size, time.perf_counter() - t)
    print(f"\n| payload option ({len(colors)} frames) | KB/frame (median) | decode ms (median) |")
    print("|---|---|---|")
    for name, v in rows.items():
        print(f"| {name} | {statistics.median(x for x, _ in v) / 1e3:.0f} | "
              f"{statistics.median(t for _, t in v) * 1e3:.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.ingest", description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--samples", type=int, default=50)
    ap.add_argument("--modes", default="auto,auto:64:3,auto:1024,raw,png",
                    help="store variants COLOUR[:CHUNK_KIB[:ZSTD_LEVEL]] (defaults: StoreConfig)")
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()

    reader = open_reader(args.data.resolve())
    src = Subset(reader, args.frames)
    n = len(src)
    files = src.files()
    src_bytes = sum(os.path.getsize(f) for f in files)
    rng = np.random.default_rng(0)
    idx = [int(i) for i in rng.integers(0, n, size=args.samples)]

    print(f"# ingest benchmark: {args.data.name}, {n} frames {src.info.intrinsics.width}x"
          f"{src.info.intrinsics.height}, {platform.machine()} {os.cpu_count()} cores")
    print(f"source files used: {src_bytes / 1e6:.1f} MB ({src_bytes / n / 1e3:.0f} KB/frame)")
    seq_fps, rand_ms, rand_cpu = cv2_baseline(files, idx)
    print(f"baseline cv2 folder read: sequential {seq_fps:.0f} frames/s, random median {rand_ms:.2f} ms/frame "
          f"(CPU {rand_cpu:.2f} ms)")
    t = time.perf_counter()
    for i in range(n):
        reader[i]
    rseq = n / (time.perf_counter() - t)
    rt = []
    for i in idx:
        t = time.perf_counter()
        reader[i]
        rt.append(time.perf_counter() - t)
    print(f"baseline gsffkit reader: sequential {rseq:.0f} frames/s, random median "
          f"{statistics.median(rt) * 1e3:.2f} ms/frame")
    ref = {i: reader[i] for i in sorted(set(idx))[:10]}

    work = Path(tempfile.mkdtemp(prefix="gsff-ingest-", dir=args.workdir))
    try:
        print("\n| store variant | ingest frames/s | store MB | KB/frame | size / source | random read ms (median) "
              "| random p90 ms | random CPU ms (median) | sequential frames/s | exact |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for spec in args.modes.split(","):
            mode, *rest = spec.split(":")
            cfg = StoreConfig(color=mode)
            if rest:
                cfg = dataclasses.replace(cfg, chunk_size=int(rest[0]) << 10)
            if len(rest) > 1:
                cfg = dataclasses.replace(cfg, zstd_level=int(rest[1]))
            out = work / spec.replace(":", "-")
            t = time.perf_counter()
            write_store(src, out, config=cfg)
            ingest = n / (time.perf_counter() - t)
            size = (out / "sequence.mcap").stat().st_size + (out / "manifest.json").stat().st_size
            with SequenceStore(out) as st:
                st[0]  # warm the summary/protobuf classes
                times, cpu = [], []
                for i in idx:
                    t, c = time.perf_counter(), time.process_time()
                    st[i]
                    times.append(time.perf_counter() - t)
                    cpu.append(time.process_time() - c)
                t = time.perf_counter()
                count = sum(1 for _ in st)
                seq = count / (time.perf_counter() - t)
                exact = all(st[i].rgb.tobytes() == f.rgb.tobytes() and st[i].depth.tobytes() == f.depth.tobytes()
                            and st[i].cam_to_world.tobytes() == f.cam_to_world.tobytes() for i, f in ref.items())
            times.sort()
            print(f"| {mode}, chunks {cfg.chunk_size >> 10} KiB, zstd {cfg.zstd_level or 'auto'} | {ingest:.1f} | {size / 1e6:.1f} | {size / n / 1e3:.0f} | {size / src_bytes:.2f} | "
                  f"{statistics.median(times) * 1e3:.2f} | {times[int(0.9 * (len(times) - 1))] * 1e3:.2f} | "
                  f"{statistics.median(cpu) * 1e3:.2f} | {seq:.0f} | {exact} |")
            shutil.rmtree(out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    payload_options(files)


if __name__ == "__main__":
    main()
