"""Loop closure (gsffkit.engine.loops): the anchor-set rule on hand-built visibility, the pose
graph against hand-solved least squares and against ground truth, and the geodesic blend."""

from __future__ import annotations

import math

import pytest
import torch

from gsffkit.engine import loops
from gsffkit.engine.lie import invert_se3, se3_exp, se3_log


def translation(x: float, y: float = 0.0, z: float = 0.0) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.tensor([x, y, z], dtype=torch.float64)
    return T


def twist(*v: float) -> torch.Tensor:
    return se3_exp(torch.tensor(v, dtype=torch.float64))


# ----------------------------------------------------------------------------- candidates
def vis(n: int, on) -> torch.Tensor:
    v = torch.zeros(n, dtype=torch.bool)
    v[list(on)] = True
    return v


def test_candidate_is_an_old_keyframe_whose_view_was_left_and_is_seen_again():
    cfg = loops.LoopConfig(min_gap=2, min_overlap=0.3, return_fraction=0.2)
    now = vis(10, range(0, 6))  # the new keyframe (id 5) sees Gaussians 0-5
    history = [vis(10, range(0, 5)),  # 0: saw 0-4 (4 of 5 seen now: overlap 5/6)
               vis(10, range(0, 3)),  # 1: still saw 0-2
               vis(10, range(6, 9)),  # 2: looked away (none of the shared ones)
               vis(10, range(5, 9)),  # 3
               vis(10, range(4, 9))]  # 4
    cand = loops.find_candidates(now, history, 5, cfg)[0]
    assert cand is not None and cand.anchor == 0
    assert cand.overlap == pytest.approx(5 / 6) and cand.stayed == 0.0


def test_no_candidate_while_the_old_view_never_left_the_camera():
    cfg = loops.LoopConfig(min_gap=2, min_overlap=0.3, return_fraction=0.2)
    now = vis(10, range(0, 6))
    history = [vis(10, range(0, 5)), vis(10, range(0, 4)), vis(10, range(1, 6)), vis(10, range(0, 6)),
               vis(10, range(0, 6))]
    assert loops.find_candidates(now, history, 5, cfg) == []
    # without the return test the same keyframe is a candidate
    relaxed = loops.LoopConfig(min_gap=2, min_overlap=0.3, return_fraction=1.0)
    assert loops.find_candidates(now, history, 5, relaxed)[0].anchor == 0


def test_no_candidate_within_the_gap_or_under_the_overlap():
    now = vis(10, range(0, 6))
    history = [vis(10, range(0, 6)), vis(10, []), vis(10, []), vis(10, [])]
    assert loops.find_candidates(now, history, 4, loops.LoopConfig(min_gap=4)) == []
    assert loops.find_candidates(now, history, 4, loops.LoopConfig(min_gap=3))[0].anchor == 0
    small = [vis(10, [0]), vis(10, []), vis(10, []), vis(10, [])]  # 1 of 6 seen: under 0.3
    assert loops.find_candidates(now, small, 4, loops.LoopConfig(min_gap=3, min_overlap=0.3)) == []


def test_candidate_pads_visibility_recorded_before_later_gaussians_existed():
    cfg = loops.LoopConfig(min_gap=1, min_overlap=0.3, return_fraction=0.2)
    now = vis(8, range(0, 8))
    history = [vis(3, range(0, 3)), vis(2, []), vis(12, range(5, 12))]  # shorter and longer vectors
    cand = loops.find_candidates(now, history, 3, cfg)[0]
    assert cand is not None and cand.anchor == 0 and cand.overlap == pytest.approx(3 / 8)


def test_no_candidate_fewer_frames_back_than_min_gap_frames():
    now = vis(10, range(0, 6))
    history = [vis(10, range(0, 6)), vis(10, []), vis(10, []), vis(10, [])]
    cfg = loops.LoopConfig(min_gap=3, min_gap_frames=100)
    assert loops.find_candidates(now, history, 4, cfg, gaps=[99, 70, 40, 10]) == []
    assert loops.find_candidates(now, history, 4, cfg, gaps=[100, 70, 40, 10])[0].anchor == 0


# ----------------------------------------------------------------------------- ICP
def _plane_depth(intr, w2c_of_camera: torch.Tensor) -> torch.Tensor:
    """Depth of a room corner (three planes) seen from a camera (world_to_cam), by ray casting."""
    v, u = torch.meshgrid(torch.arange(intr.height, dtype=torch.float64) + 0.5,
                          torch.arange(intr.width, dtype=torch.float64) + 0.5, indexing="ij")
    rays = torch.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, torch.ones_like(u)], -1)
    c2w = invert_se3(w2c_of_camera)
    d_world = rays @ c2w[:3, :3].T
    o = c2w[:3, 3]
    best = torch.full(u.shape, float("inf"), dtype=torch.float64)
    for axis, value in ((2, 1.5), (0, -0.5), (1, 0.4)):  # back wall, left wall, floor
        t = (value - o[axis]) / d_world[..., axis]
        best = torch.where((t > 0) & (t < best), t, best)
    return torch.where(torch.isfinite(best), best, torch.zeros_like(best)).float()


