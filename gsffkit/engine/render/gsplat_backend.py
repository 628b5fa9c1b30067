"""gsplat (CUDA) renderer backend: an adapter to ``gsplat.rasterization``.

Mapping of our isotropic Gaussians onto gsplat's API (gsplat 1.x, ``rasterization`` docs):
``scales = exp(log_scales)`` tiled to 3 columns, identity quaternions (wxyz ``[1, 0, 0, 0]``),
``opacities = sigmoid(opacity_logits)``, ``colors`` [N, 3] with ``sh_degree=None``,
``viewmats = world_to_cam[None]`` (so the pose gradient flows through ``viewmats`` into the
dispatch's pose delta), ``Ks`` from the pinhole intrinsics, ``packed=False``,
``radius_clip=0``, ``eps2d`` and near/far from the settings, ``rasterize_mode="classic"``.
Depth uses ``render_mode="RGB+D"``: gsplat's "D" is the accumulated z-depth sum w_i z_i,
which is our un-normalised depth ("ED" would divide by the accumulated alpha). The
background is added here as ``T * background`` (not through gsplat's ``backgrounds``, which
would also need a depth entry). Features are rasterised in a second call with the geometry
detached, so their gradient reaches only ``features``.

Known differences from the api math, all inside gsplat's compiled kernels:
- gsplat clamps alpha at 0.999 (ours: ``settings.alpha_max``, 0.99) and has no per-pixel
  3-sigma cut-off (pixels of the tiles a Gaussian's radius covers are all evaluated; the
  alpha_min skip usually removes them). ``alpha_min``, ``alpha_max``, ``t_min`` and
  ``sigma_extent`` in the settings are therefore not applied by this backend; scenes with
  opacities below ~0.35 render identically to the torch backend up to float32 rounding.
  On a SLAM map (the demo's, median opacity 0.99) the two differ at silhouettes and behind
  opaque surfaces: rgb PSNR ~50 dB between them, alpha up to ~0.17 apart at single pixels
  (benchmarks/tools/gsplat_semantics.py). ``backend="torch"`` renders the api's math
  on CUDA too.
- gsplat does not report the T > 0.5 visibility or per-Gaussian pixel counts, so
  ``visible``, ``touched`` and ``radii`` come from one no-grad pass of the torch backend
  (exactly the api definitions; it costs about one extra forward of the torch backend), only
  when the caller asks for them (``per_gaussian``; mapping and the feature pass do not).
"""

from __future__ import annotations

import importlib.util
import time

import torch

from gsffkit.engine.render.types import Camera, RenderOutput, RenderSettings
from gsffkit.errors import require

_GSPLAT = None
OPTIONAL_PER_GAUSSIAN = True  # dispatch passes per_gaussian: the auxiliary pass is skippable


def _gsplat():
    global _GSPLAT
    if _GSPLAT is None:
        _GSPLAT = require("gsplat", "gpu", "the gsplat render backend")
    return _GSPLAT


def available(device: torch.device) -> tuple[bool, str]:
    """CUDA tensors, a visible CUDA device and an importable gsplat."""
    device = torch.device(device)
    if device.type != "cuda":
        return False, f"gsplat renders CUDA tensors only, got {device.type}"
    if not torch.cuda.is_available():
        return False, "torch.cuda.is_available() is False"
    if importlib.util.find_spec("gsplat") is None:
        return False, "gsplat is not installed (pip install 'gsffkit[gpu]')"
    try:
        _gsplat()
    except Exception as exc:  # import-time failure of the extension
        return False, f"importing gsplat failed: {exc!r}"
    return True, ""


def render(means: torch.Tensor, log_scales: torch.Tensor, opacity_logits: torch.Tensor,
           colors: torch.Tensor, camera: Camera, features: torch.Tensor | None,
           render_features: bool, settings: RenderSettings, per_gaussian: bool = True) -> RenderOutput:
    """Render validated, normalised CUDA inputs (see :func:`gsffkit.engine.render.api.render`)."""
    t0 = time.perf_counter()
    gsplat = _gsplat()
    n = means.shape[0]
    device, dtype = means.device, means.dtype
    f32 = torch.float32
    w, h = int(camera.width), int(camera.height)
    K = torch.tensor([[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy],
                      [0.0, 0.0, 1.0]], dtype=f32, device=device)[None]
    means32 = means.to(f32)
    scales = torch.exp(log_scales.to(f32))[:, None].expand(n, 3)
    quats = torch.zeros(n, 4, dtype=f32, device=device)
    quats[:, 0] = 1.0
    opac = torch.sigmoid(opacity_logits.to(f32))
    viewmat = camera.world_to_cam.to(f32)[None]
    common = dict(width=w, height=h, near_plane=float(settings.near),
                  far_plane=float(settings.far), radius_clip=0.0, eps2d=float(settings.eps2d),
                  sh_degree=None, packed=False, tile_size=int(settings.tile_size),
                  rasterize_mode="classic")

    out, alphas, _meta = gsplat.rasterization(means32, quats, scales, opac, colors.to(f32),
                                              viewmat, K, render_mode="RGB+D", **common)
    alpha = alphas[0, ..., 0]
    bg = torch.tensor(settings.background, dtype=f32, device=device)
    rgb = out[0, ..., :3] + (1.0 - alpha)[..., None] * bg
    depth = out[0, ..., 3]

    feat = None
    if render_features and features is not None:
        fout, _, _ = gsplat.rasterization(means32.detach(), quats, scales.detach(),
                                          opac.detach(), features.to(f32), viewmat.detach(), K,
                                          render_mode="RGB", **common)
        feat = fout[0].to(dtype)

    # Per-Gaussian outputs exactly as the api defines them (gsplat has no T > 0.5 test), from
    # one no-grad torch-backend pass, only when asked for (render(per_gaussian=...)).
    visible = touched = radii = None
    stats = {"backend": "gsplat", "gsplat_version": getattr(gsplat, "__version__", "?")}
    if per_gaussian:
        from gsffkit.engine.render import torch_backend

        with torch.no_grad():
            aux = torch_backend.render(means.detach(), log_scales.detach(), opacity_logits.detach(),
                                       colors.detach(), _camera_detached(camera), None, False,
                                       settings)
        visible, touched, radii = aux.visible, aux.touched, aux.radii
        stats["pairs"] = aux.stats.get("pairs")
    stats["seconds_forward"] = time.perf_counter() - t0
    return RenderOutput(rgb=rgb.to(dtype), depth=depth.to(dtype), alpha=alpha.to(dtype),
                        features=feat, visible=visible, touched=touched, radii=radii, stats=stats)


def _camera_detached(camera: Camera) -> Camera:
    """The same camera with a detached pose (for the no-grad auxiliary pass)."""
    return Camera(camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height,
                  camera.world_to_cam.detach())
