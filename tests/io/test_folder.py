"""Plain rgb/ + depth/ folder reader."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from gsffkit.errors import DatasetError
from gsffkit.io import images
from gsffkit.io.folder import FolderReader
from gsffkit.structures import Intrinsics
from tests.helpers.fixtures import expected_depth, expected_rgb, random_depth, rng, write_folder, write_gray


def test_round_trip_by_stem_with_pose_dir_and_json_intrinsics(tmp_path):
    w = write_folder(tmp_path, n=3)
    r = FolderReader(w.root)
    i = r.info.intrinsics
    assert (i.fx, i.fy, i.cx, i.cy, i.width, i.height) == (20.0, 21.0, 7.5, 5.5, 16, 12)
    assert r.info.depth_scale == 1000.0 and r.info.has_pose
    for k, f in enumerate(r):
        np.testing.assert_array_equal(f.rgb, expected_rgb(w.rgb[k]))
        np.testing.assert_array_equal(f.depth, expected_depth(w.depth[k], 1000.0))
        np.testing.assert_allclose(f.cam_to_world, w.poses[k], atol=1e-15)
        assert f.timestamp == float(k)  # numeric stems 0000, 0001, ...
    assert r.info.rgb_depth_registered  # the default; an unregistered camera says so:
    assert FolderReader(w.root, registered=False).info.rgb_depth_registered is False
    assert r.info.depth_noise == "unknown"  # the default; the user can name the sensor's kind
    assert FolderReader(w.root, depth_noise="quadratic").info.depth_noise == "quadratic"


def test_colour_camera_intrinsics_resample_colour_into_depth(tmp_path):
    # a second colour camera with its own intrinsics: colour comes back in the depth camera's
    # pixel grid (images.registration_maps), depth untouched
    w = write_folder(tmp_path, n=2)
    opts = dict(color_fx=18.0, color_fy=19.0, color_cx=7.0, color_cy=5.0)
    r = FolderReader(w.root, **opts)
    color = Intrinsics(18.0, 19.0, 7.0, 5.0, 16, 12)
    expected = cv2.remap(w.rgb[1], *images.registration_maps(color, r.info.intrinsics), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(r[1].rgb, expected_rgb(expected))
    np.testing.assert_array_equal(r[1].depth, expected_depth(w.depth[1], 1000.0))
    # all four or none, named
    with pytest.raises(DatasetError, match=r"missing color_cx, color_cy.*param=color_cx"):
        FolderReader(w.root, color_fx=18.0, color_fy=19.0)


def test_pairs_by_order_when_stems_differ(tmp_path):
    w = write_folder(tmp_path, stems=["a", "b", "c"], depth_stems=["x", "y", "z"], poses=None)
    r = FolderReader(w.root)
    np.testing.assert_array_equal(r[2].depth, expected_depth(w.depth[2], 1000.0))
    assert r[2].timestamp == pytest.approx(2 / 30) and not r.info.has_pose
    with pytest.raises(DatasetError, match=r"colour 'a.png' has no depth image with stem 'a'"):
        FolderReader(w.root, match="stem")


def test_count_mismatch(tmp_path):
    w = write_folder(tmp_path, stems=["a", "b"], depth_stems=["x", "y"], poses=None)
    write_gray(w.root / "depth" / "zz.png", random_depth(rng()))
    with pytest.raises(DatasetError, match=r"2 colour images but 3 depth images.*param=depth"):
        FolderReader(w.root)


def test_intrinsics_from_options_txt_and_missing(tmp_path):
    w = write_folder(tmp_path, n=1, intrinsics=None, poses=None)
    with pytest.raises(DatasetError, match=r"no intrinsics: missing fx, fy, cx, cy \(pass --fx .*-o intrinsics=<file>"):
        FolderReader(w.root)
    r = FolderReader(w.root, fx=30, fy=31, cx=8, cy=6, depth_scale=5000)
    assert r.info.intrinsics.fx == 30.0 and r.info.intrinsics.width == 16  # size from the image
    np.testing.assert_array_equal(r[0].depth, expected_depth(w.depth[0], 5000.0))
    w2 = write_folder(tmp_path / "t", n=1, intrinsics="txt", poses=None)
    assert FolderReader(w2.root).info.intrinsics.fy == 21.0


def test_bad_intrinsics_file(tmp_path):
    w = write_folder(tmp_path, n=1, intrinsics=None, poses=None)
    (w.root / "intrinsics.json").write_text(json.dumps({"fx": 1, "fy": 1}))
    with pytest.raises(DatasetError, match=r"intrinsics JSON lacks cx, cy.*intrinsics.json"):
        FolderReader(w.root)
    (w.root / "intrinsics.json").unlink()
    (w.root / "intrinsics.txt").write_text("1 2 3\n4 5 6\n7 8 9\n")
    with pytest.raises(DatasetError, match=r"not a camera matrix.*param=intrinsics"):
        FolderReader(w.root)
    (w.root / "intrinsics.txt").write_text("20 0 7.5\n0 -21 5.5\n0 0 1\n")
    with pytest.raises(DatasetError, match=r"fy=-21.0 must be > 0.*param=fy"):
        FolderReader(w.root)


def test_tum_pose_file_by_timestamp(tmp_path):
    stems = ["1305031102.100000", "1305031102.133333", "1305031102.166667"]
    w = write_folder(tmp_path, stems=stems, poses="tum")
    r = FolderReader(w.root)
    assert r.info.extra["poses"].endswith("groundtruth.txt")
    for k, f in enumerate(r):
        assert f.timestamp == float(stems[k])
        np.testing.assert_allclose(f.cam_to_world, w.poses[k], atol=1e-12)
    with pytest.raises(DatasetError, match=r"no pose within max_dt=1e-09"):
        FolderReader(w.root, max_dt=1e-9, timestamp_scale=1.0 + 1e-9)


def test_non_rigid_pose_file(tmp_path):
    w = write_folder(tmp_path, n=2)
    (w.root / "pose" / "0001.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 3 0\n0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"not rigid.*0001.txt, frame=1, param=pose"):
        FolderReader(w.root)


def test_missing_rgb_folder(tmp_path):
    (tmp_path / "cap" / "depth").mkdir(parents=True)
    with pytest.raises(DatasetError, match=r"folder not found.*param=rgb_dir"):
        FolderReader(tmp_path / "cap")
