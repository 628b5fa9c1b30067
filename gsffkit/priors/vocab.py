"""Vocabularies for text priors: built-in class lists, names files, the sequence's own names.

``-o vocab=`` takes ``replica``, ``scannet20``, ``nyu40``, ``sequence`` (the store's class
names) or a path to a UTF-8 text file with one name per line. Names are stripped; an empty line
or a name given twice (case-insensitive) is an error naming the file and line, since the label
index of every later name would silently shift.

Index convention: a vocabulary's label index i is ``names[i]``. The sequence's own names keep
index 0 ("void"), so label index == the dataset's class id; names that mean "no label"
(:data:`VOID_NAMES`) are kept in the table but never prompted or assigned.
"""

from __future__ import annotations

from pathlib import Path

from gsffkit.errors import PriorError, where

VOID_NAMES = frozenset({"", "void", "unlabeled", "unlabelled", "none", "background"})

SCANNET20: tuple[str, ...] = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf", "picture",
    "counter", "desk", "curtain", "refrigerator", "shower curtain", "toilet", "sink", "bathtub", "otherfurniture",
)
"""The 20 classes of the ScanNet semantic-segmentation benchmark, in benchmark order."""

NYU40: tuple[str, ...] = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf", "picture",
    "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow", "mirror", "floor mat", "clothes",
    "ceiling", "books", "refrigerator", "television", "paper", "towel", "shower curtain", "box", "whiteboard",
    "person", "night stand", "toilet", "sink", "lamp", "bathtub", "bag", "otherstructure", "otherfurniture",
    "otherprop",
)
"""NYU Depth v2's 40 classes (ids 1..40 in that order; ScanNet's nyu40 mapping uses them)."""

REPLICA: tuple[str, ...] = (
    "backpack", "base cabinet", "basket", "bathtub", "beam", "beanbag", "bed", "bench", "bike", "bin", "blanket",
    "blinds", "book", "bottle", "box", "bowl", "camera", "cabinet", "candle", "chair", "chopping board", "clock",
    "cloth", "clothing", "coaster", "comforter", "computer keyboard", "cup", "cushion", "curtain", "ceiling",
    "cooktop", "countertop", "desk", "desk organizer", "desktop computer", "door", "exercise ball", "faucet",
    "floor", "handbag", "hair dryer", "handrail", "indoor plant", "knife block", "kitchen utensil", "lamp",
    "laptop", "major appliance", "mat", "microwave", "monitor", "mouse", "nightstand", "pan", "panel",
    "paper towel", "phone", "picture", "pillar", "pillow", "pipe", "plant stand", "plate", "pot", "rack",
    "refrigerator", "remote control", "scarf", "sculpture", "shelf", "shoe", "shower stall", "sink",
    "small appliance", "sofa", "stair", "stool", "switch", "table", "table runner", "tablet", "tissue paper",
    "toilet", "toothbrush", "towel", "tv screen", "tv stand", "umbrella", "utensil holder", "vase", "vent",
    "wall", "wall cabinet", "wall plug", "wardrobe", "window", "rug", "logo", "bag", "set of clothing",
)
"""Object classes of the Replica dataset's semantic annotations (hyphens written as spaces)."""

BUILTIN: dict[str, tuple[str, ...]] = {"replica": REPLICA, "scannet20": SCANNET20, "nyu40": NYU40}


def check_names(names: list[str] | tuple[str, ...], origin: str | Path, *, param: str = "vocab") -> tuple[str, ...]:
    """Stripped names; an empty name or a duplicate (case-insensitive) is a PriorError naming the line."""
    seen: dict[str, int] = {}
    out = []
    for i, raw in enumerate(names, start=1):
        name = str(raw).strip()
        if not name:
            raise PriorError(f"empty name on line {i}; every line must hold one name"
                             + where(path=origin, param=param))
        key = name.lower()
        if key in seen:
            raise PriorError(f"name {name!r} on line {i} repeats line {seen[key]}" + where(path=origin, param=param))
        seen[key] = i
        out.append(name)
    if not out:
        raise PriorError("the vocabulary is empty" + where(path=origin, param=param))
    return tuple(out)


def read_names_file(path: str | Path, *, param: str = "vocab") -> tuple[str, ...]:
    """One name per line (UTF-8); a trailing newline at the end of the file is allowed."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise PriorError("names file does not exist" + where(path=path, param=param))
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PriorError(f"cannot read names file: {exc}" + where(path=path, param=param)) from None
    lines = text.splitlines()
    return check_names(lines, path, param=param)


def resolve_vocabulary(spec: str | None, class_names: tuple[str, ...] = ()) -> tuple[str, tuple[str, ...]]:
    """(id, names) for ``-o vocab=spec``; None or "sequence": the sequence's class names."""
    if spec in (None, "", "sequence"):
        if not class_names:
            raise PriorError("the sequence has no class names; pass -o vocab=replica|scannet20|nyu40|PATH.txt"
                             + where(param="vocab"))
        return "sequence", check_names(class_names, "sequence class names")
    if spec.lower() in BUILTIN:
        return spec.lower(), BUILTIN[spec.lower()]
    path = Path(spec).expanduser()
    if not path.exists() and "/" not in spec and "." not in spec:
        raise PriorError(f"unknown vocabulary {spec!r}; use replica, scannet20, nyu40, sequence or a names file"
                         + where(param="vocab"))
    return str(path), read_names_file(path)


def is_void(name: str) -> bool:
    return name.strip().lower() in VOID_NAMES




class NamedSource:
    """A FrameSource whose SequenceInfo carries the class names of a names file (ingest's
    ``-o class_names=PATH``); everything else is the wrapped source's."""

    def __init__(self, source, names: tuple[str, ...]):
        import dataclasses

        self._source = source
        self.info = dataclasses.replace(source.info, class_names=tuple(names))

    def __len__(self) -> int:
        return len(self._source)

    def __getitem__(self, index: int):
        return self._source[index]

    def __iter__(self):
        return iter(self._source)

    def __getattr__(self, name: str):  # fingerprint(), files(), close() of the reader
        return getattr(self._source, name)


def with_class_names(source, path: str | Path) -> NamedSource:
    """``source`` with the names of ``path`` (one per line, in id order, index 0 = void); fewer
    names than the sequence's classes is an error."""
    names = read_names_file(path, param="class_names")
    k = int(source.info.num_classes)
    if k and len(names) < k:
        raise PriorError(f"{len(names)} class names for {k} class ids; give one name per id, 0 (void) first"
                         + where(path=path, param="class_names"))
    return NamedSource(source, names)


__all__ = ["BUILTIN", "NYU40", "REPLICA", "SCANNET20", "VOID_NAMES", "NamedSource", "check_names", "is_void",
           "read_names_file", "resolve_vocabulary", "with_class_names"]
