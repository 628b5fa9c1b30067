"""Write the benchmark scene (benchmarks/render.py::surface_scene) as a flat binary file for
the standalone kernel harness in this folder. From the repository root:

    python -m benchmarks.tools.composite_ab.dump_scene 30000 320 240 /tmp/scene30k.bin

Layout: int64 n, width, height; float32 fx, fy, cx, cy; then float32 means [n, 3],
log_scales [n], opacity_logits [n], colors [n, 3], world_to_cam [4, 4] (row major).
"""

from __future__ import annotations

import sys

import numpy as np

from benchmarks import render as render_bench
from benchmarks.tools import asked_for_help


def main() -> None:
    if asked_for_help(__doc__):
        return
    n, width, height, out = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    means, log_scales, opacity_logits, colors, cam = render_bench.surface_scene(n, width, height)
    with open(out, "wb") as fh:
        np.array([n, width, height], np.int64).tofile(fh)
        np.array([cam.fx, cam.fy, cam.cx, cam.cy], np.float32).tofile(fh)
        for t in (means, log_scales, opacity_logits, colors, cam.world_to_cam):
            t.detach().float().contiguous().numpy().tofile(fh)


if __name__ == "__main__":
    main()
