"""The antimatter15/splat ``.splat`` layout (``splat``): 32 bytes per Gaussian, no header.

Per record, little-endian: position float32 x3 (our world frame unchanged, as in the 3DGS
PLY: OpenCV axes, the frame that viewer expects of PLY-converted scenes), scale float32 x3
(linear: exp(log_scale), tiled for our isotropic Gaussians), colour uint8 x4 (r, g, b =
round-down of 255 * clip(rgb), a = 255 * sigmoid(opacity_logit)), rotation uint8 x4
(the unit quaternion w, x, y, z quantised as q * 128 + 128, clipped to 0..255; identity is
(255, 128, 128, 128) after the clip).

Records are sorted by decreasing exp(sum of log scales) * sigmoid(opacity), the order that
viewer's PLY converter writes (big, opaque splats first).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

RECORD = np.dtype([("position", "<f4", (3,)), ("scale", "<f4", (3,)), ("rgba", "u1", (4,)), ("rot", "u1", (4,))])
assert RECORD.itemsize == 32


def splat_order(log_scales3: np.ndarray, opacity_logits: np.ndarray) -> np.ndarray:
    """Indices by decreasing size * opacity (stable for ties)."""
    key = np.exp(np.asarray(log_scales3, np.float64).sum(1)) / (1.0 + np.exp(-np.asarray(opacity_logits, np.float64)))
    return np.argsort(-key, kind="stable")


def splat_bytes(means, log_scales, opacity_logits, colors, rotations_wxyz=None) -> bytes:
    """Encode Gaussians as .splat records (sorted as described in the module docstring)."""
    means = np.asarray(means, np.float64).reshape(-1, 3)
    n = len(means)
    ls = np.asarray(log_scales, np.float64).reshape(n, -1)
    ls3 = np.broadcast_to(ls, (n, 3)) if ls.shape[1] == 1 else ls
    op = np.asarray(opacity_logits, np.float64).reshape(n)
    rgb = np.asarray(colors, np.float64).reshape(n, 3)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)) if rotations_wxyz is None else np.asarray(rotations_wxyz, np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    order = splat_order(ls3, op)
    rec = np.zeros(n, RECORD)
    rec["position"] = means[order]
    rec["scale"] = np.exp(ls3[order])
    alpha = 1.0 / (1.0 + np.exp(-op[order]))
    rgba = np.concatenate([rgb[order], alpha[:, None]], 1)
    rec["rgba"] = np.clip(rgba * 255.0, 0, 255).astype(np.uint8)
    rec["rot"] = np.clip(q[order] * 128.0 + 128.0, 0, 255).astype(np.uint8)
    return rec.tobytes()


def export_splat(run_dir: Path, name: str) -> bytes:
    """``splat``: antimatter15 .splat records of the final map."""
    from gsffkit.export.scene import load_scene

    g = load_scene(run_dir).gmap
    return splat_bytes(g.means.numpy(), g.log_scales.numpy(), g.opacity_logits.numpy(), g.colors.numpy())
