"""`gsffkit export [RUN] --format F [--out PATH] [--overwrite]`."""

from __future__ import annotations

from pathlib import Path

import click

from gsffkit.cli._common import CliContext, pass_ctx


@click.command()
@click.argument("run", required=False)
@click.option("--format", "fmt", default=None, metavar="FORMAT",
              help="ply | ply-semantic | trajectory-tum | trajectory-kitti (--list shows all).")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Output file (default: the run's exports/ folder).")
@click.option("--overwrite", is_flag=True, help="Replace existing output files.")
@click.option("--list", "list_formats", is_flag=True, help="List the export formats and exit.")
@pass_ctx
def export(ctx: CliContext, run: str | None, fmt: str | None, out: Path | None, overwrite: bool,
           list_formats: bool):
    """Export RUN (default: the last run) to FORMAT."""
    from gsffkit import pipeline
    from gsffkit.errors import ExportError

    if list_formats:
        for name, line in pipeline.export_formats().items():
            click.echo(f"{name:<18} {line}")
        return
    if not fmt:
        raise ExportError(f"--format is required; available: {', '.join(pipeline.export_formats())} (param=--format)")
    for p in pipeline.export(fmt, run, workspace=ctx.ws(), out=out, overwrite=overwrite):
        click.echo(f"wrote {p} ({p.stat().st_size / 1e6:.2f} MB)")
