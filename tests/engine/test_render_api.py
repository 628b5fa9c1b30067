"""render() dispatch: input validation, shape normalisation, pose delta, backend selection."""

from __future__ import annotations

import logging
import types

import pytest
import torch

from gsffkit.engine.render import Camera, RenderOutput, RenderSettings, backends, render
from gsffkit.errors import ConfigError, RenderError


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny renders are dominated by thread-pool hand-offs, which stall badly when the CPU is
    shared (measured: 200 ms vs 8 ms per tiny forward+backward with 2 threads under load)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


TORCH = RenderSettings(backend="torch")


def _inputs(n=4, dtype=torch.float64):
    g = torch.Generator().manual_seed(0)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * 0.2 + torch.tensor([0.0, 0.0, 2.0], dtype=dtype)
    return dict(means=means, log_scales=torch.full((n,), -2.5, dtype=dtype),
                opacity_logits=torch.zeros(n, dtype=dtype), colors=torch.rand(n, 3, generator=g, dtype=dtype))


def _camera(dtype=torch.float64, **kw):
    args = dict(fx=20.0, fy=20.0, cx=8.0, cy=6.0, width=16, height=12, world_to_cam=torch.eye(4, dtype=dtype))
    args.update(kw)
    return Camera(**args)


@pytest.fixture(autouse=True)
def _fresh_cache():
    backends.reset_backend_cache()
    yield
    backends.reset_backend_cache()


@pytest.mark.parametrize("param,value", [
    ("means", torch.zeros(4, 2)),
    ("means", torch.zeros(4, 3, dtype=torch.int64)),
    ("means", [[0.0, 0.0, 1.0]]),
    ("log_scales", torch.zeros(3)),
    ("log_scales", torch.zeros(4, 3)),
    ("opacity_logits", torch.zeros(5)),
    ("colors", torch.zeros(4, 4)),
    ("colors", torch.zeros(4, 3, dtype=torch.float32)),  # dtype differs from means
])
def test_bad_shapes_name_the_parameter(param, value):
    kw = _inputs()
    if isinstance(value, torch.Tensor) and value.is_floating_point() and param != "colors":
        value = value.to(torch.float64)
    kw[param] = value
    with pytest.raises(RenderError, match=f"param={param}\\)"):
        render(camera=_camera(), settings=TORCH, **kw)


def test_bad_features_and_pose_delta_name_the_parameter():
    kw = _inputs()
    with pytest.raises(RenderError, match=r"param=features\)"):
        render(camera=_camera(), render_features=True, settings=TORCH, **kw)
    with pytest.raises(RenderError, match=r"param=features\)"):
        render(camera=_camera(), features=torch.zeros(3, 2, dtype=torch.float64),
               render_features=True, settings=TORCH, **kw)
    with pytest.raises(RenderError, match=r"param=pose_delta\)"):
        render(camera=_camera(), pose_delta=torch.zeros(4, 4, dtype=torch.float64), settings=TORCH, **kw)


@pytest.mark.parametrize("field,value,param", [
    ("world_to_cam", torch.eye(3, dtype=torch.float64), "camera.world_to_cam"),
    ("width", 0, "camera.width"),
    ("height", 12.5, "camera.height"),
    ("fx", -1.0, "camera.fx"),
    ("cx", float("nan"), "camera.cx"),
])
def test_bad_camera_names_the_field(field, value, param):
    with pytest.raises(RenderError, match=f"param={param}\\)"):
        render(camera=_camera(**{field: value}), settings=TORCH, **_inputs())


def test_bad_settings_name_the_field():
    # a value out of its declared range fails where the settings are made (gsffkit.config) ...
    with pytest.raises(ConfigError, match=r"tile_size=0 must be >= 1 \(param=tile_size\)"):
        RenderSettings(backend="torch", tile_size=0)
    with pytest.raises(ConfigError, match=r"near=0.0 must be > 0 \(param=near\)"):
        RenderSettings(backend="torch", near=0.0)
    # ... and what needs two fields together fails in render()
    with pytest.raises(RenderError, match=r"param=settings.near\)"):
        render(camera=_camera(), settings=RenderSettings(backend="torch", near=200.0), **_inputs())


