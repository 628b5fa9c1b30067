"""7-Scenes reader: original and 3DMatch layouts, 65535 invalid depth, real redkitchen frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gsffkit.errors import DatasetError
from gsffkit.io import images
from gsffkit.io.sevenscenes import SevenScenesReader
from gsffkit.structures import Intrinsics, SequenceInfo
from tests.helpers.fixtures import expected_depth, expected_rgb, write_7scenes


def test_original_layout_round_trip_and_65535_invalid(tmp_path):
    w = write_7scenes(tmp_path, n=3)
    r = SevenScenesReader(w.root, **w.options)
    assert r.info.name == "redkitchen_seq-01" and r.info.extra["layout"] == "original"
    assert r.info.intrinsics.fx == 585.0 and r.info.depth_scale == 1000.0
    for i, f in enumerate(r):
        np.testing.assert_array_equal(f.rgb, expected_rgb(w.rgb[i]))
        np.testing.assert_array_equal(f.depth, expected_depth(w.depth[i], 1000.0, invalid=(65535,)))
        np.testing.assert_allclose(f.cam_to_world, w.poses[i], atol=1e-15)
        assert f.timestamp == pytest.approx(i / 30)
    assert w.depth[0][1, 1] == 65535 and r[0].depth[1, 1] == 0.0
    assert r[0].source_name == "seq-01/frame-000000.color.png"
    # two unregistered Kinect cameras: flagged, and the flag survives the manifest round trip
    assert r.info.rgb_depth_registered is False
    assert SequenceInfo.from_dict(r.info.to_dict()).rgb_depth_registered is False
    # Kinect v1 depth: its error grows with range, and the manifest keeps that too
    assert r.info.depth_noise == "quadratic" and SequenceInfo.from_dict(r.info.to_dict()).depth_noise == "quadratic"


def test_3dmatch_layout_reads_camera_intrinsics(tmp_path):
    w = write_7scenes(tmp_path, n=2, layout="3dmatch")
    r = SevenScenesReader(w.root, width=16, height=12)
    i = r.info.intrinsics
    assert (i.fx, i.fy, i.cx, i.cy) == (12.0, 12.0, 7.5, 5.5) and r.info.extra["layout"] == "3dmatch"
    np.testing.assert_array_equal(r[1].rgb, expected_rgb(w.rgb[1]))


def test_colour_resampled_into_the_depth_camera(tmp_path):
    # register_color: colour goes through the colour camera's intrinsics (COLOR_CAMERA, scaled
    # to the image size) into the depth camera's pixel grid; depth is untouched
    w = write_7scenes(tmp_path, n=2)
    r = SevenScenesReader(w.root, register_color=True, **w.options)
    s = w.options["width"] / 640
    color = Intrinsics(531.0 * s, 531.0 * s, 311.0 * s, 238.5 * s, w.options["width"], w.options["height"])
    assert r.info.extra["color_intrinsics"] == [color.fx, color.fy, color.cx, color.cy]
    expected = cv2.remap(w.rgb[1], *images.registration_maps(color, r.info.intrinsics), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(r[1].rgb, expected_rgb(expected))
    np.testing.assert_array_equal(r[1].depth, expected_depth(w.depth[1], 1000.0, invalid=(65535,)))
    assert not np.array_equal(r[1].rgb, expected_rgb(w.rgb[1]))
    assert SevenScenesReader(w.root, **w.options).info.extra["color_intrinsics"] is None  # the default


def test_registration_maps():
    depth = Intrinsics(60.0, 60.0, 40.0, 30.0, 80, 60)
    # the same camera: every pixel reads itself
    mx, my = images.registration_maps(depth, depth)
    v, u = np.mgrid[0:60, 0:80]
    np.testing.assert_allclose(mx, u, atol=1e-5)
    np.testing.assert_allclose(my, v, atol=1e-5)
    # a shorter focal length and a shifted principal point: a colour image that is a linear
    # function of the viewing ray comes back as the same function of the depth camera's rays
    # (bilinear sampling of a linear image is exact away from the border)
    color = Intrinsics(54.0, 53.0, 37.5, 31.0, 80, 60)
    ray = lambda intr, uu, vv: ((uu + 0.5 - intr.cx) / intr.fx, (vv + 0.5 - intr.cy) / intr.fy)  # noqa: E731
    xc, yc = ray(color, u, v)
    img = (100 + 60 * xc + 40 * yc).astype(np.float32)
    out = cv2.remap(img, *images.registration_maps(color, depth), interpolation=cv2.INTER_LINEAR)
    xd, yd = ray(depth, u, v)
    inner = (slice(3, -3), slice(4, -4))
    np.testing.assert_allclose(out[inner], (100 + 60 * xd + 40 * yd)[inner], atol=1e-3)


def test_several_sequences_need_seq(tmp_path):
    w = write_7scenes(tmp_path, n=2, seqs=("seq-01", "seq-02"))
    with pytest.raises(DatasetError, match=r"several sequences \(seq-01, seq-02\).*param=seq"):
        SevenScenesReader(w.root, **w.options)
    assert SevenScenesReader(w.root, seq="2", **w.options).info.extra["sequence"] == "seq-02"
    with pytest.raises(DatasetError, match=r"no 7-Scenes frames in seq-07"):
        SevenScenesReader(w.root, seq="seq-07", **w.options)


def test_pose_count_mismatch(tmp_path):
    w = write_7scenes(tmp_path, n=3)
    (w.root / "seq-01" / "frame-000002.pose.txt").unlink()
    with pytest.raises(DatasetError, match=r"3 colour files but 2 pose files"):
        SevenScenesReader(w.root, **w.options)


def test_bad_intrinsics_file(tmp_path):
    w = write_7scenes(tmp_path, n=1, layout="3dmatch")
    (w.root / "camera-intrinsics.txt").write_text("585 0\n0 585\n")
    with pytest.raises(DatasetError, match=r"expected a 3x3 or 4x4 matrix, found 4 numbers.*param=intrinsics"):
        SevenScenesReader(w.root)


def test_nan_pose_is_an_error(tmp_path):
    w = write_7scenes(tmp_path, n=2)
    (w.root / "seq-01" / "frame-000001.pose.txt").write_text("nan " * 16)
    with pytest.raises(DatasetError, match=r"NaN/inf.*frame=1, param=pose"):
        SevenScenesReader(w.root, **w.options)


@pytest.mark.realdata
def test_real_redkitchen(shared_data):
    root = shared_data / "7scenes" / "redkitchen"
    r = SevenScenesReader(root)
    frames = len(list(root.glob("frame-*.color.*")))  # the shared copy grows (0-299, then 0-599)
    assert frames >= 300 and len(r) == frames and r.info.has_pose and r.info.extra["layout"] == "3dmatch"
    i = r.info.intrinsics
    assert (i.fx, i.fy, i.cx, i.cy, i.width, i.height) == (585.0, 585.0, 320.0, 240.0, 640, 480)
    for rec in r.records:  # every pose was checked rigid (1e-2) by the reader; check tighter here
        R = rec.cam_to_world[:3, :3]
        assert np.abs(R.T @ R - np.eye(3)).max() < 1e-3
    import cv2

    f = r[33]  # this frame has 46 raw 65535 pixels
    raw = cv2.imread(str(shared_data / "7scenes" / "redkitchen" / "frame-000033.depth.png"), cv2.IMREAD_UNCHANGED)
    assert (raw == 65535).sum() == 46
    assert not np.any(f.depth == np.float32(65.535)) and np.all(f.depth[raw == 65535] == 0)
    valid = f.depth[f.depth > 0]
    assert 0.8 <= valid.min() and valid.max() <= 3.61
    assert f.rgb.shape == (480, 640, 3) and f.source_name == "frame-000033.color.jpg"
