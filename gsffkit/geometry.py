"""Pose and quaternion helpers in NumPy (float64). Leaf module: no torch.

Quaternions are wxyz; convert at file boundaries (TUM stores xyzw). Poses are 4x4
``cam_to_world`` / ``world_to_cam`` matrices. The differentiable torch twins used by the
engine live in :mod:`gsffkit.engine.lie`.
"""

from __future__ import annotations

import numpy as np


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    return np.roll(np.asarray(q, dtype=np.float64), 1, axis=-1)


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.roll(np.asarray(q, dtype=np.float64), -1, axis=-1)



def quat_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """[..., 4] wxyz -> [..., 3, 3] float64 (normalises)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1)
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotation -> [..., 4] wxyz with w >= 0 (Shepperd's method, float64)."""
    R = np.asarray(R, dtype=np.float64)
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    out = np.empty((R.shape[0], 4))
    for i, m in enumerate(R):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        if tr > 0:
            s = np.sqrt(tr + 1.0) * 2
            out[i] = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            out[i] = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif m[1, 1] > m[2, 2]:
            s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            out[i] = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            out[i] = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    out[out[:, 0] < 0] *= -1
    return out.reshape(batch + (4,))


def invert_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of [..., 4, 4] rigid transforms (float64)."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def pose_from_tq(t: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    """4x4 pose from translation and wxyz quaternion."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q_wxyz)
    T[:3, 3] = t
    return T


def rigidity_error(T: np.ndarray) -> float:
    """How far a 4x4 is from a rigid transform: max of |R^T R - I|, |det R - 1|, bottom row.

    Returns inf for non-finite input. Readers reject poses with error > 1e-2 (7-Scenes
    ground truth is orthonormal only to ~2.5e-4).
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return float("inf")
    R = T[:3, :3]
    e1 = np.abs(R.T @ R - np.eye(3)).max()
    e2 = abs(np.linalg.det(R) - 1.0)
    e3 = np.abs(T[3] - np.array([0, 0, 0, 1.0])).max()
    return float(max(e1, e2, e3))


def project_to_pixels(points: np.ndarray, world_to_cam: np.ndarray, K, min_depth: float):
    """Which of the world ``points`` [N, 3] land inside the image of a pinhole camera ``K``
    (fx, fy, cx, cy, width, height) at ``world_to_cam``, in front of it (camera z > ``min_depth``):
    (indices [M], pixel columns u [M], rows v [M], camera depths z [M]); u, v are the integer pixels
    (floor of the projection, pixel centres at +0.5)."""
    pc = points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    z = pc[:, 2]
    ok = z > min_depth
    u = np.floor(K.fx * pc[:, 0] / np.where(ok, z, 1) + K.cx).astype(np.int64)
    v = np.floor(K.fy * pc[:, 1] / np.where(ok, z, 1) + K.cy).astype(np.int64)
    ok &= (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    idx = np.nonzero(ok)[0]
    return idx, u[idx], v[idx], z[idx]
