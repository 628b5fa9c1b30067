"""`gsffkit ingest` end to end through click's CliRunner.

Every format is ingested from a tiny layout written into tmp_path (tests/helpers/fixtures.py, the
ROS writers of tests/helpers/ros_bags.py) and the stored frames are compared with the reader's,
every pixel, label, pose, stamp and intrinsic, bit for bit; depth and colour are also checked
against the raw values the fixture wrote. Bad input: one test per failure mode, each asserting
exit code 2, one error line naming the path (and frame/parameter) and an untouched workspace.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import Result

from gsffkit.io.sources import open_source
from gsffkit.io.store import SequenceStore
from gsffkit.workspace import Workspace
from tests.helpers import fixtures as fx
from tests.helpers.cli_runner import invoke, ok, opt_args

SYNTH_OPTS = ("-o", "width=64", "-o", "height=48", "-o", "num_frames=6")
SYNTH_KW = dict(width=64, height=48, num_frames=6)


# ----------------------------------------------------------------------------- helpers


def store_files(folder: Path) -> dict[str, tuple[str, int]]:
    """Every file of a store folder -> (sha256, mtime_ns): identical means untouched."""
    return {p.name: (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
            for p in sorted(folder.iterdir())}


def assert_no_leftovers(ws: Path) -> None:
    """No temp folder/file anywhere under the workspace (atomic writes clean up)."""
    junk = [p for p in ws.rglob("*") if p.name.startswith(".") or p.name.endswith(".tmp")]
    assert not junk, junk


def assert_failed(r: Result, ws: Path, *needles: str, code: int = 2) -> str:
    """Exit ``code``, exactly one ``error: ...`` line on stderr holding every needle, nothing on
    stdout, and a workspace without any sequence folder or temp leftovers (the tests start from
    a fresh workspace, so nothing at all may be left: not even empty folders)."""
    assert r.exit_code == code, f"exit {r.exit_code}\nstdout: {r.stdout}\nstderr: {r.stderr}\n{r.exception!r}"
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    assert r.stdout == ""
    seqs = ws / "sequences"
    assert not seqs.exists() or not any(seqs.rglob("*")), sorted(seqs.rglob("*"))
    assert Workspace(ws).sequences() == []
    assert_no_leftovers(ws)
    assert not ws.exists(), sorted(ws.rglob("*"))
    return lines[0]


def assert_store_matches(folder: Path, source: Any) -> None:
    """The store at ``folder`` holds exactly ``source``'s frames (bit-exact arrays)."""
    with SequenceStore(folder) as st:
        a_info, b_info = source.info, st.info
        assert len(st) == len(source) == b_info.num_frames
        assert b_info.intrinsics == a_info.intrinsics
        assert (b_info.has_pose, b_info.has_labels, b_info.depth_scale, b_info.num_classes) == (
            a_info.has_pose, a_info.has_labels, a_info.depth_scale, a_info.num_classes)
        stored = list(st)  # sequential read; spot-check random access too
        assert st[len(st) - 1].rgb.tobytes() == stored[-1].rgb.tobytes()
    assert len(stored) == len(source)
    for i, b in enumerate(stored):
        a = source[i]
        assert (b.index, b.timestamp, b.source_name, b.pose_valid) == (
            a.index, a.timestamp, a.source_name, a.pose_valid), i
        assert b.intrinsics == a.intrinsics
        for name in ("rgb", "depth"):
            x, y = getattr(a, name), getattr(b, name)
            assert (y.dtype, y.shape) == (x.dtype, x.shape) and y.tobytes() == x.tobytes(), (name, i)
        if a.labels is None:
            assert b.labels is None
        else:
            assert b.labels.dtype == a.labels.dtype and np.array_equal(b.labels, a.labels), i
        if a.cam_to_world is None:
            assert b.cam_to_world is None
        else:
            assert b.cam_to_world.dtype == np.float64 and b.cam_to_world.tobytes() == a.cam_to_world.tobytes()


# ----------------------------------------------------------------------------- formats


