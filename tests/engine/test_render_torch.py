"""The pure-torch render backend against the brute-force float64 oracle, and its gradients."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from gsffkit.engine.lie import se3_exp
from gsffkit.engine.render import Camera, RenderSettings, render, torch_backend
from tests.helpers.render_reference import make_scene, reference_render


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny renders are dominated by thread-pool hand-offs, which stall badly when the CPU is
    shared (measured: 200 ms vs 8 ms per tiny forward+backward with 2 threads under load)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


TORCH = RenderSettings(backend="torch", background=(0.2, 0.4, 0.6))
# float64 tolerance: the backend and the oracle evaluate the same formulas in a different
# order (batched matmul and cumprod against a per-Gaussian loop); we measured differences of
# ~5e-15, so 1e-10 leaves ample room and still catches any real disagreement.
ATOL64 = 1e-10


def _render_scene(scene, settings=TORCH, pose_delta=None, features=True):
    return render(scene.means, scene.log_scales, scene.opacity_logits, scene.colors, scene.camera,
                  features=scene.features if features else None, pose_delta=pose_delta,
                  render_features=features, settings=settings)


def _ref_scene(scene, settings=TORCH, pose_delta=None):
    return reference_render(scene.means, scene.log_scales, scene.opacity_logits, scene.colors,
                            scene.camera, features=scene.features, pose_delta=pose_delta,
                            settings=settings)


@pytest.mark.parametrize("seed,n", [(1, 50), (2, 120), (3, 200), (4, 160)])
def test_matches_bruteforce_reference_float64(seed, n):
    scene = make_scene(seed, n=n)
    xi = torch.tensor([0.02, -0.01, 0.03, 0.01, 0.02, -0.015], dtype=torch.float64)
    out = _render_scene(scene, pose_delta=xi)
    ref = _ref_scene(scene, pose_delta=xi)
    # Discrete outputs can only be compared exactly away from the cut-offs; the seeds are fixed
    # and this guards against a scene edit that lands a pair on a threshold.
    assert ref.min_margin > 1e-9
    assert ref.touched.sum() > 0 and (ref.radii == 0).sum() > 0  # the scene exercises both
    np.testing.assert_allclose(out.rgb.numpy(), ref.rgb, atol=ATOL64, rtol=0)
    np.testing.assert_allclose(out.depth.numpy(), ref.depth, atol=ATOL64, rtol=0)
    np.testing.assert_allclose(out.alpha.numpy(), ref.alpha, atol=ATOL64, rtol=0)
    np.testing.assert_allclose(out.features.numpy(), ref.features, atol=ATOL64, rtol=0)
    np.testing.assert_array_equal(out.visible.numpy(), ref.visible)
    np.testing.assert_array_equal(out.touched.numpy(), ref.touched)
    np.testing.assert_array_equal(out.radii.numpy(), ref.radii)
    assert out.visible.dtype == torch.bool
    assert out.touched.dtype == torch.int32 and out.radii.dtype == torch.int32
    assert out.stats["backend"] == "torch" and out.stats["pairs"] >= int(ref.touched.sum())


def test_matches_reference_float32():
    scene = make_scene(5, n=150, dtype=torch.float32)
    out = _render_scene(scene)
    ref = _ref_scene(scene)
    assert out.rgb.dtype == torch.float32 and out.depth.dtype == torch.float32
    # float32: relative error ~1e-6 per term, accumulated over up to ~50 blended Gaussians.
    np.testing.assert_allclose(out.rgb.numpy(), ref.rgb, atol=2e-5, rtol=0)
    np.testing.assert_allclose(out.depth.numpy(), ref.depth, atol=1e-4, rtol=0)
    np.testing.assert_allclose(out.alpha.numpy(), ref.alpha, atol=2e-5, rtol=0)
    np.testing.assert_allclose(out.features.numpy(), ref.features, atol=5e-5, rtol=0)
    # A pair within float32 rounding of a cut-off may flip; allow a handful.
    assert np.abs(out.touched.numpy() - ref.touched).sum() <= 3
    assert (out.visible.numpy() != ref.visible).sum() <= 1


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_tile_size_does_not_change_the_result(monkeypatch, dtype):
    scene = make_scene(6, n=150, width=45, height=29, dtype=dtype)  # no tile size divides it
    default = _render_scene(scene)  # the backend's own COMPOSITE_TILE
    monkeypatch.setattr(torch_backend, "COMPOSITE_TILE", None)  # honour settings.tile_size
    # float32: the exponent is a quadratic expanded around each tile's centre, so its rounding
    # grows with the tile (measured: ~1e-6 up to 8 px, ~2e-5 on features at 16-32 px); the
    # backend composites at 4 px. float64 agrees to rounding at every size.
    sizes = (1, 3, 8, 16, 32) if dtype == torch.float64 else (1, 3, 8)
    outs = {t: _render_scene(scene, settings=dataclasses.replace(TORCH, tile_size=t))
            for t in sizes}
    atol = 1e-12 if dtype == torch.float64 else 3e-6
    for t, other in outs.items():
        for name in ("rgb", "depth", "alpha", "features"):
            torch.testing.assert_close(getattr(other, name), getattr(default, name),
                                       atol=atol, rtol=0, msg=f"{name}, tile {t}")
        if dtype == torch.float64:
            for name in ("visible", "touched", "radii"):
                assert torch.equal(getattr(other, name), getattr(default, name)), (name, t)
    assert outs[1].stats["tile_pairs"] > outs[3].stats["tile_pairs"] > outs[8].stats["tile_pairs"]
    assert outs[1].stats["pairs"] < outs[3].stats["pairs"] < outs[8].stats["pairs"]


def test_small_chunks_give_the_same_result(monkeypatch):
    scene = make_scene(7, n=120)
    full = _render_scene(scene)
    monkeypatch.setattr(torch_backend, "CHUNK_ELEMENTS", 300)  # forces one tile per chunk
    chunked = _render_scene(scene)
    torch.testing.assert_close(chunked.rgb, full.rgb, atol=1e-12, rtol=0)
    torch.testing.assert_close(chunked.features, full.features, atol=1e-12, rtol=0)
    assert torch.equal(chunked.touched, full.touched)


def test_checkpointed_chunks_give_the_same_values_and_gradients(monkeypatch):
    scene = make_scene(10, n=120)
    params = [t.clone().requires_grad_(True) for t in (scene.means, scene.log_scales,
                                                      scene.opacity_logits, scene.colors,
                                                      scene.features)]
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)

    def run():
        out = render(*params[:4], scene.camera, features=params[4], pose_delta=xi,
                     render_features=True, settings=TORCH)
        loss = (out.rgb ** 2).sum() + out.depth.sum() + out.alpha.sum() + (out.features ** 2).sum()
        return out, torch.autograd.grad(loss, params + [xi])

    plain, g_plain = run()
    monkeypatch.setattr(torch_backend, "RECOMPUTE_ABOVE", 0)
    monkeypatch.setattr(torch_backend, "CHUNK_ELEMENTS", 2000)
    ckpt, g_ckpt = run()
    torch.testing.assert_close(ckpt.rgb, plain.rgb, atol=1e-12, rtol=0)
    assert torch.equal(ckpt.touched, plain.touched) and torch.equal(ckpt.visible, plain.visible)
    for a, b in zip(g_ckpt, g_plain):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=0)


def test_pose_delta_equals_left_multiplied_pose():
    scene = make_scene(8, n=100)
    xi = torch.tensor([0.05, -0.03, 0.02, 0.04, -0.06, 0.03], dtype=torch.float64)
    with_delta = _render_scene(scene, pose_delta=xi)
    moved = Camera(scene.camera.fx, scene.camera.fy, scene.camera.cx, scene.camera.cy,
                   scene.camera.width, scene.camera.height,
                   se3_exp(xi) @ scene.camera.world_to_cam)
    scene.camera = moved
    direct = _render_scene(scene)
    for name in ("rgb", "depth", "alpha", "features"):
        torch.testing.assert_close(getattr(with_delta, name), getattr(direct, name),
                                   atol=1e-12, rtol=0)
    assert torch.equal(with_delta.touched, direct.touched)


# ---- hand-built visibility ---------------------------------------------------------------------

def _camera(width=32, height=24, dtype=torch.float64):
    return Camera(30.0, 30.0, width / 2, height / 2, width, height, torch.eye(4, dtype=dtype))


def test_visibility_hidden_front_and_outside():
    cam = _camera()
    means = torch.tensor([[0.0, 0.0, 1.0],    # 0: big opaque, in front
                          [0.0, 0.0, 2.0],    # 1: small, right behind 0
                          [5.0, 0.0, 1.0],    # 2: projects far right of the image
                          [0.0, 0.0, -1.0]],  # 3: behind the camera
                         dtype=torch.float64)
    log_scales = torch.log(torch.tensor([0.3, 0.03, 0.05, 0.05], dtype=torch.float64))
    opacity_logits = torch.tensor([8.0, 2.0, 2.0, 2.0], dtype=torch.float64)  # 0 clamps at 0.99
    colors = torch.rand(4, 3, dtype=torch.float64)
    out = render(means, log_scales, opacity_logits, colors, cam, settings=TORCH)
    # Behind 0 the transmittance is 1 - 0.99 = 0.01 <= 0.5: 1 is blended but not visible.
    assert out.visible.tolist() == [True, False, False, False]
    assert out.touched[0] > 0 and out.touched[1] > 0
    assert out.touched[2] == 0 and out.touched[3] == 0
    assert out.radii[2] == 0 and out.radii[3] == 0
    # Radius of 0 by hand: s^2 f^2 / z^2 (1 + 0) + 0.3 = 0.09 * 900 + 0.3 = 81.3 -> ceil(3 * 9.0167)
    assert out.radii[0] == 28
    # At the image centre 0 dominates: alpha 0.99, then 1 adds alpha_1 * 0.01.
    centre_alpha = out.alpha[12, 16].item()
    assert 0.99 < centre_alpha < 1.0


def test_transmittance_stop_blends_nothing_after():
    cam = _camera(8, 8)
    # Three wide Gaussians on the axis (30 px sigma: nearly flat over the 8x8 image), with
    # opacities 0.99 (clamped), 0.98 and 0.99: after two T ~ 0.01 * 0.02 = 2e-4 >= t_min, the
    # third would take it to ~2e-6 < t_min, so every pixel stops there and it is never blended.
    means = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.0, 0.0, 3.0]], dtype=torch.float64)
    log_scales = torch.log(torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    opacity_logits = torch.tensor([20.0, float(np.log(49.0)), 20.0], dtype=torch.float64)
    colors = torch.eye(3, dtype=torch.float64)
    out = render(means, log_scales, opacity_logits, colors, cam, settings=TORCH)
    assert out.touched.tolist() == [64, 64, 0]
    # Pixel (4, 4): centre (4.5, 4.5), offset 0.5 px in x and y from all three means.
    m = (0.5 ** 2 + 0.5 ** 2) / (900.0 + 0.3)
    a0 = 0.99
    a1 = 0.98 * np.exp(-0.5 * m)
    t = (1 - a0) * (1 - a1)
    expected = torch.tensor([a0, (1 - a0) * a1, 0.0], dtype=torch.float64)
    expected += t * torch.tensor(TORCH.background, dtype=torch.float64)
    torch.testing.assert_close(out.rgb[4, 4], expected, atol=1e-12, rtol=0)
    torch.testing.assert_close(out.alpha[4, 4], torch.tensor(1 - t, dtype=torch.float64),
                               atol=1e-12, rtol=0)
    assert out.visible.tolist() == [True, False, False]


# ---- empty and degenerate scenes ---------------------------------------------------------------

def _leaf(x):
    return x.clone().requires_grad_(True)


@pytest.mark.parametrize("case", ["empty", "behind", "beyond_far", "offscreen"])
def test_nothing_to_draw(case):
    cam = _camera()
    n = 0 if case == "empty" else 6
    z = {"empty": 1.0, "behind": -1.0, "beyond_far": 500.0, "offscreen": 1.0}[case]
    x = 50.0 if case == "offscreen" else 0.0
    means = _leaf(torch.tensor([[x, 0.0, z]] * n, dtype=torch.float64).reshape(n, 3))
    log_scales = _leaf(torch.full((n,), -2.0, dtype=torch.float64))
    opacity = _leaf(torch.zeros(n, dtype=torch.float64))
    colors = _leaf(torch.rand(n, 3, dtype=torch.float64))
    feats = _leaf(torch.rand(n, 5, dtype=torch.float64))
    xi = _leaf(torch.zeros(6, dtype=torch.float64))
    out = render(means, log_scales, opacity, colors, cam, features=feats, pose_delta=xi,
                 render_features=True, settings=TORCH)
    bg = torch.tensor(TORCH.background, dtype=torch.float64)
    assert torch.equal(out.rgb, bg.expand(24, 32, 3))
    assert torch.equal(out.alpha, torch.zeros(24, 32, dtype=torch.float64))
    assert torch.equal(out.depth, torch.zeros(24, 32, dtype=torch.float64))
    assert torch.equal(out.features, torch.zeros(24, 32, 5, dtype=torch.float64))
    assert out.visible.shape == (n,) and not out.visible.any()
    assert not out.touched.any() and not out.radii.any()
    (out.rgb.sum() + out.depth.sum() + out.alpha.sum() + out.features.sum()).backward()
    for t in (means, log_scales, opacity, colors, feats, xi):
        assert t.grad is not None and torch.equal(t.grad, torch.zeros_like(t))


def test_extreme_values_give_no_nan():
    cam = _camera()
    means = _leaf(torch.tensor([[0.0, 0.0, 0.01], [0.0, 0.0, 1.0], [0.1, 0.0, 1e-9],
                                [0.0, 0.0, 1.0]], dtype=torch.float32))
    log_scales = _leaf(torch.tensor([3.0, 60.0, -2.0, -40.0], dtype=torch.float32))
    opacity = _leaf(torch.tensor([0.0, 0.0, 0.0, 100.0], dtype=torch.float32))
    colors = _leaf(torch.rand(4, 3))
    out = render(means, log_scales, opacity, colors, cam, settings=TORCH)
    (out.rgb.sum() + out.depth.sum()).backward()
    for t in (out.rgb, out.depth, out.alpha, means.grad, log_scales.grad, opacity.grad, colors.grad):
        assert torch.isfinite(t).all()
    assert out.radii[1] == 0  # exp(60)^2 overflows float32: culled rather than NaN


# ---- gradients -------------------------------------------------------------------------------

# Safe distances from each discontinuity for finite differences with eps 1e-6: m, alpha and
# the normalised coordinates move by ~1e-5 at most, T relative to t_min by less.
SAFE = {"depth": 1e-3, "clamp": 1e-3, "cutoff": 1e-3, "alpha_min": 1e-4, "alpha_max": 1e-4,
        "t_min": 1e-3}


def _tiny_scene(seed, opaque=False):
    """5 Gaussians in a 12x10 image (``opaque``: 4 wide layers of alpha ~0.9-0.97 in front of
    them, so that compositing stops at t_min at some pixels), resampled until every evaluated
    quantity is SAFE from a discontinuity, so that finite differences never cross one."""
    g = np.random.default_rng(seed)
    cam = _camera(12, 10)
    for _ in range(500):
        n = 5
        z = g.uniform(1.5, 3.0, n)
        u, v = g.uniform(1, 11, n), g.uniform(1, 9, n)
        log_s = g.uniform(-3.2, -2.2, n)
        logit = g.normal(0.0, 1.0, n)
        if opaque:
            z = np.concatenate([g.uniform(0.5, 1.4, 4), z])
            u = np.concatenate([g.uniform(4, 8, 4), u])
            v = np.concatenate([g.uniform(3, 7, 4), v])
            log_s = np.concatenate([g.uniform(-0.5, 0.0, 4), log_s])
            logit = np.concatenate([g.uniform(2.2, 3.5, 4), logit])
            n += 4
        means = np.stack([(u - 6) / 30 * z, (v - 5) / 30 * z, z], 1)
        args = (torch.tensor(means), torch.tensor(log_s), torch.tensor(logit),
                torch.tensor(g.uniform(size=(n, 3))), torch.tensor(g.normal(size=(n, 3))),
                torch.tensor(g.normal(scale=0.01, size=6)))
        ref = reference_render(*args[:4], cam, features=args[4], pose_delta=args[5],
                               settings=TORCH)
        safe = all(ref.margins[k] > SAFE[k] for k in SAFE)
        stops_some = 10 < ref.stopped_pixels < 110 if opaque else ref.stopped_pixels == 0
        if safe and ref.touched.sum() > 20 and stops_some:
            return cam, [a.requires_grad_(True) for a in args]
    raise RuntimeError("no margin-safe tiny scene found")  # pragma: no cover


@pytest.mark.parametrize("seed,opaque", [(0, False), (1, True)])
def test_gradcheck_geometry_colour_and_pose(seed, opaque):
    cam, (means, log_scales, opacity, colors, feats, xi) = _tiny_scene(seed, opaque)

    def f(means, log_scales, opacity, colors, xi):
        out = render(means, log_scales, opacity, colors, cam, pose_delta=xi, settings=TORCH)
        return out.rgb, out.depth, out.alpha

    assert torch.autograd.gradcheck(f, (means, log_scales, opacity, colors, xi),
                                    eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradcheck_features():
    cam, (means, log_scales, opacity, colors, feats, xi) = _tiny_scene(2)

    def f(feats):
        return render(means, log_scales, opacity, colors, cam, features=feats, pose_delta=xi,
                      render_features=True, settings=TORCH).features

    assert torch.autograd.gradcheck(f, (feats,), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_float32_gradients_match_float64():
    scene64 = make_scene(11, n=100)
    grads = {}
    for dtype in (torch.float64, torch.float32):
        params = [t.to(dtype).clone().requires_grad_(True) for t in (
            scene64.means, scene64.log_scales, scene64.opacity_logits, scene64.colors)]
        xi = torch.zeros(6, dtype=dtype, requires_grad=True)
        cam = dataclasses.replace(scene64.camera, world_to_cam=scene64.camera.world_to_cam.to(dtype))
        out = render(*params, cam, pose_delta=xi, settings=TORCH)
        loss = (out.rgb ** 2).sum() + 0.1 * out.depth.sum()
        grads[dtype] = [g.double() for g in torch.autograd.grad(loss, params + [xi])]
    for g32, g64 in zip(grads[torch.float32], grads[torch.float64]):
        # float32 rounding amplified by the chain through conic and cumprod: ~1e-4 relative.
        torch.testing.assert_close(g32, g64, atol=1e-3 * g64.abs().max().item(), rtol=1e-3)


def test_feature_gradients_reach_only_features():
    cam, (means, log_scales, opacity, colors, feats, xi) = _tiny_scene(3)
    out = render(means, log_scales, opacity, colors, cam, features=feats, pose_delta=xi,
                 render_features=True, settings=TORCH)
    grads = torch.autograd.grad((out.features ** 2).sum(), (means, log_scales, opacity, colors,
                                                           xi, feats), allow_unused=True)
    for g in grads[:5]:
        assert g is None or torch.equal(g, torch.zeros_like(g))
    assert grads[5].abs().sum() > 0
    # ... while the colour loss does reach the geometry and the pose.
    g_geo = torch.autograd.grad(out.rgb.sum(), (means, log_scales, opacity, xi))
    assert all(g.abs().sum() > 0 for g in g_geo)


def test_no_feature_pass_when_not_asked():
    cam, (means, log_scales, opacity, colors, feats, xi) = _tiny_scene(4)

    class Untouchable:
        def __getattr__(self, name):
            raise AssertionError(f"features.{name} was touched with render_features=False")

    out = render(means, log_scales, opacity, colors, cam, features=Untouchable(), settings=TORCH)
    assert out.features is None
    # Directly on the backend: a real tensor is left out of the graph entirely.
    out = torch_backend.render(means, log_scales, opacity, colors, cam, feats, False, TORCH)
    assert out.features is None
    out.rgb.sum().backward()
    assert feats.grad is None


@pytest.mark.gpu
def test_cuda_matches_cpu():
    scene = make_scene(9, n=150, dtype=torch.float32)
    cpu = _render_scene(scene)
    cuda_scene = make_scene(9, n=150, dtype=torch.float32, device="cuda")
    gpu = _render_scene(cuda_scene)
    torch.testing.assert_close(gpu.rgb.cpu(), cpu.rgb, atol=1e-5, rtol=0)
    torch.testing.assert_close(gpu.depth.cpu(), cpu.depth, atol=1e-4, rtol=0)


# ---- the oracle itself -----------------------------------------------------------------------

def test_oracle_twist_exponential_matches_lie():
    from tests.helpers.render_reference import twist_matrix_exp

    xi = torch.tensor([0.3, -0.2, 0.5, 0.9, -1.4, 0.7], dtype=torch.float64)
    np.testing.assert_allclose(twist_matrix_exp(xi), se3_exp(xi).numpy(), atol=1e-12, rtol=0)


def test_oracle_single_gaussian_by_hand():
    cam = _camera(8, 6)  # fx = fy = 30, cx = 4, cy = 3
    # One Gaussian on the optical axis at z = 2, s = 0.1: cov2d = (0.1 * 30 / 2)^2 + 0.3 = 2.55.
    means = torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64)
    ref = reference_render(means, np.log([0.1]), [0.0], [[1.0, 0.5, 0.25]], cam, settings=TORCH)
    # Pixel (row 3, col 4) has centre (4.5, 3.5): d = (0.5, 0.5), m = 0.5 / 2.55.
    alpha = 0.5 * np.exp(-0.5 * 0.5 / 2.55)
    np.testing.assert_allclose(ref.alpha[3, 4], alpha, atol=1e-15)
    np.testing.assert_allclose(ref.rgb[3, 4], alpha * np.array([1.0, 0.5, 0.25])
                               + (1 - alpha) * np.array(TORCH.background), atol=1e-15)
    np.testing.assert_allclose(ref.depth[3, 4], 2.0 * alpha, atol=1e-15)
    assert ref.radii[0] == int(np.ceil(3 * np.sqrt(2.55)))  # 5
    # m <= 9 <=> |d|^2 <= 22.95 and alpha >= 1/255 <=> m <= 2 ln(127.5) = 9.70: the cut-off
    # binds; every pixel of the 8x6 image has |d|^2 <= 3.5^2 + 2.5^2 = 18.5, so all 48 blend.
    assert ref.touched[0] == 48 and ref.visible[0]
