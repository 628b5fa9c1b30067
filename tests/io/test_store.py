"""Sequence store: exact round trip, random access, atomic writes, damage detection, Foxglove decoding."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from gsffkit.errors import StoreError
from gsffkit.io.store import (
    MANIFEST_NAME,
    MCAP_NAME,
    TOPIC_CALIB,
    TOPIC_COLOR,
    TOPIC_DEPTH,
    TOPIC_LABELS,
    TOPIC_META,
    TOPIC_POSE,
    TOPIC_TF,
    EncodedImage,
    SequenceStore,
    StoreConfig,
    check_store,
    write_store,
)
from gsffkit.log import Progress
from gsffkit.structures import Frame, FrameSource, Intrinsics, SequenceInfo

W, H = 16, 12
SCALE = 5000.0


def _pose(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    T = np.eye(4)
    T[:3, :3] = q * np.sign(np.linalg.det(q))
    T[:3, 3] = rng.normal(size=3)
    T[:3, :3] += rng.normal(scale=1e-4, size=(3, 3))  # slightly non-orthonormal, like 7-Scenes
    return T


class ArraySource:
    """A tiny in-memory FrameSource of random frames (the readers are written elsewhere)."""

    def __init__(self, n: int = 6, *, labels: bool = True, float_depth: bool = False,
                 stamps: list[float] | None = None, interrupt_at: int | None = None,
                 jpeg: bool = False, big_labels: bool = False):
        rng = np.random.default_rng(1)
        self.intr = Intrinsics(fx=20.5, fy=21.25, cx=7.75, cy=5.9, width=W, height=H,
                               distortion=(0.1, -0.2, 0.001, 0.002, 0.05))
        self.interrupt_at = interrupt_at
        self.frames = []
        self._jpeg = []
        for i in range(n):
            u8 = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
            if jpeg:
                import cv2

                ok, buf = cv2.imencode(".jpg", u8[:, :, ::-1])
                self._jpeg.append(buf.tobytes())
                u8 = cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1]
            rgb = u8.astype(np.float32) / 255.0
            if float_depth:
                depth = rng.uniform(0.5, 4.0, size=(H, W)).astype(np.float32)
            else:
                depth = rng.integers(2000, 20000, size=(H, W)).astype(np.uint16).astype(np.float32) / SCALE
            depth[0, :3] = 0.0  # invalid pixels
            lab = None
            if labels and i != 2:
                lab = rng.integers(0, 70000 if big_labels else 40, size=(H, W)).astype(np.int32)
            pose_valid = i != 3
            T = _pose(rng) if pose_valid else None
            ts = stamps[i] if stamps else 1305031102.175304 + i / 30.0
            self.frames.append(Frame(index=i, timestamp=ts, rgb=rgb, depth=depth, intrinsics=self.intr,
                                     cam_to_world=T, labels=lab, pose_valid=pose_valid,
                                     source_name=f"frame-{i:06d}"))
        self.info = SequenceInfo(dataset="test", name="arrays", num_frames=n, intrinsics=self.intr,
                                 has_pose=True, has_labels=labels, depth_scale=SCALE,
                                 num_classes=40, label_mapping="raw" if labels else "",
                                 num_invalid_poses=1, extra={"note": "unit test"})

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        if self.interrupt_at is not None and i == self.interrupt_at:
            raise KeyboardInterrupt
        return self.frames[i]

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def encoded_rgb(self, i):
        return EncodedImage(self._jpeg[i], "jpeg") if self._jpeg else None


def assert_frames_equal(a: Frame, b: Frame) -> None:
    assert a.index == b.index and a.timestamp == b.timestamp and a.source_name == b.source_name
    assert a.pose_valid == b.pose_valid
    for x, y in ((a.rgb, b.rgb), (a.depth, b.depth)):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()  # bit-exact
    if a.labels is None:
        assert b.labels is None
    else:
        assert b.labels.dtype == a.labels.dtype and np.array_equal(a.labels, b.labels)
    if a.cam_to_world is None:
        assert b.cam_to_world is None
    else:
        assert b.cam_to_world.dtype == np.float64
        assert a.cam_to_world.tobytes() == b.cam_to_world.tobytes()
    assert a.intrinsics == b.intrinsics


@pytest.fixture
def src() -> ArraySource:
    return ArraySource()


def test_round_trip_exact(tmp_path, src):
    events: list[Progress] = []
    info = write_store(src, tmp_path / "s", progress=events.append, fingerprint="abc")
    assert events[-1].done == events[-1].total == len(src) and events[-1].stage == "ingest"
    assert info.num_frames == 6 and info.num_invalid_poses == 1
    with SequenceStore(tmp_path / "s") as st:
        assert isinstance(st, FrameSource)
        assert len(st) == len(src) and st.info == info
        for i in range(len(src)):
            assert_frames_equal(src.frames[i], st[i])
        assert st[-1].index == 5
        with pytest.raises(IndexError):
            st[6]
    m = json.loads((tmp_path / "s" / MANIFEST_NAME).read_text())
    assert m["fingerprint"] == "abc" and m["invalid_pose_frames"] == [3]
    assert [r["has_labels"] for r in m["frames"]] == [True, True, False, True, True, True]
    assert m["topics"][TOPIC_DEPTH]["encodings"] == {"16UC1": 6}
    assert m["topics"][TOPIC_COLOR]["encodings"] == {"rgb8": 6}
    assert m["topics"][TOPIC_POSE]["messages"] == 5


def test_random_access_equals_sequential(tmp_path, src):
    write_store(src, tmp_path / "s")
    with SequenceStore(tmp_path / "s") as st:
        seq = list(st)
        assert len(seq) == len(src)
        for i in np.random.default_rng(0).permutation(len(src)):
            assert_frames_equal(seq[i], st[int(i)])


def test_float_depth_falls_back_to_32fc1_exact(tmp_path):
    src = ArraySource(3, float_depth=True)
    write_store(src, tmp_path / "s")
    m = json.loads((tmp_path / "s" / MANIFEST_NAME).read_text())
    assert m["topics"][TOPIC_DEPTH]["encodings"] == {"32FC1": 3}
    with SequenceStore(tmp_path / "s") as st:
        for i in range(3):
            assert_frames_equal(src.frames[i], st[i])


def test_float64_division_depth_is_quantised_exactly(tmp_path):
    # a reader that divides in float64 then casts: still exact via the "div64" formula
    src = ArraySource(2)
    q = np.arange(H * W, dtype=np.uint16).reshape(H, W) * 37 + 1
    d = (q / 6553.5).astype(np.float32)
    src.frames = [replace(f, depth=d) for f in src.frames[:2]]
    src.info = replace(src.info, num_frames=2, depth_scale=6553.5)
    write_store(src, tmp_path / "s")
    m = json.loads((tmp_path / "s" / MANIFEST_NAME).read_text())
    assert m["topics"][TOPIC_DEPTH]["encodings"] == {"16UC1": 2}
    with SequenceStore(tmp_path / "s") as st:
        assert st[1].depth.tobytes() == d.tobytes()


def test_non_uint8_colour_and_big_labels_exact(tmp_path):
    src = ArraySource(2, big_labels=True)
    rgb = np.random.default_rng(3).random((H, W, 3), dtype=np.float32)
    src.frames = [replace(f, rgb=rgb) for f in src.frames[:2]]
    src.info = replace(src.info, num_frames=2)
    write_store(src, tmp_path / "s")
    m = json.loads((tmp_path / "s" / MANIFEST_NAME).read_text())
    assert m["topics"][TOPIC_COLOR]["encodings"] == {"32FC3": 2}
    assert m["topics"][TOPIC_LABELS]["encodings"] == {"32SC1": 2}
    with SequenceStore(tmp_path / "s") as st:
        for i in range(2):
            assert_frames_equal(src.frames[i], st[i])


def test_jpeg_passthrough_is_exact_and_kept(tmp_path):
    src = ArraySource(3, jpeg=True)
    write_store(src, tmp_path / "s")
    m = json.loads((tmp_path / "s" / MANIFEST_NAME).read_text())
    assert m["topics"][TOPIC_COLOR]["schema"] == "foxglove.CompressedImage"
    assert m["topics"][TOPIC_COLOR]["encodings"] == {"jpeg": 3}
    assert m["store_config"]["zstd_level_used"] == 6  # chunks are mostly depth
    with SequenceStore(tmp_path / "s") as st:
        for i in range(3):
            assert_frames_equal(src.frames[i], st[i])
    # colour "raw" ignores the source bytes
    write_store(src, tmp_path / "r", config=StoreConfig(color="raw"))
    m = json.loads((tmp_path / "r" / MANIFEST_NAME).read_text())
    assert m["topics"][TOPIC_COLOR]["encodings"] == {"rgb8": 3}
    assert m["store_config"]["zstd_level_used"] == 3


def test_png_colour_mode_exact(tmp_path, src):
    write_store(src, tmp_path / "s", config=StoreConfig(color="png", compression="lz4"))
    with SequenceStore(tmp_path / "s") as st:
        assert_frames_equal(src.frames[4], st[4])


def test_repeated_timestamps_get_increasing_log_times(tmp_path):
    src = ArraySource(4, stamps=[1.0, 1.0, 1.0, 0.5])
    write_store(src, tmp_path / "s")
    m = json.loads((tmp_path / "s" / MANIFEST_NAME).read_text())
    lts = [r["log_time_ns"] for r in m["frames"]]
    assert lts == [1_000_000_000, 1_000_000_001, 1_000_000_002, 1_000_000_003]
    with SequenceStore(tmp_path / "s") as st:
        assert [f.timestamp for f in st] == [1.0, 1.0, 1.0, 0.5]
        assert_frames_equal(src.frames[2], st[2])


def test_refuses_existing_store_and_overwrites(tmp_path, src):
    write_store(src, tmp_path / "s")
    with pytest.raises(StoreError, match=r"already exists.*path=.*s"):
        write_store(src, tmp_path / "s")
    small = ArraySource(2)
    write_store(small, tmp_path / "s", overwrite=True)
    with SequenceStore(tmp_path / "s") as st:
        assert len(st) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]


def test_interrupted_write_leaves_nothing_and_keeps_old(tmp_path, src):
    with pytest.raises(KeyboardInterrupt):
        write_store(ArraySource(interrupt_at=3), tmp_path / "new")
    assert list(tmp_path.iterdir()) == []
    write_store(src, tmp_path / "s")
    before = (tmp_path / "s" / MCAP_NAME).read_bytes()
    with pytest.raises(KeyboardInterrupt):
        write_store(ArraySource(interrupt_at=3), tmp_path / "s", overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]
    assert (tmp_path / "s" / MCAP_NAME).read_bytes() == before
    assert check_store(tmp_path / "s").ok


def test_check_store_ok(tmp_path, src):
    write_store(src, tmp_path / "s")
    res = check_store(tmp_path / "s")
    assert res.ok, res.problems
    assert res.frames == 6
    assert res.messages == {TOPIC_META: 6, TOPIC_COLOR: 6, TOPIC_DEPTH: 6, TOPIC_LABELS: 5,
                            TOPIC_CALIB: 6, TOPIC_POSE: 5, TOPIC_TF: 5}


def test_truncated_mcap_reported_and_refused(tmp_path, src):
    write_store(src, tmp_path / "s")
    p = tmp_path / "s" / MCAP_NAME
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    res = check_store(tmp_path / "s")
    assert not res.ok
    assert any("size" in x for x in res.problems)
    assert any("unreadable" in x for x in res.problems)
    with pytest.raises(StoreError, match=r"truncated.*sequence\.mcap"):
        SequenceStore(tmp_path / "s")


def test_corrupt_bytes_detected_by_sha_and_crc(tmp_path, src):
    write_store(src, tmp_path / "s")
    p = tmp_path / "s" / MCAP_NAME
    data = bytearray(p.read_bytes())
    data[len(data) // 3] ^= 0xFF  # same size, different content
    p.write_bytes(bytes(data))
    res = check_store(tmp_path / "s")
    assert not res.ok and any("sha256" in x for x in res.problems)


def test_manifest_count_mismatch(tmp_path, src):
    write_store(src, tmp_path / "s")
    mp = tmp_path / "s" / MANIFEST_NAME
    m = json.loads(mp.read_text())
    m["frames"] = m["frames"][:-1]
    m["info"]["num_frames"] = 5
    mp.write_text(json.dumps(m))
    res = check_store(tmp_path / "s")
    assert not res.ok and any("holds 6 frames, manifest lists 5" in x for x in res.problems)
    with pytest.raises(StoreError, match="lists 5 frames but sequence.mcap holds 6"):
        SequenceStore(tmp_path / "s")
    m["info"]["num_frames"] = 7
    mp.write_text(json.dumps(m))
    assert any("num_frames=7" in x for x in check_store(tmp_path / "s").problems)
    with pytest.raises(StoreError, match="counts disagree"):
        SequenceStore(tmp_path / "s")


def test_missing_files(tmp_path, src):
    with pytest.raises(StoreError, match="does not exist"):
        SequenceStore(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(StoreError, match="manifest.json is missing"):
        SequenceStore(tmp_path / "empty")
    assert not check_store(tmp_path / "empty").ok
    write_store(src, tmp_path / "s")
    (tmp_path / "s" / MCAP_NAME).unlink()
    with pytest.raises(StoreError, match=r"sequence\.mcap is missing"):
        SequenceStore(tmp_path / "s")
    (tmp_path / "s" / MANIFEST_NAME).write_text("{not json")
    with pytest.raises(StoreError, match="not valid JSON"):
        SequenceStore(tmp_path / "s")


def test_closed_store_raises(tmp_path, src):
    write_store(src, tmp_path / "s")
    st = SequenceStore(tmp_path / "s")
    st.close()
    st.close()  # idempotent
    with pytest.raises(StoreError, match="closed"):
        st[0]


def test_decodes_with_generic_mcap_reader_and_protobuf_decoder(tmp_path, src):
    """What Foxglove does: generic reader + schema-driven protobuf decoding (no gsffkit code)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    write_store(src, tmp_path / "s")
    seen: dict[str, list] = {}
    with open(tmp_path / "s" / MCAP_NAME, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                assert schema.encoding == "jsonschema"
                seen.setdefault(channel.topic, []).append(json.loads(message.data))
        f.seek(0)
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(
                topics=[TOPIC_COLOR, TOPIC_DEPTH, TOPIC_POSE, TOPIC_TF, TOPIC_CALIB]):
            seen.setdefault(channel.topic, []).append(decoded)
    # colour rgb8 bytes are the uint8 pixels
    img = seen[TOPIC_COLOR][0]
    assert (img.encoding, img.width, img.height, img.step) == ("rgb8", W, H, W * 3)
    u8 = np.frombuffer(img.data, np.uint8).reshape(H, W, 3)
    assert np.array_equal(u8.astype(np.float32) / 255.0, src.frames[0].rgb)
    dep = seen[TOPIC_DEPTH][0]
    assert dep.encoding == "16UC1"
    assert np.array_equal(np.frombuffer(dep.data, "<u2").reshape(H, W).astype(np.float32) / SCALE,
                          src.frames[0].depth)
    cal = seen[TOPIC_CALIB][0]
    assert list(cal.K) == [20.5, 0, 7.75, 0, 21.25, 5.9, 0, 0, 1] and cal.distortion_model == "plumb_bob"
    # the pose message: position = t, orientation (x,y,z,w) rotates like R
    T = src.frames[0].cam_to_world
    p = seen[TOPIC_POSE][0]
    assert p.frame_id == "world"
    assert np.allclose([p.pose.position.x, p.pose.position.y, p.pose.position.z], T[:3, 3], atol=0)
    o = p.pose.orientation
    w, x, y, z = o.w, o.x, o.y, o.z
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    assert np.allclose(R, T[:3, :3], atol=1e-3)
    tf = seen[TOPIC_TF][0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "camera")
    assert len(seen[TOPIC_POSE]) == 5 and len(seen[TOPIC_META]) == 6
    assert seen[TOPIC_META][3]["pose_valid"] is False and seen[TOPIC_META][3]["cam_to_world"] is None


def test_bad_config_rejected():
    with pytest.raises(StoreError, match="store.color"):
        StoreConfig(color="jpeg")


def test_real_redkitchen_frames_round_trip(tmp_path, shared_data):
    """Three real 7-Scenes frames (uint16 mm depth with 65535 holes -> 0) round-trip exactly."""
    import cv2

    folder = shared_data / "7scenes" / "redkitchen"
    intr = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
    frames = []
    for i in range(3):
        bgr = cv2.imread(str(folder / f"frame-{i:06d}.color.jpg"), cv2.IMREAD_COLOR)
        d = cv2.imread(str(folder / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
        d = np.where(d == 65535, 0, d).astype(np.float32) / 1000.0
        T = np.loadtxt(folder / f"frame-{i:06d}.pose.txt")
        frames.append(Frame(i, i / 30.0, bgr[:, :, ::-1].astype(np.float32) / 255.0, d, intr, T))

    class Real:
        info = SequenceInfo("7scenes", "redkitchen", 3, intr, True, False, 1000.0)

        def __len__(self):
            return 3

        def __getitem__(self, i):
            return frames[i]

        def __iter__(self):
            return iter(frames)

        def encoded_rgb(self, i):
            return EncodedImage((folder / f"frame-{i:06d}.color.jpg").read_bytes(), "jpeg")

    write_store(Real(), tmp_path / "s")
    with SequenceStore(tmp_path / "s") as st:
        for i in range(3):
            assert_frames_equal(frames[i], st[i])
    m = json.loads((tmp_path / "s" / MANIFEST_NAME).read_text())
    assert m["topics"][TOPIC_COLOR]["encodings"] == {"jpeg": 3}
    assert m["topics"][TOPIC_DEPTH]["encodings"] == {"16UC1": 3}


def test_invalid_pose_with_inf_matrix_round_trips(tmp_path):
    """ScanNet-style invalid pose: the inf matrix comes back as is, with no pose message."""
    src = ArraySource(3)
    bad = np.full((4, 4), np.inf)
    bad[3] = [0, 0, 0, 1]
    src.frames[1] = replace(src.frames[1], cam_to_world=bad, pose_valid=False)
    src.frames[3:] = []
    src.info = replace(src.info, num_frames=3)
    write_store(src, tmp_path / "s")
    with SequenceStore(tmp_path / "s") as st:
        f = st[1]
        assert not f.pose_valid and f.cam_to_world.tobytes() == bad.tobytes()
        assert st.manifest["invalid_pose_frames"] == [1]
        assert st.info.num_invalid_poses == 1
    assert check_store(tmp_path / "s").messages[TOPIC_POSE] == 2


def test_forked_child_reads_with_its_own_handle(tmp_path, src):
    import multiprocessing as mp
    import pickle

    write_store(src, tmp_path / "s")
    st = SequenceStore(tmp_path / "s")
    st[0]
    ctx = mp.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    # fork: the child inherits the open store (not pickled) and must not share the file offset
    proc = ctx.Process(target=_child_read, args=(st, 4, send))
    proc.start()
    child = recv.recv()
    proc.join(30)
    assert st[5].rgb.tobytes() == src.frames[5].rgb.tobytes()  # parent still reads right
    assert child == src.frames[4].rgb.tobytes()
    clone = pickle.loads(pickle.dumps(st))  # spawn-style workers reopen from the folder
    assert_frames_equal(clone[2], src.frames[2])
    clone.close()
    st.close()


def _child_read(st, i, conn):
    conn.send(st[i].rgb.tobytes())
    conn.close()


def test_source_bytes_that_do_not_reproduce_are_not_kept(tmp_path):
    """A reader that undistorts colour but offers the original JPEG: auto falls back to rgb8."""
    src = ArraySource(3, jpeg=True)
    src._jpeg = src._jpeg[1:] + src._jpeg[:1]  # bytes of another frame: pixels differ
    write_store(src, tmp_path / "s")
    m = json.loads((tmp_path / "s" / MANIFEST_NAME).read_text())
    assert m["topics"][TOPIC_COLOR]["schema"] == "foxglove.RawImage"
    assert m["topics"][TOPIC_COLOR]["encodings"] == {"rgb8": 3}
    with SequenceStore(tmp_path / "s") as st:
        assert_frames_equal(src.frames[1], st[1])
    with pytest.raises(StoreError, match=r"do not reproduce.*param=store\.color"):
        write_store(src, tmp_path / "x", config=StoreConfig(color="source"))
    assert not (tmp_path / "x").exists()


def test_jpeg_decoder_change_is_detected(tmp_path, monkeypatch):
    import gsffkit.io.store.reader as store_mod  # the reader decodes: patch it there

    src = ArraySource(2, jpeg=True)
    write_store(src, tmp_path / "s")
    real = store_mod._decode_compressed

    def other_decoder(data, path, frame):
        out = real(data, path, frame).copy()
        out[0, 0, 0] ^= 1  # a decoder that rounds one pixel differently
        return out

    monkeypatch.setattr(store_mod, "_decode_compressed", other_decoder)
    with SequenceStore(tmp_path / "s") as st:
        with pytest.raises(StoreError, match=r"decoded colour differs.*frame=1"):
            st[1]


def test_zstd_level_changes_size_not_content(tmp_path):
    import mcap.writer

    src = ArraySource(4)
    src.frames = [replace(f, depth=np.zeros((H, W), np.float32) + np.float32(1.0)) for f in src.frames]
    sizes = {}
    for level in (1, 19):
        write_store(src, tmp_path / f"l{level}", config=StoreConfig(zstd_level=level, chunk_size=1 << 20))
        sizes[level] = (tmp_path / f"l{level}" / MCAP_NAME).stat().st_size
        with SequenceStore(tmp_path / f"l{level}") as st:
            assert_frames_equal(src.frames[3], st[3])
        assert check_store(tmp_path / f"l{level}").ok
    assert sizes[19] < sizes[1]
    import zstandard

    assert mcap.writer.zstandard is zstandard  # the level override is scoped to the write


def test_overwrite_refuses_a_folder_that_is_not_a_store(tmp_path, src):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "precious.txt").write_text("keep me")
    with pytest.raises(StoreError, match="not a sequence store"):
        write_store(src, tmp_path / "data", overwrite=True)
    assert (tmp_path / "data" / "precious.txt").read_text() == "keep me"


def test_non_finite_timestamp_rejected(tmp_path):
    src = ArraySource(3)
    src.frames[1] = replace(src.frames[1], timestamp=float("nan"))
    with pytest.raises(StoreError, match=r"not finite.*frame=1.*param=timestamp"):
        write_store(src, tmp_path / "s")
    assert not (tmp_path / "s").exists()


def test_reader_records_supply_the_original_jpeg(tmp_path):
    """A SequenceReader-like source (``records[i].color`` paths) gets its JPEG kept, verified."""
    from types import SimpleNamespace

    base = ArraySource(3, jpeg=True)
    recs = []
    for i, data in enumerate(base._jpeg):
        p = tmp_path / f"c{i}.jpg"
        p.write_bytes(data)
        recs.append(SimpleNamespace(color=p))

    class RecordSource:
        info = base.info
        records = tuple(recs)

        def __len__(self):
            return 3

        def __getitem__(self, i):
            return base.frames[i]

        def __iter__(self):
            return iter(base.frames)

    write_store(RecordSource(), tmp_path / "s")
    m = json.loads((tmp_path / "s" / MANIFEST_NAME).read_text())
    assert m["topics"][TOPIC_COLOR]["encodings"] == {"jpeg": 3}
    with SequenceStore(tmp_path / "s") as st:
        assert_frames_equal(base.frames[2], st[2])
    # colour that was processed after decoding (here: flipped) does not match the file -> rgb8
    flipped = [replace(f, rgb=np.ascontiguousarray(f.rgb[::-1])) for f in base.frames]
    RecordSource.__getitem__ = lambda self, i: flipped[i]
    write_store(RecordSource(), tmp_path / "f")
    m = json.loads((tmp_path / "f" / MANIFEST_NAME).read_text())
    assert m["topics"][TOPIC_COLOR]["encodings"] == {"rgb8": 3}
    with SequenceStore(tmp_path / "f") as st:
        assert_frames_equal(flipped[1], st[1])
