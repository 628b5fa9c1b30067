"""`gsffkit eval [RUN]`: metrics + report for a run (default: the last run);
`gsffkit eval A B ...`: the results table comparing evaluated runs."""

from __future__ import annotations

from pathlib import Path

import click

from gsffkit.cli._common import CliContext, pass_ctx, progress

_EVAL_ONLY = ("store", "every", "backend", "device", "lpips_weights")
_COMPARE_ONLY = ("out", "name", "overwrite")


@click.command()
@click.argument("runs", nargs=-1, metavar="[RUN]...")
@click.option("--store", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Sequence store with the ground truth (default: the one the run read).")
@click.option("--every", type=click.IntRange(min=1), default=5, show_default=True,
              help="Render metrics on every N-th processed frame.")
@click.option("--backend", type=click.Choice(["auto", "torch", "cpu", "gsplat"]), default=None,
              help="Renderer backend for the render metrics (default: the run's).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--lpips-weights", type=click.Path(path_type=Path), default=None,
              help="Local LPIPS weights file (env GSFFKIT_LPIPS_WEIGHTS); without it LPIPS is 'not computed'.")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Several runs: folder for the table (default: <workspace>/comparisons/<name>/).")
@click.option("--name", default=None, help="Several runs: the comparison's folder name (default: A-vs-B...).")
@click.option("--overwrite", is_flag=True, help="Several runs: replace an existing comparison folder.")
@pass_ctx
def evaluate(ctx: CliContext, runs: tuple[str, ...], store: Path | None, every: int, backend: str | None,
             device: str, lpips_weights: Path | None, out: Path | None, name: str | None, overwrite: bool):
    """Evaluate RUN (a run id, dataset/name/run-id or a run folder; default: the last run):
    ATE, RPE, rotation scale, PSNR/SSIM/depth L1, mIoU; writes metrics.json and report/ (report.md, report.json,
    index.html).

    With several RUNs, compares them instead: one row per run (ATE, PSNR, SSIM, depth L1, mIoU,
    Acc, fps) from each run's metrics.json, written as table.md, table.csv and table.html to
    <workspace>/comparisons/<name>/ or --out. Runs are not re-evaluated: evaluate each first.
    """
    from gsffkit.errors import ConfigError

    click_ctx = click.get_current_context()
    given = {p for p in _EVAL_ONLY + _COMPARE_ONLY
             if click_ctx.get_parameter_source(p) == click.core.ParameterSource.COMMANDLINE}
    if len(runs) >= 2:
        bad = sorted(given & set(_EVAL_ONLY))
        if bad:
            flag = "--" + bad[0].replace("_", "-")
            raise ConfigError(f"{flag} is for evaluating one run; comparing {len(runs)} runs reads their "
                              f"metrics.json (evaluate each run first) (param={flag})")
        _compare(ctx, runs, out, name, overwrite)
        return
    bad = sorted(given & set(_COMPARE_ONLY))
    if bad:
        raise ConfigError(f"--{bad[0]} is for comparing several runs: gsffkit eval A B ... (param=--{bad[0]})")
    from gsffkit import pipeline
    from gsffkit.eval.report import metrics_table
    from gsffkit.runinfo import RunPaths

    with progress("eval", ctx.quiet) as cb:
        m = pipeline.evaluate(runs[0] if runs else None, workspace=ctx.ws(), store=store, every=every,
                              backend=backend, device=device, progress=cb, lpips_weights=lpips_weights)
    paths = RunPaths(Path(m.run_dir))
    click.echo(f"{m.sequence} / {paths.root.name}")
    for row_name, value, proto in metrics_table(m):
        click.echo(f"  {row_name:<22} {value:<14} {proto}" if ctx.verbose else f"  {row_name:<22} {value}")
    click.echo(f"wrote {paths.metrics} and {paths.report / 'report.md'} (+ index.html)")


def _compare(ctx: CliContext, runs: tuple[str, ...], out: Path | None, name: str | None, overwrite: bool) -> None:
    from gsffkit import pipeline
    from gsffkit.eval.table import render_markdown

    c = pipeline.compare(list(runs), workspace=ctx.ws(), out=out, name=name, overwrite=overwrite)
    click.echo(render_markdown(c.rows).rstrip())
    click.echo(f"wrote {c.paths.markdown}, {c.paths.csv.name} and {c.paths.html.name}")
