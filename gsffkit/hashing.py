"""sha256 of files, read in blocks (stores, checkpoints, prior caches and model weights)."""

from __future__ import annotations

import hashlib
from pathlib import Path

_BLOCK = 1 << 20


def update_from_file(h, path: str | Path) -> None:
    """Feed the bytes of ``path`` into the hash object ``h``."""
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(_BLOCK), b""):
            h.update(block)


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of the file at ``path``."""
    h = hashlib.sha256()
    update_from_file(h, path)
    return h.hexdigest()
