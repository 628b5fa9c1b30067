"""Checkpoints of the SLAM loop: written at every keyframe and at the end, read by resume.

    checkpoint/
        map.safetensors     the GaussianMap (gsffkit.engine.gaussians)
        state.safetensors   poses [F, 4, 4] float64, keyframe poses [K, 4, 4], keyframe
                            visibility [K, N] uint8 (aligned with the map), RNG state
        state.json          position, frame indices, keyframes, window, counters, timings,
                            the resolved config and the sequence fingerprint
        decoder.safetensors feature-prior runs only: the eq. 11 decoder (weight [M, N], bias
                            [M]), its Adam moments and the vocabulary embeddings [L, M] (names
                            and encoder in state.json "decoder")

The folder is replaced as a whole (gsffkit.atomic.atomic_dir), so a kill leaves the previous
checkpoint or the new one. state.json, written last, holds the sha256 of both safetensors
files; every reader (resume, eval, export) verifies them first, so a damaged checkpoint is a
one-line error naming the file instead of a traceback or silently different numbers. Resuming
also checks that the config and the observations match the ones the checkpoint was written
with; the RNG state makes the continuation bit-identical.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import torch

from gsffkit.atomic import atomic_dir
from gsffkit.config import to_dict
from gsffkit.engine.features import FeatureDecoder
from gsffkit.engine.gaussians import GaussianMap
from gsffkit.engine.keyframes import Keyframe, KeyframeSet
from gsffkit.engine.loops import LoopClosure
from gsffkit.engine.quality import FrameQuality
from gsffkit.engine.state import SlamState
from gsffkit.errors import EngineError, where
from gsffkit.hashing import sha256_file

SCHEMA = 1
CHECKSUMMED = ("map.safetensors", "state.safetensors")
DECODER = "decoder.safetensors"


def exists(folder: str | Path) -> bool:
    folder = Path(folder)
    return (folder / "state.json").is_file() and (folder / "map.safetensors").is_file()


def _fingerprint(observations: Sequence) -> dict:
    n = len(observations)
    first = observations[0] if n else None
    return {"count": n, "first_index": int(first.index) if first is not None else -1,
            "size": [int(first.intrinsics.width), int(first.intrinsics.height)] if first is not None else []}


def save(folder: str | Path, state: SlamState, cfg, observations: Sequence) -> None:
    """Write ``state`` into ``folder``."""
    from safetensors.torch import save_file

    folder = Path(folder)
    kfs = state.keyframes.keyframes
    n = len(state.gmap)
    vis = torch.zeros(len(kfs), n, dtype=torch.uint8)
    for i, kf in enumerate(kfs):
        v = kf.visible.detach().to("cpu").reshape(-1)[:n]
        vis[i, : v.numel()] = v.to(torch.uint8)
    tensors = {
        "world_to_cams": torch.stack(state.world_to_cams).double() if state.world_to_cams else torch.zeros(0, 4, 4, dtype=torch.float64),
        "keyframe_world_to_cams": torch.stack([k.world_to_cam.double().cpu() for k in kfs]) if kfs else torch.zeros(0, 4, 4, dtype=torch.float64),
        "keyframe_visibility": vis,
        "visibility_lengths": torch.tensor([min(k.visible.numel(), n) for k in kfs], dtype=torch.int64),
        "keyframe_exposure": torch.tensor([list(k.exposure) for k in kfs], dtype=torch.float64).reshape(-1, 2),
        "rng_state": state.generator.get_state(),
    }
    meta = {
        "schema": SCHEMA,
        "position": state.position,
        "frame_indices": list(state.frame_indices),
        "keyframe_positions": [k.position for k in kfs],
        "keyframe_indices": [k.index for k in kfs],
        "window": list(state.keyframes.window),
        "scene_radius": state.scene_radius,
        "frames_since_keyframe": state.frames_since_keyframe,
        "timings": state.timings,
        "counts": state.counts,
        "quality": [q.to_dict() for q in state.quality],
        "loops": [c.to_dict() for c in state.loops],
        "config": to_dict(cfg),
        "observations": _fingerprint(observations),
    }
    written = CHECKSUMMED
    if state.decoder is not None:
        voc = state.decoder.vocabulary
        meta["decoder"] = {"in_dim": state.decoder.in_dim, "out_dim": state.decoder.out_dim,
                           "vocabulary": list(voc.names) if voc is not None else None,
                           "encoder": voc.encoder if voc is not None else ""}
        written = CHECKSUMMED + (DECODER,)
    with atomic_dir(folder, overwrite=True, what="checkpoint") as tmp:
        state.gmap.save(tmp / "map.safetensors")
        save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp / "state.safetensors"))
        if state.decoder is not None:
            save_file(state.decoder.tensors(), str(tmp / DECODER))
        meta["checksums"] = {name: sha256_file(tmp / name) for name in written}
        (tmp / "state.json").write_text(json.dumps(meta, indent=1))



def _damaged(path: Path, why: str) -> EngineError:
    return EngineError(f"checkpoint file is damaged ({why}); --resume cannot continue from it and the map cannot "
                       f"be read" + where(path=path))


def verify(folder: str | Path) -> dict:
    """state.json of the checkpoint in ``folder``, after checking both safetensors files against
    the sha256 it records. A map without state.json (a map written by other tools) and
    checkpoints written before the checksums existed are not checked: {} / their meta."""
    folder = Path(folder)
    state = folder / "state.json"
    if not state.exists():
        return {}
    try:
        meta = json.loads(state.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _damaged(state, f"unreadable: {type(exc).__name__}") from None
    if not isinstance(meta, dict):
        raise _damaged(state, "not a JSON object")
    for name, digest in (meta.get("checksums") or {}).items():
        path = folder / name
        try:
            actual = sha256_file(path)
        except OSError as exc:
            raise _damaged(path, f"unreadable: {type(exc).__name__}") from None
        if actual != digest:
            raise _damaged(path, "sha256 differs from the one state.json recorded")
    return meta


def _read(path: Path, read):
    """``read(path)``; a failure (OSError, safetensors' own errors for a truncated header or bad
    offsets) becomes the damaged-file error naming ``path``."""
    try:
        return read(path)
    except Exception as exc:
        first = str(exc).splitlines()[0][:80] if str(exc) else ""
        raise _damaged(path, f"{type(exc).__name__}: {first}" if first else type(exc).__name__) from None


def _read_map(folder: Path, device) -> GaussianMap:
    return _read(folder / "map.safetensors", lambda p: GaussianMap.load(p, device=device))


def load_map(folder: str | Path, device: torch.device | str = "cpu") -> GaussianMap:
    """The checkpoint's GaussianMap, verified first (what eval and export read)."""
    folder = Path(folder)
    verify(folder)
    return _read_map(folder, device)


