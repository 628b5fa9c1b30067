"""Loop closure: when a new keyframe sees again what keyframes saw long ago, measure how far
the trajectory drifted since and spread the correction over the keyframes in between (a pose
graph), moving their Gaussians with them.

At a new keyframe ``n`` (after tracking, before growth):

1. **Candidates** (:func:`find_candidates`). An old keyframe ``a`` (at least ``min_gap``
   keyframes back) whose visible Gaussians make up ``min_overlap`` of what ``n`` sees, and
   whose view the camera has left since: some keyframe between them saw at most
   ``return_fraction`` of those shared Gaussians. Without that test every keyframe still in
   view would count as a loop, and the corrections would only add registration noise.
2. **Two registrations** (:func:`register_depth`). Point-to-plane ICP of ``n``'s depth onto
   ``a``'s depth (the loop edge) and onto the previous keyframe's (the newest chain edge),
   from the current estimates, each accepted at an inlier share of ``min_fitness``. Raw depth,
   not the map: tracking against the map cannot tell old from drifted Gaussians where both are
   in view (it lands in between, and once the old ones dominate it snaps to them, leaving the
   keyframes before the snap drifted), and a sub-map of a few keyframes' Gaussians covers too
   little of the view (each keyframe only adds what was new to it).
3. **Pose graph** (:func:`optimise_pose_graph`). Nodes are keyframes ``a .. n`` (``a``
   fixed, or the anchor of an earlier loop that spans ``a``); chain edges are their current
   relative poses, the new keyframe joined to its predecessor by the second registration; the
   loop edge joins ``a`` to ``n``, and the loop edges of earlier closures stay in the graph.
   Chain edges are weighted by the inverse square of their motion (drift grows with distance
   travelled; ``chain_power``), loop edges ``loop_weight`` times the stiffest chain edge, along
   their ICP's best-constrained direction, less along the directions it leaves loose
   (``information``).
4. **Apply** (gsffkit.engine.closure). Each moved keyframe's world correction
   ``C_k = T_k' T_k^-1`` (camera-to-world) moves the Gaussians it created and its own pose;
   the frames between two keyframes get the geodesic blend of their corrections.

A disagreement between the two registrations under ``min_correction`` is left to mapping; one
over ``max_correction``, or rotating by more than ``max_rotation_deg``, is taken for a false
match. The ICP is Open3D's; where it does not import, the engine warns once and runs without
loop closure.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from gsffkit.config import bounded, check_fields
from gsffkit.engine.keyframes import fit_visibility
from gsffkit.engine.lie import invert_se3, se3_exp, se3_log, skew
from gsffkit.structures import Intrinsics

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoopConfig:
    """Loop detection and correction (ours; MonoGS, SplaTAM and the paper have none)."""

    enabled: bool = True
    """Check every new keyframe for a loop (ours, measured on the suite of
    benchmarks/tracking_suite.py with these thresholds: redkitchen 300-599 4.21 -> 3.17 cm,
    0-599 4.67 -> 3.00; at the first thresholds the synthetic corridor 0.43 -> 0.39; no change
    on the other sequences)."""
    min_gap: int = bounded(10, ge=1)
    """Keyframes between a candidate and the new keyframe, at least."""
    min_gap_frames: int = bounded(75, ge=0)
    """Frames between a candidate and the new keyframe, at least (2.5 s at 30 Hz). Fast
    rotation makes a keyframe of nearly every frame: on TUM fr1/rpy the closures 26-61 frames
    back added error (2.77 -> 3.40 cm); the synthetic corridor's loop, 83 frames back, helped."""
    min_overlap: float = bounded(0.15, ge=0, le=1)
    """Share of the new keyframe's visible Gaussians a candidate must have seen."""
    return_fraction: float = bounded(0.5, ge=0, le=1)
    """The camera must have left the candidate's view: some keyframe between them saw at most
    this share of the Gaussians the two share (1: no such test)."""
    max_candidates: int = bounded(3, ge=1)
    """Candidates tried (largest overlap first) until one registers."""
    icp_voxel: float = bounded(0.02, gt=0)
    """Metres: voxel size the depth clouds are thinned to before ICP."""
    icp_max_distance: float = bounded(0.1, gt=0)
    """Metres: correspondence distance of the first ICP scale; each of the three scales halves it."""
    min_fitness: float = bounded(0.3, ge=0, le=1)
    """Share of the new keyframe's points with a correspondence at the last ICP scale. Ours
    (benchmarks/results/tracking_ablation.md): 0.3 lets redkitchen 300-599 close its loop at
    frame 442 (fitness 0.33), before the tracker snaps onto the old map; with the rotation cap
    (``max_rotation_deg``) 300-599 goes 4.03 -> 3.17 cm and 0-599 3.50 -> 3.00; without the cap,
    0.3 let in the false closures of 0-299 (fitness 0.45, 3.3-3.9 deg)."""
    min_correction: float = bounded(0.03, ge=0)
    """Metres (rotation counted as ``rotation_scale`` metres per radian) under which the two
    registrations are taken to agree: ICP between distant Kinect keyframes is itself off by
    2-6 cm against 7-Scenes' ground truth. Ours (benchmarks/results/tracking_ablation.md, at
    the former ``min_fitness`` 0.5): 3 cm against 2 cm, redkitchen 0-599 3.77 -> 3.50 cm,
    300-599 3.98 -> 4.03 (seed 1: 3.93 -> 3.94), 0-299 1.72 (no closure either way)."""
    max_rotation_deg: float = bounded(2.0, gt=0)
    """Degrees of rotation over which the disagreement is taken for a false match. Ours: the
    closures it refuses on redkitchen 0-299 ask for 3.3-3.9 deg, consistently over ten checks.
    In rotation that is the trajectory's own drift (it turns 0.92 of the camera's rotation
    there, from 7-Scenes' colour camera: benchmarks/results/tracking_ablation.md), but ICP
    between those keyframes lands 3-12 cm from the ground truth, and taking them costs the
    window 1.72 -> 2.44 cm; the closures that help on 300-599 ask for 0.3-1.8 deg."""
    max_correction: float = bounded(0.3, gt=0)
    """Metres over which the disagreement is taken for a false match; also the most the graph
    may move an old keyframe (a solution that moves one further is a failed solve, and the
    closure is refused)."""
    rotation_scale: float = bounded(1.0, gt=0)
    """Metres per radian when rotation and translation are compared or weighted."""
    edge_floor: float = bounded(0.01, gt=0)
    """Metres added to every chain edge's motion before it is inverted into a weight (so a
    standing camera's edge is not infinitely stiff)."""
    chain_power: float = bounded(2.0, gt=0)
    """A chain edge's weight is 1 / (edge_floor + its motion)^chain_power: at 2 its error's
    spread grows in proportion to the motion, at 1 its variance does (a random walk). Ours
    (benchmarks/results/tracking_ablation.md, seeds 0 / 1 / 2): at 1, redkitchen 0-599 2.81 /
    2.77 / 2.94 -> 2.66 / 2.76 / 2.96 cm, 300-599 3.06 / 3.05 / 2.84 -> 3.10 / 3.00 / 2.95,
    the corridor 0.48 -> 0.45; within the seeds' spread, so 2 stays (0.5: 2.75 / 3.18)."""
    loop_weight: float = bounded(100.0, gt=0)
    """Weight of the loop edge (along its firmest direction, with ``information``) as a multiple
    of the stiffest chain edge. Ours, before ``information``: 10 gives redkitchen 0-599 3.02 cm
    and 300-599 3.19, 1000 gives 2.62 and 3.10 (100: 2.81, 3.06); with it, 1000 gives 2.69 and
    3.06 (100: 2.68, 3.07)."""
    keep_edges: bool = True
    """Keep the loop edge of every applied closure in the graphs of later ones (a standard
    pose graph), so that a new correction goes into the chain since the last closure instead of
    bending loops already closed; the graph then starts at the earliest anchor whose loop spans
    the new one. Ours (benchmarks/results/tracking_ablation.md, seeds 0 / 1 / 2): redkitchen
    0-599 3.00 / 3.03 / 3.22 -> 2.81 / 2.77 / 2.94 cm, 300-599 3.17 / 3.03 / 3.21 -> 3.06 /
    3.05 / 2.84; the synthetic corridor 0.46 -> 0.48 (a third closure); no change where fewer
    than two loops close."""
    graph_iterations: int = bounded(5, ge=1)
    """Gauss-Newton iterations of the pose graph."""
    information: bool = True
    """Weight each loop edge by the information of its ICP (point-to-plane, summed over the
    final correspondences), scaled so that its best-constrained direction keeps
    ``loop_weight``: a registration that can slide along a table top or a wall corrects the
    graph across those surfaces and leaves the slide to the chain (Open3D's reconstruction
    system weights its loop edges the same way). Off: one weight for all six directions. Ours
    (benchmarks/results/tracking_ablation.md, seeds 0 / 1 / 2): redkitchen 0-599 2.81 / 2.82 /
    3.01 -> 2.68 / 2.84 / 2.92 cm, 300-599 3.06 / 3.05 / 2.84 -> 3.07 / 2.92 / 2.87, the
    synthetic corridor 0.48 -> 0.39; the sequences without a closure are unchanged. On 0-599
    the edges' errors lie mostly along their two weakest directions (1-4 % of the strongest)."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class LoopCandidate:
    anchor: int  # the old keyframe: the fixed node of the graph
    overlap: float  # share of the new keyframe's visible Gaussians it saw
    stayed: float  # the least share of the shared Gaussians a keyframe in between saw


@dataclass(frozen=True)
class Edge:
    """A relative pose between nodes ``i`` and ``k``: ``measured = T_i^-1 T_k`` (camera-to-world)."""

    i: int
    k: int
    measured: torch.Tensor  # [4, 4] float64
    weight: float
    information: torch.Tensor | None = None  # [6, 6] float64, largest eigenvalue 1 (None: identity)


@dataclass(frozen=True)
class Registration:
    relative: torch.Tensor  # [4, 4] float64: target camera <- source camera (T_target^-1 T_source)
    fitness: float  # share of source points with a correspondence at the last scale
    rmse: float  # metres, over those correspondences
    # [6, 6] float64: point-to-plane information of a right increment [rho, theta] of the source
    # camera, summed over the final correspondences (None: not measured)
    information: torch.Tensor | None = None


@dataclass(frozen=True)
class LoopClosure:
    """One applied closure (recorded in run.json)."""

    position: int  # position of the new keyframe in the processed sequence
    index: int  # its frame index
    anchor_index: int  # frame index of the anchor keyframe
    keyframes_moved: int
    correction_m: float  # translation between the two registrations
    correction_deg: float
    fitness: float  # of the loop registration
    anchor_keyframe: int = -1  # keyframe ids of the loop edge's two ends (-1: not recorded, a
    keyframe: int = -1  # closure from an older checkpoint, left out of later graphs)
    relative: tuple[float, ...] = ()  # the loop edge, anchor <- new keyframe (camera-to-world), row-major 4x4
    information: tuple[float, ...] = ()  # the loop edge's normalised information, row-major 6x6 (): none

    def __post_init__(self) -> None:
        object.__setattr__(self, "relative", tuple(float(x) for x in self.relative))  # a list from JSON
        object.__setattr__(self, "information", tuple(float(x) for x in self.information))

    def to_dict(self) -> dict:
        out = dict(self.__dict__)
        out["relative"] = list(self.relative)
        out["information"] = list(self.information)
        return out

    def information_matrix(self) -> torch.Tensor | None:
        """The loop edge's normalised information [6, 6] (:attr:`Edge.information`), or None."""
        if len(self.information) != 36:
            return None
        return torch.tensor(self.information, dtype=torch.float64).reshape(6, 6)

    def edge(self) -> tuple[int, int, torch.Tensor] | None:
        """The loop edge this closure measured: (anchor keyframe, new keyframe, relative pose),
        or None where it was not recorded."""
        if self.anchor_keyframe < 0 or len(self.relative) != 16:
            return None
        return self.anchor_keyframe, self.keyframe, torch.tensor(self.relative, dtype=torch.float64).reshape(4, 4)


