"""ingest: bad options, damaged images and what is in the way give one line, exit 2, and leave
the workspace as it was (including the store an --overwrite would have replaced)."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from tests.helpers import fixtures as fx
from tests.helpers.cli_runner import invoke

from ._snapshot import assert_unchanged, one_line_error, snapshot


@pytest.fixture
def capture(tmp_path):
    """A 64x48 own-camera folder (rgb/*.png, depth/*.png, intrinsics.json, pose/*.txt), 3 frames."""
    return fx.write_folder(tmp_path / "data", n=3, w=64, h=48)


def _ingest(ws, *args):
    return invoke(ws, ws.parent / "no-data", "ingest", *args)


def _jpeg_capture(w):
    """The capture with smooth JPEG colour (what a camera writes) instead of random PNGs."""
    y, x = np.mgrid[0:48, 0:64]
    for i, png in enumerate(w.color_files):
        img = np.dstack([x * 4, y * 5, (x + y) * 2 + 10 * i]).astype(np.uint8)
        cv2.imwrite(str(png.with_suffix(".jpg")), img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        png.unlink()
    return [p.with_suffix(".jpg") for p in w.color_files]


def _corrupt_scan(path, n=64, seed=1):
    """Flip ``n`` bytes of the JPEG's entropy-coded data (never creating a marker), the damage
    libjpeg only warns about."""
    b = bytearray(path.read_bytes())
    sos = b.index(b"\xff\xda")
    start = sos + 2 + int.from_bytes(b[sos + 2:sos + 4], "big")
    g = np.random.default_rng(seed)
    for p in g.choice(np.arange(start, len(b) - 2), size=min(n, len(b) - 2 - start), replace=False):
        v = b[p] ^ int(g.integers(1, 128))
        if b[p] != 0xFF and v != 0xFF and b[p - 1] != 0xFF:
            b[p] = v
    path.write_bytes(bytes(b))


BAD_OPTIONS = [
    (("-o", "depth_scale=-1000"), "param=depth_scale"),
    (("-o", "depth_scale=0"), "param=depth_scale"),
    (("-o", "depth_scale=NaN"), "param=depth_scale"),
    (("--depth-scale", "-5"), "param=depth_scale"),
    (("-o", "fps=-30"), "param=fps"),
    (("-o", "fps=0"), "param=fps"),
    (("--fx", "-3"), "param=fx"),
    (("-o", "bogus=1"), "param=options"),
    (("-o", "nokey"), "param=--option"),
    (("--name", "a/b"), "param=--name"),
    (("--set", "store.bogus=1"), "param=--set"),
    (("-o", "on_bad_frame=maybe"), "param=on_bad_frame"),
]


@pytest.mark.parametrize("args,names", BAD_OPTIONS, ids=[" ".join(a) for a, _ in BAD_OPTIONS])
def test_bad_option_is_refused(ws, capture, args, names):
    before = snapshot(ws)
    r = _ingest(ws, str(capture.root), "--format", "folder", *args)
    assert r.exit_code == 2
    one_line_error(r.stderr, names)
    assert_unchanged(before, ws)


def test_existing_store_is_kept_without_overwrite(ws):
    before = snapshot(ws)
    r = _ingest(ws, "synthetic/room", "-o", "width=64", "-o", "height=48", "-o", "num_frames=3")
    assert r.exit_code == 2
    one_line_error(r.stderr, "already exists", "sequences/synthetic/room")
    assert_unchanged(before, ws)


def test_incomplete_store_in_the_way(ws):
    (ws / "sequences" / "synthetic" / "half").mkdir()
    before = snapshot(ws)
    r = _ingest(ws, "synthetic/room", "--name", "half", "-o", "width=64", "-o", "height=48")
    assert r.exit_code == 2
    one_line_error(r.stderr, "no manifest.json", "synthetic/half")
    assert_unchanged(before, ws)


def test_corrupt_jpeg_names_file_and_frame(ws, capture):
    jpgs = _jpeg_capture(capture)
    _corrupt_scan(jpgs[1])
    # OpenCV alone returns an image for it (libjpeg only prints a warning)
    assert cv2.imdecode(np.fromfile(jpgs[1], np.uint8), cv2.IMREAD_UNCHANGED) is not None
    before = snapshot(ws)
    r = _ingest(ws, str(capture.root), "--format", "folder")
    assert r.exit_code == 2
    one_line_error(r.stderr, "JPEG is damaged", str(jpgs[1]), "frame=1")
    assert_unchanged(before, ws)


def test_on_bad_frame_skip_stores_the_rest_and_lists_the_dropped_frame(ws, capture):
    """With the explicit option the damaged frame is left out and recorded in the manifest's
    dropped list; the stored frames are the source's other frames, bit-exact."""
    import json

    from gsffkit.io.store import SequenceStore

    jpgs = _jpeg_capture(capture)
    _corrupt_scan(jpgs[1])
    r = _ingest(ws, str(capture.root), "--format", "folder", "--name", "skip", "-o", "on_bad_frame=skip")
    assert r.exit_code == 0, r.stderr
    store = ws / "sequences" / "folder" / "skip"
    info = json.loads((store / "manifest.json").read_text())["info"]
    assert info["num_frames"] == 2
    (drop,) = info["dropped"]
    assert drop["source_index"] == 1 and drop["name"] == jpgs[1].name and "JPEG is damaged" in drop["reason"]
    with SequenceStore(store) as s:
        for pos, src in enumerate((0, 2)):
            want = cv2.imread(str(jpgs[src]))[:, :, ::-1]
            np.testing.assert_array_equal(s[pos].rgb, fx.expected_rgb(want))
            assert s[pos].index == src


def test_overwrite_from_a_damaged_source_keeps_the_old_store(ws, capture):
    jpgs = _jpeg_capture(capture)
    assert _ingest(ws, str(capture.root), "--format", "folder", "--name", "cam").exit_code == 0
    _corrupt_scan(jpgs[2])
    before = snapshot(ws)
    r = _ingest(ws, str(capture.root), "--format", "folder", "--name", "cam", "--overwrite")
    assert r.exit_code == 2
    one_line_error(r.stderr, str(jpgs[2]), "frame=2")
    assert_unchanged(before, ws)


def test_png_with_a_bad_crc_names_the_file(ws, capture):
    f = capture.depth_files[2]
    b = bytearray(f.read_bytes())
    b[len(b) // 2] ^= 0x10  # inside IDAT: the chunk's CRC no longer matches
    f.write_bytes(bytes(b))
    before = snapshot(ws)
    r = _ingest(ws, str(capture.root), "--format", "folder")
    assert r.exit_code == 2
    one_line_error(r.stderr, "CRC", str(f), "frame=2")
    assert_unchanged(before, ws)


def test_truncated_png(ws, capture):
    fx.truncate(capture.color_files[0])
    before = snapshot(ws)
    r = _ingest(ws, str(capture.root), "--format", "folder")
    assert r.exit_code == 2
    one_line_error(r.stderr, "truncated", str(capture.color_files[0]), "frame=0")
    assert_unchanged(before, ws)


def test_missing_depth_image(ws, capture):
    capture.depth_files[1].unlink()
    before = snapshot(ws)
    r = _ingest(ws, str(capture.root), "--format", "folder")
    assert r.exit_code == 2
    one_line_error(r.stderr, "depth")
    assert_unchanged(before, ws)


def test_workspace_path_is_a_file(tmp_path):
    f = tmp_path / "ws-file"
    f.write_text("not a workspace")
    r = _ingest(f, "synthetic/room", "-o", "width=64", "-o", "height=48")
    assert r.exit_code == 2
    one_line_error(r.stderr, "is a file", str(f))
    assert f.read_text() == "not a workspace"


def test_stale_temp_of_a_killed_ingest_is_removed(ws, store):
    """A temp store whose writer is gone (its lock is free) goes at the next ingest beside it;
    one whose writer is alive stays."""
    from ._snapshot import LockHolder

    parent = store.parent
    stale = parent / ".room.k1ll3d_x.tmp"
    shutil.copytree(store, stale)
    (parent / ".room.lock").write_text("12345\n")  # left by the killed process; nobody holds it
    live = parent / ".other.abcdefgh.tmp"
    live.mkdir()
    with LockHolder(parent / "other"):
        r = _ingest(ws, "synthetic/room", "--name", "new", "-o", "width=64", "-o", "height=48", "-o", "num_frames=2")
        assert r.exit_code == 0, r.stderr
        assert not stale.exists() and live.is_dir() and (parent / "new" / "manifest.json").is_file()
    assert not (parent / ".room.lock").exists() and not (parent / ".new.lock").exists()
