"""``gsffkit priors``: build (or find) a cached prior store for a sequence."""

from __future__ import annotations

import click

from gsffkit.cli._common import echo, pass_ctx, progress


@click.command("priors")
@click.argument("sequence", required=False)
@click.option("--priors", "kind", default="auto", show_default=True, metavar="KIND",
              help="gt | noisy | sparse | text | oracle-text | features (auto: gt when the sequence has labels).")
@click.option("-o", "--option", "options", multiple=True, metavar="KEY=VALUE",
              help="Provider option, e.g. -o ratio=0.3, -o every=10, -o vocab=nyu40, -o detector=PATH (repeatable).")
@click.option("--resume", is_flag=True, help="Continue a half-built cache (frames already written are kept).")
@click.option("--overwrite", is_flag=True, help="Rebuild the cache even when it is complete.")
@pass_ctx
def priors(ctx, sequence, kind, options, resume, overwrite):
    """Precompute 2D priors for SEQUENCE (default: the last ingested) into the workspace's
    prior cache; runs with the same --priors and options read it."""
    from gsffkit import pipeline

    with progress("priors", quiet=ctx.quiet) as cb:
        res = pipeline.priors(sequence, kind=kind, options=tuple(options), workspace=ctx.ws(), resume=resume,
                              overwrite=overwrite, progress=cb)
    if res.cached:
        echo(f"priors {res.kind}: cached, {res.frames_total} prior frames ({res.cache})")
    else:
        echo(f"priors {res.kind}: {res.frames_computed} frames computed in {res.seconds:.1f} s, "
             f"{res.frames_total} prior frames ({res.cache})")
