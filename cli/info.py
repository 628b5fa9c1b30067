"""`gsffkit info` (what the workspace holds) and `gsffkit check` (verify a store)."""

from __future__ import annotations

import click

from gsffkit.cli._common import CliContext, pass_ctx, progress


@click.command()
@click.option("--system", "system", is_flag=True,
              help="Show what this installation can run (render backends, CUDA, optional modules) "
                   "instead; builds the compiled CPU renderer on first use.")
@pass_ctx
def info(ctx: CliContext, system: bool):
    """List sequences (and runs) in the workspace and what they hold."""
    from gsffkit import pipeline

    report = pipeline.info(ctx.ws(), system=system)
    if system:
        from gsffkit.system import format_report

        for line in format_report(report.system):
            click.echo(line)
        return

    seqs = report.sequences
    for folder in report.incomplete:
        click.echo(f"{folder.parent.name}/{folder.name}: incomplete store (no manifest.json); "
                   f"remove the folder to ingest it again ({folder})")
    for r in report.orphan_runs:
        click.echo(f"{r.sequence.key}: store gone; run {r.run_id} kept ({r.path})")
    if not seqs:
        if not report.incomplete and not report.orphan_runs:
            click.echo(f"no sequences in {ctx.workspace}; try: gsffkit ingest synthetic/room")
        return
    for s in seqs:
        m = s.manifest.get("info", s.manifest)
        intr = m.get("intrinsics", {})
        flags = [k for k, v in (("pose", m.get("has_pose")), ("labels", m.get("has_labels"))) if v]
        extra = f", {m.get('num_classes')} classes" if m.get("has_labels") else ""
        bad = f", {m.get('num_invalid_poses')} invalid poses" if m.get("num_invalid_poses") else ""
        dropped = f", {len(m.get('dropped', []))} dropped" if m.get("dropped") else ""
        click.echo(f"{s.sequence.key}: {m.get('num_frames')} frames {intr.get('width')}x{intr.get('height')} "
                   f"[{'+'.join(['rgbd', *flags])}{extra}{bad}{dropped}] {s.size_bytes / 1e6:.1f} MB")
        for r in s.runs:
            click.echo(f"    run {r.run_id}")
        for c in s.caches:
            click.echo(f"    priors {c.path.name}: {c.frames} prior frames, {c.output}, {c.size_bytes / 1e6:.1f} MB")


@click.command()
@click.argument("sequence", required=False)
@pass_ctx
def check(ctx: CliContext, sequence: str | None):
    """Re-read a sequence store and verify every message decodes and counts match the manifest."""
    from gsffkit import pipeline

    with progress("check", ctx.quiet) as cb:
        outcome = pipeline.check(sequence, workspace=ctx.ws(), progress=cb)
    ref, result = outcome.sequence, outcome.result
    bad_caches = [c for c in outcome.priors if not c.ok]
    for c in outcome.priors:
        if c.ok:
            click.echo(f"{ref.key}: priors {c.path.name} ok, {c.frames} prior frames")
        for problem in c.problems:
            click.echo(f"{ref.key}: priors {c.path.name}: {problem}", err=True)
    if result.ok and not bad_caches:
        click.echo(f"{ref.key}: ok, {result.frames} frames")
        return
    for problem in result.problems:
        click.echo(f"{ref.key}: {problem}", err=True)
    raise click.exceptions.Exit(2)
