"""Trajectory metrics: ATE with explicit protocol flags, RPE, and the rotation scale.

The anchor systems disagree on what "ATE RMSE" means (anchors.md 3.1), so every number here
carries its protocol:

- ``frames``: "all" processed frames (SplaTAM, Gaussian-SLAM, SNI-SLAM) or "keyframes" only
  (MonoGS).
- ``align``: "se3" Umeyama without scale (evo ``-a``; the RGB-D default), "sim3" with scale
  (evo ``-as``, monocular), "none" (raw).
- ``stat``: "rmse" (sqrt of the mean squared error) or "mean" (the mean Euclidean error that
  SplaTAM / SGS-SLAM print as "ATE RMSE").
- ``positions``: "camera_center" (translation of cam_to_world; evo, MonoGS) or "w2c_t" (the
  translation of world_to_cam, what SplaTAM compares).

Frames whose ground-truth pose is invalid (missing / non-finite) are skipped and counted.
Inputs are associated by position: ``est[i]`` and ``gt[i]`` describe the same frame.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import numpy as np

from gsffkit.errors import EvalError
from gsffkit.eval.align import Alignment, umeyama
from gsffkit.geometry import invert_se3


@dataclass(frozen=True)
class AteProtocol:
    """How an ATE number was computed (recorded next to it)."""

    frames: Literal["all", "keyframes"] = "all"
    """Default all processed frames (SplaTAM / SNI-SLAM, which GSFF says it follows)."""
    align: Literal["se3", "sim3", "none"] = "se3"
    """Default SE(3) Umeyama (evo -a; MonoGS RGB-D)."""
    stat: Literal["rmse", "mean"] = "rmse"
    """Default RMSE (evo, MonoGS, SNI-SLAM); "mean" reproduces SplaTAM's printed number."""
    positions: Literal["camera_center", "w2c_t"] = "camera_center"
    """Default camera centres (evo, MonoGS); "w2c_t" is SplaTAM's world_to_cam translation."""

    def describe(self) -> str:
        frames = "all processed frames" if self.frames == "all" else "keyframes only"
        align = "no alignment" if self.align == "none" else f"{self.align.upper()} Umeyama alignment"
        return f"ATE {self.stat.upper()} over {frames}, {align}, positions={self.positions}"


@dataclass(frozen=True)
class AteResult:
    """One ATE number with its protocol and counts."""

    value_m: float
    protocol: AteProtocol
    num_used: int  # frames that entered the statistic
    num_selected: int  # frames selected by the protocol (all or keyframes)
    num_invalid_gt: int  # selected frames skipped because their GT pose is invalid
    alignment: Alignment
    rmse_m: float
    mean_m: float
    median_m: float
    max_m: float

    @property
    def value_cm(self) -> float:
        return 100.0 * self.value_m

    def to_dict(self) -> dict:
        return {
            "value_m": self.value_m, "value_cm": self.value_cm,
            "protocol": dataclasses.asdict(self.protocol), "description": self.protocol.describe(),
            "num_used": self.num_used, "num_selected": self.num_selected,
            "num_invalid_gt": self.num_invalid_gt,
            "rmse_m": self.rmse_m, "mean_m": self.mean_m, "median_m": self.median_m, "max_m": self.max_m,
            "alignment": self.alignment.to_dict(),
        }