def find_candidates(visible: torch.Tensor, history: Sequence[torch.Tensor], new_id: int,
                    cfg: LoopConfig, gaps: Sequence[int] | None = None) -> list[LoopCandidate]:
    """The old keyframes the new keyframe ``new_id`` may close a loop with (step 1), the
    largest overlap first, at most ``cfg.max_candidates``.

    ``visible`` is the visibility at the tracked pose, ``history[k]`` keyframe k's visibility
    (vectors of different lengths are cut or False-padded to ``visible``'s), ``gaps[k]`` the
    frames between keyframe k and the new one (None: not tested)."""
    n = visible.numel()
    now = visible.to(torch.bool)
    total = int(now.sum())
    if total == 0:
        return []
    fitted = [fit_visibility(h, n) for h in history[:new_id]]
    found = []
    for a in range(0, new_id - cfg.min_gap):
        if gaps is not None and gaps[a] < cfg.min_gap_frames:
            continue
        shared = now & fitted[a]
        count = int(shared.sum())
        overlap = count / total
        if overlap < cfg.min_overlap:
            continue
        stayed = min(int((shared & fitted[k]).sum()) for k in range(a + 1, new_id)) / count
        if stayed <= cfg.return_fraction:
            found.append(LoopCandidate(a, overlap, stayed))
    found.sort(key=lambda c: -c.overlap)
    if found:
        log.debug("keyframe %d: loop candidates %s", new_id,
                  ", ".join(f"{c.anchor} ({c.overlap:.2f} of the view, {c.stayed:.2f} stayed)" for c in found[:5]))
    return found[: cfg.max_candidates]


