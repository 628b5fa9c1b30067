"""The harder variants of the synthetic scene (issue 14): motion, exposure, depth sensor model,
texture and layout options. Each option changes what it should and nothing else, and the
defaults still give SCENE_VERSION 1's frames bit for bit.

References: sha256 pins computed with the generator before these options existed; the fixed-
exposure, noise-free render of the same scene; scipy's connected components; Sobel gradients
(cv2); the Kinect disparity model of Khoshelham & Elberink 2012 evaluated here by hand.
"""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

from gsffkit.errors import ConfigError
from gsffkit.io.synthetic import CLASS_NAMES, open_synthetic
from gsffkit.io.synthetic.stats import SUITE_PRESETS, frame_motion, motion_stats

TINY = dict(width=64, height=48, num_frames=12)
SMALL = dict(width=80, height=60, num_frames=12)


def _hash_frames(src, indices) -> str:
    h = hashlib.sha256()
    for i in indices:
        f = src[i]
        for a in (f.rgb, f.depth, f.labels, f.cam_to_world):
            h.update(a.tobytes())
    return h.hexdigest()


# -- defaults are unchanged -----------------------------------------------------------------


def test_default_frames_poses_and_fingerprint_are_pinned():
    """sha256 of frames 0, 50, 99 at 64x48, of frame 0 at the default 320x240 and of the poses,
    computed before the variant options were added (the demo's frames and ground truth cannot
    have changed), and of the source fingerprint, which hashes the SequenceInfo (pinned again
    when it gained ``depth_noise``)."""
    from gsffkit.io.sources import fingerprint

    small = open_synthetic("room", width=64, height=48)
    assert _hash_frames(small, (0, 50, 99)) == "65618583585c468e87288af133dacd63a50cea5261244fedeff5980a0aea404a"
    assert hashlib.sha256(small.poses.tobytes()).hexdigest() == \
        "d3a02a95bec70e1dd0ee7dcf3b49ace04c3b230633ccdc40e53b9f4adfadf535"
    assert fingerprint(small) == "121dd89faa77387d5b7fe69a137d5032b3b06668fcaaae719eb0b10daf312062"
    full = open_synthetic("room")
    assert _hash_frames(full, (0,)) == "e99b0cef0e6f345d9c0cd23c96ab48cd2e5fc4ce912a031990d7f11ce1ed7091"
    assert fingerprint(full) == "b14647c267ab360ddcdd52e044d7090de8031799c27f6f98c2988be6e6d5bfaf"


def test_info_extra_lists_new_options_only_when_set():
    base = open_synthetic("room", **TINY)
    assert "layout" not in base.info.extra and "exposure" not in base.info.extra
    src = open_synthetic("room", layout="office", exposure="auto", depth_holes=0.1, **TINY)
    ex = src.info.extra
    assert (ex["layout"], ex["depth_holes"]) == ("office", 0.1) and "motion" not in ex
    assert np.array_equal(np.asarray(ex["exposure"]), src.exposure) and len(ex["exposure"]) == 12
    json.dumps(ex)  # the manifest stores it


# -- exposure ---------------------------------------------------------------------------------


def test_auto_exposure_is_an_affine_colour_change_with_stored_gain_and_bias():
    fixed = open_synthetic("room", **SMALL)
    auto = open_synthetic("room", exposure="auto", **SMALL)
    ab = auto.exposure
    assert ab.shape == (12, 2) and np.array_equal(fixed.exposure, np.tile([1.0, 0.0], (12, 1)))
    assert (ab[:, 0] >= 0.6).all() and (ab[:, 0] <= 1.4).all() and (np.abs(ab[:, 1]) <= 0.08).all()
    for i in (0, 5, 11):
        fa, fb = fixed[i], auto[i]
        assert np.array_equal(fa.depth, fb.depth) and np.array_equal(fa.labels, fb.labels)
        assert np.array_equal(fa.cam_to_world, fb.cam_to_world)
        a, b = ab[i]
        pred = a * fa.rgb.astype(np.float64) + b
        inside = (pred > 0.01) & (pred < 0.99)
        assert inside.mean() > 0.8
        # both sides quantised to 1/255: |error| <= (a + 1) / 2 / 255
        assert np.abs(fb.rgb - pred)[inside].max() <= (a + 1.0) / 2.0 / 255.0 + 1e-6
        assert (fb.rgb[pred >= 1.0] == 1.0).all() and (fb.rgb[pred <= 0.0] == 0.0).all()
    # novel views are ground truth (no exposure)
    assert np.array_equal(auto.render(auto.poses[5]).rgb, fixed[5].rgb)


