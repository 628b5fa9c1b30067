"""Text queries on a finished map: "where is the chair?" (``gsffkit query``, ``pipeline.query``).

Every query is embedded with the text encoder; what is selected depends on how the run learned
its semantics:

- feature-prior runs (checkpoint/decoder.safetensors, paper eq. 11-12): each Gaussian's feature
  is decoded, phi = o(f) / |o(f)|, and scored with LangSplat's canonical-negative relevancy
      rel(phi, q) = min_i  exp(phi.q) / (exp(phi.q) + exp(phi.c_i)),
  c_i the embeddings of the canonical phrases "object", "things", "stuff", "texture"
  (:data:`CANONICAL`); a Gaussian matches when rel >= ``threshold``. ``similarity`` is the mean
  cosine phi.q over the matching Gaussians; the vocabulary entry nearest to the query is reported
  too. The run's vocabulary must come from the same encoder as the query (checked by name).
- label-prior runs: the query goes to the nearest class name by cosine of the text embeddings
  (void excluded; ``_`` read as a space), ``similarity`` is that cosine, and the matching
  Gaussians are those whose decoded label (eq. 10 argmax of their feature) is that class; their
  per-Gaussian and per-pixel relevancy is the class's softmax probability over the label channels.

Outputs per query, in ``<out>/<slug>/`` (default out: ``<run>/queries``), written atomically:
``result.json`` (the :class:`QueryMatch` numbers), ``gaussians.ply`` (3DGS PLY: every Gaussian,
the matching ones in the highlight colour and the others grey; or, with ``keep_only``, only the
matching ones in their own colours) and ``relevancy_<frame>.png`` per requested processed frame
(8-bit grey, relevancy x 255, 0 where the map does not cover the pixel).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from gsffkit.atomic import atomic_dir
from gsffkit.config import bounded, check_fields, from_dict
from gsffkit.errors import ConfigError, GsffError, PriorError, where

log = logging.getLogger(__name__)

CANONICAL: tuple[str, ...] = ("object", "things", "stuff", "texture")
"""LangSplat's (and LERF's) canonical negative phrases."""


@dataclass(frozen=True)
class QueryConfig:
    threshold: float = bounded(0.6, ge=0, le=1)
    """Relevancy a Gaussian of a feature-prior run needs to match (ours, measured on the synthetic
    room: a Gaussian whose decoded feature equals the query's embedding scores 0.62-0.66 against
    the canonical phrases with MiniLM, one of another class at most 0.57; benchmarks/priors_miou.py)."""
    min_alpha: float = bounded(0.5, ge=0, le=1)
    """Pixels whose rendered opacity is below this are 0 in the relevancy images (ours)."""
    highlight: tuple[float, float, float] = (1.0, 0.1, 0.1)
    """RGB of the matching Gaussians in the highlighted PLY (ours)."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class QueryMatch:
    """The answer to one query (``to_dict`` is result.json)."""

    query: str
    mode: str  # "features" (eq. 12 / relevancy) | "labels" (nearest class)
    rule: str
    threshold: float | None  # features mode only
    count: int  # matching Gaussians
    total: int  # Gaussians in the map
    bbox_min: tuple[float, float, float] | None  # world frame, metres; None when nothing matched
    bbox_max: tuple[float, float, float] | None
    centroid: tuple[float, float, float] | None  # mean of the matching Gaussians' centres
    similarity: float | None
    matched_class: str | None  # labels mode: the nearest class name
    matched_class_id: int | None
    nearest_vocabulary: str | None  # features mode: the vocabulary entry nearest to the query
    nearest_vocabulary_similarity: float | None
    max_relevancy: float
    mean_relevancy: float  # over the matching Gaussians (nan when none)
    folder: Path
    images: tuple[Path, ...] = ()
    selected: np.ndarray = field(default=None, repr=False, compare=False)  # bool [N]
    relevancy: np.ndarray = field(default=None, repr=False, compare=False)  # float32 [N]

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("selected", "relevancy")}
        d["folder"] = str(self.folder)
        d["images"] = [p.name for p in self.images]
        for k in ("bbox_min", "bbox_max", "centroid"):
            d[k] = list(d[k]) if d[k] is not None else None
        for k, v in d.items():
            if isinstance(v, float) and not math.isfinite(v):
                d[k] = None
        return d


