"""The compiled kernels of gsffkit, built once: the CPU renderer (``csrc/render_cpu.cpp``, used
by :mod:`gsffkit.engine.render.cpu_backend`) and the gn tracker's two inner loops
(``csrc/gn_track.cpp``, used by :mod:`gsffkit.engine.tracking.gn`) share one extension module,
so neither user reaches into the other.

The sources are compiled on first use with ``torch.utils.cpp_extension.load`` (ninja) into
``$TORCH_EXTENSIONS_DIR`` or ``~/.cache/gsffkit/torch_extensions`` and cached there; torch's
file baton in the build folder serialises concurrent builds across processes, a lock here
within the process; a hash of every csrc file (headers included) is passed as a define, so any
source change rebuilds. ``-mavx512f -mavx512vl -mavx512bw -mavx512dq`` (32 vector registers) or
``-mavx2 -mfma`` (8 lanes) are added only when ``/proc/cpuinfo`` lists them (or
``GSFFKIT_CPU_ISA=avx512|avx2|base`` picks a level the CPU supports), and the
build folder name includes the instruction set, so machines sharing a home folder never load a
library built for another CPU. If there is no compiler or the build fails, :func:`available`
returns ``(False, reason)`` and the dispatch falls back to the torch backend with one warning.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import sys
import threading
import time
from pathlib import Path

import torch

from gsffkit.locks import entry_lock

log = logging.getLogger(__name__)

_CSRC = Path(__file__).resolve().parent / "csrc"
_SOURCES = ("bind.cpp", "render_cpu.cpp", "gn_track.cpp")
_LOCK = threading.Lock()
_STATE: dict[str, object] = {}  # "module" or "error" once the build was tried


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


_ISA_FLAGS = {
    # 32 vector registers and mask registers (render_cpu.cpp's Masks), 16-lane groups.
    "avx512": ["-mavx512f", "-mavx512vl", "-mavx512bw", "-mavx512dq", "-mavx2", "-mfma"],
    "avx2": ["-mavx2", "-mfma"],
    "base": [],
}
_ISA_NEEDS = {"avx512": {"avx512f", "avx512vl", "avx512bw", "avx512dq", "avx2", "fma"},
              "avx2": {"avx2", "fma"}, "base": set()}


def _isa() -> tuple[str, list[str]]:
    """(tag, extra compiler flags): the best SIMD level this CPU supports, or the one named
    by ``GSFFKIT_CPU_ISA`` (avx512, avx2 or base; for a toolchain that mis-compiles a level,
    and for the tests of the portable code paths)."""
    flags = _cpu_flags()
    want = os.environ.get("GSFFKIT_CPU_ISA", "").strip().lower()
    if want:
        if want not in _ISA_FLAGS:
            raise RuntimeError(f"GSFFKIT_CPU_ISA={want!r}: expected one of {', '.join(_ISA_FLAGS)}")
        if not _ISA_NEEDS[want] <= flags:
            raise RuntimeError(f"GSFFKIT_CPU_ISA={want!r}: this CPU lacks "
                               f"{', '.join(sorted(_ISA_NEEDS[want] - flags))}")
        return want, _ISA_FLAGS[want]
    for tag in ("avx512", "avx2"):
        if _ISA_NEEDS[tag] <= flags:
            return tag, _ISA_FLAGS[tag]
    return "base", []


def _build_dir(name: str) -> Path:
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    base = Path(root) if root else Path.home() / ".cache" / "gsffkit" / "torch_extensions"
    tag = f"py{sys.version_info[0]}{sys.version_info[1]}_torch{torch.__version__}".replace("+", "_")
    path = base / tag / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def _module_name(tag: str) -> str:
    """The extension's module (and build folder) name for an instruction-set tag."""
    return f"gsffkit_native_{tag}"


def _source_hash() -> str:
    """Hash of every file in csrc/ (headers included).

    torch's JIT versioning hashes the listed sources and the flags but not included headers;
    passing this as a define makes any csrc change (a header too) trigger a rebuild.
    """
    h = hashlib.sha256()
    for path in sorted(_CSRC.iterdir()):
        if path.is_file() and path.suffix in (".cpp", ".h"):
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _build():
    """Compile (or load the cached build of) the extension; raises on any failure."""
    compiler = os.environ.get("CXX", "c++")
    if shutil.which(compiler) is None:
        raise RuntimeError(f"no C++ compiler found (looked for {compiler!r}; set CXX)")
    from torch.utils import cpp_extension

    tag, isa_flags = _isa()
    name = _module_name(tag)
    cflags = ["-O3", "-fopenmp", "-ffp-contract=off", "-fno-math-errno", "-Wno-psabi", *isa_flags,
              f"-DGSFF_SRC_HASH={_source_hash()}"]
    build_dir = _build_dir(name)
    build_dir.mkdir(parents=True, exist_ok=True)
    # torch marks a build in progress with a plain "lock" file and waits, without end, for it
    # to disappear; a build killed half-way leaves it behind and every later process hangs.
    # An OS lock of our own (released by the kernel when its holder dies) serialises gsffkit's
    # builders, so inside it a "lock" file can only be such a leftover.
    with entry_lock(build_dir, what="compiled extension build", wait=True):
        stale = build_dir / "lock"
        if stale.exists():
            log.warning("removing a stale build lock left by a killed process (path=%s)", stale)
            stale.unlink(missing_ok=True)
        return cpp_extension.load(
            name=name, sources=[str(_CSRC / s) for s in _SOURCES], extra_cflags=cflags,
            extra_ldflags=["-fopenmp"], extra_include_paths=[str(_CSRC)],
            build_directory=str(build_dir), verbose=False)


def build_info() -> dict[str, str]:
    """What the extension is (or would be) built as: instruction-set tag, module name, build
    folder (nothing is compiled by this call)."""
    tag, _ = _isa()
    name = _module_name(tag)
    return {"isa": tag, "module": name, "build_dir": str(_build_dir(name))}


def extension():
    """The compiled module (built on first call); raises RuntimeError with the cause if not."""
    with _LOCK:
        if not _STATE:
            t0 = time.perf_counter()
            try:
                _STATE["module"] = _build()
                log.debug("native extension ready in %.1f s", time.perf_counter() - t0)
            except Exception as exc:  # compiler missing, build error, load error
                msg = str(exc).strip().splitlines()
                _STATE["error"] = f"building the C++ extension failed: {msg[-1] if msg else exc!r}"
        if "error" in _STATE:
            raise RuntimeError(_STATE["error"])
        return _STATE["module"]


def reset_build_cache() -> None:
    """Forget the build result (tests; after installing a compiler)."""
    with _LOCK:
        _STATE.clear()


def loaded():
    """The module if it was built already, else None (builds nothing)."""
    return _STATE.get("module")


def available() -> tuple[bool, str]:
    """(True, "") when the extension builds and loads here, else (False, the reason)."""
    try:
        extension()
    except RuntimeError as exc:
        return False, str(exc)
    return True, ""
