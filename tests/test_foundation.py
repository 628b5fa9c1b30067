"""Leaf modules: geometry, lie, trajectory I/O, config overrides, atomic writes, workspace."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from gsffkit import geometry
from gsffkit.atomic import atomic_dir, atomic_write_text
from gsffkit.config import apply_overrides, from_dict, to_dict
from gsffkit.engine import lie
from gsffkit.errors import ConfigError, DatasetError, GsffError, WorkspaceError
from gsffkit.structures import DroppedFrame, Intrinsics, SequenceInfo
from gsffkit.trajectory import Trajectory, check_pose, read_tum, write_tum
from gsffkit.workspace import Workspace


def _random_pose(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return geometry.pose_from_tq(rng.normal(size=3), q / np.linalg.norm(q))


def test_quaternion_matrix_round_trip_and_hand_value():
    # 90 degrees about z: wxyz = (cos45, 0, 0, sin45) maps x -> y.
    R = geometry.quat_to_matrix(np.array([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    np.testing.assert_allclose(geometry.matrix_to_quat(geometry.quat_to_matrix(q)), q, atol=1e-12)
    np.testing.assert_array_equal(geometry.xyzw_to_wxyz([1, 2, 3, 4]), [4, 1, 2, 3])
    np.testing.assert_array_equal(geometry.wxyz_to_xyzw([4, 1, 2, 3]), [1, 2, 3, 4])


def test_invert_and_rigidity():
    rng = np.random.default_rng(2)
    T = _random_pose(rng)
    np.testing.assert_allclose(geometry.invert_se3(T) @ T, np.eye(4), atol=1e-12)
    assert geometry.rigidity_error(T) < 1e-12
    bad = T.copy()
    bad[:3, :3] *= 1.1
    assert geometry.rigidity_error(bad) > 0.1
    bad[0, 0] = np.nan
    assert geometry.rigidity_error(bad) == float("inf")
    with pytest.raises(DatasetError, match="frame=3"):
        check_pose(bad, "x.txt", 3)


def test_se3_exp_log_inverse_and_small_angle():
    xi = torch.tensor([[0.1, -0.2, 0.3, 0.4, -0.5, 0.6], [1e-3, 2e-3, 0, 1e-9, 0, 0]], dtype=torch.float64)
    T = lie.se3_exp(xi)
    torch.testing.assert_close(lie.se3_log(T), xi, atol=1e-9, rtol=0)
    # Rotation part equals Rodrigues by hand for rotation about z by 0.3.
    Rz = lie.so3_exp(torch.tensor([0, 0, 0.3], dtype=torch.float64))
    c, s = math.cos(0.3), math.sin(0.3)
    torch.testing.assert_close(Rz, torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1.0]], dtype=torch.float64))
    torch.testing.assert_close(lie.invert_se3(T) @ T, torch.eye(4, dtype=torch.float64).expand(2, 4, 4))


def test_se3_exp_gradient_at_zero_matches_generators():
    # d/dxi (exp(xi) p) at 0 = [I, -p^x] (the Jacobian of paper eq. 4).
    p = torch.tensor([0.3, -0.7, 2.0], dtype=torch.float64)
    J = torch.autograd.functional.jacobian(lambda x: (lie.se3_exp(x) @ torch.cat([p, p.new_ones(1)]))[:3],
                                           torch.zeros(6, dtype=torch.float64))
    expected = torch.cat([torch.eye(3, dtype=torch.float64), -lie.skew(p)], dim=1)
    torch.testing.assert_close(J, expected)


def test_tum_trajectory_round_trip_exact(tmp_path):
    rng = np.random.default_rng(3)
    T = np.stack([_random_pose(rng) for _ in range(7)])
    ts = np.arange(7) * 0.0333 + 1305031102.175304
    write_tum(tmp_path / "t.txt", Trajectory(ts, T))
    back = read_tum(tmp_path / "t.txt")
    np.testing.assert_allclose(back.cam_to_world, T, atol=1e-12)
    np.testing.assert_allclose(back.timestamps, ts, atol=1e-6)


@pytest.mark.parametrize("line,match", [
    ("1 2 3", "expected 8 values"),
    ("1 0 0 0 0 0 0 nan", "NaN"),
    ("1 0 0 0 0 0 0 2", "quaternion norm"),
    ("1 0 0 0 a 0 0 1", "non-numeric"),
])
def test_tum_trajectory_bad_lines(tmp_path, line, match):
    p = tmp_path / "bad.txt"
    p.write_text("# header\n" + line + "\n")
    with pytest.raises(DatasetError, match=match):
        read_tum(p)


@dataclasses.dataclass(frozen=True)
class _Inner:
    iters: int = 10
    """iterations"""
    lr: float = 0.1
    mode: str = "a"
    flag: bool = False
    dims: tuple[int, ...] = (1, 2)
    opt: float | None = None


@dataclasses.dataclass(frozen=True)
class _Outer:
    inner: _Inner = dataclasses.field(default_factory=_Inner)
    name: str = "x"


def test_config_overrides_and_round_trip():
    cfg = apply_overrides(_Outer(), ["inner.iters=3", "inner.lr=1e-3", "inner.flag=true",
                                     "inner.dims=[4,5]", "inner.opt=0.5", "name=run"])
    assert cfg == _Outer(_Inner(3, 1e-3, "a", True, (4, 5), 0.5), "run")
    assert from_dict(_Outer, to_dict(cfg)) == cfg


@pytest.mark.parametrize("override,match", [
    ("inner.iter=3", "did you mean 'iters'"),
    ("inner.iters=abc", "not a valid int"),
    ("inner.iters=2.5", "not a valid int"),
    ("inner.flag=maybe", "not a boolean"),
    ("name.x=1", "has no sub-keys"),
    ("noequals", "key=value"),
])
def test_config_override_errors(override, match):
    with pytest.raises(ConfigError, match=match):
        apply_overrides(_Outer(), [override])


def test_sequence_info_round_trip():
    info = SequenceInfo("tum", "fr1_desk", 3, Intrinsics(1, 2, 3, 4, 5, 6, (0.1, 0.2)), True, False, 5000.0,
                        dropped=(DroppedFrame(2, "a.png", "no depth"),), class_names=("void", "wall"))
    assert SequenceInfo.from_dict(info.to_dict()) == info


def test_intrinsics_resize_and_crop():
    K = Intrinsics(500, 400, 320, 240, 640, 480)
    half = K.resized(320, 240)
    assert (half.fx, half.fy, half.cx, half.cy, half.width, half.height) == (250, 200, 160, 120, 320, 240)
    c = K.cropped(8)
    assert (c.cx, c.cy, c.width, c.height) == (312, 232, 624, 464)


def test_atomic_dir_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "store"
    with atomic_dir(target) as tmp:
        (tmp / "a").write_text("1")
    assert (target / "a").read_text() == "1"
    with pytest.raises(GsffError, match="already exists"):
        with atomic_dir(target):
            pass
    with pytest.raises(KeyboardInterrupt):
        with atomic_dir(target, overwrite=True) as tmp:
            (tmp / "a").write_text("2")
            raise KeyboardInterrupt
    assert (target / "a").read_text() == "1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]
    atomic_write_text(tmp_path / "f.txt", "hi")
    assert (tmp_path / "f.txt").read_text() == "hi"


def test_workspace_resolution(tmp_path):
    ws = Workspace(tmp_path)
    with pytest.raises(WorkspaceError, match="gsffkit ingest"):
        ws.resolve_sequence()
    for ds, name in [("tum", "fr1_desk"), ("replica", "room0")]:
        d = ws.sequence_dir(ds, name)
        d.mkdir(parents=True)
        (d / "manifest.json").write_text("{}")
    with pytest.raises(WorkspaceError, match="several sequences"):
        ws.resolve_sequence()
    assert ws.resolve_sequence("room0").key == "replica/room0"
    ws.remember_sequence(ws.resolve_sequence("tum/fr1_desk"))
    assert ws.resolve_sequence().key == "tum/fr1_desk"
    with pytest.raises(WorkspaceError, match="have: replica/room0, tum/fr1_desk"):
        ws.resolve_sequence("scannet/x")
