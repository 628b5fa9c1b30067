"""``oracle-text``: for measurement only. The detector and segmenter are replaced by the
sequence's ground-truth label regions, corrupted the way a real detector errs; the text encoder
is the real one, so the feature-field path (eq. 11-12) can be measured end to end on data with
known answers. Never use it as a stand-in for real priors: it reads ground truth.

Per frame, every connected region (8-connected) of each labelled class at least ``min_area``
pixels large is one "detection". With per-frame seeded draws: it is missed with probability
``missed``; its box (the region's bounding box) has each edge moved by Normal(0, ``jitter`` x
the box's side), and the mask keeps only the region's pixels inside the jittered box; its label
is swapped to a uniformly drawn other vocabulary name with probability ``swap``. Scores are 1.
Class ids map to vocabulary indices by name (identity for the sequence's own names, the default).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from gsffkit.config import bounded, check_fields, to_dict
from gsffkit.errors import PriorError, where
from gsffkit.priors.cache import MaskFrame, draw_masks
from gsffkit.priors.labels import num_classes_of, parse_options, require_labels
from gsffkit.priors.text import VocabularyMixin
from gsffkit.structures import FrameSource


@dataclass(frozen=True)
class OracleOptions:
    missed: float = bounded(0.1, ge=0.0, le=1.0)
    """Probability a region is not detected (0.1: the issue's realistic corruption)."""
    swap: float = bounded(0.05, ge=0.0, le=1.0)
    """Probability a detection gets another name (0.05: the issue's realistic corruption)."""
    jitter: float = bounded(0.05, ge=0.0, le=0.5)
    """Box-edge noise, std as a fraction of the box side (ours)."""
    min_area: int = bounded(16, ge=0)
    """Regions smaller than this many pixels are never detected (ours)."""
    seed: int = bounded(0, ge=0)
    text_encoder: str = ""
    """Text encoder folder; default $GSFFKIT_TEXT_ENCODER, else the bundled all-MiniLM-L6-v2."""
    vocab: str = ""
    """Default: the sequence's class names (label index == class id)."""
    every: int = bounded(1, ge=1)
    device: str = "auto"

    def __post_init__(self) -> None:
        check_fields(self)


class OracleProducer(VocabularyMixin):
    kind = "oracle-text"

    def __init__(self, source: FrameSource, options: OracleOptions):
        require_labels(source, self.kind)
        self.source = source
        self.options = options
        self.every = int(options.every)
        self._init_vocabulary(source, options.vocab, options.text_encoder, options.device)
        k = num_classes_of(source)
        names = tuple(source.info.class_names)
        index = {n.strip().lower(): i for i, n in enumerate(self.names)}
        self.class_to_vocab = np.full(k, -1, np.int64)
        for c in range(1, k):
            if c < len(names) and names[c].strip().lower() in index:
                self.class_to_vocab[c] = index[names[c].strip().lower()]
            elif self.vocab_id == "sequence":
                self.class_to_vocab[c] = c
        if not (self.class_to_vocab >= 0).any():
            raise PriorError("no class name of the sequence is in the vocabulary" + where(param="vocab"))

    def key(self) -> dict[str, Any]:
        opts = {k: v for k, v in to_dict(self.options).items() if k not in ("text_encoder", "device")}
        return {"options": opts, "vocabulary": list(self.names), "text_encoder": self.encoder_name}

    def prepare(self) -> None:
        self._encode()

    def compute(self, positions: list[int]) -> Iterator[tuple[int, MaskFrame]]:
        import cv2

        o = self.options
        choices = np.array(self.prompted)
        for pos in positions:
            labels = np.asarray(self.source[pos].labels)
            h, w = labels.shape
            rng = np.random.default_rng([o.seed, pos])
            masks, rows = [], []
            for c in np.unique(labels[labels > 0]):
                if c >= len(self.class_to_vocab) or self.class_to_vocab[c] < 0:
                    continue
                n, comp, stats, _ = cv2.connectedComponentsWithStats((labels == c).astype(np.uint8), connectivity=8)
                for r in range(1, n):
                    x, y, bw, bh, area = (int(v) for v in stats[r])
                    missed, noise, swap, other = rng.random(), rng.normal(0.0, 1.0, 4), rng.random(), rng.random()
                    if area < o.min_area or missed < o.missed:
                        continue
                    box = np.array([x, y, x + bw, y + bh], np.float64)
                    box += noise * o.jitter * np.array([bw, bh, bw, bh])
                    box = np.clip(np.round(box), 0, [w, h, w, h]).astype(np.int64)
                    if box[2] <= box[0] or box[3] <= box[1]:
                        continue
                    m = np.zeros((h, w), bool)
                    m[box[1]:box[3], box[0]:box[2]] = comp[box[1]:box[3], box[0]:box[2]] == r
                    if not m.any():
                        continue
                    label = int(self.class_to_vocab[c])
                    if swap < o.swap and len(choices) > 1:
                        others = choices[choices != label]
                        label = int(others[min(int(other * len(others)), len(others) - 1)])
                    masks.append(m)
                    rows.append((label, *box))
            if not masks:
                yield pos, MaskFrame.empty(h, w)
                continue
            ids, _ = draw_masks(masks, h, w)
            table = np.array(rows, np.int64)
            yield pos, MaskFrame(ids, table[:, 0].astype(np.int32), np.ones(len(rows), np.float32),
                                 table[:, 1:].astype(np.float32))


def oracle_producer(source: FrameSource, **options) -> OracleProducer:
    return OracleProducer(source, parse_options(OracleOptions, options, "oracle-text"))


__all__ = ["OracleOptions", "OracleProducer", "oracle_producer"]
