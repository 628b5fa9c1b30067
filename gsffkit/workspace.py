"""The workspace: one root holding sequences, prior caches and runs (DESIGN.md).

    sequences/<dataset>/<name>/sequence.mcap + manifest.json
    priors/<dataset>/<name>/<provider>-<params-hash>/...
    runs/<dataset>/<name>/<run-id>/ config.json trajectory.txt checkpoint/ metrics.json ...

Later commands default to the last ingested sequence and the last run (``state.json``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from gsffkit.atomic import atomic_write_text
from gsffkit.errors import WorkspaceError
from gsffkit.locks import entry_lock

DEFAULT_ROOT = "./gsff-work"


@dataclass(frozen=True)
class SequenceRef:
    dataset: str
    name: str
    path: Path  # the sequence folder

    @property
    def key(self) -> str:
        return f"{self.dataset}/{self.name}"


@dataclass(frozen=True)
class RunRef:
    sequence: SequenceRef
    run_id: str
    path: Path


class Workspace:
    def __init__(self, root: str | Path | None = None):
        self.root = Path(root or os.environ.get("GSFFKIT_HOME") or DEFAULT_ROOT)
        if self.root.exists() and not self.root.is_dir():
            raise WorkspaceError(f"the workspace path is a file, not a folder (path={self.root})")

    # ------------------------------------------------------------------ layout
    def sequence_dir(self, dataset: str, name: str) -> Path:
        return self.root / "sequences" / dataset / name

    def priors_dir(self, dataset: str, name: str) -> Path:
        return self.root / "priors" / dataset / name

    def runs_dir(self, dataset: str, name: str) -> Path:
        return self.root / "runs" / dataset / name

    # ------------------------------------------------------------------ state
    def _state_path(self) -> Path:
        return self.root / "state.json"

    def _state(self) -> dict:
        p = self._state_path()
        if p.is_file():
            try:
                return json.loads(p.read_text())
            except json.JSONDecodeError:
                return {}
        return {}

    def _set_state(self, **kv) -> None:
        # read-modify-write under the state file's lock (waiting: it is held for microseconds)
        with entry_lock(self._state_path(), what="workspace state", wait=True):
            s = self._state()
            s.update(kv)
            atomic_write_text(self._state_path(), json.dumps(s, indent=2))

    def remember_sequence(self, ref: SequenceRef) -> None:
        self._set_state(last_sequence=ref.key)

    def remember_run(self, ref: RunRef) -> None:
        self._set_state(last_run=f"{ref.sequence.key}/{ref.run_id}", last_sequence=ref.sequence.key)

    # ------------------------------------------------------------------ listing
    def sequences(self) -> list[SequenceRef]:
        return [SequenceRef(ds, seq.name, seq) for ds, seq in _entries(self.root / "sequences")
                if (seq / "manifest.json").is_file()]

    def incomplete_sequences(self) -> list[Path]:
        """Store folders without manifest.json (not a usable store; they still hold the name)."""
        return [seq for _, seq in _entries(self.root / "sequences") if not (seq / "manifest.json").is_file()]

    def orphan_runs(self) -> list[RunRef]:
        """Runs whose sequence store is gone (deleted or moved): still listed by ``info``."""
        known = {(s.dataset, s.name) for s in self.sequences()}
        return [r for ds, folder in _entries(self.root / "runs") if (ds, folder.name) not in known
                for r in self.runs(SequenceRef(ds, folder.name, self.sequence_dir(ds, folder.name)))]

    def runs(self, seq: SequenceRef | None = None) -> list[RunRef]:
        seqs = [seq] if seq else self.sequences()
        return [RunRef(s, r.name, r) for s in seqs for r in _visible_dirs(self.runs_dir(s.dataset, s.name))
                if (r / "config.json").is_file()]

    # ------------------------------------------------------------------ resolution
    def resolve_sequence(self, spec: str | None = None) -> SequenceRef:
        """``dataset/name`` (or a unique ``name``), or None for the last ingested sequence."""
        seqs = self.sequences()
        if spec is None:
            last = self._state().get("last_sequence")
            match = [s for s in seqs if s.key == last]
            if match:
                return match[0]
            if len(seqs) == 1:
                return seqs[0]
            if not seqs:
                raise WorkspaceError(f"no sequences in workspace {self.root}; run 'gsffkit ingest' first")
            raise WorkspaceError(f"several sequences and no default; pick one of: {', '.join(s.key for s in seqs)}")
        match = [s for s in seqs if s.key == spec.strip("/") or s.name == spec]
        if len(match) == 1:
            return match[0]
        if not match:
            have = ", ".join(s.key for s in seqs) or "none"
            raise WorkspaceError(f"no sequence '{spec}' in workspace {self.root} (have: {have})")
        raise WorkspaceError(f"'{spec}' is ambiguous: {', '.join(s.key for s in match)}")

    def resolve_run(self, spec: str | None = None, seq: SequenceRef | None = None) -> RunRef:
        """A run id, ``dataset/name/run-id``, a run folder path, or None for the last run."""
        if spec and Path(spec).is_dir() and (Path(spec) / "config.json").is_file():
            p = Path(spec).resolve()
            return RunRef(SequenceRef(p.parent.parent.name, p.parent.name, p.parent), p.name, p)
        runs = self.runs(seq)
        if spec is None:
            last = self._state().get("last_run")
            match = [r for r in runs if f"{r.sequence.key}/{r.run_id}" == last]
            if match:
                return match[0]
            if runs:
                return sorted(runs, key=lambda r: r.path.stat().st_mtime)[-1]
            raise WorkspaceError(f"no runs in workspace {self.root}; run 'gsffkit run' first")
        match = [r for r in runs if r.run_id == spec or f"{r.sequence.key}/{r.run_id}" == spec]
        if len(match) == 1:
            return match[0]
        have = ", ".join(f"{r.sequence.key}/{r.run_id}" for r in runs) or "none"
        if not match:
            raise WorkspaceError(f"no run '{spec}' (have: {have})")
        raise WorkspaceError(f"run '{spec}' is ambiguous: {have}")


def _visible_dirs(folder: Path) -> list[Path]:
    """Sub-folders of ``folder`` not starting with '.' (temp and partial folders), sorted."""
    return sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")) if folder.is_dir() else []


def _entries(base: Path) -> list[tuple[str, Path]]:
    """(dataset, folder) for every base/<dataset>/<name>/ (the layout of sequences/ and runs/)."""
    return [(ds.name, entry) for ds in _visible_dirs(base) for entry in _visible_dirs(ds)]