def _valid_mask(gt: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    finite = np.all(np.isfinite(gt.reshape(len(gt), -1)), axis=1)
    if valid is None:
        return finite
    valid = np.asarray(valid, dtype=bool).reshape(-1)
    if len(valid) != len(gt):
        raise EvalError(f"valid mask has {len(valid)} entries for {len(gt)} poses (param=valid)")
    return finite & valid


def _as_poses(x, name: str) -> np.ndarray:
    T = np.asarray(x, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise EvalError(f"{name} must be [N, 4, 4] cam_to_world poses, got shape {T.shape} (param={name})")
    return T


def ate(est_cam_to_world, gt_cam_to_world, *, valid=None, keyframes=None,
        protocol: AteProtocol = AteProtocol()) -> AteResult:
    """Absolute trajectory error of ``est`` against ``gt`` (both [N, 4, 4] cam_to_world).

    Args:
        valid: optional [N] bool, False where the GT pose is invalid (non-finite GT rows are
            treated as invalid as well).
        keyframes: [N] bool mask or integer positions of the keyframes (needed for
            ``protocol.frames == "keyframes"``).
        protocol: the flags above.
    """
    est = _as_poses(est_cam_to_world, "est")
    gt = _as_poses(gt_cam_to_world, "gt")
    if len(est) != len(gt):
        raise EvalError(f"{len(est)} estimated poses but {len(gt)} ground-truth poses (param=frames)")
    if not np.all(np.isfinite(est)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(est.reshape(len(est), -1)), axis=1))[0])
        raise EvalError(f"estimated pose is NaN/inf (frame={bad})")
    select = np.ones(len(est), dtype=bool)
    if protocol.frames == "keyframes":
        if keyframes is None:
            raise EvalError("protocol frames=keyframes needs the keyframe list (param=keyframes)")
        kf = np.asarray(keyframes)
        select = np.zeros(len(est), dtype=bool)
        if kf.dtype == bool:
            if len(kf) != len(est):
                raise EvalError(f"keyframe mask has {len(kf)} entries for {len(est)} poses (param=keyframes)")
            select = kf.copy()
        else:
            if kf.size and (kf.min() < 0 or kf.max() >= len(est)):
                raise EvalError(f"keyframe position out of range [0, {len(est)}) (param=keyframes)")
            select[kf.astype(np.int64)] = True
    elif protocol.frames != "all":
        raise EvalError(f"unknown ATE frames '{protocol.frames}' (param=frames; all|keyframes)")
    ok = _valid_mask(gt, valid)
    use = select & ok
    n_invalid = int((select & ~ok).sum())
    if not use.any():
        raise EvalError(f"no frame with a valid ground-truth pose among {int(select.sum())} selected"
                        f" (param=frames={protocol.frames})")
    e, g = est[use], gt[use]
    if protocol.positions == "camera_center":
        pe, pg = e[:, :3, 3], g[:, :3, 3]
    elif protocol.positions == "w2c_t":
        pe, pg = invert_se3(e)[:, :3, 3], invert_se3(g)[:, :3, 3]
    else:
        raise EvalError(f"unknown ATE positions '{protocol.positions}' (param=positions; camera_center|w2c_t)")
    if protocol.align == "none":
        al = Alignment.identity()
    elif protocol.align in ("se3", "sim3"):
        al = umeyama(pe, pg, with_scale=protocol.align == "sim3")
    else:
        raise EvalError(f"unknown ATE alignment '{protocol.align}' (param=align; se3|sim3|none)")
    err = np.linalg.norm(al.apply_points(pe) - pg, axis=1)
    rmse = float(np.sqrt(np.mean(err * err)))
    mean = float(err.mean())
    if protocol.stat not in ("rmse", "mean"):
        raise EvalError(f"unknown ATE statistic '{protocol.stat}' (param=stat; rmse|mean)")
    return AteResult(
        value_m=rmse if protocol.stat == "rmse" else mean, protocol=protocol,
        num_used=int(use.sum()), num_selected=int(select.sum()), num_invalid_gt=n_invalid,
        alignment=al, rmse_m=rmse, mean_m=mean, median_m=float(np.median(err)), max_m=float(err.max()),
    )


@dataclass(frozen=True)
class RpeResult:
    """Relative pose error over frame pairs (i, i + delta), evo's definition:
    E = inv(inv(G_i) G_j) @ inv(P_i) P_j; translation error |t(E)|, rotation error angle(R(E))."""

    delta: int
    all_pairs: bool
    num_pairs: int
    trans_rmse_m: float
    trans_mean_m: float
    rot_rmse_deg: float
    rot_mean_deg: float

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["description"] = (f"RPE over {'all' if self.all_pairs else 'consecutive'} pairs (i, i+{self.delta})"
                            " of processed frames, delta in frames, no alignment")
        return d


def _pairs(est_cam_to_world, gt_cam_to_world, delta: int, all_pairs: bool, valid, what: str):
    """Checked poses and the frame pairs of RPE and the rotation scale: evo's
    ``filter_pairs_by_index`` (``all_pairs``: every (i, i + delta); else ids 0, delta,
    2 delta, ... paired consecutively), pairs touching an invalid GT pose left out."""
    est = _as_poses(est_cam_to_world, "est")
    gt = _as_poses(gt_cam_to_world, "gt")
    if len(est) != len(gt):
        raise EvalError(f"{len(est)} estimated poses but {len(gt)} ground-truth poses (param=frames)")
    if delta < 1:
        raise EvalError(f"{what} delta must be >= 1, got {delta} (param=delta)")
    ok = _valid_mask(gt, valid)
    n = len(est)
    if all_pairs:
        pairs = [(i, i + delta) for i in range(n - delta)]
    else:
        ids = list(range(0, n, delta))
        pairs = list(zip(ids[:-1], ids[1:]))
    pairs = [(i, j) for i, j in pairs if ok[i] and ok[j]]
    if not pairs:
        raise EvalError(f"no frame pair (i, i+{delta}) with valid ground truth among {n} frames (param=delta)")
    i, j = np.array(pairs).T
    return est, gt, i, j