def _check_written(w: fx.Written, scale: float, invalid=(), rgb: bool = True, labels: bool = False):
    """Reference check of the stored frames against the raw arrays the fixture wrote."""

    def check(frames: list) -> None:
        assert len(frames) == len(w.depth)
        for i, f in enumerate(frames):
            np.testing.assert_array_equal(f.depth, fx.expected_depth(w.depth[i], scale, invalid))
            if rgb:
                np.testing.assert_array_equal(f.rgb, fx.expected_rgb(w.rgb[i]))
            if labels:
                np.testing.assert_array_equal(f.labels, w.labels[i])
            if w.poses and w.poses[i] is not None:
                np.testing.assert_allclose(f.cam_to_world, w.poses[i], atol=1e-12)
    return check


def _tum(tmp):
    w = fx.write_tum(tmp, n=4)
    return ([str(w.root), *opt_args(w.options)], lambda: open_source(w.root, "tum", **w.options),
            "tum/fr3_office", _check_written(w, 5000.0))


def _replica(tmp):
    w = fx.write_replica(tmp, n=4)  # intrinsics and depth scale from ../cam_params.json
    return [str(w.root)], lambda: open_source(w.root, "replica"), "replica/office0", _check_written(w, 6553.5)


def _replica_semantic(tmp):
    w = fx.write_replica_semantic(tmp, layout="sni", n=3)
    return ([str(w.root), *opt_args(w.options)], lambda: open_source(w.root, "replica-semantic", **w.options),
            "replica-semantic/room0", _check_written(w, 1000.0, labels=True))


def _scannet(tmp):
    w = fx.write_scannet(tmp, n=3)  # 32x24 colour resized to the 16x12 depth: rgb via the reader only
    return ([str(w.root), *opt_args(w.options)], lambda: open_source(w.root, "scannet", **w.options),
            "scannet/scene0000_00", _check_written(w, 1000.0, rgb=False))


def _sevenscenes(tmp):
    w = fx.write_7scenes(tmp, n=3)
    return ([str(w.root), *opt_args(w.options)], lambda: open_source(w.root, "7scenes", **w.options),
            "7scenes/redkitchen", _check_written(w, 1000.0, invalid=(65535,)))


def _folder(tmp):
    w = fx.write_folder(tmp, n=3, intrinsics=None)  # intrinsics only from the flags
    flags = ["--format", "folder", "--fx", "20", "--fy", "21", "--cx", "7.5", "--cy", "5.5", "--depth-scale", "1000"]
    kw = dict(fx=20.0, fy=21.0, cx=7.5, cy=5.5, depth_scale=1000.0)
    return ([str(w.root), *flags], lambda: open_source(w.root, "folder", **kw), "folder/capture",
            _check_written(w, 1000.0))


def _synthetic(tmp):
    from gsffkit.io.synthetic import DEPTH_SCALE, open_synthetic

    def check(frames):  # quantised to 1/255 and 1/5000 m by construction
        assert len(frames) == 6
        for f in frames:
            q = f.depth.astype(np.float64) * DEPTH_SCALE
            np.testing.assert_allclose(q, np.rint(q), atol=1e-3)
            c = f.rgb.astype(np.float64) * 255
            np.testing.assert_allclose(c, np.rint(c), atol=1e-4)
            assert f.labels.shape == (48, 64) and 0 <= f.labels.min() and f.labels.max() < 16
            R = f.cam_to_world[:3, :3]
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    return ["synthetic/room", *SYNTH_OPTS], lambda: open_synthetic("room", **SYNTH_KW), "synthetic/room", check


def _ros_writer():
    pytest.importorskip("rosbags")
    from tests.helpers import ros_bags

    return ros_bags


def _ros_check(mm_or_metres, depth16: bool):
    def check(frames):
        for i, f in enumerate(frames):
            want = (mm_or_metres[i].astype(np.float32) / np.float32(1000.0) if depth16
                    else np.nan_to_num(mm_or_metres[i], nan=0.0))
            assert f.depth.tobytes() == want.tobytes()
    return check


def _rosbag1(tmp):  # regression: the store used to be named after the file with its suffix (x.bag)
    tr = _ros_writer()
    tmp.mkdir(parents=True, exist_ok=True)
    p = tmp / "rgbd_dataset_freiburg1_xyz.bag"
    rgb, mm, metres, poses, cam_poses, ts = tr.write_bag(p, ros2=False, depth16=True)
    return [str(p)], lambda: open_source(p), "ros/rgbd_dataset_freiburg1_xyz", _ros_check(mm, True)