def test_register_depth_recovers_a_known_relative_pose():
    pytest.importorskip("open3d")
    from gsffkit.structures import Intrinsics

    intr = Intrinsics(fx=80.0, fy=80.0, cx=40.0, cy=30.0, width=80, height=60)
    target = torch.eye(4, dtype=torch.float64)
    target[:3, 3] = torch.tensor([-0.1, 0.0, 0.0])  # world_to_cam of a camera at x = 0.1
    source = twist(0.03, -0.02, 0.01, 0.01, 0.03, -0.02) @ target
    truth = target @ invert_se3(source)  # target camera <- source camera
    cfg = loops.LoopConfig()
    reg = loops.register_depth(_plane_depth(intr, source), intr, _plane_depth(intr, target), intr,
                               torch.eye(4, dtype=torch.float64), cfg)
    assert reg is not None and reg.fitness > 0.9
    err = invert_se3(truth) @ reg.relative
    assert float(err[:3, 3].norm()) < 4e-3  # the 2 cm voxel grid limits it (5 cm of motion in)
    assert math.degrees(float(se3_log(err)[3:].norm())) < 0.25


def test_point_to_plane_information_matches_the_numerical_jacobian():
    """J^T J of the point-to-plane residuals n . (exp(xi) p - q) (xi a right increment of the
    source camera, [rho, theta]) against central differences through se3_exp."""
    import numpy as np

    gen = np.random.default_rng(3)
    p = gen.normal(size=(40, 3)) + np.array([0.0, 0.0, 2.0])
    n = gen.normal(size=(40, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    q = p + 0.01 * gen.normal(size=(40, 3))

    def residuals(xi):
        T = se3_exp(torch.from_numpy(xi)).numpy()
        return np.sum(n * (p @ T[:3, :3].T + T[:3, 3] - q), axis=1)

    h = 1e-6
    J = np.stack([(residuals(h * e) - residuals(-h * e)) / (2 * h) for e in np.eye(6)], axis=1)
    assert np.allclose(loops.point_to_plane_information(p, n), J.T @ J, rtol=1e-6, atol=1e-6)


def test_registration_information_is_blind_along_a_plane():
    """ICP of a single wall onto itself constrains depth and the two tilts, not the slide along
    the wall or the turn about its normal: those directions of its normalised information are 0."""
    pytest.importorskip("open3d")
    from gsffkit.structures import Intrinsics

    intr = Intrinsics(fx=80.0, fy=80.0, cx=40.0, cy=30.0, width=80, height=60)
    wall = torch.full((60, 80), 1.5, dtype=torch.float32)  # fronto-parallel at 1.5 m
    reg = loops.register_depth(wall, intr, wall, intr, torch.eye(4, dtype=torch.float64), loops.LoopConfig())
    assert reg is not None and reg.information is not None
    info = loops.normalised_information(reg.information, rotation_scale=1.0)
    assert float(torch.linalg.eigvalsh(info)[-1]) == pytest.approx(1.0)
    for blind in (0, 1, 5):  # x, y slide; turn about z
        assert float(info[blind, blind]) < 1e-9
    assert float(info[2, 2]) > 0.1 and float(info[3, 3]) > 0.1 and float(info[4, 4]) > 0.1


def test_register_depth_refuses_a_poor_overlap():
    pytest.importorskip("open3d")
    from gsffkit.structures import Intrinsics

    intr = Intrinsics(fx=80.0, fy=80.0, cx=40.0, cy=30.0, width=80, height=60)
    depth = _plane_depth(intr, translation(0, 0, 0.5))
    far = torch.eye(4, dtype=torch.float64)
    far[:3, 3] = torch.tensor([3.0, 0.0, 0.0])  # 3 m off: nothing corresponds
    assert loops.register_depth(depth, intr, depth, intr, far, loops.LoopConfig()) is None


# ----------------------------------------------------------------------------- pose graph
def test_pose_graph_matches_hand_solved_least_squares():
    """Pure translations along x: chain edges measure 1.0 each (weight 1), the loop edge 1.8
    (weight 4). Minimising (x1 - 1)^2 + (x2 - x1 - 1)^2 + 4 (x2 - 1.8)^2 by hand: the normal
    equations 2 x1 - x2 = 0 and -x1 + 5 x2 = 8.2 give x1 = 8.2 / 9, x2 = 16.4 / 9."""
    nodes = torch.stack([translation(0), translation(1), translation(2)])
    edges = [loops.Edge(0, 1, translation(1.0), 1.0), loops.Edge(1, 2, translation(1.0), 1.0),
             loops.Edge(0, 2, translation(1.8), 4.0)]
    out = loops.optimise_pose_graph(nodes, [True, False, False], edges, iterations=3)
    assert out[0].equal(nodes[0])
    assert float(out[1, 0, 3]) == pytest.approx(8.2 / 9, abs=1e-9)
    assert float(out[2, 0, 3]) == pytest.approx(16.4 / 9, abs=1e-9)
    assert torch.allclose(out[:, :3, :3], torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-12)
    assert torch.allclose(out[:, 1:3, 3], torch.zeros(3, 2, dtype=torch.float64), atol=1e-12)


def test_pose_graph_removes_most_of_a_drift_around_a_closed_loop():
    """A 40-node arc (5 cm and ~3 deg per step) whose odometry carries a small bias per step;
    one exact loop edge from the first to the last node pulls the whole chain back."""
    true, est, edges = _drifting_arc(40, step=twist(0.05, 0, 0, 0, 0.05, 0))
    out = loops.optimise_pose_graph(est, [True] + [False] * 39, edges, iterations=5)
    before = (est[:, :3, 3] - true[:, :3, 3]).norm(dim=1)
    after = (out[:, :3, 3] - true[:, :3, 3]).norm(dim=1)
    assert float(before.max()) > 0.15
    assert float(after.max()) < 0.1 * float(before.max())
    assert float((out[-1, :3, 3] - true[-1, :3, 3]).norm()) < 1e-3  # the loop edge holds


def test_loop_edge_information_leaves_its_blind_direction_to_the_chain():
    """A stiff loop edge that cannot see x (its information is 0 there) corrects y and leaves x
    where the chain puts it; without the information it moves both."""
    nodes = torch.stack([translation(0.0), translation(1.0)])
    chain = loops.Edge(0, 1, translation(1.0), 1.0)
    info = torch.diag(torch.tensor([0.0, 1.0, 1.0, 1.0, 1.0, 1.0], dtype=torch.float64))
    blind = loops.Edge(0, 1, translation(1.2, 0.1), 100.0, info)
    out = loops.optimise_pose_graph(nodes, [True, False], [chain, blind])
    # (to 1e-4 m: the residuals live in the moving camera's frame, so a small turn trades between them)
    assert float(out[1, 0, 3]) == pytest.approx(1.0, abs=1e-4)
    assert float(out[1, 1, 3]) == pytest.approx(0.1 * 100 / 101, abs=1e-4)
    plain = loops.optimise_pose_graph(nodes, [True, False], [chain, loops.Edge(0, 1, translation(1.2, 0.1), 100.0)])
    assert float(plain[1, 0, 3]) == pytest.approx((1.0 + 100 * 1.2) / 101, abs=1e-4)


def test_analytic_pose_graph_with_information_matches_the_autograd_reference():
    """The whitened Jacobian against autograd's, with an anisotropic information on the loop edge."""
    _, est, edges = _drifting_arc(25)
    info = torch.diag(torch.tensor([0.02, 1.0, 0.3, 0.5, 0.05, 1.0], dtype=torch.float64))
    edges = edges[:-1] + [loops.Edge(edges[-1].i, edges[-1].k, edges[-1].measured, edges[-1].weight, info)]
    fixed = [True] + [False] * 24
    fast = loops.optimise_pose_graph(est, fixed, edges, iterations=10, jacobian="analytic")
    exact = loops.optimise_pose_graph(est, fixed, edges, iterations=10, jacobian="autograd")
    assert float((fast - exact).abs().max()) < 2e-5


def test_normalised_information_scales_rotation_and_tops_at_one():
    H = torch.diag(torch.tensor([4.0, 2.0, 1.0, 8.0, 2.0, 2.0], dtype=torch.float64))
    out = loops.normalised_information(H, rotation_scale=2.0)  # rotation of 1 rad counts as 2 m
    assert torch.allclose(torch.diagonal(out), torch.tensor([1.0, 0.5, 0.25, 0.5, 0.125, 0.125], dtype=torch.float64))


def test_pose_graph_without_free_nodes_returns_the_input():
    nodes = torch.stack([translation(0), translation(1)])
    out = loops.optimise_pose_graph(nodes, [True, True], [loops.Edge(0, 1, translation(2.0), 1.0)])
    assert out.equal(nodes)


def test_chain_weight_falls_with_motion():
    cfg = loops.LoopConfig(edge_floor=0.01, rotation_scale=1.0)
    assert loops.chain_weight(translation(0.0), cfg) == pytest.approx(1e4)
    assert loops.chain_weight(translation(0.09), cfg) == pytest.approx(100.0)
    assert loops.chain_weight(twist(0, 0, 0, 0, 0.09, 0), cfg) == pytest.approx(100.0)
    assert loops.motion_size(twist(0, 0, 0, 0, math.radians(10), 0), 2.0) == pytest.approx(2 * math.radians(10))


@pytest.mark.parametrize("power", [1.0, 2.0])
def test_loop_correction_splits_over_the_chain_as_the_edge_variances(power):
    """Two chain edges along x of 1 cm and 3 cm (edge floor 1 cm) and a near-rigid loop edge
    asking for 6 mm more: minimising w1 e1^2 + w2 (d - e1)^2 by hand gives e2 / e1 = w1 / w2
    = ((0.01 + 0.03) / (0.01 + 0.01))^power, so the longer edge takes 2^power times the share."""
    cfg = loops.LoopConfig(edge_floor=0.01, chain_power=power, rotation_scale=1.0)
    nodes = torch.stack([translation(0.0), translation(0.01), translation(0.04)])
    rels = [invert_se3(nodes[j]) @ nodes[j + 1] for j in range(2)]
    edges = [loops.Edge(j, j + 1, rel, loops.chain_weight(rel, cfg)) for j, rel in enumerate(rels)]
    edges.append(loops.Edge(0, 2, translation(0.046), 1e6 * max(e.weight for e in edges)))
    out = loops.optimise_pose_graph(nodes, [True, False, False], edges, iterations=3)
    e1 = float(out[1, 0, 3] - nodes[1, 0, 3])
    e2 = float((out[2, 0, 3] - out[1, 0, 3]) - (nodes[2, 0, 3] - nodes[1, 0, 3]))
    assert e1 + e2 == pytest.approx(0.006, abs=1e-8)
    assert e2 / e1 == pytest.approx(2.0 ** power, rel=1e-5)


def test_blend_is_the_geodesic_between_two_transforms():
    a, b = twist(0.1, 0, 0, 0, 0, 0.2), twist(0.3, 0.1, 0, 0.1, 0, 0.2)
    assert torch.allclose(loops.blend(a, b, 0.0), a, atol=1e-12)
    assert torch.allclose(loops.blend(a, b, 1.0), b, atol=1e-12)
    mid = loops.blend(a, b, 0.5)
    half = se3_log(invert_se3(a) @ mid)
    assert torch.allclose(2 * half, se3_log(invert_se3(a) @ b), atol=1e-12)


# ----------------------------------------------------------------------------- the engine's closure
def _true_c2w(k: float) -> torch.Tensor:
    """Out along x and back, yawing a little (keyframe 12 is back at keyframe 0's view)."""
    s = math.sin(math.pi * k / 12)
    return twist(0.0, 0.0, 0.0, 0.0, 0.05 * s, 0.0) @ translation(0.1 + 0.12 * s, 0.0, 0.0)


_DRIFT = torch.tensor([0.04, -0.02, 0.01, 0.0, 0.02, 0.0], dtype=torch.float64)


def _est_c2w(k: float) -> torch.Tensor:
    """The estimate: a world-frame drift growing along the path (4.6 cm, 1.1 deg at the end)."""
    return se3_exp(min(k, 12) / 12 * _DRIFT) @ _true_c2w(k)


def _drifted_state(**loop_options):
    """Twelve keyframes (positions 0, 2, ..., 22) with ray-cast depth from their true poses and
    drifted estimates; half the map made by keyframe 0, half by keyframe 11; the new keyframe
    at position 24 sees keyframe 0's Gaussians again."""
    import dataclasses
    from types import SimpleNamespace

    from gsffkit.engine.config import SlamConfig
    from gsffkit.engine.context import NewKeyframe, RunContext
    from gsffkit.engine.keyframes import Keyframe, KeyframeDecision
    from gsffkit.engine.mapping import View
    from gsffkit.engine.state import new_state
    from gsffkit.structures import Intrinsics
    from tests.helpers.tracking_scene import corner_scene

    intr = Intrinsics(fx=80.0, fy=80.0, cx=40.0, cy=30.0, width=80, height=60)
    cfg = dataclasses.replace(SlamConfig(), loops=loops.LoopConfig(enabled=True, min_gap=10, min_gap_frames=20,
                                                                    **loop_options))
    state = new_state(cfg)
    gmap = corner_scene(spacing=0.08)
    n = len(gmap)
    created = torch.zeros(n, dtype=torch.int64)
    created[n // 2:] = 11
    state.gmap = dataclasses.replace(gmap, created_at=created)
    first_half = torch.zeros(n, dtype=torch.bool)
    first_half[: n // 2] = True
    for k in range(12):  # frames between keyframes carry the drifted estimate too
        for p in (2 * k - 1, 2 * k):
            if p >= 0:
                state.world_to_cams.append(invert_se3(_est_c2w(p / 2)))
                state.frame_indices.append(p)
        w2c = invert_se3(_est_c2w(k))
        state.keyframes.keyframes.append(Keyframe(2 * k, 2 * k, w2c, first_half if k == 0 else ~first_half))
        state.views[2 * k] = View(torch.zeros(60, 80, 3), _plane_depth(intr, invert_se3(_true_c2w(k))), intr,
                                  w2c.float())
    for p in (23, 24):
        state.world_to_cams.append(invert_se3(_est_c2w(p / 2)))
        state.frame_indices.append(p)
    w2c_new = invert_se3(_est_c2w(12))
    obs = SimpleNamespace(index=24, intrinsics=intr)
    new = NewKeyframe(24, obs, torch.zeros(60, 80, 3), _plane_depth(intr, invert_se3(_true_c2w(12))), intr,
                      w2c_new, w2c_new.float(), SimpleNamespace(visible=first_half.clone()),
                      KeyframeDecision(True, 0.5, 0.0, 0.0, "overlap"))
    return state, new, RunContext([], None, 0, cfg, None, torch.device("cpu"))


def test_close_loop_moves_the_drifted_keyframes_their_gaussians_and_frames_back():
    """The closure must put the new keyframe at its true pose, leave keyframe 0 and its
    Gaussians alone, move every drifted keyframe towards the truth and its Gaussians by the
    same correction, and the frames with them."""
    pytest.importorskip("open3d")
    from gsffkit.engine.closure import close_loop

    state, new, run = _drifted_state()
    n = len(state.gmap)
    before_means = state.gmap.means.clone()
    before = [invert_se3(k.world_to_cam) for k in state.keyframes.keyframes]

    out = close_loop(state, new, run)

    assert len(state.loops) == 1 and state.counts["loop_closures"] == 1
    closure = state.loops[0]
    assert closure.anchor_index == 0 and closure.keyframes_moved == 11
    anchor, keyframe, measured = closure.edge()  # the loop edge later closures keep
    assert (anchor, keyframe) == (0, 12)
    err = invert_se3(invert_se3(_true_c2w(0)) @ _true_c2w(12)) @ measured
    assert float(err[:3, 3].norm()) < 5e-3 and math.degrees(float(se3_log(err)[3:].norm())) < 0.3
    assert 0.03 < closure.correction_m < 0.06
    err = invert_se3(_true_c2w(12)) @ invert_se3(out.world_to_cam)
    assert float(err[:3, 3].norm()) < 5e-3 and math.degrees(float(se3_log(err)[3:].norm())) < 0.3
    assert out.world_to_cam.equal(state.world_to_cams[24])
    kfs = state.keyframes.keyframes
    assert kfs[0].world_to_cam.equal(invert_se3(_est_c2w(0)))  # the anchor stays
    assert state.gmap.means[: n // 2].equal(before_means[: n // 2])  # and so do its Gaussians
    c11 = invert_se3(kfs[11].world_to_cam) @ invert_se3(before[11])  # keyframe 11's correction
    moved = before_means[n // 2:].double() @ c11[:3, :3].T + c11[:3, 3]
    assert torch.allclose(state.gmap.means[n // 2:].double(), moved, atol=1e-5)
    err_before = torch.tensor([float((before[k][:3, 3] - _true_c2w(k)[:3, 3]).norm()) for k in range(1, 12)])
    err_after = torch.tensor([float((invert_se3(kfs[k].world_to_cam)[:3, 3] - _true_c2w(k)[:3, 3]).norm())
                              for k in range(1, 12)])
    assert float(err_after.mean()) < 0.5 * float(err_before.mean())
    assert float(err_after.max()) < 0.5 * float(err_before.max())
    for k in range(1, 12):
        assert torch.allclose(kfs[k].world_to_cam, state.world_to_cams[2 * k], atol=1e-9)  # the trajectory follows
        assert state.views[2 * k].world_to_cam.double().sub(kfs[k].world_to_cam).abs().max() < 1e-6


def test_close_loop_records_the_registration_even_when_its_graph_moves_the_anchor(monkeypatch):
    """A loop onto keyframe 1 inside an earlier loop 0 -> 5: the graph starts at keyframe 0
    and moves the anchor too. The loop edge kept for later closures must still be the
    relative pose ICP measured, not one re-derived from the anchor's moved pose."""
    pytest.importorskip("open3d")
    from gsffkit.engine import closure

    state, new, run = _drifted_state()
    kfs = state.keyframes.keyframes
    earlier = kfs[0].world_to_cam @ invert_se3(kfs[5].world_to_cam)  # keyframe 0 <- 5, as estimated
    state.loops.append(loops.LoopClosure(10, 10, 0, 4, 0.03, 1.0, 0.6, 0, 5, tuple(earlier.reshape(-1).tolist())))
    monkeypatch.setattr(loops, "find_candidates", lambda *a, **k: [loops.LoopCandidate(1, 0.5, 0.0)])
    measured = {}
    real = closure._register

    def register(state, new, source, k, run):
        measured[k] = real(state, new, source, k, run)
        return measured[k]

    monkeypatch.setattr(closure, "_register", register)
    anchor_before = kfs[1].world_to_cam.clone()
    closure.close_loop(state, new, run)

    assert len(state.loops) == 2
    a, k, edge = state.loops[-1].edge()
    assert (a, k) == (1, 12)
    assert float((kfs[1].world_to_cam - anchor_before).abs().max()) > 1e-4  # the graph moved the anchor
    assert torch.allclose(edge, measured[1].relative, atol=1e-12, rtol=0)


def test_close_loop_refuses_a_rotation_over_max_rotation_deg():
    """The same loop, 1.1 deg of drift: closed under the default cap (2 deg), refused under
    0.5 deg with nothing moved (a long-baseline ICP that wants degrees is taken for a false match)."""
    pytest.importorskip("open3d")
    from gsffkit.engine.closure import close_loop

    assert loops.LoopConfig().max_rotation_deg == 2.0
    state, new, run = _drifted_state(max_rotation_deg=0.5)
    means = state.gmap.means.clone()
    poses = [T.clone() for T in state.world_to_cams]
    assert close_loop(state, new, run) is new
    assert not state.loops and state.counts["loop_checks"] == 1
    assert state.gmap.means.equal(means) and all(a.equal(b) for a, b in zip(state.world_to_cams, poses))


def test_close_loop_refuses_a_graph_solution_that_moves_a_keyframe_too_far(monkeypatch, caplog):
    """A pose-graph solution that moves an old keyframe further than loops.max_correction is
    a failed solve: the closure is refused with a warning and nothing moves."""
    pytest.importorskip("open3d")
    import logging

    from gsffkit.engine.closure import close_loop

    real = loops.optimise_pose_graph

    def blown(*args, **kwargs):
        out = real(*args, **kwargs).clone()
        out[3, 0, 3] += 5.0  # one keyframe thrown 5 m
        return out

    monkeypatch.setattr(loops, "optimise_pose_graph", blown)
    state, new, run = _drifted_state()
    means = state.gmap.means.clone()
    poses = [T.clone() for T in state.world_to_cams]
    with caplog.at_level(logging.WARNING, logger="gsffkit.engine.closure"):
        assert close_loop(state, new, run) is new
    assert "moves a keyframe by 4.9" in caplog.text and "loops.max_correction" in caplog.text
    assert not state.loops and state.counts["loop_refused"] == 1
    assert state.gmap.means.equal(means) and all(a.equal(b) for a, b in zip(state.world_to_cams, poses))


def test_close_loop_without_open3d_warns_and_changes_nothing(monkeypatch, caplog):
    from gsffkit.engine.closure import close_loop

    state, new, run = _drifted_state()
    means = state.gmap.means.clone()
    poses = [T.clone() for T in state.world_to_cams]
    monkeypatch.setattr(loops, "icp_available", lambda: False)
    with caplog.at_level("WARNING", logger="gsffkit.engine.closure"):
        assert close_loop(state, new, run) is new
        close_loop(state, new, run)
    assert [r.getMessage() for r in caplog.records].count(caplog.records[0].getMessage()) == 1  # warned once
    assert "open3d" in caplog.records[0].getMessage()
    assert state.counts["loop_unavailable"] == 2 and not state.loops
    assert state.gmap.means.equal(means) and all(a.equal(b) for a, b in zip(state.world_to_cams, poses))


def _drifting_arc(n: int = 40, step: torch.Tensor | None = None):
    """n nodes along a constant step (default a 3D arc) whose odometry carries a small bias
    per step, with chain edges from the biased estimate and one exact loop edge 0 -> n-1."""
    step = twist(0.05, 0.01, 0, 0.02, 0.05, 0.01) if step is None else step
    bias = twist(0.001, 0.002, 0, 0.001, 0, 0.002)
    true, est = [torch.eye(4, dtype=torch.float64)], [torch.eye(4, dtype=torch.float64)]
    for _ in range(n - 1):
        true.append(true[-1] @ step)
        est.append(est[-1] @ step @ bias)
    true, est = torch.stack(true), torch.stack(est)
    cfg = loops.LoopConfig()
    edges = []
    for j in range(n - 1):
        rel = invert_se3(est[j]) @ est[j + 1]
        edges.append(loops.Edge(j, j + 1, rel, loops.chain_weight(rel, cfg)))
    edges.append(loops.Edge(0, n - 1, invert_se3(true[0]) @ true[-1], 100 * max(e.weight for e in edges)))
    return true, est, edges


def test_adjoint_moves_a_twist_through_a_transform():
    T = twist(0.3, -0.2, 0.1, 0.2, -0.4, 0.3)
    xi = torch.tensor([0.01, 0.02, -0.03, 0.02, 0.01, -0.01], dtype=torch.float64)
    assert torch.allclose(se3_exp(loops.adjoint(T) @ xi), T @ se3_exp(xi) @ invert_se3(T), atol=1e-12)


def test_analytic_pose_graph_matches_the_autograd_reference():
    """The fast Jacobian's optimum against the exact (autograd) one, on a drifting 3D arc
    whose loop leaves residuals of millimetres on every edge. The first-order Jacobian moves
    the optimum by a second-order amount: under 20 micrometres here (measured 4.9)."""
    _, est, edges = _drifting_arc(25)
    fixed = [True] + [False] * 24
    fast = loops.optimise_pose_graph(est, fixed, edges, iterations=10, jacobian="analytic")
    exact = loops.optimise_pose_graph(est, fixed, edges, iterations=10, jacobian="autograd")
    assert float((fast - exact).abs().max()) < 2e-5


# ----------------------------------------------------------------------------- earlier loop edges
def _line_state(closures=()):
    """Eleven keyframes along x (0.1 m apart): exact up to keyframe 6 (as an earlier closure
    left them), then drifting in the world frame (5 cm and 2.3 deg by keyframe 10); and the
    given earlier closures."""
    from gsffkit.engine.config import SlamConfig
    from gsffkit.engine.keyframes import Keyframe
    from gsffkit.engine.state import new_state

    state = new_state(SlamConfig())
    drift = torch.tensor([0.0, 0.05, 0.0, 0.0, 0.0, 0.04], dtype=torch.float64)
    true = [translation(0.1 * k) for k in range(12)]
    est = [se3_exp(max(k - 6, 0) / 4 * drift) @ t for k, t in enumerate(true)]
    for k in range(11):
        state.keyframes.keyframes.append(Keyframe(3 * k, 3 * k, invert_se3(est[k]), torch.zeros(0, dtype=torch.bool)))
    state.loops.extend(closures)
    return state, true, est


def _closure(anchor: int, keyframe: int, relative: torch.Tensor) -> loops.LoopClosure:
    return loops.LoopClosure(3 * keyframe, 3 * keyframe, 3 * anchor, keyframe - anchor - 1, 0.03, 1.0, 0.6,
                             anchor, keyframe, tuple(relative.reshape(-1).tolist()))


def test_a_later_closure_keeps_the_loop_edge_of_an_earlier_one():
    """An earlier closure measured keyframe 2 -> 6 exactly (and left them so); a new loop from
    keyframe 4 to a new keyframe 11 spans it. With ``keep_edges`` the graph starts at keyframe
    2 (fixed), keeps the 2 -> 6 edge within 1 mm / 0.05 deg and puts the new keyframe where the
    new loop says; without it the graph starts at keyframe 4 and spreads the new correction
    over 4 -> 6 too, bending the closed loop by over 5 mm."""
    from gsffkit.engine.closure import _first_node, _graph

    state, true, est = _line_state()
    earlier = invert_se3(true[2]) @ true[6]
    state.loops.append(_closure(2, 6, earlier))
    t_loop = est[4] @ invert_se3(true[4]) @ true[11]  # the new keyframe by the loop edge
    t_recent = est[10] @ invert_se3(true[10]) @ true[11]  # ... and by the chain (drifted)

    def rel_error(poses, i, k, measured):
        d = invert_se3(measured) @ invert_se3(poses[i]) @ poses[k]
        return float(d[:3, 3].norm()), math.degrees(float(se3_log(d)[3:].norm()))

    keep = loops.LoopConfig(keep_edges=True)
    assert _first_node(state, 4, keep) == 2
    nodes, out = _graph(state, 2, 4, t_recent, t_loop, None, keep)
    assert out[0].equal(nodes[0])  # keyframe 2 stays
    dist, deg = rel_error(out, 0, 4, earlier)
    assert dist < 1e-3 and deg < 0.05
    dist, deg = rel_error(out, 2, 9, invert_se3(est[4]) @ t_loop)
    assert dist < 1e-3 and deg < 0.05

    drop = loops.LoopConfig(keep_edges=False)
    assert _first_node(state, 4, drop) == 4
    nodes, out = _graph(state, 4, 4, t_recent, t_loop, None, drop)
    assert rel_error(torch.stack(est[2:7]), 0, 4, earlier)[0] < 1e-9  # closed before
    after = invert_se3(est[2]) @ out[2]  # keyframe 6 from the unmoved keyframe 2
    assert float((invert_se3(earlier) @ after)[:3, 3].norm()) > 5e-3


def test_first_node_follows_chained_earlier_loops_and_skips_unrecorded_ones():
    """Loops 1 -> 5 and 3 -> 8 chain: a new loop from 6 starts the graph at 1. A closure from
    an older checkpoint (no recorded edge) is left out."""
    from gsffkit.engine.closure import _first_node

    eye = torch.eye(4, dtype=torch.float64)
    state, _, _ = _line_state([_closure(1, 5, eye), _closure(3, 8, eye)])
    assert _first_node(state, 6, loops.LoopConfig()) == 1
    assert _first_node(state, 9, loops.LoopConfig()) == 9  # no earlier loop spans keyframe 9
    old = loops.LoopClosure(24, 24, 0, 7, 0.03, 1.0, 0.6)
    assert old.edge() is None
    state, _, _ = _line_state([old])
    assert _first_node(state, 4, loops.LoopConfig()) == 4


def test_kept_edges_carry_their_information_only_when_the_graph_uses_it():
    from gsffkit.engine.closure import _kept_edges

    info = torch.diag(torch.tensor([0.02, 1.0, 1.0, 1.0, 0.5, 1.0], dtype=torch.float64))
    closure = loops.LoopClosure(**{**_closure(1, 5, torch.eye(4, dtype=torch.float64)).to_dict(),
                                   "information": info.reshape(-1).tolist()})
    state, _, _ = _line_state([closure])
    (a, k, _, used), = _kept_edges(state, loops.LoopConfig())
    assert (a, k) == (1, 5) and used.equal(info)
    (_, _, _, unused), = _kept_edges(state, loops.LoopConfig(information=False))
    assert unused is None


def test_loop_closure_edge_round_trips_through_its_dict():
    T = twist(0.01, 0.02, -0.03, 0.001, 0.002, 0.003)
    c = _closure(2, 7, T)
    back = loops.LoopClosure(**c.to_dict())
    assert back == c
    a, k, measured = back.edge()
    assert (a, k) == (2, 7) and measured.equal(T)
    assert back.information_matrix() is None
    info = torch.arange(36, dtype=torch.float64).reshape(6, 6) / 35
    with_info = loops.LoopClosure(**{**c.to_dict(), "information": info.reshape(-1).tolist()})
    assert loops.LoopClosure(**with_info.to_dict()).information_matrix().equal(info)


def _plain_gauss_newton(poses, fixed, edges, iterations=5):
    """The undamped solver the engine used before (every step taken), for the test below."""
    poses = poses.clone()
    free = [i for i, f in enumerate(fixed) if not f]
    index, column = torch.tensor(free), {node: j for j, node in enumerate(free)}
    ones = torch.ones(6, dtype=torch.float64)
    for _ in range(iterations):
        r = loops._residuals(poses, edges, ones)
        J = torch.zeros(6 * len(edges), 6 * len(free), dtype=torch.float64)
        for row, e in enumerate(edges):
            block = math.sqrt(e.weight) * loops.adjoint(invert_se3(e.measured) @ invert_se3(poses[e.i]))
            for node, sign in ((e.k, 1.0), (e.i, -1.0)):
                if node in column:
                    J[6 * row:6 * row + 6, 6 * column[node]:6 * column[node] + 6] += sign * block
        step = torch.linalg.solve(J.T @ J + 1e-9 * torch.eye(J.shape[1], dtype=torch.float64), -J.T @ r)
        poses[index] = se3_exp(step.reshape(-1, 6)) @ poses[index]
    return poses


def test_pose_graph_never_raises_its_cost_on_a_graph_plain_gauss_newton_diverges_on():
    """A graph the engine built on redkitchen 0-599 with colour in tracking (our keyframe
    estimates and ICP loop edges, tests/engine/data): 73 keyframes, a few already metres off
    (so their chain edges are nearly free), and 16 stiff loop edges kept from earlier closures.
    Undamped Gauss-Newton with the first-order Jacobian sends the keyframes to 1e8 m; the
    damped solver lowers the cost and moves no keyframe more than 20 cm."""
    from pathlib import Path

    import numpy as np

    data = np.load(Path(__file__).parent / "data" / "pose_graph_diverging.npz")
    bottom = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (1, 4))
    nodes = torch.from_numpy(np.stack([np.concatenate([T, bottom]) for T in data["nodes"]]))
    edges = [loops.Edge(int(i), int(k), torch.from_numpy(np.concatenate([M, bottom])), float(w))
             for (i, k), M, w in zip(data["pairs"], data["measured"], data["weights"])]
    fixed = [True] + [False] * (len(nodes) - 1)
    ones = torch.ones(6, dtype=torch.float64)

    def cost(p):
        return float((loops._residuals(p, edges, ones) ** 2).sum())

    plain = _plain_gauss_newton(nodes, fixed, edges)
    assert not math.isfinite(cost(plain)) or cost(plain) > 1e6 * cost(nodes)  # the failure this guards against
    out = loops.optimise_pose_graph(nodes, fixed, edges, iterations=5)
    assert torch.isfinite(out).all()
    assert cost(out) < cost(nodes)
    assert float((out[:, :3, 3] - nodes[:, :3, 3]).norm(dim=1).max()) < 0.2
    assert out[0].equal(nodes[0])


def test_pose_graph_takes_plain_gauss_newton_steps_on_a_well_posed_graph():
    """Damping only steps in where a step raises the cost clearly: on the drifting arc every
    Gauss-Newton step is taken, as the undamped solver takes it (so the result does not hang
    on rounding near the optimum)."""
    _, est, edges = _drifting_arc(40, step=twist(0.05, 0, 0, 0, 0.05, 0))
    fixed = [True] + [False] * 39
    out = loops.optimise_pose_graph(est, fixed, edges, iterations=5)
    assert torch.allclose(out, _plain_gauss_newton(est, fixed, edges, iterations=5), atol=1e-12)


def test_repeated_closures_keep_the_keyframe_rotations_orthonormal():
    """Every closure moves the keyframes by pose x inverse products; a rotation that is only
    nearly orthonormal (float32 tracking) must not have its error grown by them. Without the
    projection, fifteen applications took a 1e-6 error to 1 (a run's keyframe ended 1 m off)."""
    from gsffkit.engine.closure import _apply

    state, new, _ = _drifted_state()
    g = torch.Generator().manual_seed(1)
    for kf in state.keyframes.keyframes:
        E = 1e-6 * torch.randn(3, 3, generator=g, dtype=torch.float64)
        kf.world_to_cam = kf.world_to_cam.clone()
        kf.world_to_cam[:3, :3] = kf.world_to_cam[:3, :3] @ (torch.eye(3, dtype=torch.float64) + E + E.T)
    tracked = new.world_to_cam
    for i in range(15):
        nodes = torch.stack([invert_se3(kf.world_to_cam) for kf in state.keyframes.keyframes] + [invert_se3(tracked)])
        twists = torch.zeros(len(nodes), 6, dtype=torch.float64)
        twists[1:] = torch.tensor([0.002, -0.001, 0.001, 0.002, -0.003, 0.001], dtype=torch.float64) * (-1) ** i
        tracked = _apply(state, 0, 24, nodes, se3_exp(twists) @ nodes, tracked)
    for T in [kf.world_to_cam for kf in state.keyframes.keyframes[1:]] + state.world_to_cams[1:]:
        R = T[:3, :3]
        assert float((R.T @ R - torch.eye(3, dtype=torch.float64)).abs().max()) < 1e-9
