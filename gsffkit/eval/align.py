"""Closed-form point-set alignment (Umeyama 1991), SE(3) and Sim(3), in float64.

``umeyama(src, dst, with_scale)`` finds the transform that maps ``src`` onto ``dst`` in the
least-squares sense, ``dst_i ~ s * R @ src_i + t``. This is the alignment evo applies with
``PosePath3D.align(ref, correct_scale=...)`` and MonoGS uses for its ATE (anchors.md 3.1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gsffkit.errors import EvalError


@dataclass(frozen=True)
class Alignment:
    """``x -> s * R @ x + t``. ``kind`` is "se3" (s == 1), "sim3" or "none" (identity)."""

    R: np.ndarray  # [3, 3] float64 rotation (det +1)
    t: np.ndarray  # [3] float64
    s: float = 1.0
    kind: str = "se3"

    @classmethod
    def identity(cls) -> "Alignment":
        return cls(np.eye(3), np.zeros(3), 1.0, "none")

    @property
    def matrix(self) -> np.ndarray:
        """4x4 similarity matrix [[s R, t], [0, 1]]."""
        M = np.eye(4)
        M[:3, :3] = self.s * self.R
        M[:3, 3] = self.t
        return M

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        """[N, 3] -> [N, 3]."""
        p = np.asarray(points, dtype=np.float64)
        return self.s * p @ self.R.T + self.t

    def to_dict(self) -> dict:
        return {"kind": self.kind, "R": self.R.tolist(), "t": self.t.tolist(), "s": float(self.s)}


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> Alignment:
    """Least-squares similarity (or rigid) transform taking ``src`` [N, 3] onto ``dst`` [N, 3].

    Umeyama, "Least-squares estimation of transformation parameters between two point
    patterns", PAMI 1991, eqs. 34-43. Needs N >= 3 points that are not all collinear (the
    rotation is undetermined otherwise): raises :class:`EvalError`.
    """
    x = np.asarray(src, dtype=np.float64)
    y = np.asarray(dst, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape != y.shape:
        raise EvalError(f"umeyama needs two [N, 3] arrays of the same shape, got {x.shape} and {y.shape}"
                        " (param=src/dst)")
    n = x.shape[0]
    if n < 3:
        raise EvalError(f"alignment needs at least 3 positions, got {n} (param=frames)")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise EvalError("alignment input has NaN/inf positions (param=src/dst)")
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    var_x = float((xc * xc).sum() / n)
    cov = yc.T @ xc / n  # Sigma_xy in Umeyama's notation (dst x src^T)
    U, d, Vt = np.linalg.svd(cov)
    # rank check: collinear or coincident points leave the rotation about the line free
    if d[1] <= 1e-12 * max(d[0], 1e-300):
        raise EvalError(f"alignment is degenerate: the {n} positions are (nearly) collinear"
                        " (param=frames)")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / var_x) if with_scale else 1.0
    t = my - s * R @ mx
    return Alignment(R, t, s, "sim3" if with_scale else "se3")
