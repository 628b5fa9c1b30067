"""`gsffkit eval [RUN]`: metrics + report for a run (default: the last run)."""

from __future__ import annotations

from pathlib import Path

import click

from gsffkit.cli._common import CliContext, pass_ctx, progress


@click.command()
@click.argument("run", required=False)
@click.option("--store", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Sequence store with the ground truth (default: the one the run read).")
@click.option("--every", type=click.IntRange(min=1), default=5, show_default=True,
              help="Render metrics on every N-th processed frame.")
@click.option("--backend", type=click.Choice(["auto", "torch", "cpu", "gsplat"]), default=None,
              help="Renderer backend for the render metrics (default: the run's).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@pass_ctx
def evaluate(ctx: CliContext, run: str | None, store: Path | None, every: int, backend: str | None, device: str):
    """Evaluate RUN (a run id, dataset/name/run-id or a run folder; default: the last run):
    ATE, RPE, PSNR/SSIM/depth L1, mIoU; writes metrics.json and report/."""
    from gsffkit import pipeline
    from gsffkit.eval.report import metrics_table
    from gsffkit.runinfo import RunPaths

    with progress("eval", ctx.quiet) as cb:
        m = pipeline.evaluate(run, workspace=ctx.ws(), store=store, every=every, backend=backend, device=device,
                              progress=cb)
    paths = RunPaths(Path(m.run_dir))
    click.echo(f"{m.sequence} / {paths.root.name}")
    for name, value, proto in metrics_table(m):
        click.echo(f"  {name:<22} {value:<14} {proto}" if ctx.verbose else f"  {name:<22} {value}")
    click.echo(f"wrote {paths.metrics} and {paths.report / 'report.md'}")
