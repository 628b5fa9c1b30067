"""The CLI starts without importing torch or open3d (it must be instant), and every command
is registered."""

from __future__ import annotations

import subprocess
import sys

from click.testing import CliRunner

from gsffkit.cli.main import COMMANDS, cli


def test_help_does_not_import_torch():
    code = ("import sys\nfrom click.testing import CliRunner\nfrom gsffkit.cli.main import cli\n"
            "r = CliRunner().invoke(cli, ['--help'])\nassert r.exit_code == 0, r.output\n"
            "heavy = [m for m in ('torch', 'open3d', 'cv2') if m in sys.modules]\nprint(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"--help imported {out.stdout.strip()}"


def test_every_command_loads_and_has_help():
    runner = CliRunner()
    for name in COMMANDS:
        r = runner.invoke(cli, [name, "--help"])
        assert r.exit_code == 0, (name, r.output)


def test_import_gsffkit_is_light():
    out = subprocess.run([sys.executable, "-c", "import sys, gsffkit; print('torch' in sys.modules)"],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