def _read_decoder(folder: Path, meta: dict, device) -> FeatureDecoder | None:
    info = meta.get("decoder")
    if not info:
        return None
    from safetensors.torch import load_file

    t = _read(folder / DECODER, lambda p: load_file(str(p)))
    return FeatureDecoder.from_tensors(t, info.get("vocabulary"), str(info.get("encoder", "")), device=device)


def load_decoder(folder: str | Path, device: torch.device | str = "cpu") -> FeatureDecoder | None:
    """The feature-prior decoder (with its vocabulary) of the checkpoint in ``folder``, verified
    first; None for runs without a feature prior (what eval and queries read)."""
    folder = Path(folder)
    return _read_decoder(folder, verify(folder), torch.device(device))


def load(folder: str | Path, cfg, observations: Sequence, device: torch.device | str = "cpu") -> SlamState:
    """Read a checkpoint back into a :class:`SlamState`."""
    from safetensors.torch import load_file

    folder = Path(folder)
    if not exists(folder):
        raise EngineError("no checkpoint to resume from" + where(path=folder))
    meta = verify(folder)
    if meta.get("schema") != SCHEMA:
        raise EngineError(f"checkpoint schema {meta.get('schema')} is not {SCHEMA}" + where(path=folder))
    if meta["config"] != to_dict(cfg):
        diff = _diff(meta["config"], to_dict(cfg))
        raise EngineError(f"the checkpoint was written with another config ({diff}); resume with the same "
                          f"preset and --set options" + where(path=folder, param="config"))
    fp = _fingerprint(observations)
    if meta["observations"] != fp:
        raise EngineError(f"the checkpoint was written for other frames ({meta['observations']} vs {fp}); "
                          f"resume with the same --frames/--resolution" + where(path=folder, param="frames"))
    device = torch.device(device)
    t = _read(folder / "state.safetensors", lambda p: load_file(str(p)))
    gmap = _read_map(folder, device)  # verified above
    g = torch.Generator(device="cpu")
    g.set_state(t["rng_state"])
    kfs = []
    for i, (p, idx) in enumerate(zip(meta["keyframe_positions"], meta["keyframe_indices"], strict=True)):
        length = int(t["visibility_lengths"][i])
        vis = t["keyframe_visibility"][i, :length].bool().to(device)
        exposure = (float(t["keyframe_exposure"][i, 0]), float(t["keyframe_exposure"][i, 1])) \
            if "keyframe_exposure" in t else (1.0, 0.0)  # written before keyframes kept it
        kfs.append(Keyframe(int(p), int(idx), t["keyframe_world_to_cams"][i].clone(), vis, exposure))
    return SlamState(
        position=int(meta["position"]),
        world_to_cams=[T.clone() for T in t["world_to_cams"]],
        frame_indices=[int(i) for i in meta["frame_indices"]],
        keyframes=KeyframeSet(kfs, [int(w) for w in meta["window"]]),
        gmap=gmap,
        generator=g,
        scene_radius=float(meta["scene_radius"]),
        frames_since_keyframe=int(meta["frames_since_keyframe"]),
        timings={k: float(v) for k, v in meta["timings"].items()},
        counts={k: int(v) for k, v in meta["counts"].items()},
        quality=[FrameQuality.from_dict(q) for q in meta.get("quality", [])],
        loops=[LoopClosure(**c) for c in meta.get("loops", [])],
        decoder=_read_decoder(folder, meta, device),
    )


def _diff(a, b, prefix: str = "") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                return _diff(a.get(k), b.get(k), f"{prefix}{k}.")
    return f"{prefix.rstrip('.')}: {a!r} != {b!r}"
