"""One render with a pose delta and a random linear loss on every output: its outputs and
the gradients of every input. The backend tests compare two backends through it (the
oracle in render_reference.py shares no code with the backends, this does)."""

from __future__ import annotations

import torch

from gsffkit.engine.render import Camera, render

XI = (0.02, -0.01, 0.03, 0.01, 0.02, -0.015)  # the pose delta (rho, theta)


def render_with_grads(scene, settings, n_feat, dtype=None, seed=0, opacity_logits=None):
    """``scene`` (render_reference.make_scene) rendered in ``dtype`` (default: the scene's) on
    its device, optionally with other opacity logits; returns (out, grads by input name,
    "pose_delta" included)."""
    dtype = dtype or scene.means.dtype
    device = scene.means.device
    logits = scene.opacity_logits if opacity_logits is None else opacity_logits
    args = [t.detach().to(dtype).clone().requires_grad_(True)
            for t in (scene.means, scene.log_scales, logits, scene.colors, scene.features)]
    xi = torch.tensor(XI, dtype=dtype, device=device, requires_grad=True)
    cam = scene.camera
    camera = Camera(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, cam.world_to_cam.to(dtype))
    out = render(*args[:4], camera, features=args[4] if n_feat else None, pose_delta=xi,
                 render_features=bool(n_feat), settings=settings)
    g = torch.Generator(device=device).manual_seed(seed)
    loss = sum((x * torch.randn(x.shape, generator=g, dtype=dtype, device=device)).sum()
               for x in (out.rgb, out.depth, out.alpha) + ((out.features,) if n_feat else ()))
    loss.backward()
    grads = {name: a.grad for name, a in zip(("means", "log_scales", "opacity_logits",
                                              "colors", "features"), args)}
    grads["pose_delta"] = xi.grad
    return out, grads
