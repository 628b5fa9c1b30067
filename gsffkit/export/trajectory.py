"""The estimated trajectory as text: TUM (``timestamp tx ty tz qx qy qz qw``, via
:func:`gsffkit.trajectory.write_tum`) or KITTI (12 numbers a line: the 3x4 row-major
``cam_to_world``, no timestamps, one line per processed frame in order)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from gsffkit.errors import ExportError
from gsffkit.trajectory import Trajectory, read_tum, write_tum


def tum_bytes(traj: Trajectory) -> bytes:
    """TUM text exactly as :func:`write_tum` writes it."""
    with tempfile.TemporaryDirectory(prefix="gsffkit-tum-") as tmp:
        p = Path(tmp) / "trajectory.txt"
        write_tum(p, traj)
        return p.read_bytes()


def kitti_bytes(traj: Trajectory) -> bytes:
    """KITTI odometry pose lines (r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz), full precision."""
    rows = traj.cam_to_world[:, :3, :].reshape(len(traj), 12)
    return "".join(" ".join(repr(float(v)) for v in r) + "\n" for r in rows).encode("ascii")


def read_kitti(path: str | Path) -> np.ndarray:
    """[N, 4, 4] cam_to_world from a KITTI pose file."""
    vals = np.loadtxt(path, ndmin=2)
    if vals.shape[1] != 12:
        raise ExportError(f"KITTI pose lines need 12 numbers, got {vals.shape[1]} (path={path})")
    T = np.tile(np.eye(4), (len(vals), 1, 1))
    T[:, :3, :] = vals.reshape(-1, 3, 4)
    return T


def _run_trajectory(run_dir: Path) -> Trajectory:
    from gsffkit.runinfo import RunPaths

    p = RunPaths(Path(run_dir)).trajectory
    if not p.is_file():
        raise ExportError(f"run has no trajectory (path={p})")
    return read_tum(p)


def export_tum(run_dir: Path, name: str) -> bytes:
    return tum_bytes(_run_trajectory(run_dir))


def export_kitti(run_dir: Path, name: str) -> bytes:
    return kitti_bytes(_run_trajectory(run_dir))
