"""Shared CLI pieces: context object, progress rendering fed by library Progress events."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import click


@dataclass
class CliContext:
    workspace: Path
    data_root: Path
    verbose: int
    quiet: bool

    def ws(self):
        from gsffkit.workspace import Workspace

        return Workspace(self.workspace)


pass_ctx = click.make_pass_decorator(CliContext)


@contextlib.contextmanager
def progress(description: str, quiet: bool = False) -> Iterator:
    """Yield a callback for gsffkit.log.Progress events that drives a rich progress bar."""
    if quiet:
        yield None
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
                  transient=False, console=_console()) as bar:
        task = bar.add_task(description, total=None, info="")

        def callback(ev) -> None:
            info = "  ".join(f"{k}={_fmt(v)}" for k, v in ev.info.items())
            bar.update(task, completed=ev.done, total=ev.total, info=info)

        yield callback


def _fmt(v) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def _console():
    from rich.console import Console

    return Console(stderr=True)


def echo(msg: str) -> None:
    click.echo(msg)
