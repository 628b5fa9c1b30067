"""The adam tracking solver (paper / MonoGS): back-propagation to a pose delta."""

from __future__ import annotations

import math

import torch

from gsffkit.engine.lie import se3_exp
from gsffkit.engine.render.api import per_gaussian_is_free
from gsffkit.engine.tracking.common import _detached, _loss, _render, _with_per_gaussian
from gsffkit.engine.tracking.config import TrackingConfig, TrackingResult


def _track_adam(obs_rgb, obs_depth, edge, K, gmap, T0, cfg: TrackingConfig, settings, frame) -> TrackingResult:
    dev, dt = T0.device, T0.dtype
    rho = torch.zeros(3, device=dev, dtype=dt, requires_grad=True)
    theta = torch.zeros(3, device=dev, dtype=dt, requires_grad=True)
    opt = torch.optim.Adam([{"params": [rho], "lr": cfg.lr_trans}, {"params": [theta], "lr": cfg.lr_rot}])
    T = T0.clone()
    history: list[float] = []
    best = (math.inf, T0, None)
    converged = False
    last_out, last_T = None, T
    steps = 0
    per_gaussian = per_gaussian_is_free(settings, dev)  # else only for the returned render
    for _ in range(max(1, cfg.iters)):
        out = _render(gmap, K, T, settings, pose_delta=torch.cat([rho, theta]), per_gaussian=per_gaussian)
        loss = _loss(out, obs_rgb, obs_depth, edge, cfg, frame)
        value = float(loss.total.detach())
        history.append(value)
        last_out, last_T = out, T
        if cfg.keep_best and value < best[0]:
            best = (value, T, _detached(out))
        opt.zero_grad(set_to_none=False)
        loss.total.backward()
        opt.step()
        steps += 1
        with torch.no_grad():
            tau = torch.cat([rho, theta])
            T = se3_exp(tau) @ T
            rho.zero_()
            theta.zero_()
        if float(tau.norm()) < cfg.converge_eps:
            converged = True
            break
    if cfg.keep_best:
        final_loss, T_out, out = best
        render_T = T_out
    else:
        T_out, out, render_T = T, last_out, last_T
        final_loss = history[-1]
    out, extra = _with_per_gaussian(_detached(out), gmap, K, render_T, settings)
    return TrackingResult(world_to_cam=T_out.detach(), iterations=steps, renders=len(history) + extra,
                          converged=converged, final_loss=final_loss, seconds=0.0, loss_history=history,
                          render=out, render_world_to_cam=render_T.detach())