@dataclass(frozen=True)
class QueryOutcome:
    run_dir: Path
    out_dir: Path
    encoder: str
    results: tuple[QueryMatch, ...]


def relevancy(decoded: torch.Tensor, query: torch.Tensor, canonical: torch.Tensor) -> torch.Tensor:
    """LangSplat's relevancy of features [..., M] (normalised here) to the unit query [M] against
    the unit canonical embeddings [C, M]: min_i softmax([phi.q, phi.c_i])[0] -> [...]."""
    phi = torch.nn.functional.normalize(decoded, dim=-1)
    sq = phi @ query
    sc = phi @ canonical.transpose(0, 1)
    return torch.sigmoid(sq[..., None] - sc).amin(-1)


def _slug(text: str) -> str:
    s = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")
    return s[:60] or "query"


def _readable(name: str) -> str:
    return " ".join(str(name).replace("_", " ").replace("-", " ").split())


def _encode(encoder, texts: list[str]) -> torch.Tensor:
    e = np.asarray(encoder.encode(list(texts)), dtype=np.float32)
    e = e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-12)
    return torch.as_tensor(e)


def _check_queries(queries: Sequence[str]) -> list[str]:
    qs = [str(q).strip() for q in queries]
    if not qs:
        raise ConfigError("no query given: pass one or more texts, e.g. \"chair\"" + where(param="query"))
    for q in qs:
        if not q:
            raise ConfigError("a query is empty; give a text such as \"chair\"" + where(param="query"))
    slugs = [_slug(q) for q in qs]
    dup = next((q for q, s in zip(qs, slugs) if slugs.count(s) > 1), None)
    if dup is not None:
        raise ConfigError(f"queries name the same output folder '{_slug(dup)}'; give each query once"
                          + where(param="query"))
    return qs


def _load_encoder(encoder, device: str):
    if encoder is not None and not isinstance(encoder, str):
        return encoder
    from gsffkit.priors.encoders import load_text_encoder

    return load_text_encoder(encoder, device=device)


def _render_settings(run_dir: Path):
    from gsffkit.engine.render import RenderSettings

    try:
        doc = json.loads((run_dir / "config.json").read_text())
        return from_dict(RenderSettings, doc["engine"]["render"])
    except (OSError, KeyError, TypeError, ValueError, GsffError) as exc:
        log.debug("render settings not read from %s (%s); using defaults", run_dir, exc)
        return RenderSettings()


def _frame_poses(run_dir: Path, info, frames: Sequence[int]) -> list[tuple[int, np.ndarray]]:
    """(frame index, world_to_cam) of each requested processed frame."""
    from gsffkit.geometry import invert_se3
    from gsffkit.runinfo import RunPaths
    from gsffkit.trajectory import read_tum

    if not frames:
        return []
    processed = {int(i): k for k, i in enumerate(info.frame_indices)}
    missing = [int(f) for f in frames if int(f) not in processed]
    if missing:
        raise ConfigError(f"frame {missing[0]} was not processed by the run (it processed {len(processed)} frames, "
                          f"{min(processed)}..{max(processed)})" + where(frame=missing[0], param="--frames"))
    traj = read_tum(RunPaths(run_dir).trajectory)
    return [(int(f), invert_se3(traj.cam_to_world[processed[int(f)]])) for f in frames]