def depth_cloud(depth: torch.Tensor, intr: Intrinsics, cfg: LoopConfig, normals: bool):
    """A depth image's points (camera frame) thinned to ``cfg.icp_voxel`` as an Open3D cloud,
    with normals when it is an ICP target."""
    import open3d as o3d

    z = depth.detach().to("cpu", torch.float64).numpy()
    v, u = np.nonzero(z > 0)
    zz = z[v, u]
    pts = np.stack([(u + 0.5 - intr.cx) / intr.fx * zz, (v + 0.5 - intr.cy) / intr.fy * zz, zz], 1)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(cfg.icp_voxel)
    if normals:
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * cfg.icp_voxel, max_nn=30))
    return pc


@functools.lru_cache(maxsize=1)
def icp_available() -> bool:
    """Whether Open3D (the ICP) imports here; without it the engine skips loop closure."""
    try:
        import open3d  # noqa: F401
    except ImportError:
        return False
    return True


def register_depth(source_depth: torch.Tensor, source_intr: Intrinsics, target_depth: torch.Tensor,
                   target_intr: Intrinsics, init: torch.Tensor, cfg: LoopConfig) -> Registration | None:
    """Point-to-plane ICP (Open3D) of one depth image's points onto another's, from ``init``
    (target camera <- source camera): :func:`register_clouds` of their :func:`depth_cloud`."""
    return register_clouds(depth_cloud(source_depth, source_intr, cfg, normals=False),
                           depth_cloud(target_depth, target_intr, cfg, normals=True), init, cfg)


