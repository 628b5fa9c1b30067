"""Entry point: global options, logging set-up, and the one place errors become exit codes.

GsffError -> "error: <message>" on stderr, exit 2. An OSError from the file system (permission
denied, read-only file system, disk full or file-size limit, a path component that is a file,
an entry that already exists) -> "error: <what failed>: <reason> (path=...)", exit 2: the
writers stage everything in temp files and folders, so nothing half-written is left. Ctrl-C
-> exit 130. Anything else is a bug: traceback, exit 1. No heavy imports here, so ``gsffkit --help`` is instant.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import click

from gsffkit.cli._common import CliContext  # noqa: F401  (re-export for subcommands)

COMMANDS = {
    # name: (module, attribute)
    "ingest": ("gsffkit.cli.ingest", "ingest"),
    "info": ("gsffkit.cli.info", "info"),
    "check": ("gsffkit.cli.info", "check"),
    "priors": ("gsffkit.cli.priors", "priors"),
    "run": ("gsffkit.cli.run", "run"),
    "eval": ("gsffkit.cli.evaluate", "evaluate"),
    "export": ("gsffkit.cli.export", "export"),
    "batch": ("gsffkit.cli.batch", "batch"),
    "query": ("gsffkit.cli.query", "query"),
}


class GsffGroup(click.Group):
    """Lazy subcommands + error mapping in one place."""

    def list_commands(self, ctx):
        return sorted(COMMANDS)

    def get_command(self, ctx, name):
        import importlib

        if name not in COMMANDS:
            return None
        mod, attr = COMMANDS[name]
        return getattr(importlib.import_module(mod), attr)

    def invoke(self, ctx):
        from gsffkit.errors import GsffError

        try:
            return super().invoke(ctx)
        except GsffError as exc:
            logging.getLogger("gsffkit").debug("error", exc_info=True)
            click.echo(f"error: {exc}", err=True)
            ctx.exit(exc.exit_code)
        except OSError as exc:
            if exc.errno is None:  # not from the OS: a bug
                raise
            logging.getLogger("gsffkit").debug("error", exc_info=True)
            click.echo(f"error: {os_error_message(exc)}", err=True)
            ctx.exit(2)
        except KeyboardInterrupt:
            click.echo("interrupted; nothing half-written was kept", err=True)
            ctx.exit(130)


_OS_REASONS = {
    "EACCES": "permission denied", "EPERM": "operation not permitted", "EROFS": "read-only file system",
    "ENOSPC": "no space left on device", "EDQUOT": "disk quota exceeded",
    "EFBIG": "file too large (the file-size limit, ulimit -f, or the file system's)",
    "ENOTDIR": "a part of the path is a file, not a folder", "EEXIST": "it already exists",
    "EISDIR": "it is a folder, not a file", "ENOENT": "no such file or folder", "ENAMETOOLONG": "name too long",
    "EMFILE": "too many open files", "EIO": "input/output error",
}


def os_error_message(exc: OSError) -> str:
    """One line for an OSError: the reason in words and the path(s) it names."""
    import errno
    import os

    code = errno.errorcode.get(exc.errno or 0, "")
    reason = _OS_REASONS.get(code) or (exc.strerror or os.strerror(exc.errno or 0)).lower()
    paths = [str(p) for p in (exc.filename, exc.filename2) if p is not None]
    where = f" (path={', '.join(paths)})" if paths else ""
    return f"cannot access the file system: {reason} [{code or exc.errno}]{where}"


@click.group(cls=GsffGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", count=True, help="More log output (-vv for debug).")
@click.option("-q", "--quiet", is_flag=True, help="Only errors and final results.")
@click.option("--workspace", type=click.Path(path_type=Path), envvar="GSFFKIT_HOME", default="./gsff-work",
              show_default=True, help="Workspace root (env GSFFKIT_HOME).")
@click.option("--data-root", type=click.Path(path_type=Path), envvar="GSFFKIT_DATA", default="./data",
              show_default=True, help="Where dataset names like tum/fr1_desk are looked up (env GSFFKIT_DATA).")
@click.version_option(package_name="gsffkit", prog_name="gsffkit")
@click.pass_context
def cli(ctx, verbose: int, quiet: bool, workspace: Path, data_root: Path):
    """gsffkit: semantic Gaussian-Splatting RGB-D SLAM, headless, on CPU or CUDA.

    \b
    gsffkit ingest synthetic/room       # dataset -> sequence store
    gsffkit run --priors gt             # SLAM -> trajectory + semantic Gaussian map
    gsffkit export --format ply-semantic
    """
    level = logging.WARNING if quiet else [logging.WARNING, logging.INFO, logging.DEBUG][min(verbose, 2)]
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("gsffkit")
    root.handlers = [h for h in root.handlers if isinstance(h, logging.NullHandler)] + [handler]
    root.setLevel(level)
    ctx.obj = CliContext(workspace=workspace, data_root=data_root, verbose=verbose, quiet=quiet)


def main() -> None:  # pragma: no cover - console script shim
    cli(prog_name="gsffkit")
