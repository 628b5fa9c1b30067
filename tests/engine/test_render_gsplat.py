"""The gsplat (CUDA) backend against the torch backend on the same GPU: forward and gradients.

The parity tests run only with CUDA (``gpu`` marker, skipped otherwise) and gsplat installed;
the same checks also run on CPU through gsplat's own ``rasterization()`` with its CUDA
primitives swapped for CPU ones (``tests/helpers/gsplat_cpu.py``), which tests the adapter but
not gsplat's kernels. The scenes use
opacities below 0.3 so that gsplat's compiled constants (alpha clamp 0.999, no per-pixel
3-sigma cut-off) give the same result as the api math (see gsplat_backend's docstring):
at the 3-sigma boundary alpha = o * exp(-4.5) < 1/255, so the alpha_min skip removes the
same pairs. Tolerances are float32 ones: atol 1e-4 on images, gradients within
1e-3 |ref| + 1e-4 max|ref| (two different float32 summation orders on the GPU).
"""

from __future__ import annotations

import pytest
import torch

from gsffkit.engine.render import RenderSettings, render
from tests.helpers.render_grads import render_with_grads
from tests.helpers.render_reference import make_scene

BG = (0.2, 0.4, 0.6)


@pytest.fixture(scope="module")
def gsplat_ok():
    pytest.importorskip("gsplat")
    from gsffkit.engine.render import gsplat_backend

    ok, reason = gsplat_backend.available(torch.device("cuda"))
    if not ok:
        pytest.skip(reason)


def _scene(seed, n, f, device="cuda"):
    scene = make_scene(seed, n=n, width=64, height=48, n_features=f, dtype=torch.float32,
                       device=device)
    # Low opacities: gsplat and the api agree (module docstring).
    g = torch.Generator(device="cpu").manual_seed(seed)
    logits = -3.0 + 0.8 * torch.rand(n, generator=g)
    return scene, logits.to(device)


def _run(scene, logits, backend, f):
    return render_with_grads(scene, RenderSettings(backend=backend, background=BG), f,
                             opacity_logits=logits)


def _close(got, want):
    scale = want.abs().max()
    assert ((got - want).abs() <= 1e-3 * want.abs() + 1e-4 * scale).all()


def _check_parity(scene, logits, f):
    out_g, g_g = _run(scene, logits, "gsplat", f)
    out_t, g_t = _run(scene, logits, "torch", f)
    assert out_g.stats["backend"] == "gsplat"
    for name in ("rgb", "depth", "alpha") + (("features",) if f else ()):
        torch.testing.assert_close(getattr(out_g, name), getattr(out_t, name), atol=1e-4, rtol=0)
    for name in ("visible", "touched", "radii"):
        assert torch.equal(getattr(out_g, name), getattr(out_t, name))
    for name in ("means", "log_scales", "opacity_logits", "colors", "pose_delta"):
        _close(g_g[name], g_t[name])
    if f:
        _close(g_g["features"], g_t["features"])


PARITY_SCENES = [(1, 200, 0), (2, 600, 16)]


@pytest.mark.gpu
@pytest.mark.parametrize("seed,n,f", PARITY_SCENES)
def test_gsplat_matches_torch_backend(gsplat_ok, seed, n, f):
    _check_parity(*_scene(seed, n, max(f, 1)), f)


@pytest.mark.parametrize("seed,n,f", PARITY_SCENES)
def test_gsplat_adapter_on_cpu_matches_torch_backend(gsplat_on_cpu, seed, n, f):
    _check_parity(*_scene(seed, n, max(f, 1), device="cpu"), f)


def _check_feature_isolation(device):
    scene, logits = _scene(3, 300, 8, device)
    args = [t.detach().clone().requires_grad_(True)
            for t in (scene.means, scene.log_scales, logits, scene.colors, scene.features)]
    out = render(*args[:4], scene.camera, features=args[4], render_features=True,
                 settings=RenderSettings(backend="gsplat"))
    out.features.square().sum().backward()
    assert args[4].grad.abs().max() > 0
    for a in args[:4]:
        assert a.grad is None or not a.grad.any()


@pytest.mark.gpu
def test_gsplat_feature_gradient_reaches_only_features(gsplat_ok):
    _check_feature_isolation("cuda")


def test_gsplat_adapter_on_cpu_feature_gradient_reaches_only_features(gsplat_on_cpu):
    _check_feature_isolation("cpu")


def _check_per_gaussian_false(device):
    scene, logits = _scene(4, 300, 1, device)
    args = (scene.means, scene.log_scales, logits, scene.colors, scene.camera)
    full = render(*args, settings=RenderSettings(backend="gsplat"))
    lean = render(*args, per_gaussian=False, settings=RenderSettings(backend="gsplat"))
    assert lean.visible is None and lean.touched is None and lean.radii is None
    assert full.visible is not None and "pairs" in full.stats and "pairs" not in lean.stats
    for name in ("rgb", "depth", "alpha"):
        assert torch.equal(getattr(full, name), getattr(lean, name))


@pytest.mark.gpu
def test_gsplat_per_gaussian_false_skips_only_the_auxiliary_pass(gsplat_ok):
    _check_per_gaussian_false("cuda")


def test_gsplat_adapter_on_cpu_per_gaussian_false(gsplat_on_cpu):
    _check_per_gaussian_false("cpu")


def test_gsplat_not_available_on_cpu():
    from gsffkit.engine.render import gsplat_backend

    ok, reason = gsplat_backend.available(torch.device("cpu"))
    assert not ok and "CUDA" in reason


def test_cpu_tile_intersection_matches_gsplats_reference(gsplat_on_cpu):
    from gsplat.cuda import _torch_impl

    from tests.helpers.gsplat_cpu import isect_tiles

    g = torch.Generator().manual_seed(0)
    means2d = torch.rand(1, 300, 2, generator=g) * torch.tensor([100.0, 70.0]) - 10
    radii = (torch.rand(1, 300, 2, generator=g) * 20).int()
    radii[0, :20] = 0  # culled
    depths = torch.rand(1, 300, generator=g) * 5 + 0.1
    want = _torch_impl._isect_tiles(means2d, radii, depths, 16, 6, 4, True)
    got = isect_tiles(means2d, radii, depths, 16, 6, 4)
    for a, b in zip(got, want):
        assert torch.equal(a.long(), b.long())