def test_auto_exposure_drifts_and_steps_within_its_range_over_a_long_sequence():
    src = open_synthetic("room", exposure="auto", width=16, height=12, num_frames=600)
    a, b = src.exposure.T
    assert a.min() >= 0.6 and a.max() <= 1.4 and np.abs(b).max() <= 0.08
    assert a.max() - a.min() > 0.3  # it really moves through the range
    steps = np.abs(np.diff(np.log(a)))
    assert (steps > 0.12).sum() >= 3  # occasional steps (p = 0.02 per frame: ~12 expected)
    assert np.median(steps) < 0.05  # otherwise a slow drift
    # a prefix of the sequence does not depend on its length; seeds differ
    assert np.array_equal(open_synthetic("room", exposure="auto", width=16, height=12, num_frames=50).exposure,
                          src.exposure[:50])
    assert not np.array_equal(open_synthetic("room", exposure="auto", seed=1, width=16, height=12,
                                             num_frames=50).exposure, src.exposure[:50])


# -- depth sensor model -----------------------------------------------------------------------


@pytest.mark.parametrize("fraction", [0.05, 0.2])
def test_depth_holes_drop_the_requested_fraction_in_blobs_and_nothing_else(fraction):
    from scipy import ndimage

    clean = open_synthetic("room", **SMALL)
    holed = open_synthetic("room", depth_holes=fraction, **SMALL)
    sizes = []
    for i in (2, 9):
        fc, fh = clean[i], holed[i]
        gone = fh.depth == 0
        assert (fc.depth > 0).all()
        assert gone.mean() == pytest.approx(fraction, abs=0.002)
        assert np.array_equal(fh.depth[~gone], fc.depth[~gone])
        assert np.array_equal(fh.rgb, fc.rgb) and np.array_equal(fh.labels, fc.labels)
        lab, n = ndimage.label(gone)
        sizes.append(gone.sum() / n)
    assert min(sizes) > 4.0  # blobs (~80 px each at 320x240), not salt-and-pepper (~1 pixel per component)
    # anchored on surfaces: consecutive frames drop overlapping sets, far more than chance
    a, b = holed[4].depth == 0, holed[5].depth == 0
    assert (a & b).sum() / a.sum() > 2 * fraction


def test_edge_dropout_removes_depth_at_discontinuities_only():
    clean = open_synthetic("room", **SMALL)
    edged = open_synthetic("room", edge_dropout=True, **SMALL)
    for i in (0, 7):
        z, ze = clean[i].depth.astype(np.float64), edged[i].depth
        gone = ze == 0
        assert 0.01 < gone.mean() < 0.25
        assert np.array_equal(ze[~gone], clean[i].depth[~gone])
        # independent edge map: the Laplacian of inverse depth (zero on planes) above 2% of the
        # inverse depth, grown by 2 pixels
        import cv2
        from scipy import ndimage

        w = 1.0 / z
        lap = np.abs(cv2.Laplacian(w, cv2.CV_64F, ksize=1, borderType=cv2.BORDER_REPLICATE))
        jump = lap > 0.02 * w
        near = ndimage.binary_dilation(jump, iterations=2)
        assert not (gone & ~near).any()  # nothing dropped away from an edge
        assert (gone & jump).sum() > 0.3 * jump.sum()  # and most edges lose their depth
        # slanted planes (floor seen at a grazing angle) keep theirs
        floor = ndimage.binary_erosion(clean[i].labels == CLASS_NAMES.index("floor"), iterations=3)
        assert floor.any() and not (gone & floor & ~near).any()


