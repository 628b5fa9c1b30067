"""`gsffkit export [RUN] --format F [--out PATH] [--overwrite]`."""

from __future__ import annotations

from pathlib import Path

import click

from gsffkit.cli._common import CliContext, pass_ctx


@click.command()
@click.argument("run", required=False)
@click.option("--format", "fmt", default=None, metavar="FORMAT",
              help="ply | ply-semantic | glb | gltf | splat | mesh | mesh-semantic | colmap | exr | mcap | "
                   "trajectory-tum | trajectory-kitti (--list shows each with its coordinate frame).")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Output file (default: the run's exports/ folder).")
@click.option("--overwrite", is_flag=True, help="Replace existing output files.")
@click.option("-o", "--option", "options", multiple=True, metavar="KEY=VALUE",
              help="A format option, e.g. -o voxel_size=0.01 for mesh (see the format's docs).")
@click.option("--list", "list_formats", is_flag=True, help="List the export formats and exit.")
@pass_ctx
def export(ctx: CliContext, run: str | None, fmt: str | None, out: Path | None, overwrite: bool,
           options: tuple[str, ...], list_formats: bool):
    """Export RUN (default: the last run) to FORMAT."""
    from gsffkit import pipeline
    from gsffkit.errors import ExportError

    if list_formats:
        for name, line in pipeline.export_formats().items():
            click.echo(f"{name:<18} {line}")
        return
    if not fmt:
        raise ExportError(f"--format is required; available: {', '.join(pipeline.export_formats())} (param=--format)")
    for p in pipeline.export(fmt, run, workspace=ctx.ws(), out=out, overwrite=overwrite, options=options):
        click.echo(f"wrote {p} ({p.stat().st_size / 1e6:.2f} MB)")
