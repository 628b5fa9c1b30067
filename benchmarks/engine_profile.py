"""Engine time and where it goes: the synthetic room through the run stage, frames decoded
beforehand, under cProfile; prints the engine's stage timings and the calls that took most time.

    python -m benchmarks.engine_profile --frames 30
    python -m benchmarks.engine_profile --frames 40 --top 25

The profile separates the compiled kernels (``gsffkit_native_*`` built-ins) from torch's
autograd, the losses, the optimiser and Python overhead.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import tempfile
import time


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.engine_profile", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--priors", default="gt")
    ap.add_argument("--top", type=int, default=15, help="rows of the profile to print")
    args = ap.parse_args()

    from benchmarks.machine import describe
    from gsffkit.io.synthetic import open_synthetic
    from gsffkit.pipeline import run_source
    from gsffkit.runinfo import RunOptions

    src = open_synthetic("room", num_frames=args.frames)
    frames = [src[i] for i in range(len(src))]  # raycast outside the timing

    class Decoded:
        info = src.info

        def __len__(self):
            return len(frames)

        def __getitem__(self, i):
            return frames[i]

    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    out = run_source(Decoded(), tempfile.mkdtemp(), RunOptions(priors=args.priors, preset=args.preset,
                                                               evaluate=False, run_id="profile"))
    prof.disable()
    wall = time.perf_counter() - t0
    print(f"machine: {describe()}")
    print(f"{args.frames} frames, preset {args.preset}, priors {args.priors}: wall {wall:.1f} s, "
          f"{len(out.result.keyframe_indices)} keyframes, {len(out.result.gmap)} Gaussians")
    print("engine seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in out.result.timings.items()))
    text = io.StringIO()
    pstats.Stats(prof, stream=text).sort_stats("tottime").print_stats(args.top)
    print(text.getvalue())


if __name__ == "__main__":
    main()
