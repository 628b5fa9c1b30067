"""TUM RGB-D reader: exact round trips, association options, undistortion, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from gsffkit.errors import ConfigError, DatasetError, SyncError
from gsffkit.io.tum import CAMERAS, TumReader, camera_from_folder, folder_name, short_name
from tests.helpers.fixtures import expected_depth, expected_rgb, truncate, write_rgb, write_tum


def test_round_trip_every_pixel_pose_and_stamp(tmp_path):
    w = write_tum(tmp_path, n=5)
    r = TumReader(w.root, **w.options)
    assert len(r) == 5 and r.info.dataset == "tum" and r.info.name == "fr3_office"
    assert r.info.has_pose and r.info.depth_scale == 5000.0 and not r.info.dropped
    for i, f in enumerate(r):
        np.testing.assert_array_equal(f.rgb, expected_rgb(w.rgb[i]))
        np.testing.assert_array_equal(f.depth, expected_depth(w.depth[i], 5000.0))
        np.testing.assert_allclose(f.cam_to_world, w.poses[i], atol=1e-12)
        assert f.timestamp == w.timestamps[i]
        assert f.source_name == f"rgb/{w.color_files[i].name}"
        assert f.rgb.dtype == np.float32 and f.depth.dtype == np.float32 and f.cam_to_world.dtype == np.float64
    assert f.depth[0, 0] == 0.0  # raw 0 stays invalid
    assert r.info.extra["options"]["fx"] == 20.0 and r.info.extra["assoc"] == "slam80ms"
    assert r.info.depth_noise == "quadratic"  # Kinect v1 / Xtion structured light


def test_without_groundtruth_frames_have_no_pose(tmp_path):
    w = write_tum(tmp_path, n=3, with_gt=False)
    r = TumReader(w.root, **w.options)
    assert not r.info.has_pose and r[0].cam_to_world is None


def test_camera_from_folder_name_and_aliases():
    assert camera_from_folder("rgbd_dataset_freiburg2_xyz") == "fr2"
    assert camera_from_folder("fr1_desk") == "fr1" and camera_from_folder("office") is None
    assert short_name("rgbd_dataset_freiburg1_desk") == "fr1_desk"
    assert folder_name("fr1_desk") == "rgbd_dataset_freiburg1_desk"
    assert folder_name("fr3_office") == "rgbd_dataset_freiburg3_long_office_household"


def _smooth(h, w):
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 255 // (w - 1), y * 255 // (h - 1), (x + y) * 255 // (w + h - 2)], -1).astype(np.uint8)


def _reference_undistort(rgb, fx, fy, cx, cy, d):
    """Independent map: distort each output pixel's normalised ray (Brown-Conrady), then sample."""
    import cv2

    k1, k2, p1, p2, k3 = d
    h, w = rgb.shape[:2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x, y = (u - cx) / fx, (v - cy) / fy
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    mx, my = (fx * xd + cx).astype(np.float32), (fy * yd + cy).astype(np.float32)
    return cv2.remap(rgb, mx, my, cv2.INTER_LINEAR)


def test_fr1_detected_and_colour_undistorted_depth_untouched(tmp_path):
    w = write_tum(tmp_path, n=2, name="rgbd_dataset_freiburg1_desk", w=640, h=480)
    img = _smooth(480, 640)
    for p in w.color_files:
        write_rgb(p, img)
    r = TumReader(w.root)
    c = CAMERAS["fr1"]
    assert r.info.extra["camera"] == "fr1" and r.info.extra["undistort"] == "color"
    assert r.info.intrinsics.fx == c["fx"] and r.info.intrinsics.distortion == ()
    f = r[0]
    ref = _reference_undistort(img, c["fx"], c["fy"], c["cx"], c["cy"], c["distortion"])
    diff = np.abs(f.rgb * 255 - ref.astype(np.float32))
    assert diff.max() <= 2.0  # cv2's own map vs ours differ by < 1e-3 px on a smooth image
    assert np.abs(f.rgb * 255 - img).max() > 20  # and the distortion really changed the image
    np.testing.assert_array_equal(f.depth, expected_depth(w.depth[0], 5000.0))

    raw = TumReader(w.root, undistort="none")[0]
    np.testing.assert_array_equal(raw.rgb, expected_rgb(img))
    assert raw.intrinsics.distortion == c["distortion"]


def test_crop_edge_crops_all_images_and_shifts_principal_point(tmp_path):
    w = write_tum(tmp_path, n=2)
    r = TumReader(w.root, crop_edge=2, **w.options)
    f = r[1]
    assert f.rgb.shape == (8, 12, 3) and f.depth.shape == (8, 12)
    np.testing.assert_array_equal(f.rgb, expected_rgb(w.rgb[1])[2:-2, 2:-2])
    assert r.info.intrinsics.cx == w.options["cx"] - 2 and r.info.intrinsics.width == 12


def test_association_methods(tmp_path):
    w = write_tum(tmp_path, n=4, depth_shift=0.03, period=0.2)  # > 20 ms, < 80 ms
    assert len(TumReader(w.root, **w.options)) == 4
    with pytest.raises(SyncError, match=r"'rgb'.*'depth'.*max_dt=0.02"):
        TumReader(w.root, assoc="tum20ms", **w.options)


def test_no_association_names_streams_and_max_dt(tmp_path):
    w = write_tum(tmp_path, n=3, depth_shift=1.0)
    with pytest.raises(SyncError, match=r"'rgb'.*'depth'.*max_dt=0.08.*path="):
        TumReader(w.root, **w.options)


def test_dropped_frames_are_recorded(tmp_path):
    w2 = write_tum(tmp_path, n=4, period=0.2)
    lines = (w2.root / "depth.txt").read_text().splitlines()
    (w2.root / "depth.txt").write_text("\n".join(lines[:-1]) + "\n")
    r = TumReader(w2.root, **w2.options)
    assert len(r) == 3 and len(r.info.dropped) == 1
    d = r.info.dropped[0]
    assert d.source_index == 3 and d.name == f"rgb/{w2.color_files[3].name}" and "no depth" in d.reason


def test_nan_pose_is_an_error(tmp_path):
    w = write_tum(tmp_path, n=3)
    gt = w.root / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    parts = lines[4].split()
    parts[2] = "nan"
    lines[4] = " ".join(parts)
    gt.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"NaN.*groundtruth.txt.*line 5"):
        TumReader(w.root, **w.options)


