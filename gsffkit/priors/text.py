"""Open-vocabulary text priors (the paper's section 3.3): ``text`` and the shared vocabulary part.

``text``: a detector (GroundingDINO) proposes boxes for the vocabulary's names, a segmenter
(SAM) turns each box into a mask, a text encoder embeds the names. Per frame the cache holds the
mask-id image and per mask (vocabulary index, detection score, box); reading it gives the
HxWxM map of each pixel's label embedding (kind "features").

Scores: GroundingDINO gives a sigmoid logit per (query, prompt token); a name's score for a
query is the largest over that name's tokens, a query's label the best-scoring name, and its
score that value. Queries at or above ``box_threshold`` are kept, overlapping boxes reduced by
greedy NMS (IoU > ``nms_iou``), the best ``max_detections`` sent to SAM (one mask per box).
Vocabularies longer than ``prompt_names`` are prompted in chunks (GroundingDINO reads at most
``max_text_len`` tokens) and their detections merged before NMS.

Models: local Hugging Face folders (``-o detector=PATH -o segmenter=PATH -o text_encoder=PATH``
or $GSFFKIT_DETECTOR / $GSFFKIT_SEGMENTER / $GSFFKIT_TEXT_ENCODER), loaded with
``local_files_only=True``; the text encoder defaults to the bundled all-MiniLM-L6-v2.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from gsffkit.config import bounded, check_fields, to_dict
from gsffkit.errors import PriorError, require, where
from gsffkit.priors.cache import MaskFrame, draw_masks
from gsffkit.priors.encoders import load_text_encoder, model_type, resolve_device, text_encoder_id, weights_digest
from gsffkit.priors.labels import parse_options
from gsffkit.priors.vocab import is_void, resolve_vocabulary
from gsffkit.structures import FrameSource

log = logging.getLogger(__name__)

ENV = {"detector": "GSFFKIT_DETECTOR", "segmenter": "GSFFKIT_SEGMENTER", "text_encoder": "GSFFKIT_TEXT_ENCODER"}
NOT_IN_KEY = ("detector", "segmenter", "text_encoder", "device", "batch")  # paths/devices: identified by digest


@dataclass(frozen=True)
class TextOptions:
    detector: str = ""
    """GroundingDINO folder (transformers format); default $GSFFKIT_DETECTOR."""
    segmenter: str = ""
    """SAM folder (transformers format); default $GSFFKIT_SEGMENTER."""
    text_encoder: str = ""
    """CLIP / sentence-embedding folder; default $GSFFKIT_TEXT_ENCODER, else the bundled all-MiniLM-L6-v2."""
    vocab: str = ""
    """replica | scannet20 | nyu40 | sequence | PATH.txt; default: the sequence's class names."""
    box_threshold: float = bounded(0.35, ge=0.0, le=1.0)
    """Detection score to keep a box (GroundingDINO's demo default)."""
    nms_iou: float = bounded(0.5, ge=0.0, le=1.0)
    """Boxes overlapping a better one by more than this IoU are dropped (ours)."""
    max_detections: int = bounded(50, ge=1)
    """Boxes per frame sent to the segmenter (ours)."""
    prompt_names: int = bounded(40, ge=1)
    """Names per detector prompt (ours: 40 short names stay well under 256 tokens)."""
    batch: int = bounded(4, ge=1)
    """Frames per detector forward (ours)."""
    every: int = bounded(1, ge=1)
    """Prior on every k-th frame; the others use the nearest (OVO-SLAM uses 10)."""
    device: str = "auto"
    """auto | cpu | cuda."""

    def __post_init__(self) -> None:
        check_fields(self)


def model_folder(value: str, role: str, expect: tuple[str, ...], what: str) -> Path:
    """The folder for ``role`` (option or env var), checked to be a Hugging Face ``expect`` model."""
    value = value or os.environ.get(ENV[role], "")
    if not value:
        raise PriorError(f"text priors need a local {what} folder (Hugging Face format): pass -o {role}=PATH "
                         f"or set {ENV[role]}" + where(param=role))
    folder = Path(value).expanduser()
    mtype = model_type(folder, role)
    if mtype not in expect:
        raise PriorError(f"{role} folder holds a {mtype or 'unknown'!r} model, not {what} ({', '.join(expect)})"
                         + where(path=folder, param=role))
    return folder.resolve()


