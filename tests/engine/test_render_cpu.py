"""The compiled cpu render backend against the float64 brute-force oracle and the torch backend.

Tolerances (float32 kernels; the references run in float64):
- images: atol 2e-6 on rgb/alpha, 2e-6 relative to the depth range on depth, 3e-6 on features;
  we measured <= 4e-7 / 5e-7 / 9e-7 (float32 rounding of ~50 blended terms per pixel).
- gradients: |cpu - torch64| <= 1e-4 |torch64| + 3e-5 max|torch64| per tensor; we measured at
  most 5.6e-6 of the maximum (the pose gradient, a sum over all Gaussians).
- discrete outputs (radii, touched, visible) must match exactly on these fixed seeds; the
  oracle's ``min_margin`` says how far the scene is from a cut-off, in float64, and the
  float32 kernel happens to land on the same side everywhere (checked when the seeds were
  chosen; a changed scene generator may need a new seed, not a looser test).
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from gsffkit.engine import native
from gsffkit.engine.render import Camera, RenderSettings, backends, cpu_backend, render
from tests.helpers.render_grads import XI, render_with_grads
from tests.helpers.render_reference import make_scene, reference_render

BG = (0.2, 0.4, 0.6)
CPU = RenderSettings(backend="cpu", background=BG)
TORCH = RenderSettings(backend="torch", background=BG)

# (seed, N, width, height, F): overlapping clusters, border straddlers, behind-camera and
# beyond-far Gaussians, off-image ones, tiny and huge ones (make_scene mixes them all).
SCENES = [
    (1, 50, 40, 30, 128),
    (2, 300, 64, 48, 16),
    (3, 2000, 97, 61, 0),
    (4, 400, 48, 40, 20),  # features not a multiple of 16: a partial last vector
    (5, 300, 40, 30, 36),  # three vectors per pixel, read in place by the feature backward
    (6, 200, 40, 30, 140),  # two feature-backward passes (128 + 12 channels)
    (7, 300, 40, 30, 5),  # fewer than 16 channels: one partial vector per pixel
]

pytestmark = pytest.mark.skipif(not cpu_backend.available(torch.device("cpu"))[0],
                                reason="cpu backend did not build")


def _inputs(scene, dtype=torch.float64):
    return [t.detach().to(dtype).clone().requires_grad_(True)
            for t in (scene.means, scene.log_scales, scene.opacity_logits, scene.colors,
                      scene.features)]


def _scene(seed, n, w, h, f):
    return make_scene(seed, n=n, width=w, height=h, n_features=max(f, 1))


def _check_forward(seed, n, w, h, f):
    scene = _scene(seed, n, w, h, f)
    xi = torch.tensor(XI, dtype=torch.float64)
    out = render(scene.means, scene.log_scales, scene.opacity_logits, scene.colors,
                 scene.camera, features=scene.features if f else None, pose_delta=xi,
                 render_features=bool(f), settings=CPU)
    ref = reference_render(scene.means, scene.log_scales, scene.opacity_logits, scene.colors,
                           scene.camera, features=scene.features if f else None, pose_delta=xi,
                           settings=CPU)
    assert ref.touched.sum() > 0 and (ref.radii == 0).sum() > 0
    np.testing.assert_allclose(out.rgb.numpy(), ref.rgb, atol=2e-6, rtol=0)
    np.testing.assert_allclose(out.alpha.numpy(), ref.alpha, atol=2e-6, rtol=0)
    np.testing.assert_allclose(out.depth.numpy(), ref.depth, atol=2e-6 * ref.depth.max(), rtol=0)
    if f:
        np.testing.assert_allclose(out.features.numpy(), ref.features, atol=3e-6, rtol=0)
    else:
        assert out.features is None
    np.testing.assert_array_equal(out.radii.numpy(), ref.radii)
    np.testing.assert_array_equal(out.touched.numpy(), ref.touched)
    np.testing.assert_array_equal(out.visible.numpy(), ref.visible)
    assert out.rgb.dtype == torch.float64  # float64 in, float64 out (computed in float32)
    assert out.visible.dtype == torch.bool
    assert out.touched.dtype == torch.int32 and out.radii.dtype == torch.int32
    assert out.stats["backend"] == "cpu" and out.stats["pairs"] >= int(ref.touched.sum())


@pytest.mark.parametrize("seed,n,w,h,f", SCENES)
def test_forward_matches_oracle(seed, n, w, h, f):
    _check_forward(seed, n, w, h, f)


def _assert_grad_close(name, got, want):
    scale = want.abs().max().item()
    err = (got - want).abs()
    bound = 1e-4 * want.abs() + 3e-5 * scale
    worst = (err - bound).max().item()
    assert worst <= 0, f"{name}: max err {err.max().item():.3e} (scale {scale:.3e})"


def _check_gradients(seed, n, w, h, f):
    scene = _scene(seed, n, w, h, f)
    out_c, g_cpu = render_with_grads(scene, CPU, f)
    out_t, g_ref = render_with_grads(scene, TORCH, f)
    torch.testing.assert_close(out_c.rgb, out_t.rgb, atol=2e-6, rtol=0)
    for name in ("means", "log_scales", "opacity_logits", "colors", "pose_delta"):
        assert g_ref[name].abs().max() > 0, name  # the scene exercises this gradient
        _assert_grad_close(name, g_cpu[name], g_ref[name])
    if f:
        _assert_grad_close("features", g_cpu["features"], g_ref["features"])
    else:
        assert g_cpu["features"] is None


@pytest.mark.parametrize("seed,n,w,h,f", SCENES)
def test_gradients_match_torch_backend(seed, n, w, h, f):
    _check_gradients(seed, n, w, h, f)


@pytest.mark.parametrize("isa", ["avx2", "base"])
def test_portable_builds_match_oracle_and_torch(isa, monkeypatch):
    """The code paths an AVX-512 build does not take (the vector-mask form of Masks, vexp2's
    rounding by a magic number, the scalar rgb write-out, two ymm or four xmm registers per
    16-lane group): every scene's forward against the oracle and gradients against torch.
    One build per instruction set (about a minute the first time, cached after)."""
    if not native._ISA_NEEDS[isa] <= native._cpu_flags():
        pytest.skip(f"this CPU cannot run the {isa} build")
    monkeypatch.setenv("GSFFKIT_CPU_ISA", isa)
    native.reset_build_cache()
    backends.reset_backend_cache()
    try:
        ok, reason = cpu_backend.available(torch.device("cpu"))
        assert ok, reason
        assert native.build_info()["isa"] == isa
        for params in SCENES:
            _check_forward(*params)
            _check_gradients(*params)
    finally:
        monkeypatch.undo()
        native.reset_build_cache()
        backends.reset_backend_cache()


def test_isa_override_rejects_unknown_and_unsupported(monkeypatch):
    monkeypatch.setenv("GSFFKIT_CPU_ISA", "sse9")
    with pytest.raises(RuntimeError, match="GSFFKIT_CPU_ISA='sse9': expected one of"):
        native.build_info()
    monkeypatch.setattr(native, "_cpu_flags", lambda: {"sse2"})
    monkeypatch.setenv("GSFFKIT_CPU_ISA", "avx2")
    with pytest.raises(RuntimeError, match="this CPU lacks avx2, fma"):
        native.build_info()


def test_float32_inputs_match_torch_float32():
    scene = make_scene(4, n=400, width=50, height=40, n_features=16, dtype=torch.float32)
    out_c, g_cpu = render_with_grads(scene, CPU, 16, dtype=torch.float32)
    out_t, g_ref = render_with_grads(scene, TORCH, 16, dtype=torch.float32)
    assert out_c.rgb.dtype == torch.float32
    for name in ("rgb", "alpha", "features"):
        torch.testing.assert_close(getattr(out_c, name), getattr(out_t, name), atol=3e-6, rtol=0)
    assert torch.equal(out_c.touched, out_t.touched) and torch.equal(out_c.radii, out_t.radii)
    for name, want in g_ref.items():
        _assert_grad_close(name, g_cpu[name], want)


def test_feature_gradient_reaches_only_features():
    scene = make_scene(2, n=300, width=64, height=48, n_features=16)
    args = _inputs(scene)
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    out = render(*args[:4], scene.camera, features=args[4], pose_delta=xi, render_features=True,
                 settings=CPU)
    out.features.square().sum().backward()
    assert args[4].grad.abs().max() > 0
    for a in (*args[:4], xi):
        assert a.grad is None or not a.grad.any()
    # and the geometry loss gives no feature gradient
    args2 = _inputs(scene)
    out = render(*args2[:4], scene.camera, features=args2[4], render_features=True, settings=CPU)
    (out.rgb.sum() + out.depth.sum()).backward()
    assert args2[4].grad is None or not args2[4].grad.any()
    assert args2[0].grad.abs().max() > 0


def test_render_features_false_does_no_feature_work():
    scene = make_scene(2, n=300, width=64, height=48, n_features=16)
    poisoned = torch.full_like(scene.features, float("nan"))
    ref = cpu_backend.render(scene.means, scene.log_scales, scene.opacity_logits, scene.colors,
                             scene.camera, None, False, CPU)
    out = cpu_backend.render(scene.means, scene.log_scales, scene.opacity_logits, scene.colors,
                             scene.camera, poisoned, False, CPU)
    assert out.features is None
    assert torch.equal(out.rgb, ref.rgb) and torch.equal(out.depth, ref.depth)


def test_empty_and_fully_culled_scenes():
    cam = Camera(30.0, 30.0, 16.0, 12.0, 32, 24, torch.eye(4))
    for means in (torch.zeros(0, 3), torch.tensor([[0.0, 0.0, -1.0], [0.1, 0.0, 200.0]])):
        n = means.shape[0]
        means = means.requires_grad_(True)
        ls = torch.full((n,), -2.0, requires_grad=True)
        out = render(means, ls, torch.zeros(n), torch.rand(n, 3), cam,
                     features=torch.rand(n, 8), render_features=True, settings=CPU)
        bg = torch.tensor(BG).expand(24, 32, 3)
        assert torch.equal(out.rgb, bg) and not out.alpha.any() and not out.depth.any()
        assert out.features.shape == (24, 32, 8) and not out.features.any()
        assert not out.radii.any() and not out.touched.any() and not out.visible.any()
        (out.rgb.sum() + out.depth.sum()).backward()
        assert means.grad.shape == (n, 3) and not means.grad.any()


@pytest.mark.parametrize("n_feat", [4, 16, 36])  # 16: one register; 36: per-pixel lists, 3-vector backward
def test_thread_count_does_not_change_result(n_feat):
    scene = make_scene(3, n=2000, width=97, height=61, n_features=n_feat, dtype=torch.float32)
    before = torch.get_num_threads()
    outs = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            outs.append(render_with_grads(scene, CPU, n_feat, dtype=torch.float32))
    finally:
        torch.set_num_threads(before)
    (o1, g1), (o2, g2) = outs
    assert torch.equal(o1.rgb, o2.rgb) and torch.equal(o1.features, o2.features)
    assert torch.equal(o1.touched, o2.touched)
    for name in ("means", "log_scales", "opacity_logits", "colors", "features"):
        assert torch.equal(g1[name], g2[name]), name


def test_pooled_raster_state_is_never_shared_by_live_graphs():
    """The backend reuses its per-render C++ state once no autograd graph holds it; three
    renders alive at once (more than the pool of two) must each keep their own state."""
    scenes = [make_scene(s, n=300, width=40, height=30, n_features=1, dtype=torch.float32) for s in (4, 5, 6)]

    def forward(sc):
        args = _inputs(sc, torch.float32)
        out = render(*args[:4], sc.camera, settings=CPU)
        g = torch.Generator().manual_seed(0)
        loss = sum((x * torch.randn(x.shape, generator=g)).sum() for x in (out.rgb, out.depth, out.alpha))
        return args[0], loss

    live = [forward(sc) for sc in scenes]  # three graphs alive at once
    for _, loss in reversed(live):
        loss.backward()
    for (means, _), sc in zip(live, scenes):  # against one render at a time
        ref, loss = forward(sc)
        loss.backward()
        assert torch.equal(means.grad, ref.grad)


def test_pooled_feature_images_are_reused_only_once_dead(monkeypatch):
    """Large feature images come from a pool of blocks that return when their tensor dies:
    the same values and gradients as plain tensors, a dead image's block reused, a live one
    never shared."""
    scene = make_scene(7, n=400, width=50, height=40, n_features=20, dtype=torch.float32)
    monkeypatch.setattr(cpu_backend, "POOLED_MIN_BYTES", 1 << 62)  # plain tensors
    want, want_g = render_with_grads(scene, CPU, 20, dtype=torch.float32)
    monkeypatch.setattr(cpu_backend, "POOLED_MIN_BYTES", 0)  # every feature image pooled
    got, got_g = render_with_grads(scene, CPU, 20, dtype=torch.float32)
    assert torch.equal(got.features, want.features)
    for name in ("means", "log_scales", "opacity_logits", "colors", "features", "pose_delta"):
        assert torch.equal(got_g[name], want_g[name]), name

    def feature_image():
        return render(scene.means, scene.log_scales, scene.opacity_logits, scene.colors,
                      scene.camera, features=scene.features, render_features=True,
                      settings=CPU).features

    a = feature_image()
    b = feature_image()
    assert a.data_ptr() != b.data_ptr() and torch.equal(a, b)  # both alive: two blocks
    ptr_a = a.data_ptr()
    del a
    c = feature_image()  # a's block came back and is handed out again
    assert c.data_ptr() == ptr_a and torch.equal(c, b)
    del b
    ext = native.extension()
    waiting = ext.pooled_bytes()
    assert waiting >= 50 * 40 * 20 * 4  # b's block
    assert cpu_backend.release_pooled_memory() == waiting and ext.pooled_bytes() == 0
    del c  # a block in use when the pool was emptied still comes back afterwards
    assert ext.pooled_bytes() == 50 * 40 * 20 * 4


def test_build_dir_follows_torch_extensions_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    path = native._build_dir("gsffkit_native_x")
    assert path.is_dir() and path.parent.parent == tmp_path and path.name == "gsffkit_native_x"


def test_build_failure_falls_back_to_torch_with_one_warning(monkeypatch, caplog):
    def broken():
        raise RuntimeError("c++: command not found")

    scene = make_scene(1, n=50, width=40, height=30)
    try:
        monkeypatch.setattr(native, "_build", broken)
        native.reset_build_cache()
        backends.reset_backend_cache()
        ok, reason = cpu_backend.available(torch.device("cpu"))
        assert not ok and "command not found" in reason
        auto = RenderSettings(backend="auto", background=BG)
        with caplog.at_level(logging.WARNING, logger="gsffkit.engine.render.backends"):
            outs = [render(scene.means, scene.log_scales, scene.opacity_logits, scene.colors,
                           scene.camera, settings=auto) for _ in range(2)]
        assert [o.stats["backend"] for o in outs] == ["torch", "torch"]
        warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
        assert len(warnings) == 1 and "command not found" in warnings[0].getMessage()
        with pytest.raises(Exception, match="not available"):
            render(scene.means, scene.log_scales, scene.opacity_logits, scene.colors,
                   scene.camera, settings=CPU)
    finally:
        monkeypatch.undo()
        native.reset_build_cache()
        backends.reset_backend_cache()
    assert cpu_backend.available(torch.device("cpu"))[0]


@pytest.mark.parametrize("xi", [(0.0,) * 6, (0.01, 0.0, -0.02, 1e-5, 0.0, 2e-5),
                                (0.05, 0.1, -0.05, 0.3, -0.2, 0.1)])
def test_native_pose_delta_matches_torch_backend(xi):
    """The cpu backend applies se3_exp(pose_delta) @ world_to_cam itself (both branches of
    the small-angle switch): pose and world_to_cam gradients as with the torch backend."""
    scene = make_scene(2, n=300, width=64, height=48, n_features=0)
    grads = {}
    for settings in (CPU, TORCH):
        args = _inputs(scene)[:4]
        w0 = scene.camera.world_to_cam.double().clone().requires_grad_(True)
        delta = torch.tensor(xi, dtype=torch.float64, requires_grad=True)
        c = scene.camera
        out = render(*args, Camera(c.fx, c.fy, c.cx, c.cy, c.width, c.height, w0),
                     pose_delta=delta, settings=settings)
        g = torch.Generator().manual_seed(0)
        loss = ((out.rgb * torch.randn(out.rgb.shape, generator=g, dtype=torch.float64)).sum()
                + (out.depth * torch.randn(out.depth.shape, generator=g, dtype=torch.float64)).sum())
        loss.backward()
        grads[settings.backend] = {"pose_delta": delta.grad, "world_to_cam": w0.grad,
                                   "means": args[0].grad}
    for name, want in grads["torch"].items():
        _assert_grad_close(name, grads["cpu"][name], want)


def test_stale_torch_build_lock_is_removed_not_waited_on(caplog):
    """A build killed half-way leaves torch's "lock" file; torch would wait for it forever."""
    ext = native.extension()  # built (or loaded) once, so the folder holds a finished build
    stale = native._build_dir(ext.__name__) / "lock"
    stale.write_text("")
    try:
        native.reset_build_cache()
        with caplog.at_level(logging.WARNING, logger="gsffkit.engine.native"):
            again = native.extension()
        assert again is not None and not stale.exists()
        assert any("stale build lock" in r.getMessage() for r in caplog.records)
    finally:
        stale.unlink(missing_ok=True)
        native.reset_build_cache()
        backends.reset_backend_cache()
