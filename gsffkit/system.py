"""What this installation can run: torch, devices, render backends, optional modules.

:func:`system_report` answers the questions behind most "why is it slow / why does it fail"
reports: is the compiled CPU renderer built (and for which instruction set, or why not), is
CUDA visible, can gsplat be imported, which backend ``auto`` picks per device, and which
optional extras are installed. ``gsffkit info --system`` prints it.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import platform
import sys
from dataclasses import dataclass

# import names of the optional extras (pyproject.toml) and of the heavier dependencies
OPTIONAL_MODULES = ("open3d", "cv2", "mcap", "rosbags", "evo", "pytorch_msssim", "plyfile", "trimesh",
                    "pygltflib", "gsplat")


@dataclass(frozen=True)
class BackendStatus:
    """One render backend on one device type."""

    name: str
    device: str
    available: bool
    reason: str  # why not, when not available
    detail: str = ""  # e.g. the cpu extension's instruction set and build folder


@dataclass(frozen=True)
class ModuleStatus:
    name: str
    version: str | None  # None: not installed


@dataclass(frozen=True)
class SystemReport:
    python: str
    platform: str
    torch: str
    threads: int
    cuda: str  # device name, or why CUDA is not usable
    backends: tuple[BackendStatus, ...]
    auto: dict[str, str]  # device type -> the backend ``auto`` picks there
    modules: tuple[ModuleStatus, ...]


def _version(import_name: str, dists: dict[str, list[str]]) -> str | None:
    """The installed version of the distribution providing ``import_name`` (None: missing);
    found through the distributions' metadata, without importing the module."""
    if importlib.util.find_spec(import_name) is None:
        return None
    for dist in dists.get(import_name, []):
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return "installed"


def system_report() -> SystemReport:
    """Probe everything (builds the compiled CPU renderer on first use, like rendering does)."""
    import torch

    from gsffkit.engine import native
    from gsffkit.engine.render import backends

    cuda_ok = torch.cuda.is_available()
    cuda = torch.cuda.get_device_name(0) if cuda_ok else "not available (torch.cuda.is_available() is False)"
    devices = ["cpu"] + (["cuda"] if cuda_ok else [])
    rows = []
    for dev in devices:
        for name in backends.BACKENDS:
            ok, reason = backends.backend_available(name, dev)
            detail = ""
            if name == "cpu" and dev == "cpu" and ok:
                info = native.build_info()
                detail = f"{info['isa']} build in {info['build_dir']}"
            rows.append(BackendStatus(name, dev, ok, "" if ok else reason, detail))
    if not cuda_ok:
        ok, reason = backends.backend_available("gsplat", "cuda")
        rows.append(BackendStatus("gsplat", "cuda", ok, reason))
    from gsffkit.engine.render.api import RenderSettings

    auto = {dev: backends.select_backend(RenderSettings(), torch.device(dev)) for dev in devices}
    dists = importlib.metadata.packages_distributions()
    modules = tuple(ModuleStatus(m, _version(m, dists)) for m in OPTIONAL_MODULES)
    return SystemReport(python=sys.version.split()[0], platform=f"{platform.system()} {platform.machine()}",
                        torch=torch.__version__, threads=torch.get_num_threads(), cuda=cuda,
                        backends=tuple(rows), auto=auto, modules=modules)


def format_report(r: SystemReport) -> list[str]:
    """Human-readable lines (the CLI prints them)."""
    lines = [f"python {r.python} on {r.platform}; torch {r.torch}, {r.threads} threads", f"cuda: {r.cuda}"]
    for b in r.backends:
        state = "ok" if b.available else f"unavailable: {b.reason}"
        lines.append(f"render backend {b.name} on {b.device}: {state}" + (f" ({b.detail})" if b.detail else ""))
    lines.append("auto picks: " + ", ".join(f"{d} -> {n}" for d, n in r.auto.items()))
    lines.append("optional modules: " + ", ".join(f"{m.name} {m.version}" if m.version else f"{m.name} (missing)"
                                                  for m in r.modules))
    return lines
