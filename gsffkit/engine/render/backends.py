"""Backend dispatch for :func:`gsffkit.engine.render.api.render`.

Validates and normalises the inputs once (so every backend sees the same shapes: means [N, 3],
log_scales [N], opacity_logits [N], colors [N, 3], features [N, F] or None), applies the pose
delta in torch (``se3_exp(delta) @ world_to_cam``, so every backend yields pose gradients) and
picks the backend. A backend module with ``NATIVE_POSE_DELTA = True`` (the cpu backend) gets
``pose_delta=`` passed to its render instead and applies the same math itself. Backend
modules are ``gsffkit.engine.render.<name>_backend`` with

    available(device) -> (ok, reason)
    render(means, log_scales, opacity_logits, colors, camera, features, render_features,
           settings) -> RenderOutput

and are imported lazily; a missing module counts as "not available".
``auto``: gsplat for CUDA tensors when it imports, else the compiled cpu backend when it builds
(CPU tensors), else torch, with one warning naming the cause of the fallback.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import math
import numbers

import torch

from gsffkit.engine.lie import se3_exp
from gsffkit.engine.render.types import Camera, RenderOutput, RenderSettings
from gsffkit.errors import RenderError, where

log = logging.getLogger(__name__)

BACKENDS = ("torch", "cpu", "gsplat")
"""Concrete backends, in the module naming ``gsffkit.engine.render.<name>_backend``."""

# (name, device type) -> (ok, reason). Probing the cpu backend may compile it, so the answer
# is remembered for the process; reset_backend_cache() forgets it (tests, after an install).
_AVAILABILITY: dict[tuple[str, str], tuple[bool, str]] = {}
_WARNED: set[tuple[str, str]] = set()


def reset_backend_cache() -> None:
    """Forget cached availability answers and which fallbacks were already warned about."""
    _AVAILABILITY.clear()
    _WARNED.clear()


def backend_available(name: str, device: torch.device | str) -> tuple[bool, str]:
    """(ok, reason) for backend ``name`` on ``device``; never raises for a broken backend."""
    if name not in BACKENDS:
        raise RenderError(f"unknown render backend {name!r}; choose one of "
                          f"auto, {', '.join(BACKENDS)}{where(param='settings.backend')}")
    device = torch.device(device)
    key = (name, device.type)
    if key not in _AVAILABILITY:
        _AVAILABILITY[key] = _probe(name, device)
    return _AVAILABILITY[key]


def _probe(name: str, device: torch.device) -> tuple[bool, str]:
    try:
        module = _module(name)
    except ModuleNotFoundError as exc:
        return False, f"module gsffkit.engine.render.{name}_backend not importable ({exc})"
    except Exception as exc:  # a broken backend must not break rendering with another one
        return False, f"importing gsffkit.engine.render.{name}_backend failed: {exc!r}"
    try:
        ok, reason = module.available(device)
    except Exception as exc:
        return False, f"{name} backend availability check failed: {exc!r}"
    return bool(ok), str(reason)


def _module(name: str):
    return importlib.import_module("gsffkit.engine.render." + name + "_backend")


def select_backend(settings: RenderSettings, device: torch.device) -> str:
    """Resolve ``settings.backend`` (auto or a name) to an available backend name."""
    wanted = settings.backend
    if wanted != "auto":
        ok, reason = backend_available(wanted, device)
        if not ok:
            raise RenderError(f"render backend {wanted!r} is not available on "
                              f"{device.type}: {reason}{where(param='settings.backend')}")
        return wanted
    preferred = "gsplat" if device.type == "cuda" else "cpu"
    ok, reason = backend_available(preferred, device)
    if ok:
        return preferred
    key = (preferred, device.type)
    if key not in _WARNED:
        _WARNED.add(key)
        log.warning("render backend auto: %s backend not available on %s (%s); "
                    "falling back to the torch backend", preferred, device.type, reason)
    return "torch"


def per_gaussian_is_free(settings: RenderSettings, device: torch.device | str) -> bool:
    """Whether ``render(..., per_gaussian=True)`` costs nothing extra with these settings on
    ``device`` (cpu and torch backends: the compositing produces visible/touched/radii anyway;
    gsplat: they need an extra pass). Loops that need them only from their last render ask
    for them there when they are not free."""
    name = select_backend(settings, torch.device(device))
    return not getattr(_module(name), "OPTIONAL_PER_GAUSSIAN", False)


def _check_tensor(value, param: str, device: torch.device | None = None,
                  dtype: torch.dtype | None = None) -> torch.Tensor:
    at = where(param=param)
    if not isinstance(value, torch.Tensor):
        raise RenderError(f"{param} must be a torch.Tensor, got {type(value).__name__}{at}")
    if not value.is_floating_point():
        raise RenderError(f"{param} must be a floating-point tensor, got {value.dtype}{at}")
    if device is not None and value.device != device:
        raise RenderError(f"{param} is on {value.device}, expected {device} like means{at}")
    if dtype is not None and value.dtype != dtype:
        raise RenderError(f"{param} has dtype {value.dtype}, expected {dtype} like means{at}")
    return value


def _per_gaussian_scalar(value, n: int, param: str, device, dtype) -> torch.Tensor:
    value = _check_tensor(value, param, device, dtype)
    if value.dim() == 2 and value.shape[1] == 1:
        value = value[:, 0]
    if value.dim() != 1 or value.shape[0] != n:
        raise RenderError(f"{param} must have shape [N] or [N, 1] with N={n}, got "
                          f"{list(value.shape)}{where(param=param)}")
    return value


def _check_settings(settings: RenderSettings) -> None:
    if not isinstance(settings, RenderSettings):
        raise RenderError(f"settings must be a RenderSettings, got {type(settings).__name__}"
                          f"{where(param='settings')}")
    if settings.backend != "auto" and settings.backend not in BACKENDS:
        raise RenderError(f"unknown render backend {settings.backend!r}; choose one of "
                          f"auto, {', '.join(BACKENDS)}{where(param='settings.backend')}")
    if (isinstance(settings.tile_size, bool) or not isinstance(settings.tile_size, numbers.Integral)
            or settings.tile_size < 1):
        raise RenderError(f"tile_size must be a positive int, got {settings.tile_size!r}"
                          f"{where(param='settings.tile_size')}")
    if not (0.0 < settings.near < settings.far):
        raise RenderError(f"need 0 < near < far, got near={settings.near}, far={settings.far}"
                          f"{where(param='settings.near')}")
    if not (0.0 < settings.alpha_max <= 1.0) or not (0.0 <= settings.alpha_min < settings.alpha_max):
        raise RenderError(f"need 0 <= alpha_min < alpha_max <= 1, got {settings.alpha_min}, "
                          f"{settings.alpha_max}{where(param='settings.alpha_max')}")
    if len(settings.background) != 3:
        raise RenderError(f"background must have 3 values, got {settings.background!r}"
                          f"{where(param='settings.background')}")


def _check_camera(camera: Camera, device, dtype) -> torch.Tensor:
    if not isinstance(camera, Camera):
        raise RenderError(f"camera must be a Camera, got {type(camera).__name__}{where(param='camera')}")
    for name in ("width", "height"):
        value = getattr(camera, name)
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
            raise RenderError(f"camera.{name} must be a positive int, got {value!r}"
                              f"{where(param='camera.' + name)}")
    for name in ("fx", "fy", "cx", "cy"):
        value = getattr(camera, name)
        if (isinstance(value, bool) or not isinstance(value, numbers.Real)
                or not math.isfinite(value)):
            raise RenderError(f"camera.{name} must be a finite number, got {value!r}"
                              f"{where(param='camera.' + name)}")
        if name in ("fx", "fy") and value <= 0:
            raise RenderError(f"camera.{name} must be > 0, got {value!r}{where(param='camera.' + name)}")
    w2c = _check_tensor(camera.world_to_cam, "camera.world_to_cam", device)
    if tuple(w2c.shape) != (4, 4):
        raise RenderError(f"camera.world_to_cam must have shape [4, 4], got {list(w2c.shape)}"
                          f"{where(param='camera.world_to_cam')}")
    return w2c.to(dtype)


def dispatch(means: torch.Tensor, log_scales: torch.Tensor, opacity_logits: torch.Tensor,
             colors: torch.Tensor, camera: Camera, *, features: torch.Tensor | None = None,
             pose_delta: torch.Tensor | None = None, render_features: bool = False,
             per_gaussian: bool = True, settings: RenderSettings = RenderSettings()) -> RenderOutput:
    """Validate, normalise, apply ``pose_delta`` and call the selected backend.

    Raises :class:`RenderError` naming the parameter for bad shapes, dtypes, devices or an
    unknown or unavailable backend. ``features`` is not looked at unless ``render_features``.
    """
    _check_settings(settings)
    means = _check_tensor(means, "means")
    if means.dim() != 2 or means.shape[1] != 3:
        raise RenderError(f"means must have shape [N, 3], got {list(means.shape)}{where(param='means')}")
    device, dtype, n = means.device, means.dtype, means.shape[0]
    log_scales = _per_gaussian_scalar(log_scales, n, "log_scales", device, dtype)
    opacity_logits = _per_gaussian_scalar(opacity_logits, n, "opacity_logits", device, dtype)
    colors = _check_tensor(colors, "colors", device, dtype)
    if tuple(colors.shape) != (n, 3):
        raise RenderError(f"colors must have shape [N, 3] with N={n}, got {list(colors.shape)}"
                          f"{where(param='colors')}")
    if render_features:
        if features is None:
            raise RenderError("render_features=True needs features [N, F]" + where(param="features"))
        features = _check_tensor(features, "features", device, dtype)
        if features.dim() != 2 or features.shape[0] != n or features.shape[1] < 1:
            raise RenderError(f"features must have shape [N, F] with N={n}, F >= 1, got "
                              f"{list(features.shape)}{where(param='features')}")
    else:
        features = None
    w2c = _check_camera(camera, device, dtype)
    name = select_backend(settings, device)
    module = _module(name)
    # A backend with NATIVE_POSE_DELTA applies the delta itself (same math, its own gradient):
    # the cpu backend does, which saves ~40 small torch ops per call.
    native_pose = getattr(module, "NATIVE_POSE_DELTA", False)
    extra = {}
    # A backend with OPTIONAL_PER_GAUSSIAN can skip work for visible/touched/radii (gsplat's
    # extra pass); the others compute them anyway and they are dropped below.
    if getattr(module, "OPTIONAL_PER_GAUSSIAN", False):
        extra["per_gaussian"] = per_gaussian
    if pose_delta is not None:
        pose_delta = _check_tensor(pose_delta, "pose_delta", device)
        if tuple(pose_delta.shape) != (6,):
            raise RenderError(f"pose_delta must have shape [6] (rho, theta), got "
                              f"{list(pose_delta.shape)}{where(param='pose_delta')}")
        if native_pose:
            extra["pose_delta"] = pose_delta
        else:
            w2c = se3_exp(pose_delta.to(dtype)) @ w2c
    # Plain Python numbers for the backends (a camera built from NumPy values is accepted).
    camera_eff = dataclasses.replace(
        camera, fx=float(camera.fx), fy=float(camera.fy), cx=float(camera.cx),
        cy=float(camera.cy), width=int(camera.width), height=int(camera.height),
        world_to_cam=w2c)

    out = module.render(means, log_scales, opacity_logits, colors, camera_eff, features,
                        render_features, settings, **extra)
    out.stats.setdefault("backend", name)
    if not per_gaussian:
        out.visible = out.touched = out.radii = None
    return out
