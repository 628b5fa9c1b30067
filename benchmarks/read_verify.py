"""The cost of verified reading, each against the same code without the check, in one run.

    python -m benchmarks.read_verify [--data ../shared/data] [--frames 60] [--repeats 5]

1. ``store[i]`` with verify=True (MCAP summary CRC at open, the chunk CRC of every chunk read)
   against verify=False, per frame, on two stores: 7-Scenes redkitchen's first frames (640x480,
   the source JPEG kept as CompressedImage) and the synthetic room at 640x480 (raw rgb8).
2. Decoding at ingest: ``gsffkit.io.images.decode`` (JPEG: stderr captured around the decode
   to catch libjpeg's warnings; PNG: every chunk CRC) against a bare ``cv2.imdecode`` of the
   same bytes, on redkitchen's colour JPEGs and depth PNGs.

Each pair is timed alternately frame by frame (shared-CPU noise hits both alike); the table
gives medians over frames x repeats. Writes benchmarks/results/read_verify.md.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "read_verify.md"


def paired(fa, fb, items, repeats: int) -> tuple[float, float, float, float]:
    """Medians (seconds) of fa(x) and fb(x) over ``items`` x ``repeats``, timed alternately:
    (wall a, wall b, CPU a, CPU b); CPU time (this thread) is what other jobs do not inflate."""
    ta, tb, ca, cb = [], [], [], []
    for _ in range(repeats):
        for x in items:
            for fn, out, cpu in ((fa, ta, ca), (fb, tb, cb)):
                c = time.thread_time()
                t = time.perf_counter()
                fn(x)
                out.append(time.perf_counter() - t)
                cpu.append(time.thread_time() - c)
    return statistics.median(ta), statistics.median(tb), statistics.median(ca), statistics.median(cb)


def _redkitchen_head(data: Path, n: int, tmp: Path) -> Path:
    src = data / "7scenes" / "redkitchen"
    dst = tmp / "redkitchen"
    dst.mkdir(parents=True)
    shutil.copy(src / "camera-intrinsics.txt", dst)
    for i in range(n):
        for suffix in ("color.jpg", "depth.png", "pose.txt"):
            shutil.copy(src / f"frame-{i:06d}.{suffix}", dst)
    return dst


def _store_rows(stores: dict[str, Path], repeats: int) -> list[tuple]:
    from gsffkit.io.store import SequenceStore

    rows = []
    for label, folder in stores.items():
        with SequenceStore(folder, verify=True) as on, SequenceStore(folder, verify=False) as off:
            idx = list(range(len(on)))
            for i in idx:  # warm the page cache and the decoders
                on[i], off[i]
            rows.append((label, *paired(lambda i: on[i], lambda i: off[i], idx, repeats)))
    return rows


def _decode_rows(folder: Path, repeats: int) -> list[tuple]:
    from gsffkit.io import images

    rows = []
    for label, pattern, param in (("colour JPEG 640x480 (redkitchen)", "*.color.jpg", "rgb"),
                                  ("depth PNG-16 640x480 (redkitchen)", "*.depth.png", "depth")):
        files = sorted(folder.glob(pattern))
        raw = {f: np.fromfile(f, np.uint8) for f in files}
        rows.append((label, *paired(lambda f: images.decode(f, 0, param),
                                    lambda f: cv2.imdecode(raw[f], cv2.IMREAD_UNCHANGED), files, repeats)))
    return rows


def main() -> None:
    from benchmarks.machine import describe
    from gsffkit import pipeline
    from gsffkit.workspace import Workspace

    ap = argparse.ArgumentParser(prog="python -m benchmarks.read_verify")
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[1] / ".." / "shared" / "data")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    machine = describe()
    with tempfile.TemporaryDirectory(prefix="gsff-read-verify-") as tmp:
        tmp = Path(tmp)
        ws = Workspace(tmp / "ws")
        head = _redkitchen_head(a.data.resolve(), a.frames, tmp)
        kitchen = pipeline.ingest(str(head), workspace=ws, fmt="7scenes", name="kitchen").sequence.path
        room = pipeline.ingest("synthetic/room", workspace=ws,
                               options={"width": 640, "height": 480, "num_frames": a.frames}).sequence.path
        rows = _store_rows({f"7-Scenes redkitchen 640x480, JPEG colour ({a.frames} frames)": kitchen,
                            f"synthetic room 640x480, raw rgb8 ({a.frames} frames)": room}, a.repeats)
        dec = _decode_rows(head, a.repeats)
    lines = [
        "# Verified reading (issue 17)", "",
        f"Command: `python -m benchmarks.read_verify --frames {a.frames} --repeats {a.repeats}`", "",
        f"**Machine:** {machine}. Each pair timed alternately, frame by frame, in the same loop.", "",
        "| per frame | verified: wall / CPU (median) | without the check: wall / CPU (median) | cost (CPU) |",
        "|---|---|---|---|",
    ]

    def row(what, on, off, con, coff):
        return (f"| {what} | {on * 1e3:.2f} / {con * 1e3:.2f} ms | {off * 1e3:.2f} / {coff * 1e3:.2f} ms | "
                f"{(con - coff) * 1e3:+.2f} ms ({con / coff:.3f}x) |")

    for label, *t in rows:
        lines.append(row(f"`store[i]`, {label}", *t))
    for label, *t in dec:
        lines.append(row(f"ingest decode, {label}: `images.decode` vs bare `cv2.imdecode`", *t))
    worst = max(t[2] / t[3] for _, *t in rows)
    lines += ["", f"Conclusion: checking the chunk CRCs on every read costs at most {100 * (worst - 1):.1f} % "
              "of a frame read's CPU time here; the decode checks at ingest cost "
              f"{', '.join(f'{100 * (t[2] / t[3] - 1):.1f} %' for _, *t in dec)} (JPEG, PNG) of a bare decode.", ""]
    text = "\n".join(lines)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
