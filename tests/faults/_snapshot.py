"""The fault suite's checks: a workspace snapshot (file names + sha256) and the one-line error.

``snapshot(root)`` maps every path under ``root`` to the sha256 of its content (folders to
"<dir>"); a command that is refused must leave it equal. ``one_line_error`` checks what the
CLI printed: exactly one non-empty stderr line, ``error: ...``, no traceback, naming what it
must name (a file, a frame, a parameter).
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

# the CLI as a separate process (SIGKILL, ulimit, concurrent writers); SIGXFSZ is ignored by
# the Python interpreter itself, so a write past `ulimit -f` raises OSError(EFBIG) there
CLI = [sys.executable, "-c", "from gsffkit.cli.main import main; main()"]
REPO = Path(__file__).resolve().parents[2]

NUM_FRAMES = 6
STORE_OPTS = {"width": 64, "height": 48, "num_frames": NUM_FRAMES}
# the tiny run of tests/test_damaged_checkpoint.py (the cpu preset's algorithm, few iterations)
TINY = ("mapping.rho_pc=0.25", "mapping.iterations=5", "mapping.first_iterations=20", "features.iterations=3",
        "keyframes.max_interval=2")
RUN_ARGS = ("run", "--preset", "cpu", "--priors", "gt", "--no-eval", *[a for o in TINY for a in ("--set", o)])


def snapshot(root: Path) -> dict[str, str]:
    root = Path(root)
    out: dict[str, str] = {}
    if not root.exists():
        return out
    for dirpath, dirnames, filenames in os.walk(root):
        for d in dirnames:
            out[str(Path(dirpath, d).relative_to(root)) + "/"] = "<dir>"
        for f in filenames:
            p = Path(dirpath, f)
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def assert_unchanged(before: dict[str, str], root: Path) -> None:
    after = snapshot(root)
    added = sorted(set(after) - set(before))
    removed = sorted(set(before) - set(after))
    changed = sorted(k for k in set(before) & set(after) if before[k] != after[k])
    assert not (added or removed or changed), f"workspace changed: added {added}, removed {removed}, changed {changed}"


def one_line_error(stderr: str, *names: str) -> str:
    """The single 'error: ...' line of ``stderr``; asserts no traceback and that it names each of ``names``."""
    assert "Traceback" not in stderr, stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line, got:\n{stderr}"
    line = lines[0]
    assert line.startswith("error: "), line
    for name in names:
        assert str(name) in line, f"{name!r} not in: {line}"
    return line


def cli_proc(ws: Path, *args: str, env: dict | None = None, preexec_fn=None, wrap: list[str] | None = None,
             **kw) -> subprocess.Popen:
    """Start ``gsffkit --workspace ws -q args`` as a process (stdout/stderr piped, text)."""
    cmd = (wrap or []) + CLI + ["--workspace", str(ws), "-q", *args]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            env={**os.environ, **(env or {})}, preexec_fn=preexec_fn, **kw)


def cli_run(ws: Path, *args: str, timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    p = cli_proc(ws, *args, **kw)
    out, err = p.communicate(timeout=timeout)
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


class LockHolder:
    """Another process that holds a workspace entry's write lock (gsffkit.locks) until stopped."""

    def __init__(self, entry: Path):
        code = ("import sys, time\nfrom gsffkit.locks import entry_lock\n"
                "with entry_lock(sys.argv[1], what='test'):\n    print('held', flush=True)\n    time.sleep(600)\n")
        self.proc = subprocess.Popen([sys.executable, "-c", code, str(entry)], stdout=subprocess.PIPE, text=True,
                                     cwd=REPO)
        assert self.proc.stdout.readline().strip() == "held"

    def __enter__(self) -> "LockHolder":
        return self

    def __exit__(self, *exc) -> None:
        self.proc.kill()
        self.proc.wait()


def kill_when(proc: subprocess.Popen, ready, delay: float, timeout: float = 300) -> bool:
    """SIGKILL ``proc`` ``delay`` seconds after ``ready()`` first holds; False when it ended first."""
    t0 = time.monotonic()
    while not ready():
        if proc.poll() is not None:
            return False
        assert time.monotonic() - t0 < timeout, "process never got ready"
        time.sleep(0.02)
    time.sleep(delay)
    if proc.poll() is not None:
        return False
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    return True
