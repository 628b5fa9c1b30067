"""A batch plan: which sequences, which grid of run options, what to produce per run.

A plan is a small TOML file (read with :mod:`tomllib`, or ``tomli`` on Python 3.10)::

    name = "replica-paper"             # default: the file's stem
    [resources]
    threads = 2                        # torch threads per job
    memory_mb = 8000                   # Ray's memory request per job

    [[sequences]]
    spec = "replica/room0"             # a dataset name (globs: "replica/*"), a path, or synthetic/<name>
    format = "auto"                    # reader (gsffkit ingest --format)
    name = "room0"                     # store name (default: from the dataset)
    options = { depth_scale = 6553.5 } # reader options (gsffkit ingest -o)
    store = ["store.color=raw"]        # store encoding (gsffkit ingest --set)

    [grid]                             # the cartesian product of these lists is the option sets
    preset = ["paper", "speedup"]
    priors = ["gt"]
    set = [["mapping.iterations=50"], []]   # each inner list: one run's --set values
    frames = ["0:500"]
    resolution = ["640x480"]

    [eval]
    enabled = true
    every = 5                          # render metrics on every 5th processed frame

    [export]
    formats = ["ply-semantic", "trajectory-tum"]

:func:`read_plan` parses and checks the file's shape (unknown keys, types, empty grids);
:func:`resolve_jobs` resolves every sequence (a dataset that is not there fails here, before any
job starts) and expands the grid into :class:`Job` records, each named by a hash of its inputs.
Every error is one line naming the plan file and the key.
"""

from __future__ import annotations

import dataclasses
import difflib
import fnmatch
import hashlib
import itertools
import json
import logging
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gsffkit.config import FieldError, bounded, check_fields
from gsffkit.errors import ConfigError, DatasetError, GsffError, WorkspaceError, where
from gsffkit.runinfo import RunOptions
from gsffkit.workspace import Workspace

log = logging.getLogger(__name__)

PLAN_VERSION = 1
"""Version of the job hash's inputs; bump when the same plan should hash differently."""


@dataclass(frozen=True)
class BatchConfig:
    """Resources of a batch (the plan's ``[resources]`` table; CLI flags override them)."""

    threads: int = bounded(1, ge=1)
    """Torch threads per job (default 1, ours: one thread per job is bit-reproducible and, with
    one job per core, uses a 2-core machine fully; see BENCHMARKS.md "Batches")."""
    workers: int | None = bounded(None, ge=1)
    """Local processes; None: cores // threads (so two 2-thread jobs do not share 2 cores)."""
    memory_mb: int = bounded(4096, gt=0)
    """Memory Ray reserves per job in MiB (default 4096, ours: the cpu preset at 320x240 peaks
    below 1 GiB; paper-resolution runs need more, set it per plan)."""
    retries: int = bounded(2, ge=0)
    """Times a job whose worker process died (killed, out of memory) is started again, resuming
    its run from the last checkpoint (default 2, ours; Ray's own task retries for the same)."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class EvalSpec:
    enabled: bool = True
    every: int = bounded(5, ge=1)
    """Render metrics on every N-th processed frame (default 5, like ``gsffkit eval``)."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class SequenceSpec:
    """One ``[[sequences]]`` entry: what ``gsffkit ingest`` would be given."""

    spec: str
    format: str = "auto"
    name: str | None = None
    options: tuple[tuple[str, Any], ...] = ()  # reader options, sorted (hashable)
    store: tuple[str, ...] = ()

    def options_dict(self) -> dict[str, Any]:
        return dict(self.options)


@dataclass(frozen=True)
class OptionSet:
    """One point of the grid: the ``gsffkit run`` options of a job."""

    preset: str | None = None
    priors: str = "auto"  # as gsffkit run: gt when the sequence has labels, else none
    overrides: tuple[str, ...] = ()
    frames: str | None = None
    resolution: tuple[int, int] | None = None
    downscale: float | None = None
    device: str = "auto"

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["overrides"] = list(self.overrides)
        d["resolution"] = list(self.resolution) if self.resolution else None
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "OptionSet":
        d = dict(d)
        d["overrides"] = tuple(d.get("overrides") or ())
        d["resolution"] = tuple(d["resolution"]) if d.get("resolution") else None
        return cls(**d)

    def run_options(self, run_id: str, *, resume: bool = False) -> RunOptions:
        return RunOptions(priors=self.priors, preset=self.preset, overrides=self.overrides, frames=self.frames,
                          resolution=self.resolution, downscale=self.downscale, device=self.device,
                          run_id=run_id, resume=resume, evaluate=False)

    def label(self) -> str:
        parts = [self.preset or "auto", self.priors]
        parts += [o for o in self.overrides]
        if self.frames:
            parts.append(f"frames {self.frames}")
        if self.resolution:
            parts.append(f"{self.resolution[0]}x{self.resolution[1]}")
        if self.downscale:
            parts.append(f"/{self.downscale:g}")
        if self.device != "auto":
            parts.append(self.device)
        return " ".join(parts)


