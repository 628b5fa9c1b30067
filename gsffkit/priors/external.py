"""``features``: per-frame feature maps computed elsewhere (LSeg, DINO, CLIP patch features).

``-o path=FOLDER`` holds one file per frame: ``.npy``, ``.npz`` (the array named ``features``,
else the only array) or ``.pt`` (a tensor; loaded with ``weights_only=True``). Files are matched
to frames by stem (the frame's source file name without suffix) or, failing that, by the last
number in the stem (the frame index). Layout ``hwc`` (H x W x M) or ``chw``; ``auto`` takes
``chw`` for .pt (torch's convention) and ``hwc`` otherwise. Any M and any resolution; all files
must agree in shape and be floating point without NaN/inf: each violation is an error naming
the file, found before anything is written.

The cache keeps the maps at their own resolution in float16; ``-o rank=R`` stores R PCA
coefficients per pixel instead, with the mean and basis (fitted on up to 200k pixels sampled over
all files) in basis.npz. ``-o names=PATH`` (one name per line) with the text encoder gives the
cache a vocabulary, which must have the features' dimension.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from gsffkit.config import bounded, check_fields, to_dict
from gsffkit.errors import PriorError, where
from gsffkit.priors.cache import DenseFrame, frame_table
from gsffkit.priors.encoders import load_text_encoder, text_encoder_id
from gsffkit.priors.labels import parse_options
from gsffkit.priors.vocab import read_names_file
from gsffkit.structures import FrameSource

SUFFIXES = (".npy", ".npz", ".pt")
PCA_SAMPLES = 200_000  # pixels sampled for the basis (ours: enough for a stable top-64 basis)


@dataclass(frozen=True)
class FeatureOptions:
    path: str = ""
    """Folder of per-frame feature files (required)."""
    layout: str = "auto"
    """auto | hwc | chw."""
    rank: int = bounded(0, ge=0)
    """0: store the maps as they are (fp16); R > 0: R PCA coefficients per pixel + the basis."""
    names: str = ""
    """Optional names file: the cache's vocabulary (encoded with text_encoder)."""
    text_encoder: str = ""
    device: str = "auto"

    def __post_init__(self) -> None:
        check_fields(self)
        if self.layout not in ("auto", "hwc", "chw"):
            raise PriorError(f"layout {self.layout!r} is not auto, hwc or chw" + where(param="layout"))


def _last_number(stem: str) -> int | None:
    nums = re.findall(r"\d+", stem)
    return int(nums[-1]) if nums else None


