"""Format registry, detection, dataset specs and fingerprints."""

from __future__ import annotations

import json
import os

import pytest

from gsffkit.errors import DatasetError
from gsffkit.io import sources
from gsffkit.io.folder import FolderReader
from gsffkit.io.replica import ReplicaReader
from gsffkit.io.replica_semantic import ReplicaSemanticReader
from gsffkit.io.scannet import ScanNetReader
from gsffkit.io.sevenscenes import SevenScenesReader
from gsffkit.io.sources import (
    detect_format,
    fingerprint,
    known_formats,
    open_source,
    register_format,
    resolve_dataset_spec,
)
from gsffkit.io.tum import TumReader
from gsffkit.structures import FrameSource
from tests.helpers.fixtures import (
    write_7scenes,
    write_folder,
    write_replica,
    write_replica_semantic,
    write_scannet,
    write_tum,
)


def test_known_formats_has_builtins():
    assert {"tum", "replica", "replica-semantic", "scannet", "7scenes", "folder"} <= set(known_formats())


@pytest.mark.parametrize("writer,fmt,cls", [
    (write_tum, "tum", TumReader), (write_replica, "replica", ReplicaReader),
    (write_replica_semantic, "replica-semantic", ReplicaSemanticReader), (write_scannet, "scannet", ScanNetReader),
    (write_7scenes, "7scenes", SevenScenesReader), (write_folder, "folder", FolderReader),
])
def test_auto_detects_each_layout(tmp_path, writer, fmt, cls):
    w = writer(tmp_path)
    assert detect_format(w.root) == fmt
    src = open_source(w.root, **w.options)
    assert isinstance(src, cls) and isinstance(src, FrameSource) and src.info.dataset == fmt
    assert src[0].rgb.ndim == 3
    json.dumps(src.info.to_dict())  # the manifest stores it: must be plain JSON


def test_unknown_format(tmp_path):
    with pytest.raises(DatasetError, match=r"unknown format 'kitti', known: .*tum.*param=fmt"):
        open_source(tmp_path, fmt="kitti")


def test_ambiguous_format_lists_candidates(tmp_path):
    w = write_tum(tmp_path)
    (w.root / "results").mkdir()
    (w.root / "results" / "frame000000.jpg").write_bytes(b"x")
    (w.root / "traj.txt").write_text("")
    with pytest.raises(DatasetError, match=r"ambiguous dataset layout, matches replica, tum; pass fmt="):
        open_source(w.root)
    assert isinstance(open_source(w.root, fmt="tum", **w.options), TumReader)


def test_no_format_says_what_was_looked_for(tmp_path):
    with pytest.raises(DatasetError, match=r"no known dataset layout \(looked for .*tum: rgb.txt \+ depth.txt"):
        open_source(tmp_path)
    with pytest.raises(DatasetError, match=r"dataset path not found"):
        open_source(tmp_path / "missing")


def test_register_format_hook(tmp_path, monkeypatch):
    monkeypatch.setattr(sources, "_REGISTRY", dict(sources._REGISTRY))
    seen = []

    class Fake:
        def __init__(self, path, **options):
            seen.append((path, options))

    (tmp_path / "x.fake").write_text("")
    register_format("fake", Fake, lambda p: p.suffix == ".fake", "a .fake file")
    assert "fake" in known_formats()
    open_source(tmp_path / "x.fake", answer=42)
    assert seen == [(tmp_path / "x.fake", {"answer": 42})]
    with pytest.raises(ValueError, match="already registered"):
        register_format("fake", TumReader, lambda p: False)


def test_resolve_tum_aliases_and_full_names(tmp_path):
    for folder in ("rgbd_dataset_freiburg1_desk", "rgbd_dataset_freiburg3_long_office_household"):
        (tmp_path / "tum" / folder).mkdir(parents=True)
    want = ("tum", "fr1_desk", tmp_path / "tum" / "rgbd_dataset_freiburg1_desk")
    assert resolve_dataset_spec("tum/fr1_desk", tmp_path) == want
    assert resolve_dataset_spec("tum/rgbd_dataset_freiburg1_desk", tmp_path) == want
    assert resolve_dataset_spec("tum/fr3_office", tmp_path)[1:] == (
        "fr3_long_office_household", tmp_path / "tum" / "rgbd_dataset_freiburg3_long_office_household")


def test_resolve_other_datasets(tmp_path):
    write_replica_semantic(tmp_path / "replica")  # replica/room0 with a semantic layout
    assert resolve_dataset_spec("replica/room0", tmp_path) == ("replica-semantic", "room0", tmp_path / "replica" / "room0")
    w = write_scannet(tmp_path / "sn")
    (tmp_path / "scannet").symlink_to(w.root.parent)
    assert resolve_dataset_spec("scannet/scene0000_00", tmp_path) == (
        "scannet", "scene0000_00", tmp_path / "scannet" / "scene0000_00")
    write_7scenes(tmp_path / "7scenes", seqs=("seq-01", "seq-02"))
    assert resolve_dataset_spec("7scenes/redkitchen/seq-02", tmp_path) == (
        "7scenes", "redkitchen_seq-02", tmp_path / "7scenes" / "redkitchen" / "seq-02")


def test_resolve_explicit_path_and_not_found(tmp_path):
    w = write_tum(tmp_path, name="rgbd_dataset_freiburg2_xyz")
    assert resolve_dataset_spec(str(w.root), tmp_path / "elsewhere") == ("tum", "fr2_xyz", w.root)
    with pytest.raises(DatasetError, match=r"dataset 'tum/fr9_x' not found under the data root \(tried .*param=spec"):
        resolve_dataset_spec("tum/fr9_x", tmp_path)
    with pytest.raises(DatasetError, match=r"neither an existing path nor a dataset name"):
        resolve_dataset_spec("nowhere", tmp_path)


def test_fingerprint_is_cheap_stable_and_sensitive(tmp_path):
    w = write_tum(tmp_path, n=3)
    a = fingerprint(open_source(w.root, **w.options))
    assert a == fingerprint(open_source(w.root, **w.options)) and len(a) == 64
    st = w.depth_files[1].stat()
    os.utime(w.depth_files[1], ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    b = fingerprint(open_source(w.root, **w.options))
    assert b != a
    (w.root / "unrelated.txt").write_text("not read by the reader")
    assert fingerprint(open_source(w.root, **w.options)) == b


@pytest.mark.realdata
def test_real_data_specs(shared_data):
    assert resolve_dataset_spec("7scenes/redkitchen", shared_data)[:2] == ("7scenes", "redkitchen")
    ds, name, path = resolve_dataset_spec("replica/office0", shared_data)
    assert (ds, name) == ("replica", "office0") and len(open_source(path, ds)) == 4


def test_fingerprint_of_generated_source_hashes_its_info():
    class Generated:
        def __init__(self, n):
            from gsffkit.structures import Intrinsics, SequenceInfo

            self.info = SequenceInfo("synthetic", "room", n, Intrinsics(1, 1, 0, 0, 2, 2), True, False, 1.0,
                                     source_path="synthetic/room")

    assert fingerprint(Generated(3)) == fingerprint(Generated(3)) != fingerprint(Generated(4))