def test_non_unit_quaternion_is_an_error(tmp_path):
    w = write_tum(tmp_path, n=3)
    gt = w.root / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    parts = lines[3].split()
    parts[-1] = "3.0"
    lines[3] = " ".join(parts)
    gt.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"quaternion norm.*line 4"):
        TumReader(w.root, **w.options)


def test_missing_folder_and_list_file(tmp_path):
    with pytest.raises(DatasetError, match=r"not found.*param=path"):
        TumReader(tmp_path / "nope")
    w = write_tum(tmp_path, n=2)
    (w.root / "depth.txt").unlink()
    with pytest.raises(DatasetError, match=r"not found.*depth.txt"):
        TumReader(w.root, **w.options)


def test_listed_image_missing(tmp_path):
    w = write_tum(tmp_path, n=3)
    w.color_files[1].unlink()
    with pytest.raises(DatasetError, match=r"listed image file not found.*frame=1, param=rgb"):
        TumReader(w.root, **w.options)


def test_unreadable_image(tmp_path):
    w = write_tum(tmp_path, n=2)
    w.color_files[1].write_bytes(b"this is not an image")
    r = TumReader(w.root, **w.options)
    r[0]
    with pytest.raises(DatasetError, match=r"cannot decode.*frame=1, param=rgb"):
        r[1]


def test_truncated_png(tmp_path):
    w = write_tum(tmp_path, n=2)
    truncate(w.depth_files[0])
    with pytest.raises(DatasetError, match=r"PNG is truncated.*frame=0, param=depth"):
        TumReader(w.root, **w.options)[0]


def test_colour_depth_size_mismatch(tmp_path):
    w = write_tum(tmp_path, n=2)
    write_rgb(w.color_files[1], np.zeros((10, 16, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"colour is 16x10 but depth is 16x12.*frame=1, param=rgb"):
        TumReader(w.root, **w.options)[1]


def test_wrong_channels(tmp_path):
    import cv2

    w = write_tum(tmp_path, n=1)
    cv2.imwrite(str(w.depth_files[0]), np.zeros((12, 16, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"depth image must have 1 channel.*param=depth"):
        TumReader(w.root, **w.options)[0]


def test_unknown_option_has_hint(tmp_path):
    w = write_tum(tmp_path, n=1)
    with pytest.raises(ConfigError, match=r"did you mean 'depth_scale'"):
        TumReader(w.root, depth_scal=1000, **w.options)


def test_unknown_camera_needs_intrinsics(tmp_path):
    w = write_tum(tmp_path, n=1, name="my_sequence")
    with pytest.raises(DatasetError, match=r"no intrinsics.*camera=fr1\|fr2\|fr3"):
        TumReader(w.root)
    assert len(TumReader(w.root, **w.options)) == 1
