"""Loop closure in the running engine: the glue between the method in
:mod:`gsffkit.engine.loops` (candidates, ICP, the pose graph) and the SLAM state. A new
keyframe is checked before it is grown (gsffkit.engine.slam); when a loop closes, the
keyframes since the anchor, their Gaussians, cached views and the frames in between move by
the graph's corrections, and the new keyframe continues at its corrected pose."""

from __future__ import annotations

import dataclasses
import logging
import math

import torch

from gsffkit.engine import loops, mapping
from gsffkit.engine.context import NewKeyframe, RunContext, count, keyframe_view, move_view
from gsffkit.engine.lie import invert_se3, orthonormalise, se3_log
from gsffkit.engine.state import SlamState

log = logging.getLogger(__name__)


def _register(state: SlamState, new: NewKeyframe, source, k: int, run: RunContext) -> loops.Registration | None:
    """ICP of the new keyframe's depth cloud ``source`` onto keyframe k's depth, from their
    current poses."""
    kf = state.keyframes.keyframes[k]
    view = keyframe_view(state, kf.position, kf.world_to_cam.to(run.device, torch.float32), run, kf.exposure)
    target = loops.depth_cloud(view.depth, view.intrinsics, run.cfg.loops, normals=True)
    reg = loops.register_clouds(source, target, kf.world_to_cam @ invert_se3(new.world_to_cam), run.cfg.loops)
    if reg is None:
        log.debug("frame %d: loop check: no registration onto keyframe %d", new.obs.index, k)
    return reg


def close_loop(state: SlamState, new: NewKeyframe, run: RunContext) -> NewKeyframe:
    """Check keyframe ``new`` for a loop and apply the pose-graph correction
    (gsffkit.engine.loops); returns ``new`` at its corrected pose (unchanged without a loop)."""
    lc = run.cfg.loops
    kfs = state.keyframes.keyframes
    kid = len(kfs)
    if new.rendered is None or kid <= lc.min_gap:
        return new
    if not loops.icp_available():
        if not state.counts.get("loop_unavailable"):
            log.warning("loop closure needs open3d (pip install open3d-cpu); running without it "
                        "(--set loops.enabled=false silences this)")
        count(state, "loop_unavailable")
        return new
    found = loops.find_candidates(new.rendered.visible, [k.visible for k in kfs], kid, lc,
                                  [new.position - k.position for k in kfs])
    if not found:
        return new
    count(state, "loop_checks")
    source = loops.depth_cloud(new.depth, new.obs.intrinsics, lc, normals=False)
    for cand in found:
        reg = _register(state, new, source, cand.anchor, run)
        if reg is not None:
            break
    else:
        return new
    recent = _register(state, new, source, kid - 1, run)
    if recent is None:
        return new
    t_loop = invert_se3(kfs[cand.anchor].world_to_cam) @ reg.relative
    t_recent = invert_se3(kfs[kid - 1].world_to_cam) @ recent.relative
    diff = invert_se3(t_recent) @ t_loop
    size = loops.motion_size(diff, lc.rotation_scale)
    degrees = math.degrees(float(se3_log(diff)[3:].norm()))
    if not lc.min_correction <= size <= lc.max_correction or degrees > lc.max_rotation_deg:
        log.debug("frame %d: loop check against keyframe %d: registrations differ by %.3f m (%.2f deg), "
                  "not corrected", new.obs.index, cand.anchor, size, degrees)
        return new
    first = _first_node(state, cand.anchor, lc)
    # recorded either way (run.json: how firmly the edge holds each direction); used with lc.information
    info = None if reg.information is None else loops.normalised_information(reg.information, lc.rotation_scale)
    nodes, out = _graph(state, first, cand.anchor, t_recent, t_loop, info if lc.information else None, lc)
    moved = float((out[:-1, :3, 3] - nodes[:-1, :3, 3]).norm(dim=1).max())  # the old keyframes (at least the anchor)
    if not (moved <= lc.max_correction and bool(torch.isfinite(out).all())):
        # a solution moving an old keyframe further than any accepted disagreement is a failed solve
        log.warning("frame %d: loop against keyframe %d not applied: its pose graph moves a keyframe by %.2f m "
                    "(over loops.max_correction %.2f)", new.obs.index, cand.anchor, moved, lc.max_correction)
        count(state, "loop_refused")
        return new
    w2c = _apply(state, first, new.position, nodes, out, new.world_to_cam)
    w2c_dev = w2c.to(new.world_to_cam_dev.device, new.world_to_cam_dev.dtype)
    with torch.no_grad():
        rendered = mapping.render_map(state.gmap, new.tracking_intrinsics, w2c_dev, run.cfg.render)
    count(state, "renders")
    count(state, "loop_closures")
    # anchor <- new keyframe as ICP found it; not re-derived from the anchor's pose, which the
    # graph has just moved when it starts at an earlier loop's anchor
    measured = reg.relative
    closure = loops.LoopClosure(new.position, int(new.obs.index), kfs[cand.anchor].index, kid - first - 1,
                                float(diff[:3, 3].norm()), degrees, reg.fitness, cand.anchor, kid,
                                tuple(measured.reshape(-1).tolist()),
                                () if info is None else tuple(info.reshape(-1).tolist()))
    state.loops.append(closure)
    log.info("frame %d: loop closed against keyframe %d (frame %d): %.1f cm, %.2f deg over %d keyframes",
             closure.index, cand.anchor, closure.anchor_index, 100 * closure.correction_m, closure.correction_deg,
             closure.keyframes_moved)
    return dataclasses.replace(new, world_to_cam=w2c, world_to_cam_dev=w2c_dev, rendered=rendered)