def _ros2(tmp):
    tr = _ros_writer()
    tmp.mkdir(parents=True, exist_ok=True)
    p = tmp / "rec2"
    rgb, mm, metres, poses, cam_poses, ts = tr.write_bag(p, ros2=True, bgr=True)
    return [str(p)], lambda: open_source(p), "ros/rec2", _ros_check(metres, False)


# format -> make(tmp): (ingest args, reader factory, expected dataset/name, reference check of the store)
FORMATS = {"tum": _tum, "replica": _replica, "replica-semantic": _replica_semantic, "scannet": _scannet,
           "7scenes": _sevenscenes, "folder": _folder, "synthetic": _synthetic, "rosbag1": _rosbag1,
           "ros2": _ros2}


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_every_format_ingests_exactly(tmp_path, fmt):
    args, open_reader, key, reference = FORMATS[fmt](tmp_path / "data")
    ws = tmp_path / "ws"
    r = ok(invoke(ws, tmp_path / "data", "ingest", *args))
    dataset, name = key.split("/")
    folder = ws / "sequences" / dataset / name
    assert r.stdout.startswith(f"{key}: ") and str(folder) in r.stdout
    assert (folder / "manifest.json").is_file() and (folder / "sequence.mcap").is_file()
    assert [s.key for s in Workspace(ws).sequences()] == [key]
    assert Workspace(ws).resolve_sequence().key == key  # remembered as the default
    assert_no_leftovers(ws)
    src = open_reader()
    try:
        n = len(src)
        assert f": {n} frames {src.info.intrinsics.width}x{src.info.intrinsics.height}" in r.stdout
        assert_store_matches(folder, src)
    finally:
        getattr(src, "close", lambda: None)()
    with SequenceStore(folder) as st:
        reference(list(st))


def test_progress_output_without_quiet(tmp_path):
    """Without -q the rich progress bar goes to stderr and the summary line to stdout."""
    w = fx.write_tum(tmp_path / "data", n=3)
    r = ok(invoke(tmp_path / "ws", tmp_path / "data", "ingest", str(w.root), *opt_args(w.options), quiet=False))
    assert "ingest" in r.stderr and "3/3" in r.stderr
    assert r.stdout.count("\n") == 1 and r.stdout.startswith("tum/fr3_office: 3 frames 16x12 +pose")


def test_name_option_names_the_store(tmp_path):
    w = fx.write_7scenes(tmp_path / "data", n=2)
    ok(invoke(tmp_path / "ws", tmp_path / "data", "ingest", str(w.root), "--name", "kitchen_a", *opt_args(w.options)))
    assert [s.key for s in Workspace(tmp_path / "ws").sequences()] == ["7scenes/kitchen_a"]


# ----------------------------------------------------------------------------- name resolution


@pytest.mark.parametrize("spec, folder, key", [
    ("tum/fr1_desk", "rgbd_dataset_freiburg1_desk", "tum/fr1_desk"),
    ("tum/rgbd_dataset_freiburg1_desk", "rgbd_dataset_freiburg1_desk", "tum/fr1_desk"),
    ("tum-rgbd/fr1_desk", "rgbd_dataset_freiburg1_desk", "tum/fr1_desk"),
    ("tum/fr3_office", "rgbd_dataset_freiburg3_long_office_household", "tum/fr3_long_office_household"),
])
def test_tum_names_resolve_through_the_data_root(tmp_path, spec, folder, key):
    root = tmp_path / "data"
    w = fx.write_tum(root / "tum", n=3, name=folder)
    ws = tmp_path / "ws"
    ok(invoke(ws, root, "ingest", spec, *opt_args(w.options)))
    (ref,) = Workspace(ws).sequences()
    assert ref.key == key
    assert_store_matches(ref.path, open_source(w.root, "tum", **w.options))


@pytest.mark.parametrize("spec, key", [
    ("7scenes/redkitchen", "7scenes/redkitchen"),
    ("7-scenes/redkitchen", "7scenes/redkitchen"),
    ("7scenes/redkitchen/seq-02", "7scenes/redkitchen_seq-02"),
])
def test_7scenes_names_resolve_through_the_data_root(tmp_path, spec, key):
    root = tmp_path / "data"
    w = fx.write_7scenes(root / "7scenes", n=2, seqs=("seq-01", "seq-02"))
    ws = tmp_path / "ws"
    ok(invoke(ws, root, "ingest", spec, *opt_args(w.options), *([] if "seq-" in spec else ["-o", "seq=1"])))
    (ref,) = Workspace(ws).sequences()
    assert ref.key == key
    want = w.root / "seq-02" if "seq-02" in spec else w.root
    opts = dict(w.options) if "seq-" in spec else dict(w.options, seq="1")
    assert_store_matches(ref.path, open_source(want, "7scenes", **opts))