class VocabularyMixin:
    """Vocabulary names + text encoder shared by text and oracle-text."""

    output = "features"

    def _init_vocabulary(self, source: FrameSource, vocab: str, encoder: str, device: str) -> None:
        self.vocab_id, self.names = resolve_vocabulary(vocab or None, tuple(source.info.class_names))
        self.encoder_spec = encoder or None
        self.encoder_name = text_encoder_id(self.encoder_spec)  # checks the folder before anything runs
        self.device = device
        self._embeddings: np.ndarray | None = None

    @property
    def prompted(self) -> list[int]:
        """Vocabulary indices that are named in prompts / assigned (void-like names are not)."""
        return [i for i, n in enumerate(self.names) if not is_void(n)]

    def _encode(self) -> None:
        if self._embeddings is None:
            enc = load_text_encoder(self.encoder_spec, self.device)
            self._embeddings = enc.encode(list(self.names))
            self.dim = enc.dim

    def vocabulary(self):
        self._encode()
        return self.names, self._embeddings, self.encoder_name

    def meta(self) -> dict[str, Any]:
        self._encode()
        return {"num_classes": 0, "feature_dim": int(self.dim), "encoder": self.encoder_name,
                "vocab": self.vocab_id}

    def plan(self) -> list[tuple[int, bool]]:
        return [(p, True) for p in range(0, len(self.source), self.every)]


