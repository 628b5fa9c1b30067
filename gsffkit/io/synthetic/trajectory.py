"""Camera trajectory of the synthetic scene: realistic hand-held motion (~1.5 cm and ~0.7 deg
per frame at 30 Hz, like TUM fr1_desk) on a closed loop that revisits its start; the camera
stays near the back wall and looks into the furnished half of the room."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LOOP_FRAMES = 100
"""Frames per trajectory loop at ``speed`` 1.0 (the default sequence is one closed loop)."""


# --------------------------------------------------------------------------------------------
# Trajectory.


@dataclass(frozen=True)
class _TrajParams:
    phases: tuple[float, ...]
    amps: tuple[float, ...]


def _look_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world rotation (columns: OpenCV right, down, forward) for a camera looking at
    ``yaw`` (about +z, from +x) and ``pitch`` (up positive), rolled by ``roll`` about forward."""
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    right = np.cross(f, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    cr, sr = math.cos(roll), math.sin(roll)
    r2 = cr * right + sr * down
    d2 = -sr * right + cr * down
    return np.stack([r2, d2, f], 1)


def _pose(t: float, L: float, W: float, H: float, tp: _TrajParams) -> np.ndarray:
    """cam_to_world at loop phase ``t`` (radians); a sum of sinusoids, so C-infinity smooth."""
    a = tp.phases
    A = tp.amps
    x = 0.85 + A[0] * math.sin(2.0 * t + a[0])
    y = W / 2.0 + A[1] * math.sin(t + a[1])
    z = 1.45 + A[2] * math.sin(t + a[2])
    # look roughly at a focus point in the furnished half (orbit-like parallax) plus a sweep
    fx, fy, fz = L * 0.70, W / 2.0, 1.10
    yaw = math.atan2(fy - y, fx - x) + A[3] * math.sin(t + a[3])
    pitch = math.atan2(fz - z, math.hypot(fx - x, fy - y)) + A[4] * math.sin(t + a[4])
    roll = A[5] * math.sin(2.0 * t + a[5])
    T = np.eye(4)
    T[:3, :3] = _look_rotation(yaw, pitch, roll)
    T[:3, 3] = (x, y, z)
    return T