def test_column_shaped_scales_and_opacities_are_accepted():
    kw = _inputs()
    flat = render(camera=_camera(), settings=TORCH, **kw)
    kw["log_scales"] = kw["log_scales"][:, None]
    kw["opacity_logits"] = kw["opacity_logits"][:, None]
    col = render(camera=_camera(), settings=TORCH, **kw)
    assert torch.equal(flat.rgb, col.rgb) and torch.equal(flat.touched, col.touched)


def test_numpy_scalars_in_the_camera_are_accepted():
    import numpy as np

    cam = _camera(width=np.int64(16), height=np.int32(12), fx=np.float32(20.0))
    ref = render(camera=_camera(), settings=TORCH, **_inputs())
    out = render(camera=cam, settings=TORCH, **_inputs())
    assert torch.equal(out.rgb, ref.rgb)


def test_pose_dtype_follows_means():
    kw = _inputs(dtype=torch.float32)
    out = render(camera=_camera(dtype=torch.float64), settings=TORCH, **kw)
    assert out.rgb.dtype == torch.float32 and out.alpha.sum() > 0


def test_pose_delta_reaches_the_pose_gradient():
    kw = _inputs()
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    out = render(camera=_camera(), pose_delta=xi, settings=TORCH, **kw)
    out.depth.sum().backward()
    assert xi.grad.abs()[2] > 0  # moving the camera along z changes the depth


def test_unknown_backend():
    with pytest.raises(RenderError, match=r"unknown render backend 'vulkan'.*param=settings.backend"):
        render(camera=_camera(), settings=RenderSettings(backend="vulkan"), **_inputs())


def test_requested_backend_that_is_missing(monkeypatch):
    def missing(name):
        raise ModuleNotFoundError(f"No module named 'gsffkit.engine.render.{name}_backend'")

    monkeypatch.setattr(backends, "_module", missing)
    with pytest.raises(RenderError, match=r"render backend 'gsplat' is not available on cpu"):
        render(camera=_camera(), settings=RenderSettings(backend="gsplat"), **_inputs())


def _fake_backend(name, ok=True, reason=""):
    calls = []

    def fake_render(means, log_scales, opacity_logits, colors, camera, features, render_features,
                    settings):
        calls.append(camera.world_to_cam)
        h, w = camera.height, camera.width
        z = means.new_zeros
        return RenderOutput(rgb=z(h, w, 3), depth=z(h, w), alpha=z(h, w), features=None,
                            visible=torch.zeros(len(means), dtype=torch.bool),
                            touched=torch.zeros(len(means), dtype=torch.int32),
                            radii=torch.zeros(len(means), dtype=torch.int32), stats={})

    module = types.SimpleNamespace(available=lambda device: (ok, reason), render=fake_render)
    return module, calls


def test_auto_on_cpu_picks_cpu_when_available(monkeypatch, caplog):
    cpu, calls = _fake_backend("cpu")
    real = backends._module
    monkeypatch.setattr(backends, "_module", lambda name: cpu if name == "cpu" else real(name))
    with caplog.at_level(logging.WARNING, logger="gsffkit.engine.render.backends"):
        out = render(camera=_camera(), settings=RenderSettings(backend="auto"), **_inputs())
    assert out.stats["backend"] == "cpu" and len(calls) == 1
    assert not caplog.records


def test_auto_on_cpu_falls_back_to_torch_with_one_warning(monkeypatch, caplog):
    cpu, calls = _fake_backend("cpu", ok=False, reason="the C++ extension did not build: no compiler")
    real = backends._module
    monkeypatch.setattr(backends, "_module", lambda name: cpu if name == "cpu" else real(name))
    with caplog.at_level(logging.WARNING, logger="gsffkit.engine.render.backends"):
        out1 = render(camera=_camera(), settings=RenderSettings(backend="auto"), **_inputs())
        out2 = render(camera=_camera(), settings=RenderSettings(backend="auto"), **_inputs())
    assert out1.stats["backend"] == out2.stats["backend"] == "torch" and not calls
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "cpu backend not available" in warnings[0].getMessage()
    assert "no compiler" in warnings[0].getMessage()


