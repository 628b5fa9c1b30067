"""``gsffkit run``: SLAM on an ingested sequence -> a run folder (trajectory, map, metrics)."""

from __future__ import annotations

import click

from gsffkit.cli._common import echo, pass_ctx, progress


@click.command("run")
@click.argument("sequence", required=False)
@click.option("--priors", default="auto", show_default=True, metavar="KIND|CACHE",
              help="Semantic supervision: auto (gt when the sequence has labels, else none), gt, noisy, sparse, "
                   "text, oracle-text, features, none, or a prior cache folder; read from the prior cache, "
                   "built first when missing.")
@click.option("-o", "--prior-option", "prior_options", multiple=True, metavar="KEY=VALUE",
              help="Prior provider option, as for gsffkit priors (repeatable).")
@click.option("--preset", type=click.Choice(["paper", "speedup", "cpu"]), default=None,
              help="Engine preset [default: cpu on CPU, paper on CUDA].")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a config value, e.g. --set mapping.iterations=50 (repeatable).")
@click.option("--frames", default=None, metavar="A:B[:STRIDE]", help="Frame range over the stored frames.")
@click.option("--resolution", default=None, metavar="WxH", help="Resize frames, e.g. 320x240.")
@click.option("--downscale", type=float, default=None, help="Divide width and height by this factor.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--run-id", default=None, help="Run folder name [default: <preset>-<priors>-<time>].")
@click.option("--resume", is_flag=True, help="Continue an interrupted run (the newest, or --run-id).")
@click.option("--overwrite", is_flag=True, help="Replace an existing run with the same id.")
@click.option("--no-eval", is_flag=True, help="Skip the evaluation after the run.")
@pass_ctx
def run(ctx, sequence, priors, prior_options, preset, overrides, frames, resolution, downscale, device, run_id, resume,
        overwrite, no_eval):
    """Run the SLAM engine on SEQUENCE (default: the last ingested sequence)."""
    from gsffkit import pipeline
    from gsffkit.frames import parse_resolution
    from gsffkit.runinfo import RunOptions

    opts = RunOptions(priors=priors, prior_options=tuple(prior_options), preset=preset, overrides=tuple(overrides), frames=frames,
                      resolution=parse_resolution(resolution) if resolution else None, downscale=downscale,
                      device=device, run_id=run_id, resume=resume, overwrite=overwrite, evaluate=not no_eval)
    with progress("run", quiet=ctx.quiet) as cb:
        out = pipeline.run(sequence, workspace=ctx.ws(), options=opts, progress=cb)
    info = out.info
    echo(f"run {out.run_dir.name}: {len(info.frame_indices)} frames, {len(info.keyframe_indices)} keyframes, "
         f"{info.num_gaussians} Gaussians, {info.timings_s.get('total', 0.0):.1f} s ({info.fps:.2f} fps), "
         f"peak memory {info.peak_memory_mb:.0f} MB")
    echo(f"priors: {info.priors}" + (" (auto: the sequence " + ("has labels)" if info.priors == "gt" else
                                                               "has no labels)") if priors == "auto" else ""))
    q = info.extra.get("tracking_quality") or {}
    if q.get("degraded_frames"):
        echo(f"tracking: {q['degraded_frames']} of {q['frames']} frames degraded (first at frame "
             f"{q['first_degraded_index']}); run.json tracking_quality lists them")
    closures = info.extra.get("loop_closures") or []
    if closures:
        echo(f"loops: {len(closures)} closed (run.json loop_closures lists them)")
    for line in _metric_lines(out.metrics):
        echo(line)
    echo(f"written to {out.run_dir}")


def _metric_lines(metrics) -> list[str]:
    """One short line of headline metrics (each with its protocol in metrics.json)."""
    if metrics is None:
        return []
    parts = []
    ate = getattr(metrics, "ate_rmse_cm", None)
    if ate is not None:
        parts.append(f"ATE RMSE {ate:.2f} cm (SE(3) Umeyama, all frames)")
    render = getattr(metrics, "render", None)
    if render is not None:
        parts.append(f"PSNR {render.psnr_db:.2f} dB, depth L1 {render.depth_l1_cm:.2f} cm (every 5th frame)")
    sem = getattr(metrics, "semantic", None)
    if sem is not None:
        parts.append(f"mIoU {100 * sem.miou:.1f}%, acc {100 * sem.pixel_accuracy:.1f}%")
    return ["metrics: " + "; ".join(parts)] if parts else []
