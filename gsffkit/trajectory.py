"""Trajectories: timestamps + cam_to_world poses, with strict TUM text I/O. Leaf module."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsffkit.errors import DatasetError, where
from gsffkit.geometry import matrix_to_quat, pose_from_tq, rigidity_error, wxyz_to_xyzw, xyzw_to_wxyz


@dataclass(frozen=True)
class Trajectory:
    """``timestamps`` [N] seconds and ``cam_to_world`` [N, 4, 4] float64.

    ``frame_indices`` [N] ties each pose to a sequence frame (defaults to 0..N-1).
    """

    timestamps: np.ndarray
    cam_to_world: np.ndarray
    frame_indices: np.ndarray | None = None

    def __post_init__(self):
        ts = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        T = np.asarray(self.cam_to_world, dtype=np.float64).reshape(-1, 4, 4)
        if len(ts) != len(T):
            raise ValueError(f"Trajectory: {len(ts)} timestamps but {len(T)} poses")
        idx = np.arange(len(ts)) if self.frame_indices is None else np.asarray(self.frame_indices, np.int64)
        object.__setattr__(self, "timestamps", ts)
        object.__setattr__(self, "cam_to_world", T)
        object.__setattr__(self, "frame_indices", idx)

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def positions(self) -> np.ndarray:
        """Camera centres in world coordinates [N, 3]."""
        return self.cam_to_world[:, :3, 3]

def write_tum(path: str | Path, traj: Trajectory) -> None:
    """Write ``timestamp tx ty tz qx qy qz qw`` lines (TUM's xyzw order), full precision."""
    from gsffkit.atomic import atomic_write_text

    q = wxyz_to_xyzw(matrix_to_quat(traj.cam_to_world[:, :3, :3])) if len(traj) else np.zeros((0, 4))
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for ts, T, qq in zip(traj.timestamps, traj.cam_to_world, q, strict=True):
        vals = [*T[:3, 3], *qq]
        lines.append(f"{ts:.6f} " + " ".join(repr(float(v)) for v in vals))
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_tum(path: str | Path, check_rigid: bool = True) -> Trajectory:
    """Read a TUM trajectory file (comments with '#', 8 numbers a line)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"trajectory file not found{where(path)}")
    ts, poses = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise DatasetError(f"expected 8 values 'timestamp tx ty tz qx qy qz qw', got {len(parts)}"
                               f"{where(path, param=f'line {lineno}')}")
        try:
            vals = np.array([float(p) for p in parts])
        except ValueError as exc:
            raise DatasetError(f"non-numeric value{where(path, param=f'line {lineno}')}: {exc}") from None
        if not np.all(np.isfinite(vals)):
            raise DatasetError(f"NaN/inf in pose{where(path, param=f'line {lineno}')}")
        T = pose_from_tq(vals[1:4], xyzw_to_wxyz(vals[4:8]))
        if check_rigid and abs(np.linalg.norm(vals[4:8]) - 1.0) > 1e-2:
            raise DatasetError(f"quaternion norm {np.linalg.norm(vals[4:8]):.4f} is not 1"
                               f"{where(path, param=f'line {lineno}')}")
        ts.append(vals[0])
        poses.append(T)
    return Trajectory(np.array(ts), np.array(poses).reshape(-1, 4, 4))


def check_pose(T: np.ndarray, path, frame: int, tol: float = 1e-2) -> np.ndarray:
    """Validate a 4x4 cam_to_world (finite, rigid within ``tol``) or raise DatasetError."""
    err = rigidity_error(T)
    if not np.isfinite(err):
        raise DatasetError(f"pose has NaN/inf or wrong shape{where(path, frame)}")
    if err > tol:
        raise DatasetError(f"pose is not rigid (error {err:.3g} > {tol}){where(path, frame, 'pose')}")
    return np.asarray(T, dtype=np.float64)