@dataclass(frozen=True)
class BatchPlan:
    name: str
    sequences: tuple[SequenceSpec, ...]
    option_sets: tuple[OptionSet, ...]
    eval: EvalSpec = EvalSpec()
    exports: tuple[str, ...] = ()
    resources: BatchConfig = BatchConfig()
    source: str = ""  # the plan file (for messages), or "command line"


@dataclass(frozen=True)
class Job:
    """One (sequence, option set) pair; ``key`` is the hash of its inputs (its identity)."""

    key: str
    dataset: str  # the store's dataset folder and name (where ingest writes it)
    name: str
    sequence: SequenceSpec
    options: OptionSet
    run_id: str
    store_exists: bool = False  # at resolution time

    @property
    def sequence_key(self) -> str:
        return f"{self.dataset}/{self.name}"

    @property
    def uses_cuda(self) -> bool:
        return self.options.device.startswith("cuda")

    def to_dict(self) -> dict[str, Any]:
        return {"key": self.key, "dataset": self.dataset, "name": self.name, "run_id": self.run_id,
                "sequence": {"spec": self.sequence.spec, "format": self.sequence.format, "name": self.sequence.name,
                             "options": dict(self.sequence.options), "store": list(self.sequence.store)},
                "options": self.options.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Job":
        s = d["sequence"]
        seq = SequenceSpec(s["spec"], s.get("format", "auto"), s.get("name"),
                           tuple(sorted((s.get("options") or {}).items())), tuple(s.get("store") or ()))
        return cls(d["key"], d["dataset"], d["name"], seq, OptionSet.from_dict(d["options"]), d["run_id"])


# ----------------------------------------------------------------------------- reading
_TOP = ("name", "resources", "sequences", "grid", "eval", "export")
_SEQ = ("spec", "format", "name", "options", "store")
_GRID = ("preset", "priors", "set", "frames", "resolution", "downscale", "device")
_EXPORT = ("formats",)


def _toml():
    if sys.version_info >= (3, 11):
        import tomllib

        return tomllib
    from gsffkit.errors import require

    return require("tomli", "dev", "reading a batch plan on Python 3.10")


def read_plan(path: str | Path) -> BatchPlan:
    """Parse and check a plan file (no dataset is opened yet: :func:`resolve_jobs` does that)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError("batch plan not found" + where(path, param="PLAN"))
    try:
        doc = _toml().loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:  # tomllib.TOMLDecodeError is a ValueError
        raise ConfigError(f"batch plan is not valid TOML: {str(exc).splitlines()[0]}" + where(path)) from None
    return plan_from_dict(doc, source=str(path), default_name=path.stem)


def plan_from_dict(doc: dict[str, Any], *, source: str = "command line", default_name: str = "batch") -> BatchPlan:
    """A :class:`BatchPlan` from the plan's data (a parsed TOML document)."""
    _known(doc, _TOP, "", source)
    name = doc.get("name", default_name)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name):
        raise ConfigError(f"plan name {name!r} must be one folder name (letters, digits, '_', '.', '-')"
                          + where(source, param="name"))
    resources = _section(doc, "resources", BatchConfig, source)
    evals = _section(doc, "eval", EvalSpec, source)
    seqs_doc = doc.get("sequences")
    if not isinstance(seqs_doc, list) or not seqs_doc:
        raise ConfigError("the plan lists no sequences: add [[sequences]] entries with spec = \"...\""
                          + where(source, param="sequences"))
    sequences = tuple(_sequence(s, i, source) for i, s in enumerate(seqs_doc))
    grid = doc.get("grid", {})
    if not isinstance(grid, dict):
        raise ConfigError("grid must be a table ([grid])" + where(source, param="grid"))
    _known(grid, _GRID, "grid.", source)
    option_sets = expand_grid(grid, source)
    exp = doc.get("export", {})
    if not isinstance(exp, dict):
        raise ConfigError("export must be a table ([export])" + where(source, param="export"))
    _known(exp, _EXPORT, "export.", source)
    formats = exp.get("formats", [])
    if not isinstance(formats, list) or not all(isinstance(f, str) for f in formats):
        raise ConfigError("export.formats must be a list of format names" + where(source, param="export.formats"))
    _check_formats(formats, source)
    return BatchPlan(name, sequences, option_sets, evals, tuple(formats), resources, source)


