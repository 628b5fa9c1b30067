"""The test suite's layout: shared builders live in tests/helpers, and nothing imports a test module.

A test module imported by another module runs its module-level code (skips, fixtures) in the
importer and ties the two together; tests and benchmarks share code through ``tests.helpers``
only. The check reads every Python file under tests/ and benchmarks/ (no import is executed).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _is_test_module(dotted: str) -> bool:
    return any(part.startswith("test_") for part in dotted.split("."))


def bad_imports(source: str, filename: str = "<string>") -> list[str]:
    """The imports in ``source`` that break the layout, as ``file:line: what``: a ``test_*``
    module (absolute, relative or through importlib), or a ``tests`` module outside
    ``tests.helpers``."""
    found = []

    def check(node: ast.AST, dotted: str, relative: bool = False) -> None:
        if _is_test_module(dotted):
            found.append(f"{filename}:{node.lineno}: imports test module {dotted}")
        elif not relative and (dotted == "tests" or dotted.startswith("tests.")) \
                and not (dotted == "tests.helpers" or dotted.startswith("tests.helpers.")):
            found.append(f"{filename}:{node.lineno}: imports {dotted}, not from tests.helpers")

    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                check(node, alias.name)
        elif isinstance(node, ast.ImportFrom):
            base, relative = node.module or "", node.level > 0
            if _is_test_module(base):
                check(node, base, relative)
                continue
            for alias in node.names:
                check(node, f"{base}.{alias.name}" if base else alias.name, relative)
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and getattr(node.func, "attr", getattr(node.func, "id", None)) in ("import_module", "__import__")):
            check(node, node.args[0].value)
    return found


def test_no_module_imports_a_test_module():
    files = sorted(p for d in ("tests", "benchmarks") for p in (ROOT / d).rglob("*.py"))
    assert len(files) > 20 and ROOT / "tests" / "conftest.py" in files
    bad = [b for p in files for b in bad_imports(p.read_text(), str(p.relative_to(ROOT)))]
    assert not bad, "\n".join(bad)


def test_checker_catches_bad_imports():
    good = ("import os\nfrom tests.helpers import fixtures as fx\nfrom tests.helpers.cli_runner import ok\n"
            "import tests.helpers.fakerun\nfrom . import helpers\nfrom .helpers.slam_config import tiny_config\n"
            "import importlib\nimportlib.import_module('tests.helpers.ros_bags')\n")
    assert bad_imports(good) == []
    for src in ("from tests.engine.test_tracking import corner_scene",
                "from tests.io import test_ros",
                "import tests.engine.test_slam as ts",
                "from .test_ingest import invoke",
                "from . import test_ingest",
                "def f():\n    from tests.cli.test_ingest import ok",
                "import importlib\nimportlib.import_module('tests.io.test_ros')",
                "from tests.engine import render_reference",  # a shared module left outside tests/helpers
                "from tests import fixtures"):
        found = bad_imports(src, "bad.py")
        assert len(found) == 1 and found[0].startswith("bad.py:"), (src, found)
    assert bad_imports("x = 1\n\nfrom tests.io.test_ros import write_bag\n", "b.py") == [
        "b.py:3: imports test module tests.io.test_ros"]