def query_run(run_dir: str | Path, queries: Sequence[str], *, encoder=None, config: QueryConfig = QueryConfig(),
              out: str | Path | None = None, frames: Sequence[int] = (), keep_only: bool = False,
              overwrite: bool = False, device: str = "cpu") -> QueryOutcome:
    """Answer ``queries`` on the run in ``run_dir`` (rules in the module docstring).

    ``encoder``: a text encoder object (``name``, ``encode``), a spec for
    :func:`gsffkit.priors.encoders.load_text_encoder`, or None (its default). ``frames``: processed
    frame indices to write relevancy images for. Every input is checked, and every output folder
    found free (or ``overwrite``), before anything is written.
    """
    from gsffkit.engine.checkpoint import load_decoder, load_map
    from gsffkit.engine.features import decode_labels
    from gsffkit.runinfo import RunPaths, read_run_info
    from gsffkit.structures import Intrinsics

    run_dir = Path(run_dir)
    qs = _check_queries(queries)
    info = read_run_info(run_dir)
    paths = RunPaths(run_dir)
    if not paths.map.is_file():
        raise PriorError("the run has no map checkpoint to query" + where(path=paths.map))
    decoder = load_decoder(paths.checkpoint, device=device)
    K = int(info.num_classes)
    if decoder is None and K < 2:
        raise PriorError(f"the run has no semantic features (priors '{info.priors}'); queries need a run with label "
                         f"or feature priors" + where(path=run_dir))
    if decoder is not None and decoder.vocabulary is None:
        raise PriorError("the run's feature prior carried no vocabulary, so its decoded features cannot be compared "
                         "with text" + where(path=run_dir))
    poses = _frame_poses(run_dir, info, frames)
    out_dir = Path(out) if out is not None else run_dir / "queries"
    folders = [out_dir / _slug(q) for q in qs]
    for f in folders:
        if f.exists() and not overwrite:
            raise GsffError(f"query output already exists (pass --overwrite to replace it)" + where(path=f))
    enc = _load_encoder(encoder, device)
    gmap = load_map(paths.checkpoint, device=device)
    q_emb = _encode(enc, qs).to(device)
    if decoder is not None:
        voc = decoder.vocabulary
        if enc.name != voc.encoder or int(q_emb.shape[1]) != voc.dim:
            raise PriorError(f"the run's vocabulary was embedded with encoder '{voc.encoder}' ({voc.dim}-d) but the "
                             f"query encoder is '{enc.name}' ({int(q_emb.shape[1])}-d); pass the same encoder"
                             + where(path=run_dir, param="encoder"))
        mode = "features"
        canon = _encode(enc, list(CANONICAL)).to(device)
        vocab = torch.as_tensor(voc.embeddings, dtype=torch.float32, device=device)
        with torch.no_grad():
            decoded = decoder(gmap.features)
    else:
        mode = "labels"
        names = tuple(info.class_names) or tuple(f"class {i}" for i in range(K))
        class_emb = _encode(enc, [_readable(n) for n in names[1:K]]).to(device)
        labels = decode_labels(gmap.features, K)
        probs = torch.softmax(gmap.features[:, 1:K], dim=-1)
    intr = Intrinsics.from_dict(info.extra["intrinsics"]) if poses else None
    settings = _render_settings(run_dir) if poses else None
    means = gmap.means.detach().cpu().numpy()
    results = []
    for qi, (q, folder) in enumerate(zip(qs, folders, strict=True)):
        qv = q_emb[qi]
        if mode == "features":
            rel = relevancy(decoded, qv, canon)
            sel = rel >= config.threshold
            cos = torch.nn.functional.normalize(decoded, dim=-1) @ qv
            similarity = float(cos[sel].mean()) if bool(sel.any()) else None
            vs = vocab @ qv
            near, near_sim = voc.names[int(vs.argmax())], float(vs.max())
            cls_name, cls_id = None, None
            rule = ("LangSplat relevancy min_i softmax(phi.q, phi.c_i)[q], phi = o(f)/|o(f)|, c_i in "
                    f"{list(CANONICAL)}; match when >= threshold")
        else:
            sims = class_emb @ qv
            j = int(sims.argmax())
            cls_id, cls_name, similarity = j + 1, names[j + 1], float(sims[j])
            sel = labels == cls_id
            rel = probs[:, j]
            near, near_sim = None, None
            rule = "nearest class name by text-embedding cosine; match when the Gaussian's argmax label is that class"
        sel_np = sel.cpu().numpy()
        rel_np = rel.detach().float().cpu().numpy()
        pts = means[sel_np]
        bbox = (tuple(float(v) for v in pts.min(0)), tuple(float(v) for v in pts.max(0))) if len(pts) else (None, None)
        centroid = tuple(float(v) for v in pts.mean(0)) if len(pts) else None
        images = []
        files: dict[str, bytes] = {}
        for frame, w2c in poses:
            img = _relevancy_image(gmap, intr, w2c, settings, config, mode, decoder, qv,
                                   canon if mode == "features" else None, cls_id if mode == "labels" else None, K)
            name = f"relevancy_{frame:06d}.png"
            files[name] = img
            images.append(folder / name)
        files["gaussians.ply"] = _ply(gmap, sel_np, keep_only, config)
        match = QueryMatch(
            query=q, mode=mode, rule=rule, threshold=config.threshold if mode == "features" else None,
            count=int(sel_np.sum()), total=len(gmap), bbox_min=bbox[0], bbox_max=bbox[1], centroid=centroid,
            similarity=similarity, matched_class=cls_name, matched_class_id=cls_id, nearest_vocabulary=near,
            nearest_vocabulary_similarity=near_sim, max_relevancy=float(rel_np.max()) if len(rel_np) else float("nan"),
            mean_relevancy=float(rel_np[sel_np].mean()) if sel_np.any() else float("nan"), folder=folder,
            images=tuple(images), selected=sel_np, relevancy=rel_np)
        doc = dict(match.to_dict(), run=str(run_dir), encoder=enc.name, keep_only=keep_only)
        files["result.json"] = (json.dumps(doc, indent=1, allow_nan=False) + "\n").encode()
        with atomic_dir(folder, overwrite=overwrite, what="query output") as tmp:
            for name, data in files.items():
                (tmp / name).write_bytes(data)
        log.info("query %r: %d of %d Gaussians (%s) -> %s", q, match.count, match.total, mode, folder)
        results.append(match)
    return QueryOutcome(run_dir, out_dir, enc.name, tuple(results))