def _known(table: dict[str, Any], allowed: tuple[str, ...], prefix: str, source: str) -> None:
    if not isinstance(table, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'plan'} must be a table" + where(source, param=prefix.rstrip(".")))
    for key in table:
        if key not in allowed:
            close = difflib.get_close_matches(key, allowed, n=1)
            hint = f"; did you mean '{prefix}{close[0]}'?" if close else f"; known: {', '.join(allowed)}"
            raise ConfigError(f"unknown key '{prefix}{key}' in the batch plan{hint}" + where(source, param=prefix + key))


def _section(doc: dict[str, Any], key: str, cls, source: str):
    table = doc.get(key, {})
    names = tuple(f.name for f in dataclasses.fields(cls))
    _known(table, names, key + ".", source)
    for k, v in table.items():
        if not isinstance(v, (int, float, bool)) and v is not None:
            raise ConfigError(f"{key}.{k} must be a number, got {v!r}" + where(source, param=f"{key}.{k}"))
    try:
        return cls(**table)
    except FieldError as exc:
        raise exc.within(key + ".", path=source) from None


def _sequence(entry: Any, i: int, source: str) -> SequenceSpec:
    param = f"sequences[{i}]"
    if isinstance(entry, str):
        entry = {"spec": entry}
    if not isinstance(entry, dict):
        raise ConfigError(f"{param} must be a table with spec = \"...\"" + where(source, param=param))
    _known(entry, _SEQ, param + ".", source)
    spec = entry.get("spec")
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError(f"{param}.spec must name a dataset or a path" + where(source, param=param + ".spec"))
    options = entry.get("options", {})
    if not isinstance(options, dict):
        raise ConfigError(f"{param}.options must be a table of reader options" + where(source, param=param + ".options"))
    store = entry.get("store", [])
    if not isinstance(store, list) or not all(isinstance(s, str) for s in store):
        raise ConfigError(f"{param}.store must be a list of store.KEY=VALUE strings"
                          + where(source, param=param + ".store"))
    name, fmt = entry.get("name"), entry.get("format", "auto")
    for k, v in (("name", name), ("format", fmt)):
        if v is not None and not isinstance(v, str):
            raise ConfigError(f"{param}.{k} must be a string" + where(source, param=f"{param}.{k}"))
    return SequenceSpec(spec.strip(), fmt, name, tuple(sorted(options.items())), tuple(store))


def _values(grid: dict[str, Any], key: str, default: list, source: str) -> list:
    v = grid.get(key, default)
    v = v if isinstance(v, list) else [v]
    if not v:
        raise ConfigError(f"grid.{key} is an empty list, so the grid expands to zero jobs; give at least one value"
                          + where(source, param=f"grid.{key}"))
    return v


def expand_grid(grid: dict[str, Any], source: str = "command line") -> tuple[OptionSet, ...]:
    """The cartesian product of the grid's value lists, each point checked like ``gsffkit run``'s flags."""
    from gsffkit.frames import parse_resolution

    presets = _values(grid, "preset", [None], source)
    priors = _values(grid, "priors", ["auto"], source)
    raw_sets = _values(grid, "set", [[]], source) if "set" in grid else [[]]
    if all(isinstance(s, str) for s in raw_sets):  # set = ["a=1", "b=2"]: one set of overrides
        sets = [tuple(raw_sets)]
    elif all(isinstance(s, list) and all(isinstance(x, str) for x in s) for s in raw_sets):
        sets = [tuple(s) for s in raw_sets]
    else:
        raise ConfigError("grid.set must be a list of KEY=VALUE strings, or a list of such lists (one per run)"
                          + where(source, param="grid.set"))
    frames = _values(grid, "frames", [None], source)
    res = _values(grid, "resolution", [None], source)
    down = _values(grid, "downscale", [None], source)
    devices = _values(grid, "device", ["auto"], source)
    out = []
    for p, pr, s, fr, r, d, dev in itertools.product(presets, priors, sets, frames, res, down, devices):
        try:
            resolution = parse_resolution(r) if isinstance(r, str) else (tuple(r) if r else None)
            opt = OptionSet(preset=p, priors=pr, overrides=s, frames=fr, resolution=resolution, downscale=d,
                            device=dev)
            _check_options(opt)
        except GsffError as exc:
            raise ConfigError(f"{str(exc).split(' (param=')[0]}" + where(source, param="grid")) from None
        out.append(opt)
    return tuple(dict.fromkeys(out))


