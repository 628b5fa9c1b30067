"""``gsffkit batch PLAN``: many sequences x option sets, resumable, on local processes or Ray."""

from __future__ import annotations

from pathlib import Path

import click

from gsffkit.cli._common import CliContext, echo, pass_ctx, progress


@click.command("batch")
@click.argument("plan", required=False, type=click.Path(path_type=Path, dir_okay=False))
@click.option("--sequences", "sequences", multiple=True, metavar="SPEC",
              help="Instead of a PLAN: sequences to run (dataset names, globs like 'replica/*', paths; repeatable).")
@click.option("--preset", "presets", multiple=True, type=click.Choice(["paper", "speedup", "cpu"]),
              help="With --sequences: engine preset(s) (repeatable: one job per value).")
@click.option("--priors", "priors", multiple=True, metavar="NAME",
              help="With --sequences: prior provider(s), e.g. gt, none (repeatable).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="With --sequences: --set of every run.")
@click.option("--frames", default=None, metavar="A:B[:STRIDE]", help="With --sequences: frame range of every run.")
@click.option("--resolution", default=None, metavar="WxH", help="With --sequences: resize frames of every run.")
@click.option("--export", "exports", multiple=True, metavar="FORMAT", help="With --sequences: export formats.")
@click.option("--no-eval", is_flag=True, help="With --sequences: skip the evaluation of each run.")
@click.option("--name", default=None, help="With --sequences: the batch's name [default: a hash of the arguments].")
@click.option("--backend", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="local: a process pool on this machine; ray: Ray tasks (pip install 'gsffkit[ray]').")
@click.option("--address", default=None, metavar="auto|HOST:PORT",
              help="Ray cluster to join (default: a local Ray instance).")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Local worker processes [default: cores / threads per job].")
@click.option("--threads", type=click.IntRange(min=1), default=None,
              help="Torch threads per job [default: the plan's, else 1].")
@click.option("--status", "status", is_flag=True, help="Print the results table of this batch as it stands, run nothing.")
@pass_ctx
def batch(ctx: CliContext, plan, sequences, presets, priors, overrides, frames, resolution, exports, no_eval, name,
          backend, address, workers, threads, status):
    """Run PLAN (a TOML file: sequences, a grid of run options, evals and exports) as one job per
    (sequence, option set): ingest if missing, run (resuming a partial run, skipping a finished
    one), eval, export. The workspace must be on storage every worker sees.

    \b
    gsffkit batch plan.toml
    gsffkit batch --sequences 'replica/*' --preset paper --priors gt
    gsffkit batch plan.toml --backend ray --address auto
    gsffkit batch plan.toml --status
    """
    import dataclasses

    from gsffkit.batch import batch_status, read_plan, run_batch, simple_plan
    from gsffkit.errors import ConfigError

    if plan is not None and sequences:
        raise ConfigError("give a PLAN file or --sequences, not both (param=--sequences)")
    if plan is not None:
        extra = [f for f, v in (("--preset", presets), ("--priors", priors), ("--set", overrides), ("--frames", frames),
                                ("--resolution", resolution), ("--export", exports), ("--no-eval", no_eval),
                                ("--name", name)) if v]
        if extra:
            raise ConfigError(f"{', '.join(extra)} go with --sequences; a PLAN sets them itself (param={extra[0]})")
        the_plan = read_plan(plan)
    else:
        the_plan = simple_plan(list(sequences), presets=list(presets), priors=list(priors), overrides=list(overrides),
                               frames=frames, resolution=resolution, exports=list(exports), evaluate=not no_eval,
                               name=name)
    if status:
        st = batch_status(the_plan.name, ctx.ws())
        _print_table(st.rows)
        echo(f"batch {st.name}: " + ", ".join(f"{n} {s}" for s, n in sorted(st.counts.items())) + f"  ({st.folder})")
        return
    res = the_plan.resources
    res = dataclasses.replace(res, **{k: v for k, v in (("workers", workers), ("threads", threads)) if v})
    with progress(f"batch {the_plan.name}", quiet=ctx.quiet) as cb:
        out = run_batch(the_plan, workspace=ctx.ws(), data_root=ctx.data_root, backend=backend, address=address,
                        resources=res, progress=cb)
    if not ctx.quiet:
        _print_table(out.rows)
    ran = len(out.jobs) - out.skipped
    echo(f"batch {out.name}: {len(out.jobs)} jobs, {out.done} done ({out.skipped} already complete, {ran} run"
         f"{' on ' + out.backend if out.backend else ''}), {len(out.failed)} failed, {out.seconds:.1f} s")
    for rec in out.failed:
        echo(f"  failed {rec.sequence} {rec.label}: {rec.error} (log: {rec.log})")
    echo(f"results: {out.results.csv}, {out.results.markdown.name}, {out.results.html.name}")
    if out.failed:
        click.get_current_context().exit(1)


def _print_table(rows) -> None:
    from gsffkit.batch.table import render_text

    if rows:
        echo(render_text(rows))