def test_kinect_noise_grows_with_depth_squared_as_the_model_says():
    """Depth error against the exact render, binned by depth, on ~50k pixels: the std follows
    z^2 / (f b) * sqrt(sigma_d^2 + step^2 / 12) (disparity noise plus 1/8-px quantisation)."""
    clean = open_synthetic("room", width=160, height=120, num_frames=100, cache_frames=0)
    kin = open_synthetic("room", width=160, height=120, num_frames=100, cache_frames=0, depth_noise="kinect")
    z, e = [], []
    for i in (0, 33, 66):
        zc = clean[i].depth.astype(np.float64)
        z.append(zc.ravel())
        e.append((kin[i].depth - zc).ravel())
        assert np.array_equal(kin[i].rgb, clean[i].rgb) and np.array_equal(kin[i].labels, clean[i].labels)
    z, e = np.concatenate(z), np.concatenate(e)
    fb, sd, step = 580.0 * 0.075, 1.4e-3 * 580.0 * 0.075, 1.0 / 8.0
    centres, stds = [], []
    for lo in np.arange(1.0, 3.6, 0.25):
        m = (z >= lo) & (z < lo + 0.25)
        if m.sum() < 1500:
            continue
        # error relative to the model at each pixel's own depth, so the bin width does not matter
        model = z[m] ** 2 / fb * math.sqrt(sd ** 2 + step ** 2 / 12.0)
        assert (e[m] / model).std() == pytest.approx(1.0, abs=0.15), lo
        assert abs(e[m].mean()) < 0.3 * model.mean()
        centres.append(float(np.sqrt((z[m] ** 2).mean())))
        stds.append(e[m].std())
    assert len(centres) >= 5 and centres[-1] / centres[0] > 1.6  # ~2 m to ~3.4 m
    slope = np.polyfit(np.log(centres), np.log(stds), 1)[0]
    assert slope == pytest.approx(2.0, abs=0.35)


def test_max_depth_cuts_far_depth_only():
    clean = open_synthetic("room", **SMALL)
    cut = open_synthetic("room", max_depth=2.5, **SMALL)
    zc, zk = clean[3].depth, cut[3].depth
    far = zc > 2.5
    assert far.any() and (zk[far] == 0).all() and np.array_equal(zk[~far], zc[~far])


# -- motion -----------------------------------------------------------------------------------


def _angular_jerk(poses: np.ndarray) -> float:
    """Mean |w_{i+1} - w_i| in degrees, w_i the world-frame rotation vector from frame i to i+1."""
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_matrix(poses[:, :3, :3])
    w = np.einsum("nij,nj->ni", poses[:-1, :3, :3], (rot[:-1].inv() * rot[1:]).as_rotvec())
    return float(np.degrees(np.linalg.norm(np.diff(w, axis=0), axis=1)).mean())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_handheld_motion_has_jerks_and_fast_flicks_within_the_documented_range(seed):
    smooth = open_synthetic("room", seed=seed, width=16, height=12, num_frames=300)
    hand = open_synthetic("room", seed=seed, motion="handheld", width=16, height=12, num_frames=300)
    s, h = motion_stats(smooth.poses), motion_stats(hand.poses)
    # documented: peaks ~50-80 deg/s at speed 1 (TUM fr1/rpy: 64 deg/s mean, 124 peak)
    assert 45.0 <= h.rot_max_deg_s <= 100.0 and h.rot_max_deg > 1.3 * s.rot_max_deg
    assert 0.6 <= h.rot_mean_deg <= 1.3 and 1.0 <= h.trans_mean_cm <= 2.0 and h.trans_max_cm <= 3.5
    # jerky: the angular velocity vector changes from frame to frame far more than on the loop
    assert _angular_jerk(hand.poses) > 3 * _angular_jerk(smooth.poses)
    assert hand.min_clearance >= 0.5  # the path still keeps clear of every surface


