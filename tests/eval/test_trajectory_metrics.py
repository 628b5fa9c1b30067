"""ATE / RPE / Umeyama against hand-computed values and against evo (independent reference)."""

from __future__ import annotations

import numpy as np
import pytest

from gsffkit.errors import EvalError
from gsffkit.eval import AteProtocol, ate, rotation_angle_deg, rotation_scale, rpe, translation_scale, umeyama
from gsffkit.geometry import invert_se3, pose_from_tq


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _traj(n=40, seed=0):
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = _rot(rng.normal(size=3), rng.uniform(0, 0.5))
        T[i, :3, 3] = [np.cos(i / 6), np.sin(i / 6), 0.05 * i]
    return T


def _similar(T, R, t, s):
    out = T.copy()
    out[:, :3, :3] = R @ T[:, :3, :3]
    out[:, :3, 3] = s * T[:, :3, 3] @ R.T + t
    return out


def test_umeyama_recovers_known_similarity():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(30, 3))
    R, t, s = _rot([1, 2, 3], 0.7), np.array([0.3, -1.0, 2.0]), 2.5
    y = s * x @ R.T + t
    al = umeyama(x, y, with_scale=True)
    np.testing.assert_allclose(al.R, R, atol=1e-12)
    np.testing.assert_allclose(al.t, t, atol=1e-12)
    assert al.s == pytest.approx(s, abs=1e-12)
    rigid = umeyama(x, x @ R.T + t)
    assert rigid.s == 1.0 and rigid.kind == "se3"
    np.testing.assert_allclose(rigid.R, R, atol=1e-12)
    assert np.linalg.det(rigid.R) == pytest.approx(1.0)


def test_umeyama_reflection_case_gives_rotation():
    # a mirrored point set: the best proper rotation must still have det +1
    rng = np.random.default_rng(2)
    x = rng.normal(size=(20, 3))
    y = x * np.array([1, 1, -1])
    assert np.linalg.det(umeyama(x, y).R) == pytest.approx(1.0)