def _check_options(opt: OptionSet) -> None:
    """What ``gsffkit run`` would reject, rejected now (before any job starts)."""
    from gsffkit.config import apply_overrides
    from gsffkit.engine.config import PRESETS
    from gsffkit.engine.config import preset as make_preset
    from gsffkit.priors import PROVIDERS

    for k, v, tp in (("preset", opt.preset, (str, type(None))), ("priors", opt.priors, str),
                     ("frames", opt.frames, (str, type(None))), ("device", opt.device, str),
                     ("downscale", opt.downscale, (int, float, type(None)))):
        if not isinstance(v, tp) or isinstance(v, bool):
            raise ConfigError(f"grid.{k} value {v!r} has the wrong type")
    if opt.preset is not None and opt.preset not in PRESETS:
        raise ConfigError(f"unknown preset {opt.preset!r}; choose one of {', '.join(PRESETS)}")
    if opt.priors not in PROVIDERS and opt.priors != "auto" and not Path(opt.priors).is_dir():  # or a cache folder
        raise ConfigError(f"unknown priors {opt.priors!r}; available: {', '.join(sorted(PROVIDERS))}")
    if opt.device not in ("auto", "cpu") and not opt.device.startswith("cuda"):
        raise ConfigError(f"unknown device {opt.device!r} (auto | cpu | cuda)")
    opt.run_options("check")  # RunOptions' own range checks (resolution, downscale)
    if opt.resolution and opt.downscale is not None:
        raise ConfigError("give resolution or downscale, not both")
    if opt.frames is not None:
        from gsffkit.frames import parse_frames

        # the syntax only (against a store just long enough); the run checks the range against its store
        bounds = [abs(int(x)) for x in opt.frames.split(":") if x.strip().lstrip("-").isdigit()]
        parse_frames(opt.frames, max(bounds, default=0) + 1)
    apply_overrides(make_preset(opt.preset or "cpu"), list(opt.overrides))


def _check_formats(formats: list[str], source: str) -> None:
    if not formats:
        return
    from gsffkit.export import FORMATS

    for f in formats:
        if f not in FORMATS:
            raise ConfigError(f"unknown export format {f!r}; available: {', '.join(sorted(FORMATS))}"
                              + where(source, param="export.formats"))


# ----------------------------------------------------------------------------- resolving
def job_key(dataset: str, name: str, seq: SequenceSpec, opt: OptionSet) -> str:
    """The job's identity: a hash of everything that decides its run (not of what is done after)."""
    doc = {"v": PLAN_VERSION, "store": f"{dataset}/{name}", "format": seq.format, "options": dict(seq.options),
           "store_overrides": list(seq.store), "run": opt.to_dict()}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def run_id_for(opt: OptionSet, key: str) -> str:
    return f"{opt.preset or 'auto'}-{opt.priors}-{key[:10]}"


def resolve_jobs(plan: BatchPlan, workspace: Workspace, data_root: str | Path) -> list[Job]:
    """Every (sequence, option set) pair of ``plan`` as a :class:`Job`, plan order. Each sequence
    must resolve now: a store in the workspace, or a dataset its reader opens."""
    targets: list[tuple[SequenceSpec, str, str, bool]] = []
    for i, seq in enumerate(plan.sequences):
        for concrete in _expand_spec(seq, i, plan, workspace, Path(data_root)):
            targets.append(_resolve_sequence(concrete, i, plan, workspace, Path(data_root)))
    jobs: dict[str, Job] = {}
    for seq, dataset, name, exists in targets:
        for opt in plan.option_sets:
            key = job_key(dataset, name, seq, opt)
            if key in jobs:
                log.info("job %s (%s, %s) is listed twice; running it once", key, f"{dataset}/{name}", opt.label())
                continue
            jobs[key] = Job(key, dataset, name, seq, opt, run_id_for(opt, key), exists)
    if not jobs:
        raise ConfigError("the plan expands to zero jobs" + where(plan.source, param="grid"))
    return list(jobs.values())


_GLOB = re.compile(r"[*?\[]")