def test_rotation_speed_scales_angular_rates_only():
    base = open_synthetic("room", width=16, height=12, num_frames=100)
    fast = open_synthetic("room", rotation_speed=3.0, width=16, height=12, num_frames=100)
    assert np.allclose(base.poses[:, :3, 3], fast.poses[:, :3, 3], atol=1e-12)
    _, rb = frame_motion(base.poses)
    _, rf = frame_motion(fast.poses)
    assert 2.5 < rf.mean() / rb.mean() < 3.3


# -- texture and layout -----------------------------------------------------------------------


def _grad_energy(rgb: np.ndarray, mask: np.ndarray | None = None) -> float:
    import cv2

    g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)
    gx, gy = cv2.Sobel(g, cv2.CV_64F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_64F, 0, 1, ksize=3)
    e = gx ** 2 + gy ** 2
    return float(e.mean() if mask is None else e[mask].mean())


def test_low_and_mixed_texture_remove_image_gradients_where_they_should():
    from scipy import ndimage

    rich, low, mixed = (open_synthetic("room", texture=k, **SMALL) for k in ("rich", "low", "mixed"))
    wall = CLASS_NAMES.index("wall")
    for i in (0, 6):
        fr, fl, fm = rich[i], low[i], mixed[i]
        assert np.array_equal(fr.depth, fl.depth) and np.array_equal(fr.labels, fm.labels)
        # inside the walls (away from object borders): nearly uniform in low and mixed
        inner = ndimage.binary_erosion(fr.labels == wall, iterations=2)
        assert inner.mean() > 0.05
        e_rich = _grad_energy(fr.rgb, inner)
        assert _grad_energy(fl.rgb, inner) < 0.1 * e_rich and _grad_energy(fm.rgb, inner) < 0.1 * e_rich
        assert _grad_energy(fl.rgb) < 0.5 * _grad_energy(fr.rgb)
        # mixed keeps the furniture's texture (the same colours away from the walls)
        furn = ndimage.binary_erosion(fr.labels > 3, iterations=2)
        same = np.abs(fm.rgb - fr.rgb).max(-1) <= 1.0 / 255.0 + 1e-6  # (antialiased pixels may mix in wall)
        assert furn.mean() > 0.05 and same[furn].mean() > 0.99
        # weak colours: low saturation on the walls
        sat = lambda im: float((im.max(-1) - im.min(-1))[inner].mean())  # noqa: E731
        assert sat(fl.rgb) < 0.6 * sat(fr.rgb)


@pytest.mark.parametrize("layout", ["office", "corridor", "cluttered"])
def test_layouts_differ_in_geometry_keep_the_labels_and_a_valid_path(layout):
    room = open_synthetic("room", **TINY)
    src = open_synthetic("room", layout=layout, **TINY)
    L, W, H = src.room_box
    assert src.info.class_names == CLASS_NAMES
    names = {o.name for o in src.objects}
    assert names != {o.name for o in room.objects}
    seen = set()
    for i in range(0, 12, 3):
        f = src[i]
        assert f.labels.min() >= 1 and f.labels.max() < len(CLASS_NAMES)  # closed box: no void
        seen |= set(np.unique(f.labels).tolist())
        p = f.cam_to_world[:3, 3]
        assert (p > 0.5).all() and p[0] < L - 0.5 and p[1] < W - 0.5 and p[2] < H - 0.5
    assert {1, 2}.issubset(seen) and len(seen) >= 5
    assert src.min_clearance >= 0.5
    v = src.mesh().vertices
    assert v.min() >= -1e-9 and (v.max(0) <= np.array([L, W, H]) + 1e-9).all()
    if layout == "office":
        assert (L, W) == pytest.approx((6.0, 4.5)) and sum(o.class_id == CLASS_NAMES.index("table")
                                                           for o in src.objects) == 4
    if layout == "corridor":
        walk = open_synthetic("room", layout=layout, width=16, height=12, num_frames=100).poses
        assert L / W > 4 and np.ptp(walk[:, 0, 3]) > 0.7  # long, and the camera walks along it
        fwd = walk[:, :3, 2]  # optical axes: all look down the corridor
        assert (fwd[:, 0] > 0.8).all()
    if layout == "cluttered":
        assert len(src.objects) >= len(room.objects) + 6
    other = open_synthetic("room", layout=layout, seed=1, **TINY).mesh().vertices
    assert other.shape != v.shape or not np.array_equal(other, v)  # seeds give other arrangements


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("layout", ["office", "corridor", "cluttered"])
def test_layouts_are_found_for_several_seeds(layout, seed):
    src = open_synthetic("room", layout=layout, seed=seed, width=16, height=12, num_frames=100)
    assert src.min_clearance >= 0.5


