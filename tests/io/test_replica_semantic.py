"""Replica semantic layouts (Semantic-NeRF, SNI-SLAM, SGS-SLAM) and the label mappings."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from gsffkit.errors import DatasetError
from gsffkit.io.replica_semantic import ReplicaSemanticReader
from tests.helpers.fixtures import expected_depth, expected_rgb, write_gray, write_replica_semantic


@pytest.mark.parametrize("layout,scale", [("sni", 1000.0), ("sgs", 6553.5), ("semantic-nerf", 1000.0)])
def test_round_trip_each_layout(tmp_path, layout, scale):
    w = write_replica_semantic(tmp_path, layout=layout, n=3)
    r = ReplicaSemanticReader(w.root, **w.options)
    assert r.info.extra["layout"] == layout and r.info.has_labels and r.info.label_mapping == "raw"
    assert r.info.depth_scale == scale and r.info.num_classes == 101
    for i, f in enumerate(r):
        np.testing.assert_array_equal(f.rgb, expected_rgb(w.rgb[i]))
        np.testing.assert_array_equal(f.depth, expected_depth(w.depth[i], scale))
        np.testing.assert_array_equal(f.labels, w.labels[i])
        np.testing.assert_array_equal(f.cam_to_world, w.poses[i])
        assert f.labels.dtype == np.int32


def test_semantic_nerf_intrinsics_from_hfov(tmp_path):
    w = write_replica_semantic(tmp_path, layout="semantic-nerf", n=1)
    r = ReplicaSemanticReader(w.root, width=16, height=12)
    i = r.info.intrinsics
    assert (i.fx, i.fy, i.cx, i.cy) == pytest.approx((8.0, 8.0, 7.5, 5.5))  # 16/2/tan(45 deg), (W-1)/2
    assert r.info.name == "room0_Sequence_1"


def test_several_sequences_need_a_choice(tmp_path):
    write_replica_semantic(tmp_path, layout="semantic-nerf", n=1, sequence="Sequence_1")
    w = write_replica_semantic(tmp_path, layout="semantic-nerf", n=2, sequence="Sequence_2", seed=9)
    with pytest.raises(DatasetError, match=r"several sequences \(Sequence_1, Sequence_2\).*param=sequence"):
        ReplicaSemanticReader(w.root, **w.options)
    r = ReplicaSemanticReader(w.root, sequence="2", **w.options)
    assert len(r) == 2
    np.testing.assert_array_equal(r[1].labels, w.labels[1])


def test_natural_sort_rgb_10_after_rgb_9(tmp_path):
    w = write_replica_semantic(tmp_path, layout="sni", n=11)
    r = ReplicaSemanticReader(w.root, **w.options)
    assert r[10].source_name == "rgb/rgb_10.png" and r[9].source_name == "rgb/rgb_9.png"
    np.testing.assert_array_equal(r[10].rgb, expected_rgb(w.rgb[10]))


def test_remap_unique_is_contiguous_and_keeps_void(tmp_path):
    w = write_replica_semantic(tmp_path, n=3, ids=(0, 3, 7, 12))
    r = ReplicaSemanticReader(w.root, label_mapping="remap_unique", **w.options)
    assert r.info.num_classes == 4 and r.info.label_mapping == "remap_unique"
    lut = {0: 0, 3: 1, 7: 2, 12: 3}
    for i, f in enumerate(r):
        np.testing.assert_array_equal(f.labels, np.vectorize(lut.get)(w.labels[i]))


def test_pkl_class_list_and_dict(tmp_path):
    w = write_replica_semantic(tmp_path, n=2, ids=(0, 3, 7))
    (w.root / "semantic_classes.pkl").write_bytes(pickle.dumps([0, 7, 3]))
    r = ReplicaSemanticReader(w.root, label_mapping="pkl", **w.options)
    assert r.info.num_classes == 3
    np.testing.assert_array_equal(r[0].labels, np.vectorize({0: 0, 7: 1, 3: 2}.get)(w.labels[0]))
    (w.root / "semantic_classes.pkl").write_bytes(pickle.dumps({3: 5}))  # 7 absent -> void
    r = ReplicaSemanticReader(w.root, label_mapping="pkl", **w.options)
    assert r.info.num_classes == 6
    np.testing.assert_array_equal(r[1].labels, np.vectorize({0: 0, 7: 0, 3: 5}.get)(w.labels[1]))


def test_json_class_map_in_parent(tmp_path):
    w = write_replica_semantic(tmp_path, n=1, ids=(0, 3, 7))
    (w.root.parent / "semantic_classes.json").write_text(json.dumps([3, 7]))  # no 0: ids start at 1
    r = ReplicaSemanticReader(w.root, label_mapping="json", **w.options)
    np.testing.assert_array_equal(r[0].labels, np.vectorize({0: 0, 3: 1, 7: 2}.get)(w.labels[0]))


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("touch PWNED",))


def test_malicious_pickle_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    w = write_replica_semantic(tmp_path, n=1)
    (w.root / "semantic_classes.pkl").write_bytes(pickle.dumps(_Evil()))
    with pytest.raises(DatasetError, match=r"refusing to unpickle: global '(posix|os)\.system'.*param=class_map"):
        ReplicaSemanticReader(w.root, label_mapping="pkl", **w.options)
    assert not (tmp_path / "PWNED").exists()
    (w.root / "semantic_classes.pkl").write_bytes(pickle.dumps(np.arange(3)))  # numpy needs a global too
    with pytest.raises(DatasetError, match=r"refusing to unpickle.*convert the map to JSON"):
        ReplicaSemanticReader(w.root, label_mapping="pkl", **w.options)


def test_raw_id_beyond_num_classes(tmp_path):
    w = write_replica_semantic(tmp_path, n=2, ids=(0, 120))
    r = ReplicaSemanticReader(w.root, **w.options)
    with pytest.raises(DatasetError, match=r"label id 120 >= num_classes=101.*frame=0, param=labels"):
        r[0]
    assert ReplicaSemanticReader(w.root, num_classes=128, **w.options)[0].labels.max() == 120


def test_label_count_mismatch(tmp_path):
    w = write_replica_semantic(tmp_path, n=2)
    (w.root / "semantic_class" / "semantic_class_1.png").unlink()
    with pytest.raises(DatasetError, match=r"2 colour files but 1 label files"):
        ReplicaSemanticReader(w.root, **w.options)


def test_label_size_mismatch(tmp_path):
    w = write_replica_semantic(tmp_path, n=1)
    write_gray(w.root / "semantic_class" / "semantic_class_0.png", np.zeros((5, 5), np.uint8))
    with pytest.raises(DatasetError, match=r"labels are 5x5.*param=labels"):
        ReplicaSemanticReader(w.root, **w.options)[0]


def test_no_layout(tmp_path):
    with pytest.raises(DatasetError, match=r"no Replica semantic layout found"):
        ReplicaSemanticReader(tmp_path)


def test_opengl_poses_option_flips_y_and_z_axes(tmp_path):
    w = write_replica_semantic(tmp_path, n=1)
    f = ReplicaSemanticReader(w.root, opengl_poses=True, **w.options)[0]
    np.testing.assert_array_equal(f.cam_to_world[:, 0], w.poses[0][:, 0])
    np.testing.assert_array_equal(f.cam_to_world[:, 1:3], -w.poses[0][:, 1:3])