def pixel_scores(out, mode: str, qv: torch.Tensor, config: QueryConfig, *, decoder=None, canon=None,
                 cls_id: int | None = None, K: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(relevancy [H, W], match [H, W] bool) of a render ``out`` (features rendered) for one query,
    by the same rule as the Gaussians: features mode relevancy >= threshold, labels mode the
    pixel's decoded label is ``cls_id`` (relevancy: that class's softmax probability); pixels with
    rendered opacity < ``min_alpha`` are 0 / no match."""
    from gsffkit.engine.features import decode_labels

    if mode == "features":
        rel = relevancy(decoder(out.features), qv, canon)
        match = rel >= config.threshold
    else:
        rel = torch.softmax(out.features[..., 1:K], dim=-1)[..., cls_id - 1]
        match = decode_labels(out.features, K) == cls_id
    covered = out.alpha.reshape(rel.shape) >= config.min_alpha
    return torch.where(covered, rel, torch.zeros_like(rel)), match & covered


def render_view(gmap, intr, w2c, settings):
    """The map rendered with features at ``w2c`` ([4, 4] world_to_cam)."""
    from gsffkit.engine.render import Camera, render

    cam = Camera.from_intrinsics(intr, torch.as_tensor(w2c, dtype=gmap.means.dtype, device=gmap.means.device))
    with torch.no_grad():
        return render(gmap.means, gmap.log_scales, gmap.opacity_logits, gmap.colors, cam, features=gmap.features,
                      render_features=True, settings=settings)


def _relevancy_image(gmap, intr, w2c, settings, config: QueryConfig, mode: str, decoder, qv, canon, cls_id, K) -> bytes:
    import cv2

    with torch.no_grad():
        rel, _ = pixel_scores(render_view(gmap, intr, w2c, settings), mode, qv, config, decoder=decoder, canon=canon,
                              cls_id=cls_id, K=K)
    img = np.clip(np.rint(rel.float().cpu().numpy() * 255.0), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - cv2 encodes any uint8 image
        raise GsffError("could not encode a relevancy image")
    return buf.tobytes()


def _ply(gmap, sel: np.ndarray, keep_only: bool, config: QueryConfig) -> bytes:
    from gsffkit.export.ply import gaussians_ply_bytes

    means = gmap.means.detach().cpu().numpy()
    log_scales = gmap.log_scales.detach().cpu().numpy()
    opac = gmap.opacity_logits.detach().cpu().numpy()
    colors = gmap.colors.detach().cpu().numpy().astype(np.float64)
    if keep_only:
        return gaussians_ply_bytes(means[sel], log_scales[sel], opac[sel], colors[sel])
    grey = np.clip(colors @ np.array([0.299, 0.587, 0.114]), 0.0, 1.0)[:, None] * 0.6 + 0.2
    shown = np.repeat(grey, 3, axis=1)
    shown[sel] = np.asarray(config.highlight, dtype=np.float64)
    return gaussians_ply_bytes(means, log_scales, opac, shown)
