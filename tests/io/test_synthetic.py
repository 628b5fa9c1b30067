"""The built-in synthetic scene: determinism, geometric and photometric consistency between
views, class coverage, trajectory realism, texture strength, quantisation and options.

References are independent of the generator where possible: back-projection with the
pinhole formulas of gsffkit.structures, the room's plane equations, Sobel gradients (cv2),
Open3D distance queries on the exported mesh.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from gsffkit.config import to_dict
from gsffkit.errors import ConfigError, DatasetError
from gsffkit.io.synthetic import CLASS_NAMES, SyntheticConfig, SyntheticSource, detect_synthetic, open_synthetic
from gsffkit.structures import FrameSource, Intrinsics

SMALL = dict(width=80, height=60, num_frames=12)


@pytest.fixture(scope="module")
def full():
    """The default scene at the default size, all 100 frames rendered once (CPU-timed: the
    process time of all threads, which a busy shared machine inflates less than wall time)."""
    t0 = time.process_time()
    src = open_synthetic("room", cache_frames=0)
    frames = [src[i] for i in range(len(src))]
    return src, frames, time.process_time() - t0


def _backproject(depth: np.ndarray, K: Intrinsics, cam_to_world: np.ndarray):
    """World points of every pixel centre (u + 0.5, v + 0.5) with depth = camera z."""
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    z = depth.astype(np.float64)
    pc = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], -1).reshape(-1, 3)
    return pc @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]


def _rot_angle_deg(Ra, Rb) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


# -- determinism ------------------------------------------------------------------------------


def test_same_name_is_bit_identical_and_names_or_seeds_differ():
    a, b = open_synthetic("room", **SMALL), open_synthetic("room", **SMALL)
    for i in (0, 7, 11):
        fa, fb = a[i], b[i]
        assert fa.rgb.tobytes() == fb.rgb.tobytes()
        assert fa.depth.tobytes() == fb.depth.tobytes()
        assert fa.labels.tobytes() == fb.labels.tobytes()
        assert fa.cam_to_world.tobytes() == fb.cam_to_world.tobytes()
    # repeated access (cache hit and cache miss) gives the same arrays
    c = open_synthetic("room", cache_frames=0, **SMALL)
    assert c[7].rgb.tobytes() == a[7].rgb.tobytes() == a[7].rgb.tobytes()
    other = open_synthetic("office", **SMALL)
    seeded = open_synthetic("room", seed=1, **SMALL)
    for src in (other, seeded):
        assert not np.array_equal(src[0].rgb, a[0].rgb)
        assert not np.array_equal(src.poses, a.poses)


def test_returned_frames_are_copies():
    src = open_synthetic("room", **SMALL)
    f = src[3]
    f.rgb[:] = 0.0
    f.depth[:] = 0.0
    assert src[3].rgb.max() > 0.0 and src[3].depth.max() > 0.0


# -- geometry ---------------------------------------------------------------------------------


def test_depth_is_camera_z_at_pixel_centres_on_the_ceiling():
    """A tilted camera looking up at the empty ceiling: every back-projected pixel lies on
    the plane z = H (independent check of the depth = z and u + 0.5 conventions)."""
    src = open_synthetic("room", **SMALL)
    H_room = src.config.room_size[2]
    pitch = math.radians(70.0)  # look up, tilted, with some yaw
    f = np.array([math.cos(pitch) * math.cos(0.4), math.cos(pitch) * math.sin(0.4), math.sin(pitch)])
    right = np.cross(f, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, np.cross(f, right), f], 1)
    T[:3, 3] = (0.9, 1.4, 1.5)
    K = Intrinsics(60.0, 60.0, 40.0, 30.0, 80, 60)
    view = src.render(T, K)
    assert (view.labels == CLASS_NAMES.index("ceiling")).all()
    X = _backproject(view.depth, K, T)
    # depth is quantised to 0.2 mm along z; the plane error stays below that
    assert np.abs(X[:, 2] - H_room).max() < 2.5e-4


def test_depth_consistent_between_frames(full):
    """Back-project frame i, move into frame i+5, and compare with frame i+5's depth there.

    The reference is frame i+5's inverse depth interpolated bilinearly (exact inside a planar
    patch), used only where the 4 neighbours share one class and a smooth depth."""
    src, frames, _ = full
    K = src.intrinsics
    ok_frac = []
    for i in (0, 30, 60, 90):
        fa, fb = frames[i], frames[i + 5]
        X = _backproject(fa.depth, K, fa.cam_to_world)
        w2c = np.linalg.inv(fb.cam_to_world)
        pc = X @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[:, 2]
        u = K.fx * pc[:, 0] / z + K.cx - 0.5  # continuous pixel index (centres at integers)
        v = K.fy * pc[:, 1] / z + K.cy - 0.5
        inside = (u >= 0) & (v >= 0) & (u < K.width - 1) & (v < K.height - 1)
        u0, v0 = np.floor(u[inside]).astype(int), np.floor(v[inside]).astype(int)
        du, dv = u[inside] - u0, v[inside] - v0
        d4 = np.stack([fb.depth[v0, u0], fb.depth[v0, u0 + 1], fb.depth[v0 + 1, u0], fb.depth[v0 + 1, u0 + 1]], 1)
        l4 = np.stack([fb.labels[v0, u0], fb.labels[v0, u0 + 1], fb.labels[v0 + 1, u0], fb.labels[v0 + 1, u0 + 1]], 1)
        smooth = (l4 == l4[:, :1]).all(1) & (d4.max(1) - d4.min(1) < 0.05)
        inv = 1.0 / d4
        w = np.stack([(1 - du) * (1 - dv), du * (1 - dv), (1 - du) * dv, du * dv], 1)
        z_ref = 1.0 / (inv * w).sum(1)
        err = np.abs(z_ref - z[inside])[smooth]
        # 1 mm = 5 quantisation steps (0.2 mm) of the two depth maps plus interpolation
        ok_frac.append(float((err < 1e-3).mean()))
        assert inside.mean() > 0.8  # 5 frames apart, most of the view overlaps
    assert min(ok_frac) > 0.9, ok_frac


def test_colour_is_view_independent():
    """The same world point seen from another camera (frame i+5's centre, aimed exactly at
    the point) has the same colour and class as in frame i (pixel-centre samples, i.e.
    without the edge antialiasing, which mixes several points into one pixel)."""
    src = open_synthetic("room", antialias=False)
    rng = np.random.default_rng(0)
    K1 = Intrinsics(100.0, 100.0, 0.5, 0.5, 1, 1)  # one ray, through the principal point
    diffs, same_label, n = [], 0, 0
    for i in (10, 55):
        fa, fb = src[i], src[i + 5]
        X = _backproject(fa.depth, src.intrinsics, fa.cam_to_world)
        centre = fb.cam_to_world[:3, 3]
        for k in rng.choice(len(X), 120, replace=False):
            fwd = X[k] - centre
            dist = np.linalg.norm(fwd)
            fwd /= dist
            right = np.cross(fwd, [0, 0, 1.0])
            right /= np.linalg.norm(right)
            T = np.eye(4)
            T[:3, :3] = np.stack([right, np.cross(fwd, right), fwd], 1)
            T[:3, 3] = centre
            view = src.render(T, K1)
            if abs(view.depth[0, 0] - dist) > 2e-3:  # occluded from the other camera
                continue
            n += 1
            v, u = divmod(int(k), src.intrinsics.width)
            diffs.append(np.abs(view.rgb[0, 0] - fa.rgb[v, u]).max())
            same_label += int(view.labels[0, 0] == fa.labels[v, u])
    diffs = np.array(diffs) * 255.0
    assert n > 150
    assert same_label >= n - 2  # a point exactly on an object edge may flip
    # quantised to 1/255; the back-projected point is off the surface by <= 0.1 mm, which on
    # a 6 mm texture ramp moves the colour by ~1/255
    assert np.median(diffs) <= 1.0 and (diffs <= 2.0).mean() > 0.95, np.percentile(diffs, [50, 95, 100])


def test_antialiasing_blends_only_edge_pixels(full):
    src, frames, _ = full
    plain = open_synthetic("room", antialias=False)
    for i in (0, 70):
        aa, pa = frames[i], plain[i]
        assert np.array_equal(aa.depth, pa.depth) and np.array_equal(aa.labels, pa.labels)
        changed = np.abs(aa.rgb - pa.rgb).max(2) > 0
        # every changed pixel sits on a label or depth edge, or a face edge of an object
        lab = aa.labels
        edge = np.zeros_like(changed)
        edge[:, 1:] |= lab[:, 1:] != lab[:, :-1]
        edge[:, :-1] |= lab[:, 1:] != lab[:, :-1]
        edge[1:] |= lab[1:] != lab[:-1]
        edge[:-1] |= lab[1:] != lab[:-1]
        assert edge.any() and changed[edge].mean() > 0.5  # class boundaries get blended
        assert 0.03 < changed.mean() < 0.35, changed.mean()


def test_path_keeps_clearance_from_every_surface():
    import open3d as o3d

    src = open_synthetic("room", num_frames=100, width=32, height=24)
    m = src.mesh()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(m.vertices.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(m.triangles)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    d = scene.compute_distance(o3d.core.Tensor(src.poses[:, :3, 3].astype(np.float32))).numpy()
    assert d.min() >= 0.5
    assert set(np.unique(m.triangle_class)) == set(range(1, len(CLASS_NAMES)))
    assert len(src.objects) >= 8 + 6  # furniture groups plus 4 walls, floor, ceiling


@pytest.mark.parametrize("name,seed", [("room", 3), ("room", 5), ("lab", 0), ("office", 2)])
def test_other_seeds_find_a_layout_with_clearance(name, seed):
    # these needed 64-238 layout draws; the old cap of 50 rejected them
    src = open_synthetic(name, seed=seed, num_frames=10, width=32, height=24)
    assert src.min_clearance >= src.config.clearance
    assert src[0].depth.shape == (24, 32)


# -- sequence content ---------------------------------------------------------------------------


def test_every_class_seen_and_texture_has_gradients_and_generation_is_fast(full):
    import cv2

    src, frames, seconds = full
    labels = np.stack([f.labels for f in frames])
    present = set(np.unique(labels).tolist())
    assert present == set(range(1, len(CLASS_NAMES))), sorted(present)
    assert len(present) >= 10 and (labels == 0).sum() == 0  # a closed room: no ray misses
    med = []
    for f in frames[::10]:
        grey = f.rgb.mean(2)
        gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        med.append(float(np.median(np.hypot(gx, gy))))
    # measured ~0.011 per pixel; a flat-shaded room without texture gives < 0.001
    assert min(med) > 0.006, med
    assert 0.05 <= min(f.rgb.min() for f in frames) and max(f.rgb.max() for f in frames) <= 0.95
    # measured ~10 CPU-s (~100 ms per frame) on the shared 2-core machine
    assert seconds < 30.0, seconds


def test_trajectory_is_smooth_realistic_and_loops():
    src = open_synthetic("room", width=32, height=24)
    P = src.poses
    assert P.shape == (100, 4, 4) and P.dtype == np.float64
    R = P[:, :3, :3]
    assert np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max() < 1e-12
    assert np.abs(np.linalg.det(R) - 1.0).max() < 1e-12
    t = P[:, :3, 3]
    step = np.linalg.norm(np.diff(t, axis=0), axis=1)
    ang = np.array([_rot_angle_deg(R[i], R[i + 1]) for i in range(len(R) - 1)])
    # TUM fr1_desk at 30 Hz: ~1.4 cm and ~0.8 deg per frame
    assert 0.01 <= step.mean() <= 0.02 and step.max() <= 0.025, (step.mean(), step.max())
    assert 0.5 <= ang.mean() <= 1.0 and ang.max() <= 1.5, (ang.mean(), ang.max())
    # no jumps: the second difference is tiny compared to the step (C2 path)
    acc = np.linalg.norm(np.diff(t, 2, axis=0), axis=1)
    assert acc.max() < 0.15 * step.mean()
    # closed loop: frame 99 -> frame 0 is one ordinary step (revisit)
    assert np.linalg.norm(t[-1] - t[0]) <= step.max()
    assert _rot_angle_deg(R[-1], R[0]) <= ang.max()
    traj = src.trajectory()
    assert np.allclose(traj.timestamps, np.arange(100) / 30.0) and np.array_equal(traj.cam_to_world, P)


def test_quantisation_survives_the_uint_round_trip():
    src = open_synthetic("room", **SMALL)
    f = src[5]
    q8 = np.round(f.rgb * 255.0).astype(np.uint8)
    assert np.array_equal((q8.astype(np.float32) / 255.0), f.rgb)
    q16 = np.round(f.depth * 5000.0).astype(np.uint16)
    assert np.array_equal(q16.astype(np.float32) / np.float32(5000.0), f.depth)
    assert f.depth.min() > 0.5 and f.depth.max() < 6.0


def test_frame_and_info_records():
    src = open_synthetic("room", **SMALL)
    assert isinstance(src, FrameSource) and len(src) == 12
    info = src.info
    assert (info.dataset, info.name, info.depth_scale, info.label_mapping) == ("synthetic", "room", 5000.0, "raw")
    assert info.has_pose and info.has_labels and info.num_frames == 12
    assert info.class_names[0] == "void" and info.num_classes == len(info.class_names) >= 11
    # the options; those added after SCENE_VERSION 1 only when set (test_synthetic_variants.py)
    assert all(to_dict(src.config)[k] == v for k, v in info.extra.items()) and "width" in info.extra
    K = info.intrinsics
    assert (K.width, K.height, K.cx, K.cy) == (80, 60, 40.0, 30.0) and K.fx == K.fy
    assert math.degrees(2 * math.atan(K.width / 2 / K.fx)) == pytest.approx(65.0)
    f = src[-1]
    assert f.index == 11 and f.timestamp == pytest.approx(11 / 30.0)
    assert f.rgb.dtype == np.float32 and f.rgb.shape == (60, 80, 3)
    assert f.depth.dtype == np.float32 and f.labels.dtype == np.int32 and f.pose_valid
    assert [g.index for g in src] == list(range(12))
    assert isinstance(SyntheticSource("synthetic/room", **SMALL).config, SyntheticConfig)
    assert detect_synthetic("synthetic/room") and not detect_synthetic("tum/fr1_desk")


# -- options and errors ---------------------------------------------------------------------------


def test_options_override_the_defaults():
    src = open_synthetic("synthetic/lab", width=64, height=48, num_frames=3, seed=4, fx=50.0, fps=15.0)
    c = src.config
    assert (c.name, c.width, c.height, c.num_frames, c.seed) == ("lab", 64, 48, 3, 4)
    assert src.intrinsics.fx == 50.0 == src.intrinsics.fy and src[2].timestamp == pytest.approx(2 / 15.0)
    assert src[0].rgb.shape == (48, 64, 3)


def test_depth_noise_has_the_requested_std_and_is_deterministic():
    clean = open_synthetic("room", **SMALL)
    noisy = open_synthetic("room", depth_noise_std=0.01, **SMALL)
    d = (noisy[4].depth - clean[4].depth).astype(np.float64)
    assert d.std() == pytest.approx(0.01, rel=0.1) and abs(d.mean()) < 0.002
    assert np.array_equal(noisy[4].depth, open_synthetic("room", depth_noise_std=0.01, **SMALL)[4].depth)
    assert np.array_equal(noisy[4].rgb, clean[4].rgb)  # colour is unaffected


def test_unknown_option_is_a_config_error_with_a_hint():
    with pytest.raises(ConfigError, match="did you mean 'num_frames'"):
        open_synthetic("room", num_frame=5)


@pytest.mark.parametrize("key,value", [("num_frames", 0), ("width", 2), ("speed", -1.0),
                                       ("depth_noise_std", -0.1), ("room_size", (2.0, 2.0, 2.0))])
def test_invalid_option_names_the_parameter(key, value):
    with pytest.raises(ConfigError, match=f"param={key}"):
        open_synthetic("room", **{key: value})


def test_index_out_of_range():
    src = open_synthetic("room", **SMALL)
    with pytest.raises(IndexError, match="frame=12"):
        src[12]
    with pytest.raises(DatasetError):
        src[-13]


def test_config_is_frozen_and_documented():
    cfg = SyntheticConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.width = 10  # type: ignore[misc]
    import inspect

    import gsffkit.io.synthetic as mod

    text = inspect.getsource(mod.SyntheticConfig)
    for field in dataclasses.fields(SyntheticConfig):
        block = text.split(f"    {field.name}:", 1)[1].split('"""')[1]
        assert "default" in block, field.name


def test_registry_and_store_round_trip_are_exact(tmp_path):
    """Through the format registry and the sequence store (``gsffkit ingest synthetic/room``):
    what comes back equals what was generated, bit for bit."""
    sources = pytest.importorskip("gsffkit.io.sources")
    store = pytest.importorskip("gsffkit.io.store")
    from gsffkit import pipeline
    from gsffkit.workspace import Workspace

    assert isinstance(sources.open_source("synthetic/room", "auto", **SMALL), SyntheticSource)
    res = pipeline.ingest("synthetic/room", workspace=Workspace(tmp_path), options=dict(SMALL, num_frames=3))
    back = store.open_store(res.sequence.path)
    ref = open_synthetic("room", **dict(SMALL, num_frames=3))
    assert back.info.class_names == ref.info.class_names and back.info.depth_scale == 5000.0
    for i in range(3):
        a, b = back[i], ref[i]
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth)
        assert np.array_equal(a.labels, b.labels) and np.allclose(a.cam_to_world, b.cam_to_world, atol=1e-12)