def _kept_edges(state: SlamState, lc: loops.LoopConfig) -> list[tuple[int, int, torch.Tensor, torch.Tensor | None]]:
    """The loop edges of the closures applied so far, each with its normalised information
    (None: isotropic, and always without ``lc.information``); none without ``lc.keep_edges``."""
    if not lc.keep_edges:
        return []
    return [(*e, c.information_matrix() if lc.information else None) for c in state.loops if (e := c.edge()) is not None]


def _first_node(state: SlamState, anchor: int, lc: loops.LoopConfig) -> int:
    """The graph's first (fixed) keyframe: the anchor, or, with ``lc.keep_edges``, the anchor
    of an earlier closure whose loop spans it (and so on), so that the new correction does not
    bend a loop already closed."""
    first = anchor
    edges = _kept_edges(state, lc)
    changed = True
    while changed:
        changed = False
        for a, k, _, _ in edges:
            if a < first < k:
                first, changed = a, True
    return first


def _graph(state: SlamState, first: int, anchor: int, t_recent: torch.Tensor, t_loop: torch.Tensor,
           information: torch.Tensor | None, lc: loops.LoopConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The pose graph of a closure (gsffkit.engine.loops step 3): nodes are keyframes
    ``first`` (fixed) .. the newest, then the new keyframe at ``t_recent``; edges the chain, the
    new loop edge from ``anchor`` and, with ``lc.keep_edges``, the loop edges of earlier
    closures within the nodes (each loop edge with its normalised ``information``, None:
    isotropic). Returns the nodes' camera-to-world poses before and after."""
    kfs = state.keyframes.keyframes
    nodes = torch.stack([invert_se3(kf.world_to_cam) for kf in kfs[first:]] + [t_recent])
    edges = []
    for j in range(len(nodes) - 1):
        rel = invert_se3(nodes[j]) @ nodes[j + 1]
        edges.append(loops.Edge(j, j + 1, rel, loops.chain_weight(rel, lc)))
    stiff = lc.loop_weight * max(e.weight for e in edges)
    edges.append(loops.Edge(anchor - first, len(nodes) - 1, invert_se3(nodes[anchor - first]) @ t_loop, stiff,
                            information))
    edges += [loops.Edge(a - first, k - first, measured, stiff, info) for a, k, measured, info in _kept_edges(state, lc)
              if a >= first]
    return nodes, loops.optimise_pose_graph(nodes, [True] + [False] * (len(nodes) - 1), edges,
                                            lc.graph_iterations, lc.rotation_scale)


def _apply(state: SlamState, first: int, position: int, nodes: torch.Tensor, poses: torch.Tensor,
           tracked: torch.Tensor) -> torch.Tensor:
    """Move keyframes ``first+1 ..`` from ``nodes`` to ``poses`` (camera-to-world, the new
    keyframe last), their Gaussians and cached views with them, and every frame after keyframe
    ``first`` by the blend of its neighbouring keyframes' world corrections ``C = T' T^-1``;
    returns the new keyframe's world_to_cam (``tracked`` is the one it was tracked at)."""
    kfs = state.keyframes.keyframes
    moved = range(first + 1, len(kfs))
    corrections = {k: poses[k - first] @ invert_se3(nodes[k - first]) for k in moved}
    _move_gaussians(state, corrections)
    for k in moved:
        kf = kfs[k]
        kf.world_to_cam = orthonormalise(kf.world_to_cam @ invert_se3(corrections[k]))
        move_view(state, kf.position, kf.world_to_cam)
    anchors = [(kfs[first].position, torch.eye(4, dtype=torch.float64))]
    anchors += [(kfs[k].position, corrections[k]) for k in moved]
    anchors.append((position, poses[-1] @ tracked))
    for (p0, c0), (p1, c1) in zip(anchors[:-1], anchors[1:]):
        for f in range(p0 + 1, p1 + 1):
            blended = loops.blend(c0, c1, (f - p0) / (p1 - p0))
            state.world_to_cams[f] = orthonormalise(state.world_to_cams[f] @ invert_se3(blended))
    return state.world_to_cams[position]


def _move_gaussians(state: SlamState, corrections: dict[int, torch.Tensor]) -> None:
    """Move the Gaussians created by keyframe k by the world transform ``corrections[k]``."""
    g = state.gmap
    means = g.means.clone()
    for k, c in corrections.items():
        sel = g.created_at == k
        if bool(sel.any()):
            c = c.to(means.device, means.dtype)
            means[sel] = means[sel] @ c[:3, :3].T + c[:3, 3]
    state.gmap = dataclasses.replace(g, means=means)
