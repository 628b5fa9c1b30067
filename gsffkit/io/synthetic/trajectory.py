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


# --------------------------------------------------------------------------------------------
# Variants: other camera paths (layouts) and the hand-held motion model.


@dataclass(frozen=True)
class _Path:
    """A layout's camera path around which the loop of :func:`_pose` is drawn: centre x0
    (m) and the forward excursion ``walk`` (m: x = x0 + walk (1 - cos t) / 2 ... walk and
    back), the lateral amplitude scale, and the look-at focus ``ahead`` metres in front of
    the camera (None: the room's fixed focus at 0.7 L)."""

    x0: float = 0.85
    walk: float = 0.0
    lateral: float = 1.0
    ahead: float | None = None
    focus_z: float = 1.10


def _smooth_offsets(tau: float, knots: np.ndarray, spacing: float) -> np.ndarray:
    """Uniform cubic B-spline (C2: piecewise-linear random accelerations) through the control
    points ``knots`` [K, d] spaced ``spacing`` frames apart, evaluated at frame time ``tau``."""
    u = max(tau, 0.0) / spacing
    k = min(int(math.floor(u)), len(knots) - 4)
    f = u - k
    w = np.array([(1.0 - f) ** 3, 3.0 * f ** 3 - 6.0 * f ** 2 + 4.0, -3.0 * f ** 3 + 3.0 * f ** 2 + 3.0 * f + 1.0,
                  f ** 3]) / 6.0
    return w @ knots[k:k + 4]


@dataclass(frozen=True)
class _Handheld:
    """Seeded hand-held perturbations (see SyntheticConfig.motion). Times are in frames at
    speed 1; the rotation terms run on the rotation clock (speed * rotation_speed)."""

    warp: tuple[tuple[float, float, float], ...]  # (amplitude frames, angular freq rad/frame, phase)
    shake: np.ndarray  # [K, 3] metres, knots every SHAKE_SPACING frames
    tremor: np.ndarray  # [K, 3] radians (yaw, pitch, roll), knots every TREMOR_SPACING frames
    flicks: np.ndarray  # [F, 4]: centre (frames), sigma (frames), yaw amplitude, pitch amplitude (rad)

    SHAKE_SPACING = 5.0
    TREMOR_SPACING = 2.0

    @staticmethod
    def make(entropy: list[int], horizon: float) -> "_Handheld":
        """Draw the perturbations for frame times up to ``horizon``; each kind has its own
        stream, so a longer sequence extends a shorter one instead of re-drawing it."""
        streams = [np.random.default_rng(entropy + [7, k]) for k in range(4)]
        # speed profile: tau + sum A sin(w tau + phi), with sum A w <= 0.45 (monotonic time,
        # speed between 0.55x and 1.45x of the nominal)
        periods = streams[0].uniform(35.0, 110.0, size=3)
        share = streams[0].dirichlet(np.ones(3))
        w = 2.0 * math.pi / periods
        amps = 0.45 * share / w
        warp = tuple((float(a), float(o), float(p)) for a, o, p in zip(amps, w, streams[0].uniform(0, 2 * math.pi, 3)))
        n_shake = int(math.ceil(horizon / _Handheld.SHAKE_SPACING)) + 5
        n_tremor = int(math.ceil(horizon / _Handheld.TREMOR_SPACING)) + 5
        shake = streams[1].normal(0.0, 0.004, size=(n_shake, 3))
        tremor = streams[2].normal(0.0, math.radians(0.4), size=(n_tremor, 3))
        tremor[:, 2] *= 0.5  # less roll than yaw / pitch
        fl, t = [], streams[3].exponential(30.0)
        while t < horizon + 30.0:  # one flick per ~60 frames (2 s at 30 Hz), at least 25 apart
            sign = streams[3].choice([-1.0, 1.0], size=2)
            fl.append([t, streams[3].uniform(4.0, 7.0), sign[0] * math.radians(streams[3].uniform(6.0, 12.0)),
                       sign[1] * math.radians(streams[3].uniform(1.0, 5.0))])
            t += 25.0 + streams[3].exponential(35.0)
        return _Handheld(warp, shake, tremor, np.asarray(fl, dtype=np.float64).reshape(-1, 4))

    def time(self, tau: float) -> float:
        """Warped frame time (the speed profile)."""
        return tau + sum(a * math.sin(w * tau + p) for a, w, p in self.warp)

    def rotation(self, tau_rot: float) -> np.ndarray:
        """(yaw, pitch, roll) offsets in radians at rotation-clock time ``tau_rot``."""
        out = _smooth_offsets(tau_rot, self.tremor, self.TREMOR_SPACING)
        if len(self.flicks):
            c, s, ay, ap = self.flicks.T
            g = np.exp(-0.5 * ((tau_rot - c) / s) ** 2)
            out = out + np.array([float(ay @ g), float(ap @ g), 0.0])
        return out

    def position(self, tau: float) -> np.ndarray:
        return _smooth_offsets(tau, self.shake, self.SHAKE_SPACING)


def _pose_variant(t: float, t_rot: float, L: float, W: float, H: float, tp: _TrajParams, path: _Path,
                  d_pos=(0.0, 0.0, 0.0), d_rot=(0.0, 0.0, 0.0)) -> np.ndarray:
    """:func:`_pose` generalised: position at loop phase ``t``, orientation at ``t_rot``
    (the look-at of the position at ``t_rot`` plus the sweeps), the layout's ``path`` and
    additive offsets (hand-held shake ``d_pos`` in m, ``d_rot`` yaw/pitch/roll in rad)."""
    a = tp.phases
    A = tp.amps

    def place(s: float):
        x = path.x0 + 0.5 * path.walk * (1.0 - math.cos(s)) + A[0] * math.sin(2.0 * s + a[0])
        y = W / 2.0 + path.lateral * A[1] * math.sin(s + a[1])
        z = 1.45 + A[2] * math.sin(s + a[2])
        return x, y, z

    x, y, z = place(t)
    xr, yr, zr = place(t_rot)
    if path.ahead is None:
        fx, fy, fz = L * 0.70, W / 2.0, path.focus_z
    else:
        fx, fy, fz = xr + path.ahead, W / 2.0, path.focus_z
    yaw = math.atan2(fy - yr, fx - xr) + A[3] * math.sin(t_rot + a[3]) + d_rot[0]
    pitch = math.atan2(fz - zr, math.hypot(fx - xr, fy - yr)) + A[4] * math.sin(t_rot + a[4]) + d_rot[1]
    roll = A[5] * math.sin(2.0 * t_rot + a[5]) + d_rot[2]
    T = np.eye(4)
    T[:3, :3] = _look_rotation(yaw, pitch, roll)
    T[:3, 3] = (x + d_pos[0], y + d_pos[1], z + d_pos[2])
    return T
