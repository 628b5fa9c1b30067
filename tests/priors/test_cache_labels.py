"""The prior cache with the label providers: gt read back exactly (also resampled), same inputs ->
cached, --resume, noisy/sparse against their definitions, every-k nearest, listing and checking."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gsffkit.errors import PriorError
from gsffkit.frames import ResizedSource
from gsffkit.priors import build_priors, cached_priors, make_producer
from gsffkit.priors.cache import (
    CachedPriors,
    build_cache,
    list_caches,
    masks_from_labels,
    sequence_identity,
    verify_cache,
)
from gsffkit.priors.gt import gt_priors


@pytest.fixture(scope="module")
def room():
    from gsffkit.io.synthetic import open_synthetic

    return open_synthetic("room", width=64, height=48, num_frames=8)


def test_masks_from_labels_round_trip():
    lab = np.array([[0, 3, 3, 5], [0, 3, 5, 5], [7, 7, 7, 7]], np.int32)
    m = masks_from_labels(lab)
    assert m.mask_ids.dtype == np.int16
    # one mask per class, largest first (7 and 3 have 4 and 3 pixels); void is -1
    assert list(m.labels) == [7, 3, 5] and (m.mask_ids[lab == 0] == -1).all()
    lut = np.concatenate([[0], m.labels])
    assert np.array_equal(lut[m.mask_ids.astype(int) + 1], lab)
    assert m.boxes[1].tolist() == [1, 0, 3, 2]  # class 3: x 1..2, y 0..1 -> edges [1, 0, 3, 2]


def test_gt_cache_reads_back_the_labels_exactly(room, tmp_path):
    direct = gt_priors(room)
    prior, res = cached_priors("gt", room, tmp_path)
    assert not res.cached and res.frames_computed == len(room)
    assert prior.kind == "labels" and prior.num_classes == direct.num_classes
    assert prior.class_names == room.info.class_names
    for i in range(len(room)):
        got, ref = prior.get(i).labels, direct.get(i).labels
        assert got.dtype == np.int32 and np.array_equal(got, ref)
    # resampled to a run's size: the same labels ResizedSource gives (nearest neighbour)
    view = ResizedSource(room, (40, 30))
    small, _ = cached_priors("gt", room, tmp_path, size=(40, 30))
    for i in (0, 5):
        assert np.array_equal(small.get(i).labels, gt_priors(view).get(i).labels)


def test_same_inputs_are_cached_and_options_change_the_hash(room, tmp_path):
    a = build_cache(make_producer("gt", room), room, tmp_path)
    b = build_cache(make_producer("gt", room), room, tmp_path)
    assert b.cached and b.frames_computed == 0 and b.path == a.path
    c = build_cache(make_producer("gt", room, every=2), room, tmp_path)
    assert c.path != a.path and c.frames_total == 4
    m = json.loads((a.path / "manifest.json").read_text())
    assert m["sequence"]["id"] == sequence_identity(room)["id"] and m["kind"] == "gt"
    assert [r["index"] for r in m["frames"]] == list(range(8))


def test_every_k_serves_the_nearest_prior_frame(room, tmp_path):
    prior, _ = cached_priors("gt", room, tmp_path, options={"every": 3})  # frames 0, 3, 6
    assert np.array_equal(prior.get(1).labels, room[0].labels)
    assert np.array_equal(prior.get(2).labels, room[3].labels)
    assert np.array_equal(prior.get(7).labels, room[6].labels)


def test_resume_reuses_written_frames(room, tmp_path):
    producer = make_producer("noisy", room, ratio=0.2)

    class Stop(KeyboardInterrupt):
        pass

    calls = []

    def interrupt(ev):
        calls.append(ev.done)
        if ev.done == 3:
            raise Stop

    with pytest.raises(Stop):
        build_cache(producer, room, tmp_path, progress=interrupt, batch=1)
    partial = [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]
    assert len(partial) == 1 and len(list((partial[0] / "frames").iterdir())) == 3
    assert list_caches(tmp_path) == []  # a partial cache is not listed
    res = build_cache(make_producer("noisy", room, ratio=0.2), room, tmp_path, resume=True)
    assert res.frames_computed == 5 and not res.cached
    whole = build_cache(make_producer("noisy", room, ratio=0.2), room, tmp_path / "other")
    a, b = CachedPriors(res.path), CachedPriors(whole.path)
    for i in range(8):  # seeded per frame: a resumed build equals a fresh one
        assert np.array_equal(a.get(i).labels, b.get(i).labels)


def test_noisy_pixel_ratio(room, tmp_path):
    prior = build_priors("noisy", room, ratio=0.3, seed=1)
    for i in (0, 4):
        ref = np.asarray(room[i].labels)
        got = prior.get(i).labels
        labelled = ref > 0
        wrong = (got != ref) & labelled
        assert abs(wrong.sum() / labelled.sum() - 0.3) < 0.01
        assert (got[~labelled] == 0).all() and got.max() < prior.num_classes


def test_noisy_region_relabels_whole_regions(room):
    import cv2

    prior = build_priors("noisy", room, ratio=0.5, mode="region")
    ref = np.asarray(room[2].labels)
    got = prior.get(2).labels
    for c in np.unique(ref[ref > 0]):
        n, comp = cv2.connectedComponents((ref == c).astype(np.uint8), connectivity=8)
        for k in range(1, n):
            assert len(np.unique(got[comp == k])) == 1  # a region is changed as a whole or not at all
    assert (got != ref).any()


def test_sparse_frames_and_pixels(room):
    prior = build_priors("sparse", room, frames=0.25, pixels=0.5)
    have = [i for i in range(8) if prior.get(i) is not None]
    assert have == [0, 4]
    ref = np.asarray(room[4].labels)
    got = prior.get(4).labels
    kept = got > 0
    assert np.array_equal(got[kept], ref[kept])
    assert abs(kept.sum() / (ref > 0).sum() - 0.5) < 0.01


def test_verify_and_a_cache_of_another_sequence(room, tmp_path):
    from gsffkit.io.synthetic import open_synthetic

    res = build_cache(make_producer("gt", room), room, tmp_path)
    assert verify_cache(res.path).ok
    f = res.path / "frames" / "000003.npz"
    f.write_bytes(f.read_bytes()[:-10])
    bad = verify_cache(res.path)
    assert not bad.ok and "000003.npz" in bad.problems[0]
    other = open_synthetic("room", width=64, height=48, num_frames=8, seed=5)
    with pytest.raises(PriorError, match="was built for sequence") as e:
        cached_priors(str(res.path), other, tmp_path)
    assert "\n" not in str(e.value)


def test_bad_options_are_one_line_errors(room, tmp_path):
    with pytest.raises(PriorError, match="ratio"):
        make_producer("noisy", room, ratio=1.5)
    with pytest.raises(PriorError, match="mode"):
        make_producer("noisy", room, mode="blobs")
    with pytest.raises(PriorError, match="unknown config key"):
        make_producer("gt", room, evry=2)
    assert not any(tmp_path.iterdir())


def test_a_second_writer_of_a_cache_waits_then_finds_it(room, tmp_path):
    import threading

    from gsffkit.locks import entry_lock

    producer = make_producer("gt", room)
    first = build_cache(producer, room, tmp_path / "probe")  # the folder name the cache will have
    final = tmp_path / first.path.name
    held, release, results = threading.Event(), threading.Event(), []

    def hold_and_build():  # another writer: holds the lock, builds, releases
        with entry_lock(final, what="prior cache"):
            held.set()
            release.wait(10)
            results.append(build_cache(make_producer("gt", room), room, tmp_path))

    t = threading.Thread(target=hold_and_build)
    t.start()
    assert held.wait(10)
    second: list = []
    w = threading.Thread(target=lambda: second.append(build_cache(make_producer("gt", room), room, tmp_path)))
    w.start()
    w.join(0.5)
    assert w.is_alive() and not second  # waiting for the first writer
    release.set()
    t.join()
    w.join(30)
    assert not results[0].cached and second[0].cached and second[0].path == final
    assert verify_cache(final).ok
