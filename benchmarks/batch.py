"""Batch benchmark: what ``gsffkit batch`` costs per job over running the same jobs by hand, and
what 2 local workers gain over 1.

The jobs: synthetic room and office (``--size``, ``--frames``) x priors gt / none, cpu preset with
the SLAM tests' small overrides; each job ingests (once per sequence), runs, evaluates and exports
the trajectory. Every measurement starts from an empty workspace, in a fresh process, with one
torch thread per job, and is repeated ``--repeats`` times, interleaved:

    by hand, Python   one process calling gsffkit.pipeline's ingest / run / evaluate / export in a loop
    by hand, CLI      the shell loop: gsffkit ingest, run --no-eval, eval, export per job
    batch, 1 worker   gsffkit batch PLAN --workers 1
    batch, 2 workers  gsffkit batch PLAN --workers 2
    batch, rerun      the finished plan again (nothing to do)

Overhead per job = (batch with 1 worker - by hand in Python) / jobs, medians over the repeats.

    python -m benchmarks.batch [--repeats 3] [--frames 8] [--size 80x60] [--out benchmarks/results/batch.md]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tests.helpers.slam_config import TEST_OVERRIDES

SEQUENCES = ("room", "office")
PRIORS = ("gt", "none")
OVERRIDES = [*TEST_OVERRIDES, "mapping.iterations=8", "mapping.first_iterations=40"]


def plan_text(size: tuple[int, int], frames: int) -> str:
    q = lambda xs: "[" + ", ".join(f'"{x}"' for x in xs) + "]"  # noqa: E731
    seqs = "".join(f'[[sequences]]\nspec = "synthetic/{s}"\noptions = {{ width = {size[0]}, height = {size[1]}, '
                   f"num_frames = {frames} }}\n" for s in SEQUENCES)
    return (f'name = "bench"\n[resources]\nthreads = 1\n{seqs}[grid]\npreset = "cpu"\npriors = {q(PRIORS)}\n'
            f'set = {q(OVERRIDES)}\n[export]\nformats = ["trajectory-tum"]\n')


HAND_PY = """
import sys, torch
torch.set_num_threads(1)
from gsffkit import pipeline
from gsffkit.runinfo import RunOptions
from gsffkit.workspace import Workspace
ws = Workspace(sys.argv[1])
w, h, n = (int(x) for x in sys.argv[2:5])
overrides = tuple(sys.argv[5].split("|"))
for s in ("room", "office"):
    pipeline.ingest("synthetic/" + s, workspace=ws, options=dict(width=w, height=h, num_frames=n))
    for p in ("gt", "none"):
        out = pipeline.run("synthetic/" + s, workspace=ws, options=RunOptions(preset="cpu", priors=p,
                           overrides=overrides, run_id="hand-" + p, evaluate=False))
        pipeline.evaluate(str(out.run_dir), workspace=ws)
        pipeline.export("trajectory-tum", str(out.run_dir), workspace=ws)