def test_umeyama_rejects_degenerate_input():
    with pytest.raises(EvalError, match="at least 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(5.0), [1, 0, 0])
    with pytest.raises(EvalError, match="collinear"):
        umeyama(line, line + 1)


def test_ate_hand_values():
    gt = np.tile(np.eye(4), (4, 1, 1))
    gt[:, 0, 3] = [0, 1, 2, 3]
    gt[:, 1, 3] = [0, 0, 1, 1]
    est = gt.copy()
    est[:, 2, 3] += np.array([0.03, 0.04, 0.0, 0.0])  # errors 3, 4, 0, 0 cm in z
    r = ate(est, gt, protocol=AteProtocol(align="none"))
    assert r.value_m == pytest.approx(np.sqrt((0.03**2 + 0.04**2) / 4))
    assert r.value_cm == pytest.approx(100 * r.value_m)
    m = ate(est, gt, protocol=AteProtocol(align="none", stat="mean"))
    assert m.value_m == pytest.approx(0.07 / 4)
    assert (r.num_used, r.num_selected, r.num_invalid_gt) == (4, 4, 0)


def test_ate_se3_removes_rigid_motion_and_sim3_removes_scale():
    gt = _traj()
    R, t = _rot([0, 0, 1], 1.0), np.array([1.0, 2.0, 3.0])
    moved = _similar(gt, R, t, 1.0)
    assert ate(moved, gt).value_m == pytest.approx(0.0, abs=1e-12)
    assert ate(moved, gt, protocol=AteProtocol(align="none")).value_m > 1.0
    scaled = _similar(gt, R, t, 0.5)
    assert ate(scaled, gt).value_m > 0.1
    r = ate(scaled, gt, protocol=AteProtocol(align="sim3"))
    assert r.value_m == pytest.approx(0.0, abs=1e-12)
    assert r.alignment.s == pytest.approx(2.0)


def test_ate_skips_invalid_gt_and_selects_keyframes():
    gt = _traj(10)
    est = gt.copy()
    est[3, :3, 3] += [10.0, 0, 0]  # huge error on a frame whose GT is invalid
    est[7, :3, 3] += [0.0, 0.02, 0]
    gt_bad = gt.copy()
    gt_bad[3] = np.nan
    none = AteProtocol(align="none")
    r = ate(est, gt_bad, protocol=none)
    assert (r.num_used, r.num_invalid_gt) == (9, 1)
    assert r.value_m == pytest.approx(np.sqrt(0.02**2 / 9))
    valid = np.ones(10, bool)
    valid[3] = False
    assert ate(est, gt, valid=valid, protocol=none).value_m == pytest.approx(r.value_m)
    kf = ate(est, gt_bad, keyframes=[0, 3, 7], protocol=AteProtocol(frames="keyframes", align="none"))
    assert (kf.num_selected, kf.num_used, kf.num_invalid_gt) == (3, 2, 1)
    assert kf.value_m == pytest.approx(np.sqrt(0.02**2 / 2))
    with pytest.raises(EvalError, match="keyframe"):
        ate(est, gt, protocol=AteProtocol(frames="keyframes"))


def test_ate_w2c_translation_differs_from_camera_centre():
    # pure rotation error at a frame far from the origin: camera centres agree, w2c_t does not
    gt = np.tile(np.eye(4), (3, 1, 1))
    gt[:, :3, 3] = [[0, 0, 0], [1, 0, 0], [2, 0, 0]]
    est = gt.copy()
    est[2, :3, :3] = _rot([0, 0, 1], 0.1)
    cc = ate(est, gt, protocol=AteProtocol(align="none"))
    assert cc.value_m == pytest.approx(0.0)
    w = ate(est, gt, protocol=AteProtocol(align="none", positions="w2c_t", stat="mean"))
    expected = np.linalg.norm(invert_se3(est[2])[:3, 3] - invert_se3(gt[2])[:3, 3]) / 3
    assert w.value_m == pytest.approx(expected) and expected > 0.05


def test_rpe_hand_values():
    gt = np.tile(np.eye(4), (3, 1, 1))
    gt[:, 0, 3] = [0, 1, 2]
    est = gt.copy()
    est[2] = pose_from_tq([2.0, 0.1, 0.0], [np.cos(0.05), 0, 0, np.sin(0.05)])  # 0.1 rad yaw
    r = rpe(est, gt, delta=1)
    assert r.num_pairs == 2
    # pair (1, 2): translation error 0.1, rotation 0.1 rad; pair (0, 1): zero
    assert r.trans_rmse_m == pytest.approx(np.sqrt(0.1**2 / 2))
    assert r.rot_mean_deg == pytest.approx(np.degrees(0.1) / 2)


def test_rotation_scale_of_an_under_rotating_estimate():
    # a camera yawing 1 degree a frame about a tilted axis; the estimate turns 0.9 degree a
    # frame about the same axis, placed anywhere (its world frame is its own)
    axis = [0.2, 1.0, 0.1]
    gt = np.tile(np.eye(4), (46, 1, 1))
    est = gt.copy()
    for i in range(46):
        gt[i, :3, :3] = _rot(axis, np.radians(1.0 * i))
        est[i, :3, :3] = _rot([1, 0, 0], 0.3) @ _rot(axis, np.radians(0.9 * i))
        gt[i, :3, 3] = est[i, :3, 3] = [0.01 * i, 0, 0]
    assert rotation_scale(est, gt, delta=15) == pytest.approx(0.9, abs=1e-9)
    assert rotation_scale(gt, gt, delta=1) == pytest.approx(1.0, abs=1e-12)
    # ground truth that is not quite orthonormal (7-Scenes': determinants 0.9998-1.0002) is
    # projected onto rotations first, so it does not read as extra turning
    skewed = gt.copy()
    skewed[:, :3, 0] *= 1.0002
    assert rotation_scale(gt, skewed, delta=15) == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(EvalError, match="param=delta"):
        rotation_scale(est, gt, delta=0)
    with pytest.raises(EvalError, match="does not rotate"):
        rotation_scale(est, np.tile(np.eye(4), (46, 1, 1)), delta=15)


def test_translation_scale_of_an_estimate_that_falls_short():
    # a camera sliding along a curve; the estimate covers 0.9 of every step, in a world frame of
    # its own (turned and moved), so only the distances between camera centres count
    n = 46
    gt = np.tile(np.eye(4), (n, 1, 1))
    s = np.linspace(0.0, 1.0, n)
    gt[:, :3, 3] = np.stack([s, 0.3 * np.sin(3 * s), 0.1 * s], 1)
    est = gt.copy()
    est[:, :3, 3] = 0.9 * gt[:, :3, 3] @ _rot([0.1, 1.0, 0.3], 0.7).T + np.array([2.0, -1.0, 0.5])
    assert translation_scale(est, gt, delta=15) == pytest.approx(0.9, abs=1e-12)
    assert translation_scale(gt, gt, delta=1) == pytest.approx(1.0, abs=1e-12)
    # a pair touching an invalid ground-truth pose is skipped: with frame 15 invalid only (30, 45) is left
    est[30:, :3, 3] = gt[30:, :3, 3] + 5.0  # from frame 30 on the steps are exact: ratio 1 over the pair left
    valid = np.ones(n, bool)
    valid[15] = False
    assert translation_scale(est, gt, delta=15, valid=valid) == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(EvalError, match="param=delta"):
        translation_scale(est, gt, delta=0)
    with pytest.raises(EvalError, match="does not move"):
        translation_scale(est, np.tile(np.eye(4), (n, 1, 1)), delta=15)


def test_rotation_angle_of_a_slightly_skewed_matrix():
    # half a degree about a tilted axis, its first column stretched by 2e-4 as 7-Scenes' poses
    # are: the angle is read at the nearest rotation (the trace alone would read about 1 degree)
    R = _rot([0.3, 1.0, -0.2], np.radians(0.5))
    skewed = R.copy()
    skewed[:, 0] *= 1.0002
    assert rotation_angle_deg(R)[0] == pytest.approx(0.5, abs=1e-9)
    assert rotation_angle_deg(skewed)[0] == pytest.approx(0.5, abs=2e-3)
    naive = np.degrees(np.arccos(np.clip((np.trace(skewed) - 1.0) / 2.0, -1.0, 1.0)))
    assert abs(naive - 0.5) > 0.05
    assert rotation_angle_deg(np.stack([np.eye(3), R])).shape == (2,)


def _write_tum(path, T):
    from gsffkit.trajectory import Trajectory, write_tum

    write_tum(path, Trajectory(np.arange(len(T)) * 0.1, T))


@pytest.mark.parametrize("correct_scale", [False, True])
def test_ate_and_rpe_match_evo(tmp_path, monkeypatch, correct_scale):
    monkeypatch.setenv("HOME", str(tmp_path))  # evo writes ~/.evo/settings.json
    monkeypatch.setenv("MPLBACKEND", "Agg")
    from evo.core import metrics, sync
    from evo.tools import file_interface

    rng = np.random.default_rng(3)
    gt = _traj(50)
    est = _similar(gt, _rot([1, -1, 0.5], 0.4), np.array([0.2, 0.1, -0.3]), 0.7)
    est[:, :3, 3] += rng.normal(scale=0.01, size=(50, 3))
    for i in range(50):
        est[i, :3, :3] = _rot(rng.normal(size=3), 0.01) @ est[i, :3, :3]
    _write_tum(tmp_path / "gt.txt", gt)
    _write_tum(tmp_path / "est.txt", est)
    ref = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.txt"))
    e = file_interface.read_tum_trajectory_file(str(tmp_path / "est.txt"))
    ref, e = sync.associate_trajectories(ref, e, max_diff=0.01)
    for rel, delta in ((metrics.PoseRelation.translation_part, 1), (metrics.PoseRelation.rotation_angle_deg, 1)):
        m = metrics.RPE(rel, delta=delta, delta_unit=metrics.Unit.frames, all_pairs=False)
        m.process_data((ref, e))
        ours = rpe(est, gt, delta=delta)
        want = ours.trans_rmse_m if rel == metrics.PoseRelation.translation_part else ours.rot_rmse_deg
        assert want == pytest.approx(m.get_statistic(metrics.StatisticsType.rmse), rel=1e-6)
    e.align(ref, correct_scale=correct_scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, e))
    ours = ate(est, gt, protocol=AteProtocol(align="sim3" if correct_scale else "se3"))
    assert ours.rmse_m == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-6)
    assert ours.mean_m == pytest.approx(ape.get_statistic(metrics.StatisticsType.mean), rel=1e-6)
