"""`gsffkit ingest`: dataset folder (or synthetic scene) -> canonical sequence store."""

from __future__ import annotations

import click

from gsffkit.cli._common import CliContext, pass_ctx, progress


def _parse_options(items: tuple[str, ...]) -> dict:
    from gsffkit.config import parse_value
    from gsffkit.errors import ConfigError

    out = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"reader option '{item}' must look like key=value (param=--option)")
        k, v = item.split("=", 1)
        out[k.strip()] = parse_value(v)
    return out


@click.command()
@click.argument("dataset")
@click.option("--format", "fmt", default="auto", show_default=True,
              help="Reader: auto, tum, replica, replica-semantic, scannet, 7scenes, folder, rosbag1, ros2.")
@click.option("--name", default=None, help="Store name (default: from the dataset).")
@click.option("-o", "--option", "options", multiple=True, metavar="KEY=VALUE",
              help="Reader option, e.g. -o depth_scale=1000 -o undistort=none -o assoc=tum20ms (repeatable).")
@click.option("--fx", type=float, default=None, help="Intrinsics override (own-camera folders).")
@click.option("--fy", type=float, default=None)
@click.option("--cx", type=float, default=None)
@click.option("--cy", type=float, default=None)
@click.option("--depth-scale", type=float, default=None, help="Depth units per metre (e.g. 1000 for mm).")
@click.option("--overwrite", is_flag=True, help="Replace an existing store.")
@click.option("--set", "store_overrides", multiple=True, metavar="store.KEY=VALUE",
              help="Store encoding, e.g. --set store.color=raw (decoder-independent colour) or "
                   "--set store.zstd_level=3 (repeatable).")
@pass_ctx
def ingest(ctx: CliContext, dataset: str, fmt: str, name, options, fx, fy, cx, cy, depth_scale, overwrite,
           store_overrides):
    """Ingest DATASET (tum/fr1_desk, replica/room0, scannet/scene0000_00, 7scenes/redkitchen,
    synthetic/room, or a path) into the workspace's sequence store."""
    from gsffkit import pipeline

    opts = _parse_options(options)
    for key, val in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy), ("depth_scale", depth_scale)):
        if val is not None:
            opts[key] = val
    # a long path as the bar's label would push the frame counts off an 80-column terminal
    label = dataset if len(dataset) <= 32 else "..." + dataset[-29:]
    with progress(f"ingest {label}", ctx.quiet) as cb:
        res = pipeline.ingest(dataset, workspace=ctx.ws(), data_root=ctx.data_root, fmt=fmt, name=name,
                              options=opts, overwrite=overwrite, progress=cb, store_overrides=store_overrides)
    info = res.info
    click.echo(f"{res.sequence.key}: {info.num_frames} frames {info.intrinsics.width}x{info.intrinsics.height}"
               f"{' +pose' if info.has_pose else ''}{' +labels' if info.has_labels else ''}"
               f"  ({res.frames_per_second:.1f} frames/s) -> {res.sequence.path}")