"""


CPU = [0.0]  # CPU seconds (user + sys) of the commands timed so far, their worker processes included


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)  # waited-for descendants: pool workers are joined
    return ru.ru_utime + ru.ru_stime


def _timed(cmd: list[str], env: dict[str, str]) -> float:
    c0, t0 = _children_cpu(), time.perf_counter()
    r = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    dt = time.perf_counter() - t0
    CPU[0] += _children_cpu() - c0
    if r.returncode != 0:
        raise SystemExit(f"failed ({r.returncode}): {' '.join(cmd)}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    return dt


def _engine_seconds(ws: Path) -> float:
    return sum(json.loads(p.read_text())["timings_s"].get("total", 0.0) for p in (ws / "runs").rglob("run.json"))


def hand_cli(ws: Path, size, frames: int, env) -> float:
    gsffkit = str(Path(sys.executable).with_name("gsffkit"))
    base = [gsffkit, "-q", "--workspace", str(ws)]
    total = 0.0
    for s in SEQUENCES:
        total += _timed(base + ["ingest", f"synthetic/{s}", "-o", f"width={size[0]}", "-o", f"height={size[1]}",
                                "-o", f"num_frames={frames}"], env)
        for p in PRIORS:
            sets = [a for o in OVERRIDES for a in ("--set", o)]
            total += _timed(base + ["run", f"synthetic/{s}", "--preset", "cpu", "--priors", p, "--run-id", f"cli-{p}",
                                    "--no-eval", *sets], env)
            run = f"synthetic/{s}/cli-{p}"
            total += _timed(base + ["eval", run], env)
            total += _timed(base + ["export", run, "--format", "trajectory-tum"], env)
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--size", default="80x60")
    ap.add_argument("--cli-repeats", type=int, default=None,
                    help="repeats that include the shell loop (slow: 16 processes; default: all)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/batch.md"))
    args = ap.parse_args()
    size = tuple(int(x) for x in args.size.split("x"))
    from benchmarks.machine import describe

    machine = describe()
    load0 = os.getloadavg()[0]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    gsffkit = str(Path(sys.executable).with_name("gsffkit"))
    times: dict[str, list[float]] = {k: [] for k in ("hand_py", "hand_cli", "batch1", "batch2", "rerun")}
    engine: dict[str, list[float]] = {k: [] for k in ("hand_py", "hand_cli", "batch1", "batch2")}
    cpu: dict[str, list[float]] = {k: [] for k in times}
    tmp = Path(tempfile.mkdtemp(prefix="gsff-bench-batch-"))
    plan = tmp / "bench.toml"
    plan.write_text(plan_text(size, args.frames))
    n_jobs = len(SEQUENCES) * len(PRIORS)
    try:
        for rep in range(args.repeats):
            cli = args.cli_repeats is None or rep < args.cli_repeats
            for kind in ("hand_py", "batch1", "hand_cli", "batch2") if cli else ("hand_py", "batch1", "batch2"):
                ws = tmp / f"{kind}-{rep}"
                CPU[0] = 0.0
                if kind == "hand_py":
                    dt = _timed([sys.executable, "-c", HAND_PY, str(ws), str(size[0]), str(size[1]), str(args.frames),
                                 "|".join(OVERRIDES)], env)
                elif kind == "hand_cli":
                    dt = hand_cli(ws, size, args.frames, env)
                else:
                    workers = "1" if kind == "batch1" else "2"
                    dt = _timed([gsffkit, "-q", "--workspace", str(ws), "batch", str(plan), "--workers", workers], env)
                times[kind].append(dt)
                cpu[kind].append(CPU[0])
                engine[kind].append(_engine_seconds(ws))
                print(f"repeat {rep} {kind}: {dt:.1f} s wall, {CPU[0]:.1f} s CPU, {engine[kind][-1]:.1f} s engine",
                      flush=True)
                if kind == "batch2":
                    CPU[0] = 0.0
                    times["rerun"].append(_timed([gsffkit, "-q", "--workspace", str(ws), "batch", str(plan),
                                                  "--workers", "2"], env))
                    cpu["rerun"].append(CPU[0])
                    print(f"repeat {rep} rerun: {times['rerun'][-1]:.2f} s, {CPU[0]:.2f} s CPU", flush=True)
                shutil.rmtree(ws, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    med = {k: statistics.median(v) for k, v in times.items() if v}
    emed = {k: statistics.median(v) for k, v in engine.items() if v}
    cmed = {k: statistics.median(v) for k, v in cpu.items() if v}
    overhead = (med["batch1"] - med["hand_py"]) / n_jobs
    lines = [
        "# Batch layer: overhead per job and 2 workers against 1",
        "",
        f"Command: `python -m benchmarks.batch --repeats {args.repeats} --frames {args.frames} --size {args.size}"
        + (f" --cli-repeats {args.cli_repeats}" if args.cli_repeats is not None else "") + "`",
        "",
        f"Machine: {machine} (at the start); 1-min load {os.getloadavg()[0]:.1f} at the end"
        + (" (other processes shared the cores: compare within this run only)"
           if max(load0, os.getloadavg()[0]) > (os.cpu_count() or 1) else ""),
        "",
        f"{n_jobs} jobs (synthetic room and office, {args.size}, {args.frames} frames, x priors gt / none; cpu preset "
        "with the tests' small overrides; ingest, run, eval, trajectory export), each measurement from an empty "
        f"workspace in fresh processes, one torch thread per job; medians of {args.repeats} interleaved repeats.",
        "",
        "| measurement | wall (s), median | each repeat (s) | CPU (s), median | engine time summed over runs (s), median |",
        "|---|---:|---|---:|---:|",
    ]
    names = {"hand_py": "by hand, one Python process (pipeline calls in a loop)",
             "hand_cli": "by hand, shell loop of gsffkit ingest / run / eval / export",
             "batch1": "gsffkit batch, 1 worker", "batch2": "gsffkit batch, 2 workers",
             "rerun": "gsffkit batch again on the finished plan (no work)"}
    for k, title in names.items():
        if k not in med:
            continue
        e = f"{emed[k]:.1f}" if k in emed else "-"
        lines.append(f"| {title} | {med[k]:.2f} | {', '.join(f'{x:.1f}' for x in times[k])} | {cmed[k]:.1f} | {e} |")
    lines += [
        "",
        f"- batch-layer overhead per job against the Python loop: {overhead:+.2f} s "
        f"({(med['batch1'] / med['hand_py'] - 1) * 100:+.1f} % of the by-hand wall time)",
        f"- in CPU time (less sensitive to other processes): {(cmed['batch1'] - cmed['hand_py']) / n_jobs:+.2f} s "
        "per job",
        *([f"- against the shell loop of CLI commands: {(med['batch1'] - med['hand_cli']) / n_jobs:+.2f} s per job"]
          if "hand_cli" in med else []),
        f"- speed-up of 2 workers over 1: {med['batch1'] / med['batch2']:.2f}x",
        f"- rerunning the finished plan: {med['rerun']:.2f} s",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)


if __name__ == "__main__":
    main()
