"""Format registry, detection, dataset-name resolution and source fingerprints.

- :func:`open_source` opens a dataset folder (or file) with a named reader or, with
  ``fmt="auto"``, the one format whose detector accepts it.
- :func:`resolve_dataset_spec` turns ``tum/fr1_desk``, ``replica/room0``,
  ``scannet/scene0000_00``, ``7scenes/redkitchen`` or an explicit path into
  ``(dataset, name, path)``.
- :data:`READERS` is the static table of the built-in readers (module, class and detector
  names); their modules are imported the first time the registry is used, so the dependency
  runs one way: this module knows the readers, no reader imports this module.
  :func:`register_format` adds a reader from outside that table.
- :func:`fingerprint` hashes the (relative path, size, mtime_ns) of every file a reader uses.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from gsffkit.errors import DatasetError, where
from gsffkit.structures import FrameSource

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FormatEntry:
    """A registered reader: ``cls(path, **options)`` builds it, ``detect(path)`` recognises it.

    ``resolve(name, data_root) -> Path | None`` optionally maps a dataset spec's name to a
    path (used for specs like ``synthetic/room`` that need no folder lookup); ``looks_for``
    is the one-line description shown when detection finds nothing.
    """

    name: str
    cls: Callable[..., FrameSource]
    detect: Callable[[Path], bool]
    looks_for: str = ""
    resolve: Callable[[str, Path], Path | None] | None = None


@dataclass(frozen=True)
class ReaderEntryPoint:
    """One built-in reader, by name: ``module.cls`` reads it, ``module.detect`` recognises it.

    ``optional``: the module may be absent from an installation (it is then left out).
    """

    name: str
    module: str
    cls: str
    detect: str
    looks_for: str
    optional: bool = False


# The built-in readers, in registry order (the order detection lists what it looked for).
READERS: tuple[ReaderEntryPoint, ...] = (
    ReaderEntryPoint("tum", "gsffkit.io.tum", "TumReader", "detect", "rgb.txt + depth.txt (TUM RGB-D)"),
    ReaderEntryPoint("replica", "gsffkit.io.replica", "ReplicaReader", "detect",
                     "results/frame*.jpg + traj.txt (Replica NICE-SLAM)"),
    ReaderEntryPoint("replica-semantic", "gsffkit.io.replica_semantic", "ReplicaSemanticReader", "detect",
                     "rgb/ depth/ semantic_class/ + traj(_w_c).txt or frames/ depths/ semantic_ids/ "
                     "(Replica semantic)"),
    ReaderEntryPoint("scannet", "gsffkit.io.scannet", "ScanNetReader", "detect",
                     "color/ depth/ intrinsic/ (ScanNet export)"),
    ReaderEntryPoint("7scenes", "gsffkit.io.sevenscenes", "SevenScenesReader", "detect",
                     "frame-XXXXXX.color.png|jpg or seq-XX/ (7-Scenes)"),
    ReaderEntryPoint("folder", "gsffkit.io.folder", "FolderReader", "detect", "rgb/ + depth/ (plain folder)"),
    ReaderEntryPoint("synthetic", "gsffkit.io.synthetic", "SyntheticSource", "detect_synthetic",
                     "synthetic/<name> (the built-in procedural room)", optional=True),
    ReaderEntryPoint("rosbag1", "gsffkit.io.ros", "RosbagReader", "detect_rosbag1",
                     "a ROS1 .bag file (TUM RGB-D bags)", optional=True),
    ReaderEntryPoint("ros2", "gsffkit.io.ros", "RosbagReader", "detect_ros2",
                     "a ROS2 .mcap file or rosbag2 folder", optional=True),
)

_REGISTRY: dict[str, FormatEntry] = {}
_BUILTINS_LOADED = False

# Spellings accepted for a dataset prefix -> registry name.
_DATASET_ALIASES = {
    "tum": "tum", "tum-rgbd": "tum", "tum_rgbd": "tum",
    "replica": "replica", "replica-semantic": "replica-semantic", "replica_semantic": "replica-semantic",
    "scannet": "scannet",
    "7scenes": "7scenes", "7-scenes": "7scenes", "sevenscenes": "7scenes", "seven-scenes": "7scenes",
    "folder": "folder",
}
# Folder names tried under the data root for each dataset (first existing wins).
_DATA_DIRS = {
    "tum": ("tum", "TUM", "tum_rgbd", "TUM_RGBD"),
    "replica": ("replica", "Replica"),
    "replica-semantic": ("replica-semantic", "replica_semantic", "replica", "Replica"),
    "scannet": ("scannet", "ScanNet", "scannet/scans", "ScanNet/scans"),
    "7scenes": ("7scenes", "7-scenes", "7Scenes", "sevenscenes"),
    "folder": ("folder", "."),
}
# Datasets whose spec may turn out to be a sibling format once the folder is seen.
_FAMILIES = {"replica": ("replica", "replica-semantic"), "replica-semantic": ("replica-semantic", "replica")}


def register_format(name: str, cls: Callable[..., FrameSource], detect_fn: Callable[[Path], bool],
                    looks_for: str = "", resolve_fn: Callable[[str, Path], Path | None] | None = None,
                    replace: bool = False) -> None:
    """Add a reader that :data:`READERS` does not list (a plugin calls this when imported)."""
    if name in _REGISTRY and not replace and _REGISTRY[name].cls is not cls:
        raise ValueError(f"format '{name}' is already registered by {_REGISTRY[name].cls!r}")
    _REGISTRY[name] = FormatEntry(name, cls, detect_fn, looks_for, resolve_fn)


def _load_builtins() -> None:
    """Import the modules of :data:`READERS` (once) and register their readers."""
    global _BUILTINS_LOADED
    if _BUILTINS_LOADED:
        return
    _BUILTINS_LOADED = True
    for ep in READERS:
        try:
            mod = importlib.import_module(ep.module)
        except ModuleNotFoundError as exc:
            if not ep.optional or exc.name != ep.module:
                raise
            log.debug("optional reader module %s not present", ep.module)
            continue
        register_format(ep.name, getattr(mod, ep.cls), getattr(mod, ep.detect), ep.looks_for)


def known_formats() -> list[str]:
    """Registered format names, sorted."""
    _load_builtins()
    return sorted(_REGISTRY)


def _entry(fmt: str, path=None) -> FormatEntry:
    _load_builtins()
    name = _DATASET_ALIASES.get(fmt, fmt)
    if name not in _REGISTRY:
        raise DatasetError(f"unknown format '{fmt}', known: {', '.join(sorted(_REGISTRY))}{where(path, param='fmt')}")
    return _REGISTRY[name]


def detect_formats(path: str | Path) -> list[str]:
    """Every registered format whose detector accepts ``path`` (a detector that crashes counts as no)."""
    _load_builtins()
    p = Path(path)
    hits = []
    for name, entry in _REGISTRY.items():
        if _safe_detect(entry, p):
            hits.append(name)
    return sorted(hits)


def detect_format(path: str | Path) -> str:
    """The one format that matches ``path``, else DatasetError listing candidates or what was looked for."""
    p = Path(path)
    hits = detect_formats(p)
    if len(hits) == 1:
        return hits[0]
    if not hits and not p.exists():
        raise DatasetError(f"dataset path not found{where(p, param='path')}")
    if not hits:
        looked = "; ".join(f"{e.name}: {e.looks_for}" for e in _REGISTRY.values() if e.looks_for)
        raise DatasetError(f"no known dataset layout (looked for {looked}){where(p, param='fmt')}")
    raise DatasetError(f"ambiguous dataset layout, matches {', '.join(hits)}; pass fmt=<one of them>"
                       f"{where(p, param='fmt')}")


def open_source(path: str | Path, fmt: str = "auto", **options: Any) -> FrameSource:
    """Open a dataset with the reader ``fmt`` (or the detected one); options go to the reader."""
    p = Path(path)
    name = detect_format(p) if fmt == "auto" else _entry(fmt, p).name
    log.info("opening %s as '%s'", p, name)
    return _REGISTRY[name].cls(p, **options)


# ----------------------------------------------------------------------------- dataset specs


def _candidates(dataset: str, name: str) -> tuple[list[str], str]:
    """Folder names to try for ``name`` and the canonical short name."""
    if dataset == "tum":
        from gsffkit.io.tum import ALIASES, folder_name, short_name

        short = short_name(name)
        short = ALIASES.get(short, short)
        return list(dict.fromkeys([folder_name(short), name, short])), short
    return [name], name


def resolve_dataset_spec(spec: str, data_root: str | Path) -> tuple[str, str, Path]:
    """``dataset/name`` (or an existing path) -> (dataset, name, path).

    ``tum/fr1_desk`` -> ``<data_root>/tum/rgbd_dataset_freiburg1_desk`` (the full folder name
    and aliases like ``fr3_office`` work too); ``replica/room0``, ``scannet/scene0000_00``,
    ``7scenes/redkitchen`` (``7scenes/redkitchen/seq-01`` names a sequence). An explicit
    existing path gets its dataset from detection and its name from the folder.
    """
    _load_builtins()
    root = Path(data_root)
    explicit = Path(spec).expanduser()
    head, _, rest = spec.strip("/").partition("/")
    ds = _DATASET_ALIASES.get(head.lower(), head.lower() if head.lower() in _REGISTRY else None)
    if ds is not None and rest:
        entry = _REGISTRY[ds]
        if entry.resolve is not None:
            p = entry.resolve(rest, root)
            if p is not None:
                return ds, rest.replace("/", "_"), Path(p)
        elif _safe_detect(entry, Path(spec)):  # a spec the reader understands itself (synthetic/room)
            return ds, rest.replace("/", "_"), Path(spec)
        parts = rest.split("/")
        tried = []
        for base in _DATA_DIRS.get(ds, (ds,)):
            names, short = _candidates(ds, parts[0])
            for n in names:
                cand = root / base / n / Path(*parts[1:]) if len(parts) > 1 else root / base / n
                tried.append(cand)
                if cand.exists():
                    name = "_".join([short] + parts[1:])
                    return _family_format(ds, cand), name, cand
        if explicit.exists():
            return detect_format(explicit), explicit.resolve().name, explicit
        shown = ", ".join(str(t) for t in dict.fromkeys(tried[:4]))
        raise DatasetError(f"dataset '{spec}' not found under the data root (tried {shown}; set --data-root "
                           f"or GSFFKIT_DATA){where(root, param='spec')}")
    if explicit.exists():
        fmt = detect_format(explicit)
        name = explicit.resolve().name
        if fmt == "tum":
            from gsffkit.io.tum import short_name

            name = short_name(name)
        return fmt, name, explicit
    raise DatasetError(f"'{spec}' is neither an existing path nor a dataset name like tum/fr1_desk "
                       f"(datasets: {', '.join(sorted(set(_DATASET_ALIASES.values()) | set(_REGISTRY)))})"
                       f"{where(spec, param='spec')}")


def _safe_detect(entry: FormatEntry, path: Path) -> bool:
    try:
        return bool(entry.detect(path))
    except OSError:
        return False


def _family_format(ds: str, path: Path) -> str:
    """For 'replica/room0', pick replica or replica-semantic by what the folder holds."""
    fam = _FAMILIES.get(ds)
    if not fam:
        return ds
    for f in fam:
        if _safe_detect(_REGISTRY[f], path):
            return f
    return ds


# ----------------------------------------------------------------------------- fingerprints


def fingerprint(source: Any) -> str:
    """sha256 hex over the sorted (relative path, size, mtime_ns) of the files ``source`` reads.

    Uses ``source.fingerprint()`` if the source defines one, else ``source.files()`` when the
    reader offers it, else every file under an existing ``source.info.source_path``. Cheap:
    ``stat`` only, no file contents. A source with no files on disk (generated data) hashes
    its ``SequenceInfo`` instead.
    """
    own = getattr(source, "fingerprint", None)
    if callable(own):
        return str(own())
    root = Path(getattr(source, "root", None) or source.info.source_path or ".")
    if hasattr(source, "files"):
        files = list(source.files())
    elif source.info.source_path and root.is_file():
        files = [root]
    elif source.info.source_path and root.is_dir():
        files = [Path(d) / f for d, _, fs in os.walk(root) for f in fs]
    else:
        blob = json.dumps(source.info.to_dict(), sort_keys=True, default=str).encode()
        return hashlib.sha256(b"info\n" + blob).hexdigest()
    rows = set()
    for f in files:
        f = Path(f)
        try:
            st = f.stat()
        except OSError as exc:
            raise DatasetError(f"cannot stat source file for the fingerprint: {exc.strerror}"
                               f"{where(f, param='fingerprint')}") from None
        try:
            rel = f.relative_to(root).as_posix() if root.is_dir() else f.name
        except ValueError:
            rel = f.as_posix()
        rows.add((rel, st.st_size, st.st_mtime_ns))
    h = hashlib.sha256()
    for rel, size, mtime in sorted(rows):
        h.update(f"{rel}\t{size}\t{mtime}\n".encode())
    return h.hexdigest()
