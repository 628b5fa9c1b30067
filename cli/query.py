"""`gsffkit query [RUN] TEXT [TEXT ...]`: which Gaussians of a run's map a text names."""

from __future__ import annotations

from pathlib import Path

import click

from gsffkit.cli._common import CliContext, pass_ctx


def _frames(value: str | None) -> tuple[int, ...]:
    from gsffkit.errors import ConfigError

    if not value:
        return ()
    try:
        return tuple(int(v) for v in value.replace(" ", "").split(",") if v)
    except ValueError:
        raise ConfigError(f"--frames takes comma-separated frame indices, got '{value}' (param=--frames)") from None


@click.command()
@click.argument("args", nargs=-1, metavar="[RUN] TEXT...")
@click.option("--run", "run", default=None, help="Run to query (default: RUN when the first argument names one, "
                                                 "else the last run).")
@click.option("--frames", default=None, metavar="I,J,...", help="Processed frame indices to write relevancy images for.")
@click.option("--threshold", type=click.FloatRange(0.0, 1.0), default=None,
              help="Relevancy a Gaussian needs to match (feature-prior runs; default 0.6).")
@click.option("--keep-only", is_flag=True, help="PLY with only the matching Gaussians (default: all, matching ones "
                                                 "highlighted).")
@click.option("--encoder", default=None, help="Text encoder (a local model folder; default: the bundled MiniLM).")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Output folder (default: the run's queries/ folder); one sub-folder per query.")
@click.option("--overwrite", is_flag=True, help="Replace existing query outputs.")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@pass_ctx
def query(ctx: CliContext, args: tuple[str, ...], run: str | None, frames: str | None, threshold: float | None,
          keep_only: bool, encoder: str | None, out: Path | None, overwrite: bool, device: str):
    """Find the Gaussians that TEXT names in RUN (a run id, dataset/name/run-id or a run
    folder; default: the last run): e.g. gsffkit query "chair" "red sofa". Writes per query a
    PLY, result.json (count, 3D box, centroid, similarity) and relevancy images (--frames)."""
    from gsffkit import pipeline
    from gsffkit.errors import WorkspaceError

    texts = list(args)
    ws = ctx.ws()
    if run is None and len(texts) >= 2:
        try:
            ws.resolve_run(texts[0])
            run, texts = texts[0], texts[1:]
        except WorkspaceError:
            pass
    res = pipeline.query(texts, run, workspace=ws, out=out, frames=_frames(frames), threshold=threshold,
                         keep_only=keep_only, overwrite=overwrite, encoder=encoder, device=device)
    for m in res.results:
        what = (f"class '{m.matched_class}' (similarity {m.similarity:.3f})" if m.mode == "labels"
                else f"relevancy >= {m.threshold:g}" + (f", similarity {m.similarity:.3f}" if m.similarity is not None
                                                       else ""))
        where = (f"centroid ({', '.join(f'{v:.2f}' for v in m.centroid)}) m" if m.centroid is not None else "no match")
        click.echo(f"{m.query!r}: {m.count} of {m.total} Gaussians, {what}; {where}")
        click.echo(f"  wrote {m.folder}")
