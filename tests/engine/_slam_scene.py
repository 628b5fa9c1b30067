"""A tiny ray-cast box room for the engine tests (independent of the renderer and of
gsffkit.io): exact depth, smooth textured walls, one label per wall, a known trajectory."""

from __future__ import annotations

import math

import numpy as np

from gsffkit.geometry import invert_se3
from gsffkit.structures import Intrinsics, Observation, PriorFrame

BOX_MIN = np.array([-2.0, -1.5, -1.0])
BOX_MAX = np.array([2.0, 1.5, 4.0])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def cam_to_world(k: int, step: float = 0.01, yaw_deg: float = 0.4) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rot_y(math.radians(yaw_deg * k))
    T[:3, 3] = [step * k, 0.3 * step * k, 0.5 * step * k]
    return T


def _texture(wall: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    f = 2.0 + wall
    r = 0.5 + 0.35 * np.sin(f * a) * np.cos(1.3 * f * b)
    g = 0.5 + 0.35 * np.cos(0.7 * f * a + 1.0) * np.sin(f * b + 0.5)
    bl = 0.3 + 0.04 * wall + 0.25 * np.sin(1.7 * a + 2.1 * b)
    return np.stack([r, g, bl], -1)


def raycast(T_cw: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rgb [H, W, 3] float32, depth [H, W] float32 (camera z), labels [H, W] int32 (1..6)."""
    W, H = intr.width, intr.height
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
    R, o = T_cw[:3, :3], T_cw[:3, 3]
    d = d_cam @ R.T
    best_t = np.full((H, W), np.inf)
    wall = np.zeros((H, W), np.int32)
    for axis in range(3):
        for side, bound in enumerate((BOX_MIN[axis], BOX_MAX[axis])):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (bound - o[axis]) / d[..., axis]
            p = o + t[..., None] * d
            inside = np.ones((H, W), bool)
            for ax2 in range(3):
                if ax2 != axis:
                    inside &= (p[..., ax2] >= BOX_MIN[ax2] - 1e-9) & (p[..., ax2] <= BOX_MAX[ax2] + 1e-9)
            ok = inside & (t > 0) & (t < best_t)
            best_t = np.where(ok, t, best_t)
            wall = np.where(ok, 1 + 2 * axis + side, wall)
    p = o + best_t[..., None] * d
    rgb = np.zeros((H, W, 3))
    for w in range(1, 7):
        axis = (w - 1) // 2
        others = [a for a in range(3) if a != axis]
        m = wall == w
        rgb[m] = _texture(w, p[m][:, others[0]], p[m][:, others[1]])
    return rgb.astype(np.float32), best_t.astype(np.float32), wall


def intrinsics(width: int = 80, height: int = 60) -> Intrinsics:
    f = 0.9 * width
    return Intrinsics(f, f, width / 2.0, height / 2.0, width, height)


class BoxScene:
    """Observations, GT poses and label priors of the box room (kind "labels", 7 classes)."""

    kind = "labels"
    num_classes = 7
    feature_dim = 0

    def __init__(self, n: int = 15, width: int = 80, height: int = 60, step: float = 0.01, yaw_deg: float = 0.4):
        self.intr = intrinsics(width, height)
        self.poses = [cam_to_world(k, step, yaw_deg) for k in range(n)]
        self.obs, self.labels = [], []
        for k, T in enumerate(self.poses):
            rgb, depth, lab = raycast(T, self.intr)
            self.obs.append(Observation(k, 0.1 * k, rgb, depth, self.intr))
            self.labels.append(lab)

    def get(self, index: int) -> PriorFrame | None:
        return PriorFrame(index=index, labels=self.labels[index])

    def gt_world_to_cam(self) -> np.ndarray:
        """GT poses relative to frame 0 (the engine's world is the first camera)."""
        T0 = self.poses[0]
        return np.stack([invert_se3(invert_se3(T0) @ T) for T in self.poses])


def ate_rmse(est_w2c: np.ndarray, gt_w2c: np.ndarray) -> float:
    """Camera-centre RMSE without alignment (both start at the identity)."""
    ce = np.stack([invert_se3(T)[:3, 3] for T in est_w2c])
    cg = np.stack([invert_se3(T)[:3, 3] for T in gt_w2c])
    return float(np.sqrt(((ce - cg) ** 2).sum(-1).mean()))
