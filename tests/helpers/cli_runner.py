"""Running the ``gsffkit`` CLI in-process with click's CliRunner (the CLI tests' helpers)."""

from __future__ import annotations

from pathlib import Path

from click.testing import CliRunner, Result

from gsffkit.cli.main import cli


def invoke(ws: Path, data_root: Path, *args: str, quiet: bool = True) -> Result:
    """Run ``gsffkit --workspace ws --data-root data_root [-q] args`` in-process."""
    pre = ["--workspace", str(ws), "--data-root", str(data_root)] + (["-q"] if quiet else [])
    return CliRunner().invoke(cli, [*pre, *args])


def ok(r: Result) -> Result:
    assert r.exit_code == 0, f"exit {r.exit_code}\nstdout: {r.stdout}\nstderr: {r.stderr}\n{r.exception!r}"
    return r


def opt_args(options: dict) -> list[str]:
    """A fixture's reader options as repeated ``-o key=value``."""
    return [a for k, v in options.items() for a in ("-o", f"{k}={v}")]
