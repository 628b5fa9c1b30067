"""Timestamp association: both methods against hand-computed and brute-force references."""

from __future__ import annotations

import numpy as np
import pytest

from gsffkit.errors import SyncError
from gsffkit.io.associate import (
    associate,
    associate_slam80ms,
    associate_tum20ms,
    greedy_pairs,
    greedy_pairs_reference,
    nearest,
)


def test_nearest_matches_argmin():
    g = np.random.default_rng(0)
    ref = np.sort(g.uniform(0, 10, 200))
    q = g.uniform(-1, 11, 300)
    idx, dt = nearest(ref, q)
    brute = np.array([np.argmin(np.abs(ref - t)) for t in q])
    np.testing.assert_array_equal(idx, brute)
    np.testing.assert_allclose(dt, np.abs(ref[brute] - q))


def test_slam80ms_hand_example_not_one_to_one_and_frame_rate_filter():
    rgb = [0.0, 0.01, 0.05, 0.10, 0.30]
    depth = [0.0, 0.10]
    a = associate_slam80ms(rgb, depth, None)
    # 0.01 is within 1/32 s of 0.0 -> filtered; 0.05 reuses depth 0; 0.30 has no depth < 0.08 s.
    np.testing.assert_array_equal(a.rgb, [0, 2, 3])
    np.testing.assert_array_equal(a.depth, [0, 0, 1])
    reasons = dict(a.dropped)
    assert "frame-rate" in reasons[1] and "no depth" in reasons[4]


def test_slam80ms_drops_frames_without_pose():
    a = associate_slam80ms([0.0, 0.1, 0.2], [0.0, 0.1, 0.2], [0.0, 0.05], max_dt=0.08)
    np.testing.assert_array_equal(a.rgb, [0, 1])
    np.testing.assert_array_equal(a.pose, [0, 1])
    assert "no pose" in dict(a.dropped)[2]


def test_tum20ms_equals_official_greedy_on_random_stamps():
    g = np.random.default_rng(1)
    rgb = np.sort(g.uniform(0, 3, 90))
    depth = np.sort(g.uniform(0, 3, 90))
    ia, ib = greedy_pairs(rgb, depth, 0.02, 0.0)
    assert list(zip(ia.tolist(), ib.tolist())) == greedy_pairs_reference(rgb, depth, 0.02)
    ia, ib = greedy_pairs(rgb, depth, 0.03, 0.005)
    assert list(zip(ia.tolist(), ib.tolist())) == greedy_pairs_reference(rgb, depth, 0.03, 0.005)


def test_tum20ms_is_one_to_one():
    a = associate_tum20ms([0.0, 0.005, 0.5], [0.001], None)
    np.testing.assert_array_equal(a.rgb, [0])  # 0.005 loses the shared depth sample
    assert "no unused depth" in dict(a.dropped)[1]


def test_no_match_names_streams_and_max_dt():
    with pytest.raises(SyncError, match=r"'rgb'.*'depth'.*max_dt=0.08"):
        associate("slam80ms", [0.0, 1.0], [5.0, 6.0], None, path="/x")
    with pytest.raises(SyncError, match=r"'rgb'.*'groundtruth'.*max_dt=0.02"):
        associate("tum20ms", [0.0], [0.0], [9.0], names=("rgb", "depth", "groundtruth"))


def test_unknown_method():
    with pytest.raises(SyncError, match="param=assoc"):
        associate("nearest", [0.0], [0.0], path="/x")