def _expand_spec(seq: SequenceSpec, i: int, plan: BatchPlan, ws: Workspace, data_root: Path) -> list[SequenceSpec]:
    """``replica/*``: the matching stores of the workspace and the matching dataset folders
    under the data root (a spec without wildcards is itself)."""
    if not _GLOB.search(seq.spec):
        return [seq]
    if seq.name:
        raise ConfigError(f"sequences[{i}] names one store ({seq.name!r}) but its spec {seq.spec!r} is a pattern"
                          + where(plan.source, param=f"sequences[{i}].name"))
    head, _, pattern = seq.spec.strip("/").partition("/")
    found = {s.key for s in ws.sequences() if fnmatch.fnmatchcase(s.key, seq.spec.strip("/"))}
    if pattern and not _GLOB.search(head) and data_root.is_dir():
        flat = head.lower().replace("-", "").replace("_", "")
        for base in sorted(data_root.iterdir()):
            if base.is_dir() and base.name.lower().replace("-", "").replace("_", "") == flat:
                for d in (base, base / "scans"):
                    if d.is_dir():
                        found |= {f"{head}/{c.name}" for c in d.iterdir()
                                  if c.is_dir() and not c.name.startswith(".") and fnmatch.fnmatchcase(c.name, pattern)}
    if not found:
        raise DatasetError(f"sequences[{i}] {seq.spec!r} matches no store in the workspace and no dataset folder "
                           f"under the data root {data_root}" + where(plan.source, param=f"sequences[{i}].spec"))
    return [dataclasses.replace(seq, spec=s) for s in sorted(found)]


def _resolve_sequence(seq: SequenceSpec, i: int, plan: BatchPlan, ws: Workspace, data_root: Path
                      ) -> tuple[SequenceSpec, str, str, bool]:
    """(spec, dataset, store name, store exists): a workspace store of that key wins; otherwise
    the dataset is opened (and closed) to learn where ingest would write it."""
    from gsffkit.pipeline import open_dataset

    stores = {s.key: s for s in ws.sequences()}
    if seq.spec.strip("/") in stores and seq.name is None:
        ref = stores[seq.spec.strip("/")]
        return seq, ref.dataset, ref.name, True
    try:
        opened = open_dataset(seq.spec, data_root=data_root, fmt=seq.format, options=seq.options_dict())
    except GsffError as exc:
        raise type(exc)(f"sequences[{i}] {seq.spec!r} does not resolve: {exc}") from None
    except (OSError, TypeError, ValueError) as exc:
        raise DatasetError(f"sequences[{i}] {seq.spec!r} does not resolve: {exc}"
                           + where(plan.source, param=f"sequences[{i}]")) from None
    close = getattr(opened.source, "close", None)
    if callable(close):
        close()
    name = seq.name or opened.name
    if not name or name.startswith(".") or any(c in name for c in "/\\"):
        raise WorkspaceError(f"sequences[{i}] store name {name!r} must be one folder name"
                             + where(plan.source, param=f"sequences[{i}].name"))
    exists = (ws.sequence_dir(opened.dataset, name) / "manifest.json").is_file()
    return seq, opened.dataset, name, exists


def simple_plan(sequences: list[str], *, presets: list[str] = (), priors: list[str] = (),
                overrides: list[str] = (), frames: str | None = None, resolution: str | None = None,
                device: str = "auto", exports: list[str] = (), evaluate: bool = True, every: int = 5,
                name: str | None = None, resources: BatchConfig = BatchConfig()) -> BatchPlan:
    """The plan of ``gsffkit batch --sequences 'replica/*' --preset paper --priors gt``; its name
    (the batch folder) is a hash of these arguments unless given."""
    source = "command line"
    if not sequences:
        raise ConfigError("give a PLAN file or --sequences" + where(param="--sequences"))
    grid: dict[str, Any] = {"preset": list(presets) or [None], "priors": list(priors) or ["auto"],
                            "set": [list(overrides)], "frames": [frames], "resolution": [resolution],
                            "device": [device]}
    option_sets = expand_grid(grid, source)
    _check_formats(list(exports), source)
    seqs = tuple(SequenceSpec(s.strip()) for s in sequences if s.strip())
    if name is None:
        doc = json.dumps([[s.spec for s in seqs], [o.to_dict() for o in option_sets], list(exports), evaluate, every],
                         sort_keys=True, default=str)
        name = "cli-" + hashlib.sha256(doc.encode()).hexdigest()[:8]
    return BatchPlan(name, seqs, option_sets, EvalSpec(evaluate, every), tuple(exports), resources, source)


__all__ = ["BatchConfig", "BatchPlan", "EvalSpec", "Job", "OptionSet", "SequenceSpec", "expand_grid",
           "job_key", "plan_from_dict", "read_plan", "resolve_jobs", "simple_plan"]
