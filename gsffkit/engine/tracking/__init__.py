"""Camera tracking: estimate one frame's world_to_cam against a frozen Gaussian map.

Two solvers share one objective family (paper eq. 6, :mod:`gsffkit.engine.losses`):

``adam`` -- the paper's / MonoGS's solver. A 6-vector twist ``tau = [rho, theta]`` enters the
    renderer as ``pose_delta`` (left-multiplied: ``se3_exp(tau) @ world_to_cam``), the loss of
    eq. 6 is back-propagated to it, one Adam step is taken (lr_trans for rho, lr_rot for theta,
    MonoGS ``cam_trans_delta`` / ``cam_rot_delta``), the step is folded into the pose and tau
    is reset to zero (Adam's moments persist), and the frame stops when ``||tau|| <
    converge_eps`` (MonoGS ``pose_utils.update_pose``) or after ``iters`` renders.

``gn`` -- our solver for machines without a GPU, where a render (+ backward) is the cost.
    It renders the map only a few times per frame (``gn_renders``) and between renders runs
    dense frame-to-model Gauss-Newton on the rendered images, with no renderer in the loop:

    1. Render at the current estimate ``T_k``: rgb, depth, alpha. Model depth is the rendered
       (un-normalised, MonoGS) depth where ``alpha > alpha_mask`` -- the quantity that mapping
       fits to the sensor depth, so the model's prediction of the observation -- giving a
       vertex map ``V`` in camera-k coordinates, normals ``n`` (cross product of central
       differences) and the grey image's Scharr gradients. Model pixels within
       ``gn_edge_dilate`` of a depth jump larger than ``gn_depth_edge`` x depth are dropped:
       splats blend foreground and background there.
    2. Estimate ``M``, the rigid motion from the observed camera to camera k (identity at
       start), by minimising over the observed pixels x with valid depth, with the observed
       points ``X = backproject(D_obs(x))`` and ``p = M X``, ``u = pi(p)``:

         (1 - lambda_t) * sum rho_H( n(u) . (p - V(u)) / gn_depth_sigma )        point-to-plane
         + lambda_t * sum m_e(x) rho_H( (I_hat(u) - I_obs(x)) / gn_color_sigma ) photometric

       (rho_H the Huber loss with threshold ``gn_huber`` in sigma units, solved by IRLS;
       geometry sampled at the nearest pixel -- projective data association, as in
       KinectFusion -- intensity and its gradient bilinearly). Analytic Jacobians for the
       left increment ``M <- se3_exp(delta) M``: d p / d delta = [I, -[p]x], so the
       point-to-plane row is ``[n, p x n]`` and the photometric row ``[a, p x a]`` with
       ``a = (d pi / d p)^T grad I_hat(u)``. Normal equations in float64 with
       Levenberg-Marquardt damping ``gn_damping * diag(H)``; coarse-to-fine over
       ``gn_levels`` 2x average-pooled levels, ``gn_iters`` iterations per level, stopping a
       level when ``||delta|| < converge_eps``.
    3. ``T_{k+1} = M^-1 T_k``; re-render and repeat until the whole correction of one render
       is below ``converge_eps`` (MonoGS's threshold, on the same 6-vector) or ``gn_renders``
       renders were done. Because the last render is taken at (nearly) the solution, the
       model images there match the observation and the bias of the fixed-render
       linearisation vanishes; each render cuts the error ~10x on a consistent map, so 3-4
       renders suffice for motions of a few cm.

``final_loss`` is eq. 6 at the last rendered pose for both solvers, so they can be compared
(gn's with the observation in the exposure it matched, ``gn_exposure``; (1, 0) on a fixed-
exposure camera, up to the match's noise).
All tensors follow the map's device and dtype; nothing random is drawn (deterministic on CPU).

On float32 CPU maps, gn's two inner loops (each iteration's normal equations, each model
level's vertex map / edge mask / normals) run as compiled kernels from the renderer's C++
extension (``gn_native``, default on; ``csrc/gn_track.cpp``); the torch code in
:mod:`.gn` is their test reference and runs everywhere else (other devices or dtypes, no
compiler). Module layout: ``config`` (TrackingConfig, TrackingResult), ``api`` (initial_pose,
track), ``adam``, ``gn``, ``common`` (input checks, render, eq. 6).

Measured trade-off (benchmarks/results/tracking.md, 2-core CPU, compiled cpu renderer): on a
map that reproduces the observation exactly, gn recovers 2 cm / 1 deg to ~0.002 mm in 3-4
renders (adam: ~0.7 mm / 0.04 deg after 100 renders, limited by its fixed step size). On maps
built from one keyframe (back-projection or a few mapping iterations) the map itself is the
limit: sorted compositing renders slanted surfaces ~1 % too near and blurs colour edges, and
gn, whose geometric term trusts the rendered depth, is then less accurate than adam (e.g.
160x120 synthetic room, one mapped keyframe, 14 mm motion: adam 5.8 mm, gn 10.6 mm). Choose adam
where accuracy matters and renders are cheap (GPU, paper preset), gn where renders are the cost.
"""

from gsffkit.engine.tracking.api import initial_pose, track
from gsffkit.engine.tracking.config import PoseInit, Solver, TrackingConfig, TrackingResult

__all__ = ["PoseInit", "Solver", "TrackingConfig", "TrackingResult", "initial_pose", "track"]