class FeatureProducer:
    kind = "features"
    output = "dense"
    every = 1

    def __init__(self, source: FrameSource, options: FeatureOptions):
        if not options.path:
            raise PriorError("--priors features needs the folder of feature files: pass -o path=FOLDER"
                             + where(param="path"))
        self.source = source
        self.options = options
        self.folder = Path(options.path).expanduser()
        if not self.folder.is_dir():
            raise PriorError("feature folder does not exist" + where(path=self.folder, param="path"))
        self.files = sorted(p for p in self.folder.iterdir() if p.is_file() and p.suffix.lower() in SUFFIXES)
        if not self.files:
            raise PriorError(f"no feature files ({', '.join(SUFFIXES)}) in the folder"
                             + where(path=self.folder, param="path"))
        self.matched = self._match()
        self.names = read_names_file(options.names, param="names") if options.names else ()
        self.encoder_name = text_encoder_id(options.text_encoder or None) if self.names else ""
        self._shape: tuple[int, int, int] | None = None
        self._basis = None
        self._embeddings = None

    def _match(self) -> dict[int, Path]:
        table = frame_table(self.source)
        by_stem = {Path(r["source_name"]).stem: pos for pos, r in enumerate(table) if r["source_name"]}
        by_index = {r["index"]: pos for pos, r in enumerate(table)}
        out: dict[int, Path] = {}
        for f in self.files:
            pos = by_stem.get(f.stem)
            if pos is None:
                num = _last_number(f.stem)
                pos = by_index.get(num) if num is not None else None
            if pos is None:
                raise PriorError(f"feature file matches no frame by stem or index ({len(self.files)} files, "
                                 f"{len(table)} frames)" + where(path=f, param="path"))
            if pos in out:
                raise PriorError(f"two feature files for frame {table[pos]['index']}: {out[pos].name} and {f.name}"
                                 + where(path=f, param="path"))
            out[pos] = f
        return out

    def _load(self, f: Path) -> np.ndarray:
        try:
            if f.suffix.lower() == ".npy":
                arr = np.load(f, allow_pickle=False)
            elif f.suffix.lower() == ".npz":
                with np.load(f, allow_pickle=False) as z:
                    key = "features" if "features" in z.files else (z.files[0] if len(z.files) == 1 else None)
                    if key is None:
                        raise PriorError(f".npz holds {z.files}, none named 'features'" + where(path=f, param="path"))
                    arr = z[key]
            else:
                import torch

                t = torch.load(f, map_location="cpu", weights_only=True)
                if not isinstance(t, torch.Tensor):
                    raise PriorError(f".pt file holds a {type(t).__name__}, not a tensor" + where(path=f, param="path"))
                arr = t.float().numpy() if t.is_floating_point() else t.numpy()
        except PriorError:
            raise
        except Exception as exc:  # numpy/torch raise many types for a broken file
            raise PriorError(f"cannot read feature file: {type(exc).__name__}: {exc}"
                             + where(path=f, param="path")) from None
        if arr.ndim != 3:
            raise PriorError(f"feature map has shape {arr.shape}; expected 3 dims (HxWxM or MxHxW)"
                             + where(path=f, param="path"))
        if not np.issubdtype(arr.dtype, np.floating):
            raise PriorError(f"feature map dtype is {arr.dtype}; expected floating point" + where(path=f, param="path"))
        layout = self.options.layout
        if layout == "auto":
            layout = "chw" if f.suffix.lower() == ".pt" else "hwc"
        if layout == "chw":
            arr = np.moveaxis(arr, 0, -1)
        if not np.isfinite(arr).all():
            raise PriorError("feature map holds NaN or inf" + where(path=f, param="path"))
        if self._shape is None:
            self._shape = tuple(arr.shape)
        elif tuple(arr.shape) != self._shape:
            raise PriorError(f"feature map shape {tuple(arr.shape)} differs from the first file's {self._shape}"
                             + where(path=f, param="path"))
        return arr

    def key(self) -> dict[str, Any]:
        h = hashlib.sha256()
        for pos, f in sorted(self.matched.items()):
            h.update(f"{pos}:{f.name}:{f.stat().st_size}:{f.stat().st_mtime_ns}".encode())
        opts = {k: v for k, v in to_dict(self.options).items() if k not in ("path", "device", "text_encoder", "names")}
        return {"options": opts, "files": h.hexdigest(), "names": list(self.names), "text_encoder": self.encoder_name}

    def prepare(self) -> None:
        """Read every file once: validates them all and samples pixels for the PCA basis."""
        rng = np.random.default_rng(0)
        samples = []
        per_file = max(1, PCA_SAMPLES // max(len(self.matched), 1))
        for _, f in sorted(self.matched.items()):
            arr = self._load(f)
            if self.options.rank:
                flat = arr.reshape(-1, arr.shape[-1])
                samples.append(flat[rng.choice(len(flat), size=min(per_file, len(flat)), replace=False)])
        m = self._shape[2]
        if self.options.rank:
            if self.options.rank >= m:
                raise PriorError(f"rank {self.options.rank} must be below the feature dimension {m}"
                                 + where(param="rank"))
            x = np.concatenate(samples).astype(np.float64)
            mean = x.mean(0)
            _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
            self._basis = (mean.astype(np.float32), vt[: self.options.rank].astype(np.float32))
        if self.names:
            enc = load_text_encoder(self.options.text_encoder or None, self.options.device)
            if enc.dim != m:
                raise PriorError(f"the text encoder {enc.name} gives {enc.dim}-d embeddings but the features are "
                                 f"{m}-d" + where(param="names"))
            self._embeddings = enc.encode(list(self.names))

    def basis(self):
        return self._basis

    def meta(self) -> dict[str, Any]:
        h, w, m = self._shape
        return {"num_classes": 0, "feature_dim": int(m), "feature_resolution": [int(w), int(h)],
                "rank": int(self.options.rank), "encoder": self.encoder_name}

    def vocabulary(self):
        return self.names, self._embeddings, self.encoder_name

    def plan(self) -> list[tuple[int, bool]]:
        return [(p, True) for p in sorted(self.matched)]

    def compute(self, positions: list[int]) -> Iterator[tuple[int, DenseFrame]]:
        for pos in positions:
            arr = self._load(self.matched[pos]).astype(np.float32)
            if self._basis is not None:
                mean, basis = self._basis
                arr = (arr - mean) @ basis.T
            half = arr.astype(np.float16)
            if not np.isfinite(half).all():
                raise PriorError("feature values exceed float16's range (|x| > 65504); scale them first"
                                 + where(path=self.matched[pos], param="path"))
            yield pos, DenseFrame(half)


def feature_producer(source: FrameSource, **options) -> FeatureProducer:
    return FeatureProducer(source, parse_options(FeatureOptions, options, "features"))


__all__ = ["FeatureOptions", "FeatureProducer", "feature_producer"]