# -- reachability and errors ------------------------------------------------------------------


def test_variants_reach_the_store_through_the_cli(tmp_path):
    from click.testing import CliRunner

    from gsffkit.cli.main import cli
    from gsffkit.io.store import open_store

    opts = ["width=64", "height=48", "num_frames=3", "layout=corridor", "exposure=auto", "motion=handheld",
            "texture=low", "depth_noise=kinect", "depth_holes=0.1", "edge_dropout=true", "max_depth=4.5",
            "rotation_speed=2"]
    res = CliRunner().invoke(cli, ["--workspace", str(tmp_path), "ingest", "synthetic/room",
                                   *[a for o in opts for a in ("-o", o)]], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    store = open_store(tmp_path / "sequences" / "synthetic" / "room")
    ref = open_synthetic("room", width=64, height=48, num_frames=3, layout="corridor", exposure="auto",
                         motion="handheld", texture="low", depth_noise="kinect", depth_holes=0.1,
                         edge_dropout=True, max_depth=4.5, rotation_speed=2.0)
    assert store.info.extra["exposure"] == ref.exposure.tolist() and store.info.extra["layout"] == "corridor"
    for i in range(3):
        assert np.array_equal(store[i].rgb, ref[i].rgb) and np.array_equal(store[i].depth, ref[i].depth)


@pytest.mark.parametrize("key,value", [("motion", "jerky"), ("exposure", "manual"), ("texture", "none"),
                                       ("layout", "cave"), ("depth_noise", "tof"), ("depth_holes", 0.95),
                                       ("depth_holes", -0.1), ("rotation_speed", 0.0), ("max_depth", -1.0)])
def test_bad_option_values_are_one_line_errors_naming_the_option(key, value):
    with pytest.raises(ConfigError) as exc:
        open_synthetic("room", **{key: value})
    msg = str(exc.value)
    assert "\n" not in msg and key in msg


def test_kinect_noise_and_gaussian_std_do_not_combine():
    with pytest.raises(ConfigError, match="param=depth_noise_std"):
        open_synthetic("room", depth_noise="kinect", depth_noise_std=0.01)


def test_suite_presets_open_and_render():
    for name, opts in SUITE_PRESETS.items():
        src = open_synthetic("room", **{**opts, "width": 16, "height": 12, "num_frames": 2})
        assert src[1].rgb.shape == (12, 16, 3), name


def test_depth_noise_kind_follows_the_noise_options():
    """The generated scene reports what its depth noise is: exact by default, constant for
    additive Gaussian noise, quadratic for the Kinect model."""
    assert open_synthetic("room", **TINY).info.depth_noise == "none"
    assert open_synthetic("room", depth_noise_std=0.005, **TINY).info.depth_noise == "constant"
    assert open_synthetic("room", depth_noise="kinect", **TINY).info.depth_noise == "quadratic"
