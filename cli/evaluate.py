"""`gsffkit eval [RUN]`: metrics + report for a run (default: the last run)."""

from __future__ import annotations

from pathlib import Path

import click

from gsffkit.cli._common import CliContext, pass_ctx, progress


def _store_for(ctx: CliContext, info, store: Path | None):
    """The store to evaluate against: --store, else the one the run read, else the workspace's
    sequence of the same name."""
    from gsffkit.errors import WorkspaceError
    from gsffkit.io.store import SequenceStore

    if store is not None:
        return SequenceStore(store)
    p = Path(info.store_path) if info.store_path else None
    if p is not None and (p / "manifest.json").is_file():
        return SequenceStore(p)
    ws = ctx.ws()
    if "/" in info.sequence:
        ds, name = info.sequence.split("/", 1)
        cand = ws.sequence_dir(ds, name)
        if (cand / "manifest.json").is_file():
            return SequenceStore(cand)
    raise WorkspaceError(f"the run's sequence store is gone; pass --store (path={info.store_path})")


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
    from gsffkit.eval import evaluate_run
    from gsffkit.eval.report import metrics_table
    from gsffkit.runinfo import RunPaths, read_run_info

    ref = ctx.ws().resolve_run(run)
    info = read_run_info(ref.path)
    src = _store_for(ctx, info, store)
    with progress("eval", ctx.quiet) as cb:
        m = evaluate_run(ref.path, src, every=every, backend=backend,
                         device=None if device == "auto" else device, progress=cb)
    click.echo(f"{info.sequence} / {ref.run_id}")
    for name, value, proto in metrics_table(m):
        click.echo(f"  {name:<22} {value:<14} {proto}" if ctx.verbose else f"  {name:<22} {value}")
    paths = RunPaths(ref.path)
    click.echo(f"wrote {paths.metrics} and {paths.report / 'report.md'}")