def register_clouds(src, dst, init: torch.Tensor, cfg: LoopConfig) -> Registration | None:
    """Point-to-plane ICP of cloud ``src`` onto ``dst`` (which has normals) from ``init``, over
    three scales of correspondence distance; None when the final inlier share is under
    ``cfg.min_fitness``."""
    import open3d as o3d

    if len(src.points) < 100 or len(dst.points) < 100:
        return None
    T = init.detach().to("cpu", torch.float64).numpy()
    est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    result = None
    for scale in range(3):
        dist = cfg.icp_max_distance / 2**scale
        crit = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30)
        result = o3d.pipelines.registration.registration_icp(src, dst, dist, T, est, crit)
        T = result.transformation
    if result is None or result.fitness < cfg.min_fitness:
        log.debug("ICP: %.2f of the points correspond (rmse %.4f m), under loops.min_fitness",
                  0.0 if result is None else result.fitness, 0.0 if result is None else result.inlier_rmse)
        return None
    T = np.array(T)
    pairs = np.asarray(result.correspondence_set)
    info = point_to_plane_information(np.asarray(src.points)[pairs[:, 0]],
                                      np.asarray(dst.normals)[pairs[:, 1]] @ T[:3, :3])
    return Registration(torch.from_numpy(T), float(result.fitness), float(result.inlier_rmse), torch.from_numpy(info))


