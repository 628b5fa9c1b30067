"""A tiny hand-built run folder + FrameSource for eval / export / CLI tests (no engine run).

The scene: Gaussians on a plane 2 m in front of the first camera, colours <= 0.8, two
classes split by the sign of x. GT images are rendered from the map at the GT poses with the
torch backend, so a run whose trajectory equals the GT reproduces them exactly.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from gsffkit.engine.gaussians import GaussianMap
from gsffkit.runinfo import RunInfo, RunPaths
from gsffkit.structures import Frame, Intrinsics, SequenceInfo
from gsffkit.trajectory import Trajectory, write_tum

W, H = 32, 24
INTR = Intrinsics(fx=30.0, fy=30.0, cx=16.0, cy=12.0, width=W, height=H)
K = 3  # void + 2 classes


def settings():
    from gsffkit.engine.render import RenderSettings

    return RenderSettings(backend="torch")


def make_map(n_side: int = 14, feature_dim: int = 4) -> GaussianMap:
    g = torch.Generator().manual_seed(0)
    xs = torch.linspace(-1.4, 1.4, n_side)
    X, Y = torch.meshgrid(xs, xs, indexing="xy")
    n = X.numel()
    means = torch.stack([X.reshape(-1), 0.75 * Y.reshape(-1), torch.full((n,), 2.0)], 1)
    colors = 0.1 + 0.7 * torch.rand(n, 3, generator=g)
    cls = torch.where(means[:, 0] < 0, 1, 2)
    feats = torch.zeros(n, feature_dim)
    feats[torch.arange(n), cls] = 5.0
    feats[:, 0] = 8.0  # a strong void logit: decode_labels must ignore it
    return GaussianMap(means=means, log_scales=torch.full((n,), float(np.log(0.12))),
                       opacity_logits=torch.full((n,), 3.0), colors=colors, features=feats,
                       created_at=torch.zeros(n, dtype=torch.int64))


def gt_poses(n: int = 8) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, 3] = [0.02 * i, 0.01 * np.sin(i), 0.005 * i]
    return T


_CACHE: dict = {}


def render_frame(gmap: GaussianMap, cam_to_world: np.ndarray, intr: Intrinsics = INTR):
    """Rendered GT view (cached per map and pose: the torch backend takes ~0.3 s a frame)."""
    key = (tuple(v.numpy().tobytes() for v in gmap.tensors().values()), np.asarray(cam_to_world).tobytes(), intr)
    if key not in _CACHE:
        _CACHE[key] = _render(gmap, cam_to_world, intr)
    return _CACHE[key]


def _render(gmap: GaussianMap, cam_to_world: np.ndarray, intr: Intrinsics):
    from gsffkit.engine.render import Camera, render
    from gsffkit.geometry import invert_se3

    cam = Camera.from_intrinsics(intr, torch.as_tensor(invert_se3(cam_to_world), dtype=torch.float32))
    with torch.no_grad():
        return render(gmap.means, gmap.log_scales, gmap.opacity_logits, gmap.colors, cam,
                      features=gmap.features, render_features=True, settings=settings())


@dataclass
class ListSource:
    """A FrameSource over a list of frames."""

    frames: list
    info: SequenceInfo = field(default=None)

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        return self.frames[i]

    def __iter__(self):
        return iter(self.frames)


def make_source(gmap: GaussianMap, poses: np.ndarray, *, rgb_offset: float = 0.0, depth_offset: float = 0.0,
                with_labels: bool = True, invalid: tuple[int, ...] = (), upsample: int = 1) -> ListSource:
    """GT frames rendered at ``poses`` (+ offsets); ``upsample`` stores them k x larger
    (pixel repetition, intrinsics scaled) to exercise the eval's resizing."""
    from gsffkit.eval import decode_labels

    frames = []
    intr = INTR.resized(W * upsample, H * upsample)
    for i, T in enumerate(poses):
        out = render_frame(gmap, T)
        rgb = out.rgb.clamp(0, 1).numpy().astype(np.float32) + rgb_offset
        depth = out.depth.numpy().astype(np.float32)
        depth = np.where(out.alpha.numpy() > 0.5, depth, 0).astype(np.float32)  # raw (unnormalised) depth
        depth = np.where(depth > 0, depth + depth_offset, 0).astype(np.float32)
        labels = decode_labels(out.features, K).numpy().astype(np.int32) if with_labels else None
        if upsample > 1:
            rep = lambda a: np.repeat(np.repeat(a, upsample, 0), upsample, 1)  # noqa: E731
            rgb, depth = rep(rgb), rep(depth)
            labels = rep(labels) if labels is not None else None
        ok = i not in invalid
        frames.append(Frame(index=i, timestamp=0.1 * i, rgb=rgb, depth=depth, intrinsics=intr,
                            cam_to_world=T.copy() if ok else None, labels=labels, pose_valid=ok))
    info = SequenceInfo(dataset="fake", name="plane", num_frames=len(frames), intrinsics=intr, has_pose=True,
                        has_labels=with_labels, depth_scale=1000.0, num_classes=K if with_labels else 0,
                        class_names=("void", "left", "right") if with_labels else ())
    return ListSource(frames, info)


def make_run(root: Path, gmap: GaussianMap, est_cam_to_world: np.ndarray, *, keyframes=(0, 4),
             num_classes: int = K, extra: dict | None = None, run_id: str = "r1",
             config: dict | None = None) -> Path:
    run = Path(root) / "runs" / "fake" / "plane" / run_id
    paths = RunPaths(run)
    run.mkdir(parents=True)
    n = len(est_cam_to_world)
    info = RunInfo(sequence="fake/plane", store_path=str(Path(root) / "sequences" / "fake" / "plane"),
                   frame_indices=tuple(range(n)), keyframe_indices=tuple(keyframes), num_classes=num_classes,
                   class_names=("void", "left", "right")[:num_classes], feature_dim=gmap.feature_dim,
                   priors="gt", preset="test", backend="torch", timings_s={"total": 1.0},
                   num_gaussians=len(gmap), extra=extra or {"resolution": [W, H]})
    paths.info.write_text(json.dumps(info.to_dict()))
    paths.config.write_text(json.dumps(config or {"preset": "test", "tracking": {"iters": 3}}))
    write_tum(paths.trajectory, Trajectory(0.1 * np.arange(n), est_cam_to_world))
    paths.checkpoint.mkdir()
    gmap.save(paths.map)
    return run
