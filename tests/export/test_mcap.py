"""mcap: read back with the mcap reader and mcap_protobuf's decoder; poses, images, renders,
map point clouds."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest

from gsffkit import export as ex
from gsffkit.geometry import quat_to_matrix

pytest.importorskip("mcap_protobuf")


def _read(p):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    msgs = defaultdict(list)
    with open(p, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            msgs[channel.topic].append((schema.name, message.log_time, decoded))
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return msgs, meta


def _T(pos, q):
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(np.array([q.w, q.x, q.y, q.z]))
    T[:3, 3] = [pos.x, pos.y, pos.z]
    return T


def test_mcap_reads_back(tiny, scene, tmp_path):
    (p,) = ex.export(tiny.run, "mcap", tmp_path / "r.mcap")
    msgs, meta = _read(p)
    traj = scene.trajectory
    n = len(traj)
    assert meta["gsffkit"]["sequence"] == "synthetic/room"
    tf = [m for m in msgs["/tf"] if m[2].child_frame_id == "camera"]
    assert len(tf) == n and all(s == "foxglove.FrameTransform" for s, _, _ in tf)
    for i, (_, t, m) in enumerate(tf):
        assert m.parent_frame_id == "world" and t == round(traj.timestamps[i] * 1e9)
        np.testing.assert_allclose(_T(m.translation, m.rotation), traj.cam_to_world[i], atol=1e-9)
    (_, _, est), = msgs["/trajectory/estimated"]
    assert len(est.poses) == n
    np.testing.assert_allclose(_T(est.poses[-1].position, est.poses[-1].orientation), traj.cam_to_world[-1], atol=1e-9)
    # ground truth, first-frame aligned to the estimate
    gt = [m for _, _, m in msgs["/pose/gt"]]
    assert len(gt) == n
    T0 = _T(gt[0].pose.position, gt[0].pose.orientation)
    np.testing.assert_allclose(T0, traj.cam_to_world[0], atol=1e-9)
    g_store = [scene.frame(i).cam_to_world for i in range(n)]
    rel = np.linalg.inv(g_store[0]) @ g_store[-1]
    np.testing.assert_allclose(_T(gt[-1].pose.position, gt[-1].pose.orientation), T0 @ rel, atol=1e-9)
    # input images and renders
    imgs = msgs["/camera/image"]
    assert len(imgs) == n and imgs[0][0] == "foxglove.RawImage"
    im = imgs[2][2]
    K = scene.intrinsics
    assert (im.width, im.height, im.encoding) == (K.width, K.height, "rgb8")
    ref = np.round(np.clip(scene.frame(2).rgb, 0, 1) * 255).astype(np.uint8)
    np.testing.assert_array_equal(np.frombuffer(im.data, np.uint8).reshape(K.height, K.width, 3), ref)
    kf = scene.positions("keyframes")
    renders = msgs["/render/image"]
    assert [t for _, t, _ in renders] == [round(traj.timestamps[p] * 1e9) for p in kf]
    r = renders[0][2]
    out = scene.render(traj.cam_to_world[kf[0]])
    np.testing.assert_array_equal(np.frombuffer(r.data, np.uint8).reshape(K.height, K.width, 3),
                                  np.round(np.clip(out.rgb.numpy(), 0, 1) * 255).astype(np.uint8))
    # the map, coloured by rgb and by label
    for topic in ("/map/rgb", "/map/labels"):
        (schema, _, pc), = msgs[topic]
        assert schema == "foxglove.PointCloud" and pc.frame_id == "world"
        off = {f.name: f.offset for f in pc.fields}
        assert set(off) == {"x", "y", "z", "red", "green", "blue", "alpha", "label"}
        raw = np.frombuffer(pc.data, np.uint8).reshape(-1, pc.point_stride)
        xyz = raw[:, off["x"]:off["x"] + 12].copy().view("<f4")
        np.testing.assert_array_equal(xyz, scene.gmap.means.numpy())
        lab = raw[:, off["label"]:off["label"] + 4].copy().view("<u4")[:, 0]
        np.testing.assert_array_equal(lab, scene.labels)
        if topic == "/map/rgb":
            rgb = raw[:, [off["red"], off["green"], off["blue"]]]
            np.testing.assert_array_equal(rgb, np.round(np.clip(scene.gmap.colors.numpy(), 0, 1) * 255))


def test_options(tiny, tmp_path):
    (p,) = ex.export(tiny.plain, "mcap", tmp_path / "r.mcap", options=["every=2", "renders=none"])
    msgs, _ = _read(p)
    assert len(msgs["/camera/image"]) == 3 and "/render/image" not in msgs and "/map/labels" not in msgs