def test_explicit_path_and_replica_folder_spelling(tmp_path):
    """An explicit path needs no data root; 'replica/office0' finds <root>/Replica/office0."""
    w = fx.write_replica(tmp_path / "data", n=2)
    ws = tmp_path / "ws"
    ok(invoke(ws, tmp_path / "elsewhere", "ingest", str(w.root)))
    ok(invoke(ws, tmp_path / "data", "ingest", "replica/office0", "--name", "again"))
    keys = [s.key for s in Workspace(ws).sequences()]
    assert keys == ["replica/again", "replica/office0"]
    src = open_source(w.root, "replica")
    for ref in Workspace(ws).sequences():
        assert_store_matches(ref.path, src)


def _link_frames(src: Path, dst: Path, n: int) -> None:
    """A data root holding symlinks to the first ``n`` real frames (nothing copied)."""
    dst.mkdir(parents=True)
    for p in sorted(src.iterdir()):
        m = re.match(r"frame-(\d+)\.", p.name)
        if (m and int(m.group(1)) < n) or p.name == "camera-intrinsics.txt":
            (dst / p.name).symlink_to(p)


@pytest.mark.realdata
def test_real_7scenes_redkitchen_first_frames(tmp_path, shared_data):
    """Real Kinect JPEG/PNG data through the name resolution, checked against cv2 and the txt files."""
    real = shared_data / "7scenes" / "redkitchen"
    if not real.is_dir():
        pytest.skip(f"{real} not present")
    n = 4
    root = tmp_path / "data"
    _link_frames(real, root / "7scenes" / "redkitchen", n)
    ws = tmp_path / "ws"
    r = ok(invoke(ws, root, "ingest", "7scenes/redkitchen"))
    assert r.stdout.startswith(f"7scenes/redkitchen: {n} frames 640x480 +pose")
    folder = ws / "sequences" / "7scenes" / "redkitchen"
    assert_store_matches(folder, open_source(root / "7scenes" / "redkitchen", "7scenes"))
    with SequenceStore(folder) as st:
        K = np.loadtxt(real / "camera-intrinsics.txt")
        intr = st.info.intrinsics
        assert (intr.fx, intr.fy, intr.cx, intr.cy) == (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        assert (intr.width, intr.height) == (640, 480)
        enc = st.manifest["topics"]["/camera/color"]["encodings"]  # JPEG kept only if the reader offers it
        assert set(enc) <= {"jpeg", "rgb8"} and sum(enc.values()) == n
        import cv2

        for i in range(n):
            f = st[i]
            raw = cv2.imread(str(real / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
            np.testing.assert_array_equal(f.depth, fx.expected_depth(raw, 1000.0, (65535,)))
            bgr = cv2.imread(str(real / f"frame-{i:06d}.color.jpg"))
            np.testing.assert_array_equal(f.rgb, fx.expected_rgb(bgr[:, :, ::-1]))
            np.testing.assert_allclose(f.cam_to_world, np.loadtxt(real / f"frame-{i:06d}.pose.txt"), atol=1e-6)
    # the full 300-frame scene resolves by name too (reader only: ingesting it takes ~1 min)
    full = open_source(real, "7scenes")
    assert len(full) == len(list(real.glob("frame-*.color.jpg")))
    assert full[n - 1].rgb.tobytes() == open_source(root / "7scenes" / "redkitchen", "7scenes")[n - 1].rgb.tobytes()


@pytest.mark.realdata
def test_real_replica_office0(tmp_path, shared_data):
    if not (shared_data / "replica" / "office0").is_dir():
        pytest.skip("replica/office0 not present")
    ws = tmp_path / "ws"
    r = ok(invoke(ws, shared_data, "ingest", "replica/office0"))
    assert r.stdout.startswith("replica/office0: ") and " 1200x680 +pose" in r.stdout
    assert_store_matches(ws / "sequences" / "replica" / "office0", open_source(shared_data / "replica" / "office0"))


# ----------------------------------------------------------------------------- bad input


def test_missing_folder(tmp_path):
    ws, missing = tmp_path / "ws", tmp_path / "nowhere" / "scene"
    assert_failed(invoke(ws, tmp_path, "ingest", str(missing)), ws, str(missing), "param=spec")


def test_unknown_dataset_name_says_where_it_looked(tmp_path):
    ws, root = tmp_path / "ws", tmp_path / "data"
    line = assert_failed(invoke(ws, root, "ingest", "tum/fr1_nothing"), ws, "tum/fr1_nothing",
                         str(root / "tum" / "rgbd_dataset_freiburg1_nothing"), "--data-root")
    assert f"path={root}" in line


def test_unknown_format(tmp_path):
    w, ws = fx.write_tum(tmp_path / "data", n=2), tmp_path / "ws"
    assert_failed(invoke(ws, tmp_path, "ingest", str(w.root), "--format", "tumm", *opt_args(w.options)), ws,
                  "unknown format 'tumm'", "7scenes, folder", str(w.root), "param=fmt")


def test_ambiguous_format(tmp_path):
    w, ws = fx.write_tum(tmp_path / "data", n=2), tmp_path / "ws"
    (w.root / "results").mkdir()  # ... and a Replica layout in the same folder
    (w.root / "results" / "frame000000.jpg").write_bytes(b"x")
    (w.root / "traj.txt").write_text("")
    assert_failed(invoke(ws, tmp_path, "ingest", str(w.root), *opt_args(w.options)), ws,
                  "ambiguous", "replica, tum", str(w.root), "param=fmt")
    # the way out the message suggests (regression: --format used to fail the same way on an explicit path)
    ok(invoke(ws, tmp_path, "ingest", str(w.root), "--format", "tum", *opt_args(w.options)))
    (ref,) = Workspace(ws).sequences()
    assert ref.key == "tum/fr3_office"
    assert_store_matches(ref.path, open_source(w.root, "tum", **w.options))


def test_unreadable_image(tmp_path):
    w, ws = fx.write_tum(tmp_path / "data", n=4), tmp_path / "ws"
    w.color_files[2].write_bytes(b"this is not a PNG")
    assert_failed(invoke(ws, tmp_path, "ingest", str(w.root), *opt_args(w.options)), ws,
                  "cannot decode", str(w.color_files[2]), "frame=2", "param=rgb")


def test_truncated_image(tmp_path):
    w, ws = fx.write_tum(tmp_path / "data", n=4), tmp_path / "ws"
    fx.truncate(w.depth_files[2])
    assert_failed(invoke(ws, tmp_path, "ingest", str(w.root), *opt_args(w.options)), ws,
                  "truncated", str(w.depth_files[2]), "frame=2", "param=depth")


def test_colour_depth_size_mismatch(tmp_path):
    w, ws = fx.write_folder(tmp_path / "data", n=3), tmp_path / "ws"  # size from the first colour image
    fx.write_gray(w.depth_files[1], np.full((10, 14), 1000, np.uint16))
    assert_failed(invoke(ws, tmp_path, "ingest", str(w.root)), ws,
                  "14x10", "16x12", str(w.depth_files[1]), "frame=1", "param=depth")


def test_count_mismatch(tmp_path):
    w, ws = fx.write_replica(tmp_path / "data", n=4, traj_lines=3), tmp_path / "ws"
    assert_failed(invoke(ws, tmp_path, "ingest", str(w.root)), ws,
                  "3 poses", "4", str(w.root / "traj.txt"), "param=traj.txt")


def test_no_timestamp_association(tmp_path):
    w, ws = fx.write_tum(tmp_path / "data", n=3, depth_shift=5.0), tmp_path / "ws"  # depth 5 s late
    assert_failed(invoke(ws, tmp_path, "ingest", str(w.root), *opt_args(w.options)), ws,
                  "'rgb'", "'depth'", "max_dt=0.08", str(w.root), "param=max_dt")


def test_non_rigid_pose(tmp_path):
    w, ws = fx.write_7scenes(tmp_path / "data", n=3), tmp_path / "ws"
    T = w.poses[1].copy()
    T[:3, :3] *= 1.1  # scaled rotation
    pose = w.root / "seq-01" / "frame-000001.pose.txt"
    fx.write_matrix(pose, T)
    assert_failed(invoke(ws, tmp_path, "ingest", str(w.root), *opt_args(w.options)), ws,
                  "not rigid", str(pose), "frame=1", "param=pose")


def test_nan_pose(tmp_path):
    w, ws = fx.write_7scenes(tmp_path / "data", n=3), tmp_path / "ws"
    T = w.poses[2].copy()
    T[0, 3] = np.nan
    pose = w.root / "seq-01" / "frame-000002.pose.txt"
    fx.write_matrix(pose, T)
    assert_failed(invoke(ws, tmp_path, "ingest", str(w.root), *opt_args(w.options)), ws,
                  "NaN", str(pose), "frame=2", "param=pose")


def test_store_exists_needs_overwrite(tmp_path):
    root, ws = tmp_path / "data", tmp_path / "ws"
    w = fx.write_tum(root, n=3, seed=0)
    ok(invoke(ws, root, "ingest", str(w.root), *opt_args(w.options)))
    folder = ws / "sequences" / "tum" / "fr3_office"
    before = store_files(folder)
    import shutil

    shutil.rmtree(w.root)
    w = fx.write_tum(root, n=4, seed=7)  # the same folder, new content
    r = invoke(ws, root, "ingest", str(w.root), *opt_args(w.options))
    assert r.exit_code == 2 and r.stdout == ""
    (line,) = r.stderr.splitlines()
    assert line.startswith("error: ") and "already exists" in line and "--overwrite" in line and str(folder) in line
    assert store_files(folder) == before  # byte for byte, not even touched
    assert_no_leftovers(ws)
    r = ok(invoke(ws, root, "ingest", str(w.root), "--overwrite", *opt_args(w.options)))
    assert r.stdout.startswith("tum/fr3_office: 4 frames")
    assert store_files(folder) != before
    assert_store_matches(folder, open_source(w.root, "tum", **w.options))
    assert [s.key for s in Workspace(ws).sequences()] == ["tum/fr3_office"]
    assert_no_leftovers(ws)


def test_ctrl_c_halfway_keeps_nothing_half_written(tmp_path, monkeypatch):
    from gsffkit.io.base import SequenceReader

    root, ws = tmp_path / "data", tmp_path / "ws"
    w = fx.write_tum(root, n=5)
    real_load = SequenceReader._load
    asked: list[int] = []

    def load(self, i):
        asked.append(i)
        if i == 2 and interrupt[0]:
            raise KeyboardInterrupt
        return real_load(self, i)

    monkeypatch.setattr(SequenceReader, "_load", load)
    interrupt = [True]
    r = invoke(ws, root, "ingest", str(w.root), *opt_args(w.options))
    assert asked == [0, 1, 2]  # frames 0 and 1 were written before the interrupt
    assert r.exit_code == 130 and r.stdout == ""
    assert r.stderr.splitlines() == ["interrupted; nothing half-written was kept"]
    assert not ws.exists(), sorted(ws.rglob("*"))  # no partial store, no temp folder, no empty folders

    interrupt[0] = False  # a good store first, then an interrupted --overwrite
    ok(invoke(ws, root, "ingest", str(w.root), *opt_args(w.options)))
    folder = ws / "sequences" / "tum" / "fr3_office"
    before = store_files(folder)
    interrupt[0] = True
    asked.clear()
    r = invoke(ws, root, "ingest", str(w.root), "--overwrite", *opt_args(w.options))
    assert r.exit_code == 130 and asked == [0, 1, 2]
    assert store_files(folder) == before
    assert [s.key for s in Workspace(ws).sequences()] == ["tum/fr3_office"]
    assert_no_leftovers(ws)
    monkeypatch.undo()
    assert_store_matches(folder, open_source(w.root, "tum", **w.options))


def test_bad_option_syntax(tmp_path):
    w, ws = fx.write_tum(tmp_path / "data", n=2), tmp_path / "ws"
    assert_failed(invoke(ws, tmp_path, "ingest", str(w.root), "-o", "depth_scale:5000"), ws,
                  "'depth_scale:5000'", "key=value", "param=--option")


def test_unknown_reader_option_suggests_the_right_one(tmp_path):
    w, ws = fx.write_tum(tmp_path / "data", n=2), tmp_path / "ws"
    assert_failed(invoke(ws, tmp_path, "ingest", str(w.root), *opt_args(w.options), "-o", "depth_scael=5000"), ws,
                  "'depth_scael'", "did you mean 'depth_scale'", str(w.root), "param=options")


def test_unknown_synthetic_option_suggests_the_right_one(tmp_path):
    ws = tmp_path / "ws"
    assert_failed(invoke(ws, tmp_path, "ingest", "synthetic/room", "-o", "widht=64"), ws,
                  "'widht'", "did you mean 'width'")


# ----------------------------------------------------------------------------- store encoding


def test_set_store_color_png_round_trips_exactly(tmp_path):
    w, ws = fx.write_tum(tmp_path / "data", n=3), tmp_path / "ws"
    ok(invoke(ws, tmp_path, "ingest", str(w.root), "--set", "store.color=png", "--set", "store.zstd_level=3",
              *opt_args(w.options)))
    folder = ws / "sequences" / "tum" / "fr3_office"
    with SequenceStore(folder) as st:
        assert st.manifest["topics"]["/camera/color"]["encodings"] == {"png": 3}
        assert st.manifest["store_config"]["zstd_level"] == 3
    assert_store_matches(folder, open_source(w.root, "tum", **w.options))


def test_set_unknown_store_key(tmp_path):
    w, ws = fx.write_tum(tmp_path / "data", n=2), tmp_path / "ws"
    assert_failed(invoke(ws, tmp_path, "ingest", str(w.root), "--set", "store.colour=raw", *opt_args(w.options)), ws,
                  "'colour'", "did you mean 'color'", "param=--set")
    assert_failed(invoke(ws, tmp_path, "ingest", str(w.root), "--set", "mapping.iterations=3", *opt_args(w.options)),
                  ws, "store.<key>=value", "'mapping.iterations=3'", "param=--set")


# ----------------------------------------------------------------------------- the README table


README = Path(__file__).resolve().parents[2] / "README.md"


def _readme_rows() -> list[tuple[str, str, str]]:
    """(dataset, command, what-is-read) of the table in README's 'Your data' section."""
    text = README.read_text()
    section = text[text.index("## Your data"):]
    section = section[: section.index("\n## ", 5)] if "\n## " in section[5:] else section
    rows = []
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")] if line.startswith("| ") else []
        if len(cells) == 3 and cells[1].startswith("`gsffkit ingest"):
            rows.append((cells[0], cells[1].strip("`"), cells[2]))
    return rows


def _row_format(command: str) -> str:
    args = command.split()[2:]
    if "--format" in args:
        return args[args.index("--format") + 1]
    if args[0].endswith(".bag"):
        return "rosbag1"
    return args[0].split("/")[0]


def _options_class(fmt: str):
    from gsffkit.io import folder, replica, replica_semantic, scannet, sevenscenes, tum
    from gsffkit.io.synthetic import SyntheticConfig

    classes = {"tum": tum.TumOptions, "replica": replica.ReplicaOptions,
               "replica-semantic": replica_semantic.ReplicaSemanticOptions, "scannet": scannet.ScanNetOptions,
               "7scenes": sevenscenes.SevenScenesOptions, "folder": folder.FolderOptions,
               "synthetic": SyntheticConfig}
    if fmt in ("rosbag1", "ros2"):
        from gsffkit.io.ros import RosOptions

        return RosOptions
    return classes[fmt]


def test_readme_table_names_real_formats_flags_and_options():
    import dataclasses

    from gsffkit.cli.ingest import ingest
    from gsffkit.io.sources import known_formats

    rows = _readme_rows()
    assert len(rows) == 8, rows
    flags = {o for p in ingest.params for o in p.opts}
    seen = set()
    for dataset, command, what in rows:
        fmt = _row_format(command)
        assert fmt in known_formats(), (dataset, fmt)
        seen.add(fmt)
        for flag in re.findall(r"(?<![\w-])(--[a-z][\w-]*)", command):
            assert flag in flags, (dataset, flag)
        fields = {f.name for f in dataclasses.fields(_options_class(fmt))}
        keys = re.findall(r"-o ([a-z_]+)=", command + " " + what)
        assert keys, f"README row '{dataset}' shows no -o option"
        for key in keys:
            assert key in fields, f"README row '{dataset}': -o {key} is not a {fmt} reader option"
    assert seen == {"tum", "replica", "replica-semantic", "scannet", "7scenes", "rosbag1", "folder", "synthetic"}


def _write_plain_640(root: Path, n: int = 2) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """rgb/ + depth/ PNGs at 640x480 (smooth images, cheap to encode) for the README's own-camera row."""
    y, x = np.mgrid[0:480, 0:640]
    rgbs, depths = [], []
    for i in range(n):
        rgb = np.stack([(x + 7 * i) % 256, y % 256, (x + y) % 256], -1).astype(np.uint8)
        dep = (500 + x * 3 + y * 5 + i).astype(np.uint16)
        fx.write_rgb(root / "rgb" / f"{i:04d}.png", rgb)
        fx.write_gray(root / "depth" / f"{i:04d}.png", dep)
        rgbs.append(rgb)
        depths.append(dep)
    return rgbs, depths


def test_readme_commands_work_on_fixtures(tmp_path, monkeypatch):
    """Each README row's command, verbatim, on a fixture under the default folder names; the
    tiny fixtures add only their image-size options (`-o width=16 ...`)."""
    root = tmp_path / "data"
    tum = fx.write_tum(root / "tum", n=3, name="rgbd_dataset_freiburg1_desk")
    rep = fx.write_replica(root, n=2, scene="room0")  # <root>/Replica/room0 + cam_params.json
    sem = fx.write_replica_semantic(tmp_path / "elsewhere", n=2)
    sc = fx.write_scannet(root / "scannet", n=2)  # <root>/scannet/scans/scene0000_00
    sev = fx.write_7scenes(root / "7scenes", n=2)
    own = tmp_path / "own"
    rgbs, depths = _write_plain_640(own)
    extra = {"tum": (tum, opt_args(tum.options)), "replica": (rep, []),
             "replica-semantic": (sem, opt_args(sem.options)), "scannet": (sc, opt_args(sc.options)),
             "7scenes": (sev, opt_args(sev.options)), "folder": (None, []), "synthetic": (None, list(SYNTH_OPTS))}
    paths = {"path/to/room0": str(sem.root), "path/to/folder": str(own)}
    ros = "rosbag1" in {_row_format(c) for _, c, _ in _readme_rows()}
    if ros:
        tr = _ros_writer()
        tr.write_bag(tmp_path / "rgbd.bag", ros2=False, depth16=True)
        extra["rosbag1"] = (None, [])
    monkeypatch.chdir(tmp_path)  # `gsffkit ingest rgbd.bag` is relative
    ws = tmp_path / "ws"
    for dataset, command, _ in _readme_rows():
        args = [paths.get(a, a) for a in command.split()[2:]]
        fmt = _row_format(command)
        r = invoke(ws, root, "ingest", *args, *extra[fmt][1])
        assert r.exit_code == 0, (dataset, command, r.stderr)
        key = r.stdout.split(":")[0]
        folder = ws / "sequences" / key
        with SequenceStore(folder) as st:
            assert len(st) > 0 and st.info.dataset == key.split("/")[0]
    keys = sorted(s.key for s in Workspace(ws).sequences())
    assert keys == sorted(["tum/fr1_desk", "replica/room0", "replica-semantic/room0", "scannet/scene0000_00",
                           "7scenes/redkitchen", "folder/own", "synthetic/room"] + (["ros/rgbd"] if ros else []))
    with SequenceStore(ws / "sequences" / "folder" / "own") as st:  # the flags became the intrinsics
        intr = st.info.intrinsics
        assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height) == (525, 525, 319.5, 239.5, 640, 480)
        for i, f in enumerate(st):
            np.testing.assert_array_equal(f.rgb, fx.expected_rgb(rgbs[i]))
            np.testing.assert_array_equal(f.depth, fx.expected_depth(depths[i], 1000.0))


@pytest.mark.parametrize("bad", ["a/b", ".hidden"])
def test_store_name_must_be_one_visible_folder(tmp_path, bad):
    """Regression: --name a/b wrote sequences/7scenes/a/b, which `info` and `check` never list."""
    w, ws = fx.write_7scenes(tmp_path / "data", n=2), tmp_path / "ws"
    assert_failed(invoke(ws, tmp_path, "ingest", str(w.root), "--name", bad, *opt_args(w.options)), ws,
                  f"'{bad}'", "param=--name")