def test_auto_tolerates_a_missing_or_broken_module(monkeypatch):
    real = backends._module

    def broken(name):
        if name == "cpu":
            raise RuntimeError("half-written module")
        return real(name)

    monkeypatch.setattr(backends, "_module", broken)
    assert backends.backend_available("cpu", "cpu")[0] is False
    out = render(camera=_camera(), settings=RenderSettings(backend="auto"), **_inputs())
    assert out.stats["backend"] == "torch"


def test_auto_on_cuda_prefers_gsplat(monkeypatch):
    gsplat, _ = _fake_backend("gsplat")
    monkeypatch.setattr(backends, "_module", lambda name: gsplat)
    assert backends.select_backend(RenderSettings(), torch.device("cuda")) == "gsplat"
    backends.reset_backend_cache()
    gsplat_missing, _ = _fake_backend("gsplat", ok=False, reason="gsplat not installed")
    monkeypatch.setattr(backends, "_module", lambda name: gsplat_missing)
    assert backends.select_backend(RenderSettings(), torch.device("cuda")) == "torch"


def test_backend_gets_the_effective_pose(monkeypatch):
    from gsffkit.engine.lie import se3_exp

    fake, calls = _fake_backend("cpu")
    monkeypatch.setattr(backends, "_module", lambda name: fake)
    xi = torch.tensor([0.1, 0.0, 0.0, 0.0, 0.2, 0.0], dtype=torch.float64)
    w2c = torch.eye(4, dtype=torch.float64)
    w2c[:3, 3] = torch.tensor([0.0, 1.0, 0.0])
    render(camera=_camera(world_to_cam=w2c), pose_delta=xi, settings=RenderSettings(backend="cpu"),
           **_inputs())
    torch.testing.assert_close(calls[0], se3_exp(xi) @ w2c, atol=1e-15, rtol=0)


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_per_gaussian_false_drops_only_the_per_gaussian_outputs(backend):
    if not backends.backend_available(backend, "cpu")[0]:
        pytest.skip(f"{backend} backend not available")
    settings = RenderSettings(backend=backend)
    outs, grads = [], []
    for flag in (True, False):
        leaves = {k: v.clone().requires_grad_(True) for k, v in _inputs(n=12).items()}
        out = render(camera=_camera(), per_gaussian=flag, settings=settings, **leaves)
        (out.rgb.sum() + out.depth.sum() + out.alpha.sum()).backward()
        outs.append(out)
        grads.append({k: v.grad for k, v in leaves.items()})
    full, lean = outs
    assert full.visible is not None and full.touched is not None and full.radii is not None
    assert lean.visible is None and lean.touched is None and lean.radii is None
    for name in ("rgb", "depth", "alpha"):
        assert torch.equal(getattr(full, name), getattr(lean, name))
    for k in grads[0]:
        assert torch.equal(grads[0][k], grads[1][k])
    assert backends.per_gaussian_is_free(settings, "cpu")


def test_optional_per_gaussian_backend_gets_the_flag(monkeypatch):
    fake, _ = _fake_backend("gsplat")
    seen = []

    def render_with_flag(*args, per_gaussian=True):
        seen.append(per_gaussian)
        return fake.render(*args)

    module = types.SimpleNamespace(available=fake.available, render=render_with_flag, OPTIONAL_PER_GAUSSIAN=True)
    monkeypatch.setattr(backends, "_module", lambda name: module)
    settings = RenderSettings(backend="gsplat")
    out = render(camera=_camera(), per_gaussian=False, settings=settings, **_inputs())
    assert seen == [False] and out.visible is None
    render(camera=_camera(), settings=settings, **_inputs())
    assert seen == [False, True]
    assert not backends.per_gaussian_is_free(settings, "cpu")
