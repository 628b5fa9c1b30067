"""Coordinate conventions of the export formats, and the one conversion between them.

gsffkit's world frame is the frame of the run's trajectory (``cam_to_world``); cameras use
OpenCV axes: x right, y down, z forward (viewing direction), metres. PLY, .splat, COLMAP,
EXR headers, meshes and MCAP keep this frame unchanged (COLMAP and the 3DGS viewers use the
same camera axes).

glTF 2.0 is right-handed, +y up, metres, and its cameras look along -z. Our frame is mapped
to it by a 180-degree rotation about x (``OPENCV_TO_GLTF`` = diag(1, -1, -1)): (x, y, z) ->
(x, -y, -z), the usual OpenCV-to-OpenGL camera flip. It is a rotation (det +1), so
handedness is kept and a Gaussian's orientation is rotated by the same quaternion.

For comparison: PlayCanvas splat-transform maps a 3DGS PLY's (x, y, z) to (-x, -y, z) (a
180-degree rotation about z). Ours equals theirs followed by a 180-degree rotation about y:
ours = diag(-1, 1, -1) @ theirs.
"""

from __future__ import annotations

import numpy as np

OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0])
"""Rotation taking a point in gsffkit's (OpenCV-axes) world frame to glTF's y-up frame."""

OPENCV_TO_GLTF_QUAT_XYZW = np.array([1.0, 0.0, 0.0, 0.0])
"""The same rotation as a unit quaternion, (x, y, z, w) order: 180 degrees about x."""

SPLAT_TRANSFORM_TO_OURS = np.diag([-1.0, 1.0, -1.0])
"""glTF positions written by splat-transform from our PLY, mapped onto ours."""


def points_to_gltf(points: np.ndarray) -> np.ndarray:
    """[N, 3] points from gsffkit's world frame to glTF's (float64)."""
    return np.asarray(points, np.float64) @ OPENCV_TO_GLTF.T


def quat_mul_xyzw(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (x, y, z, w) quaternions (broadcasting over leading axes)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, np.float64), -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], -1)


def rotations_to_gltf(q_xyzw: np.ndarray) -> np.ndarray:
    """[N, 4] Gaussian orientations (x, y, z, w) in our frame -> glTF's, normalised."""
    q = quat_mul_xyzw(OPENCV_TO_GLTF_QUAT_XYZW, q_xyzw)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


__all__ = ["OPENCV_TO_GLTF", "OPENCV_TO_GLTF_QUAT_XYZW", "SPLAT_TRANSFORM_TO_OURS", "points_to_gltf",
           "quat_mul_xyzw", "rotations_to_gltf"]