def point_to_plane_information(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """[6, 6] information (J^T J) of point-to-plane residuals n . (exp(xi) p - q) for a right
    increment xi = [rho, theta] of the source camera: J = [n, p x n] per correspondence, with
    source points ``points`` [N, 3] and the target's normals rotated into the source camera
    ``normals`` [N, 3]."""
    J = np.concatenate([normals, np.cross(points, normals)], axis=1)
    return J.T @ J


def normalised_information(information: torch.Tensor, rotation_scale: float) -> torch.Tensor:
    """An edge's information in the graph's scaled coordinates (rotation as ``rotation_scale``
    metres per radian) divided by its largest eigenvalue: 1 along the best-constrained
    direction, the share of it elsewhere."""
    s = torch.tensor([1.0, 1.0, 1.0] + [1.0 / rotation_scale] * 3, dtype=torch.float64)
    H = s[:, None] * information.to(torch.float64) * s[None, :]
    H = 0.5 * (H + H.T)
    top = float(torch.linalg.eigvalsh(H)[-1])
    return H / top if top > 0 else torch.eye(6, dtype=torch.float64)


def motion_size(T: torch.Tensor, rotation_scale: float) -> float:
    """Translation norm + rotation_scale * rotation angle of a rigid transform."""
    xi = se3_log(T.to(torch.float64))
    return float(T[:3, 3].norm()) + rotation_scale * float(xi[3:].norm())


def chain_weight(T: torch.Tensor, cfg: LoopConfig) -> float:
    """Weight of a chain edge of relative motion ``T``: its size plus the floor, to the power
    ``-cfg.chain_power`` (the inverse square by default)."""
    return 1.0 / (cfg.edge_floor + motion_size(T, cfg.rotation_scale)) ** cfg.chain_power


def _whitening(e: Edge, scale: torch.Tensor) -> torch.Tensor:
    """[6, 6] A with residual A log(Z^-1 T_i^-1 T_k): sqrt(w) S, times L^T where the edge has
    an information L L^T."""
    A = math.sqrt(e.weight) * torch.diag(scale)
    if e.information is not None:
        eye = torch.eye(6, dtype=torch.float64)
        A = torch.linalg.cholesky(e.information.to(torch.float64) + 1e-9 * eye).T @ A
    return A


def _residuals(poses: torch.Tensor, edges: list[Edge], scale: torch.Tensor,
               whitening: list[torch.Tensor] | None = None) -> torch.Tensor:
    if whitening is None:
        whitening = [_whitening(e, scale) for e in edges]
    out = []
    for e, A in zip(edges, whitening):
        rel = invert_se3(poses[e.i]) @ poses[e.k]
        out.append(A @ se3_log(invert_se3(e.measured) @ rel))
    return torch.cat(out)


def adjoint(T: torch.Tensor) -> torch.Tensor:
    """[6, 6] adjoint of a rigid transform for twists [rho, theta]: exp(Ad(T) xi) = T exp(xi) T^-1."""
    R, t = T[:3, :3], T[:3, 3]
    out = torch.zeros(6, 6, dtype=T.dtype, device=T.device)
    out[:3, :3] = R
    out[:3, 3:] = skew(t) @ R
    out[3:, 3:] = R
    return out


_COST_TOLERANCE = 1e-6  # relative cost rise a pose-graph step may bring and still be taken


def optimise_pose_graph(poses: torch.Tensor, fixed: list[bool], edges: list[Edge], iterations: int = 5,
                        rotation_scale: float = 1.0, jacobian: str = "analytic") -> torch.Tensor:
    """Least-squares poses [n, 4, 4] (camera-to-world, float64) for a graph of relative-pose
    ``edges``; nodes with ``fixed[i]`` stay. Each residual is ``sqrt(w) * log(Z^-1 T_i^-1 T_k)``
    with the rotation part scaled by ``rotation_scale`` (and whitened by the edge's
    information where it has one); Gauss-Newton on left increments
    ``T_i <- exp(d_i) T_i``, each step taken only if it does not raise the cost (by more than a
    relative 1e-6, rounding), with Levenberg-Marquardt damping (``H + mu diag(H)``) raised until
    it does not. Undamped steps are kept wherever they help, so well-posed graphs get plain
    Gauss-Newton; graphs of many stiff loop edges that disagree (redkitchen 0-599 with colour
    in tracking: 18 closures) made plain Gauss-Newton diverge to 1e42 m.

    ``jacobian="analytic"``: d r / d d_k = -d r / d d_i = A Ad(Z^-1 T_i^-1) (A = sqrt(w) S), the
    first-order form (it drops the inverse left Jacobian of the residual, whose effect on the
    optimum is second order in the remaining residuals); "autograd": the exact Jacobian from
    autograd (the reference it is tested against; 1.3 s against 0.05 s for 5 iterations at 50
    nodes, AMD EPYC Zen 5)."""
    poses = poses.detach().to(torch.float64).clone()
    free = [i for i, f in enumerate(fixed) if not f]
    if not free or not edges:
        return poses
    scale = torch.tensor([1.0, 1.0, 1.0, rotation_scale, rotation_scale, rotation_scale], dtype=torch.float64)
    index = torch.tensor(free)
    column = {node: j for j, node in enumerate(free)}
    whitening = [_whitening(e, scale) for e in edges]

    def residual(delta: torch.Tensor) -> torch.Tensor:
        upd = se3_exp(delta.reshape(-1, 6)) @ poses[index]
        cur = poses.clone()
        cur[index] = upd
        return _residuals(cur, edges, scale, whitening)

    def analytic() -> torch.Tensor:
        J = torch.zeros(6 * len(edges), 6 * len(free), dtype=torch.float64)
        for row, (e, A) in enumerate(zip(edges, whitening)):
            block = A @ adjoint(invert_se3(e.measured) @ invert_se3(poses[e.i]))
            for node, sign in ((e.k, 1.0), (e.i, -1.0)):
                if node in column:
                    c = column[node]
                    J[6 * row:6 * row + 6, 6 * c:6 * c + 6] += sign * block
        return J

    zero = torch.zeros(6 * len(free), dtype=torch.float64)
    eye = torch.eye(6 * len(free), dtype=torch.float64)
    r = residual(zero)
    cost = float(r @ r)
    mu = 0.0  # LM damping, relative to diag(H); 0 = a Gauss-Newton step
    for _ in range(iterations):
        if jacobian == "autograd":
            J = torch.autograd.functional.jacobian(residual, zero, vectorize=True)
        else:
            J = analytic()
        H = J.T @ J + 1e-9 * eye
        g = J.T @ r
        while True:
            step = torch.linalg.solve(H + mu * torch.diag(torch.diagonal(H)), -g)
            trial = poses.clone()
            trial[index] = se3_exp(step.reshape(-1, 6)) @ poses[index]
            r_trial = _residuals(trial, edges, scale, whitening)
            cost_trial = float(r_trial @ r_trial)
            # a step is refused only when it raises the cost clearly: near the optimum the cost
            # moves by rounding alone, and refusing on that would make the result hang on it
            if math.isfinite(cost_trial) and cost_trial <= cost * (1.0 + _COST_TOLERANCE):
                break
            mu = max(1e-4, 10.0 * mu)
            if mu > 1e8:  # no step lowers the cost: this is the optimum we can reach
                return poses
        poses, r, cost = trial, r_trial, cost_trial
        mu = 0.0 if mu <= 1e-4 else mu / 10.0
        if float(step.abs().max()) < 1e-10:
            break
    return poses


def blend(a: torch.Tensor, b: torch.Tensor, s: float) -> torch.Tensor:
    """The geodesic blend of two rigid transforms: a at s = 0, b at s = 1."""
    return a @ se3_exp(s * se3_log(invert_se3(a) @ b))