def rpe(est_cam_to_world, gt_cam_to_world, *, delta: int = 1, all_pairs: bool = False,
        valid=None) -> RpeResult:
    """Relative pose error. Pairs as in evo ``filter_pairs_by_index``: ``all_pairs`` uses
    every (i, i + delta); otherwise ids 0, delta, 2 delta, ... paired consecutively (evo's
    default). Pairs touching a frame with an invalid GT pose are skipped."""
    est, gt, i, j = _pairs(est_cam_to_world, gt_cam_to_world, delta, all_pairs, valid, "RPE")
    rel_e = invert_se3(est[i]) @ est[j]
    rel_g = invert_se3(gt[i]) @ gt[j]
    E = invert_se3(rel_g) @ rel_e
    te = np.linalg.norm(E[:, :3, 3], axis=1)
    re = _angle_deg(E[:, :3, :3])
    return RpeResult(delta=delta, all_pairs=all_pairs, num_pairs=len(i),
                     trans_rmse_m=float(np.sqrt(np.mean(te ** 2))), trans_mean_m=float(te.mean()),
                     rot_rmse_deg=float(np.sqrt(np.mean(re ** 2))), rot_mean_deg=float(re.mean()))


def _angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles in degrees of [N, 3, 3] rotations (atan2: stable near 0 and pi, unlike arccos)."""
    cos = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
    sin = 0.5 * np.linalg.norm(np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0],
                                         R[:, 1, 0] - R[:, 0, 1]], -1), axis=1)
    return np.degrees(np.arctan2(sin, cos))


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The nearest rotations (SVD) to [N, 3, 3] matrices; ground truth such as 7-Scenes' is
    not exactly orthonormal (determinants 0.9998-1.0002), which would bias small angles."""
    U, _, Vt = np.linalg.svd(R)
    D = np.ones((len(R), 3))
    D[:, 2] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[:, None, :]) @ Vt


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles in degrees of [N, 3, 3] matrices, each taken at its nearest rotation."""
    return _angle_deg(nearest_rotation(np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)))


def rotation_scale(est_cam_to_world, gt_cam_to_world, *, delta: int = 15, valid=None) -> float:
    """How much the estimate turns for each degree the camera turned: the summed rotation
    angles of the estimate over the pairs (0, delta), (delta, 2 delta), ... divided by the
    ground truth's over the same pairs. 1 is unbiased; under 1 the trajectory under-rotates
    (colour read through the wrong focal length does this: 7-Scenes' colour through the depth
    camera's 585 px gives about 0.9). Pairs touching an invalid GT pose are skipped."""
    est, gt, i, j = _pairs(est_cam_to_world, gt_cam_to_world, delta, False, valid, "rotation scale")
    turned = [float(_angle_deg(nearest_rotation(T[i, :3, :3]).transpose(0, 2, 1) @ nearest_rotation(T[j, :3, :3])).sum())
              for T in (est, gt)]
    if turned[1] <= 0.0:
        raise EvalError("the ground truth does not rotate between the pairs; no rotation scale (param=gt)")
    return turned[0] / turned[1]


def translation_scale(est_cam_to_world, gt_cam_to_world, *, delta: int = 15, valid=None) -> float:
    """How far the estimate travels for each metre the camera travelled: the summed distances
    between the camera centres of the pairs (0, delta), (delta, 2 delta), ... of the estimate,
    divided by the ground truth's over the same pairs (the translation counterpart of
    :func:`rotation_scale`; independent of either world frame). 1 is unbiased; under 1 the
    trajectory falls short of the motion, as a tracker that cannot see a slide along a plane
    does. Pairs touching an invalid GT pose are skipped."""
    est, gt, i, j = _pairs(est_cam_to_world, gt_cam_to_world, delta, False, valid, "translation scale")
    moved = [float(np.linalg.norm(T[j, :3, 3] - T[i, :3, 3], axis=1).sum()) for T in (est, gt)]
    if moved[1] <= 0.0:
        raise EvalError("the ground truth does not move between the pairs; no translation scale (param=gt)")
    return moved[0] / moved[1]