class TextProducer(VocabularyMixin):
    kind = "text"

    def __init__(self, source: FrameSource, options: TextOptions):
        self.source = source
        self.options = options
        self.every = int(options.every)
        self.detector_dir = model_folder(options.detector, "detector", ("grounding-dino",), "GroundingDINO")
        self.segmenter_dir = model_folder(options.segmenter, "segmenter", ("sam",), "SAM")
        self._init_vocabulary(source, options.vocab, options.text_encoder, options.device)
        if not self.prompted:
            raise PriorError("the vocabulary has no names to detect" + where(param="vocab"))
        self._models = None

    def key(self) -> dict[str, Any]:
        opts = {k: v for k, v in to_dict(self.options).items() if k not in NOT_IN_KEY}
        info = self.source.info
        return {"options": opts, "vocabulary": list(self.names), "text_encoder": self.encoder_name,
                "detector": f"{self.detector_dir.name}:{weights_digest(self.detector_dir)}",
                "segmenter": f"{self.segmenter_dir.name}:{weights_digest(self.segmenter_dir)}",
                "resolution": [info.intrinsics.width, info.intrinsics.height]}

    def prepare(self) -> None:
        self._encode()
        if self._models is not None:
            return
        tr = require("transformers", "priors", "text priors")
        dev = resolve_device(self.device)
        try:
            dproc = tr.AutoProcessor.from_pretrained(str(self.detector_dir), local_files_only=True)
            det = tr.AutoModelForZeroShotObjectDetection.from_pretrained(str(self.detector_dir), local_files_only=True)
        except (OSError, ValueError, KeyError) as exc:
            raise PriorError(f"cannot load the detector: {str(exc).splitlines()[0]}"
                             + where(path=self.detector_dir, param="detector")) from exc
        try:
            sproc = tr.SamProcessor.from_pretrained(str(self.segmenter_dir), local_files_only=True)
            seg = tr.SamModel.from_pretrained(str(self.segmenter_dir), local_files_only=True)
        except (OSError, ValueError, KeyError) as exc:
            raise PriorError(f"cannot load the segmenter: {str(exc).splitlines()[0]}"
                             + where(path=self.segmenter_dir, param="segmenter")) from exc
        self._models = (dproc, det.to(dev).eval(), sproc, seg.to(dev).eval(), dev)
        self._chunks = self._prompt_chunks(dproc.tokenizer, int(getattr(det.config, "max_text_len", 256)))
        log.info("text priors: detector %s, segmenter %s, encoder %s, %d names in %d prompt(s), on %s",
                 self.detector_dir.name, self.segmenter_dir.name, self.encoder_name, len(self.prompted),
                 len(self._chunks), dev)

    def _prompt_chunks(self, tokenizer, max_len: int) -> list[tuple[str, list[tuple[int, list[int]]]]]:
        """[(prompt, [(vocabulary index, token positions)])], each prompt within ``max_len`` tokens."""
        chunks, pending = [], list(self.prompted)
        while pending:
            take = pending[:self.options.prompt_names]
            while True:
                prompt, spans = self._spans(tokenizer, take)
                if len(tokenizer(prompt)["input_ids"]) <= max_len or len(take) == 1:
                    break
                take = take[:max(1, len(take) // 2)]
            chunks.append((prompt, spans))
            pending = pending[len(take):]
        return chunks

    def _spans(self, tokenizer, indices: list[int]) -> tuple[str, list[tuple[int, list[int]]]]:
        parts, ranges, pos = [], [], 0
        for i in indices:
            name = self.names[i].lower()
            ranges.append((i, pos, pos + len(name)))
            parts.append(name)
            pos += len(name) + 3  # " . "
        prompt = " . ".join(parts) + " ."
        offsets = tokenizer(prompt, return_offsets_mapping=True)["offset_mapping"]
        spans = []
        for i, s, e in ranges:
            toks = [t for t, (a, b) in enumerate(offsets) if b > a and a >= s and b <= e]
            if toks:
                spans.append((i, toks))
        return prompt, spans

    def compute(self, positions: list[int]) -> Iterator[tuple[int, MaskFrame]]:
        for start in range(0, len(positions), self.options.batch):
            chunk = positions[start:start + self.options.batch]
            images = [_uint8(self.source[p].rgb) for p in chunk]
            dets = self._detect(images)
            for pos, img, (boxes, labels, scores) in zip(chunk, images, dets):
                yield pos, self._segment(img, boxes, labels, scores)

    def _detect(self, images: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        import torch

        dproc, det, _, _, dev = self._models
        per_image: list[list[np.ndarray]] = [[] for _ in images]
        for prompt, spans in self._chunks:
            if not spans:
                continue
            inputs = dproc(images=images, text=[prompt] * len(images), return_tensors="pt")
            inputs = {k: v.to(dev) if hasattr(v, "to") else v for k, v in inputs.items()}
            with torch.inference_mode():
                out = det(**inputs)
            probs = out.logits.sigmoid().float().cpu().numpy()  # (B, Q, T)
            boxes = out.pred_boxes.float().cpu().numpy()  # (B, Q, 4) cx cy w h, normalised
            cls = np.stack([probs[..., toks].max(-1) for _, toks in spans], -1)  # (B, Q, names)
            vocab_idx = np.array([i for i, _ in spans])
            for b, img in enumerate(images):
                h, w = img.shape[:2]
                best = cls[b].argmax(-1)
                score = cls[b].max(-1)
                cx, cy, bw, bh = boxes[b].T
                xyxy = np.stack([(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h], 1)
                xyxy = np.clip(xyxy, 0, [w, h, w, h])
                keep = score >= self.options.box_threshold
                per_image[b].append(np.concatenate([xyxy[keep], vocab_idx[best[keep]][:, None],
                                                    score[keep][:, None]], 1))
        out = []
        for rows in per_image:
            d = np.concatenate(rows) if rows else np.zeros((0, 6))
            d = d[nms(d[:, :4], d[:, 5], self.options.nms_iou)][: self.options.max_detections]
            out.append((d[:, :4].astype(np.float32), d[:, 4].astype(np.int32), d[:, 5].astype(np.float32)))
        return out

    def _segment(self, img: np.ndarray, boxes: np.ndarray, labels: np.ndarray, scores: np.ndarray) -> MaskFrame:
        import torch

        _, _, sproc, seg, dev = self._models
        h, w = img.shape[:2]
        if not len(boxes):
            return MaskFrame.empty(h, w)
        masks = []
        for s in range(0, len(boxes), 16):
            inputs = sproc(images=img, input_boxes=[boxes[s:s + 16].tolist()], return_tensors="pt")
            sizes = (inputs["original_sizes"].cpu(), inputs["reshaped_input_sizes"].cpu())
            inputs = {k: v.to(dev) for k, v in inputs.items()}
            with torch.inference_mode():
                out = seg(**inputs, multimask_output=False)
            m = sproc.image_processor.post_process_masks(out.pred_masks.float().cpu(), *sizes)[0]  # (n, 1, H, W)
            masks += [np.asarray(x[0], bool) for x in m]
        ids, _ = draw_masks(masks, h, w)
        return MaskFrame(ids, labels, scores, boxes.astype(np.float32))


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Greedy non-maximum suppression: indices kept, best score first."""
    order = np.argsort(-scores, kind="stable")
    keep = []
    area = np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)
    while order.size:
        i = order[0]
        keep.append(i)
        rest = order[1:]
        xx0 = np.maximum(boxes[i, 0], boxes[rest, 0])
        yy0 = np.maximum(boxes[i, 1], boxes[rest, 1])
        xx1 = np.minimum(boxes[i, 2], boxes[rest, 2])
        yy1 = np.minimum(boxes[i, 3], boxes[rest, 3])
        inter = np.clip(xx1 - xx0, 0, None) * np.clip(yy1 - yy0, 0, None)
        union = area[i] + area[rest] - inter
        ov = np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
        order = rest[ov <= iou]
    return np.array(keep, dtype=np.int64)


def _uint8(rgb: np.ndarray) -> np.ndarray:
    return (np.clip(np.asarray(rgb, np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def text_producer(source: FrameSource, **options) -> TextProducer:
    return TextProducer(source, parse_options(TextOptions, options, "text"))


__all__ = ["TextOptions", "TextProducer", "VocabularyMixin", "model_folder", "nms", "text_producer"]
