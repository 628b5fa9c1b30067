"""One line naming the machine a benchmark ran on: CPU model, the instruction set the compiled
kernels were built for (which decides their speed), cores and the load average."""

from __future__ import annotations

import os
import platform


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe() -> str:
    """e.g. ``AMD EPYC, kernels built for avx2, 2 cores, x86_64, load 0.3``."""
    from gsffkit.engine import native

    try:
        isa = native.build_info()["isa"]
    except RuntimeError as exc:  # GSFFKIT_CPU_ISA names a level this CPU lacks
        isa = f"? ({exc})"
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (f"{cpu_model()}, kernels built for {isa}, {os.cpu_count()} cores, {platform.machine()}, "
            f"1-min load {load:.1f}")
