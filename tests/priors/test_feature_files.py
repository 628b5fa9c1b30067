"""``--priors features``: the user's maps matched by index or stem, stored fp16 or PCA-compressed,
and each malformed input a one-line error before anything is written."""

from __future__ import annotations

import numpy as np
import pytest

from gsffkit.errors import PriorError
from gsffkit.priors import cached_priors, make_producer


@pytest.fixture(scope="module")
def room():
    from gsffkit.io.synthetic import open_synthetic

    return open_synthetic("room", width=32, height=24, num_frames=4)


def _maps(n=4, h=6, w=8, m=5, seed=0):
    g = np.random.default_rng(seed)
    return [g.normal(size=(h, w, m)).astype(np.float32) for _ in range(n)]


def test_npy_maps_by_index_round_trip(room, tmp_path):
    d = tmp_path / "feats"
    d.mkdir()
    maps = _maps()
    for i, a in enumerate(maps):
        np.save(d / f"frame-{i:04d}.npy", a)
    prior, res = cached_priors("features", room, tmp_path / "c", options={"path": str(d)})
    assert prior.kind == "features" and prior.feature_dim == 5 and prior.vocabulary is None
    for i, a in enumerate(maps):
        got = prior.get(i).features
        assert got.shape == (6, 8, 5) and got.dtype == np.float32  # the prior's own resolution
        np.testing.assert_array_equal(got, a.astype(np.float16).astype(np.float32))


def test_pt_chw_and_npz_with_pca(room, tmp_path):
    torch = pytest.importorskip("torch")
    d = tmp_path / "feats"
    d.mkdir()
    g = np.random.default_rng(1)
    basis = g.normal(size=(2, 12)).astype(np.float32)
    maps = [(g.normal(size=(6, 8, 2)) @ basis + 3.0).astype(np.float32) for _ in range(4)]  # rank-2 data
    for i, a in enumerate(maps):
        torch.save(torch.from_numpy(np.moveaxis(a, -1, 0).copy()), d / f"{i}.pt")
    prior, _ = cached_priors("features", room, tmp_path / "c", options={"path": str(d), "rank": 2})
    for i, a in enumerate(maps):
        np.testing.assert_allclose(prior.get(i).features, a, atol=0.02 * np.abs(a).max())
    d2 = tmp_path / "npz"
    d2.mkdir()
    for i, a in enumerate(maps[:2]):
        np.savez(d2 / f"{i:06d}.npz", features=a)
    p2, _ = cached_priors("features", room, tmp_path / "c2", options={"path": str(d2)})
    # frames 2 and 3 have no file: the nearest prior frame (1) serves them
    np.testing.assert_allclose(p2.get(3).features, maps[1], atol=0.01)


def _case(d, kind):
    maps = _maps()
    if kind == "shape":
        maps[2] = maps[2][:, :5]
    elif kind == "dtype":
        maps[1] = (maps[1] * 10).astype(np.int32)
    elif kind == "nan":
        maps[3][0, 0, 0] = np.nan
    elif kind == "count":
        maps.append(maps[0])  # a fifth file for a 4-frame sequence
    for i, a in enumerate(maps):
        np.save(d / f"{i:04d}.npy", a)


@pytest.mark.parametrize("kind,match", [("shape", "differs from the first file's"), ("dtype", "dtype is int32"),
                                        ("nan", "NaN or inf"), ("count", "matches no frame")])
def test_bad_feature_files(room, tmp_path, kind, match):
    d = tmp_path / "feats"
    d.mkdir()
    _case(d, kind)
    with pytest.raises(PriorError, match=match) as e:
        cached_priors("features", room, tmp_path / "cache", options={"path": str(d)})
    assert "\n" not in str(e.value) and "path=" in str(e.value)
    assert not (tmp_path / "cache").exists()


def test_missing_folder_option(room):
    with pytest.raises(PriorError, match="-o path=FOLDER"):
        make_producer("features", room)


def test_names_give_the_features_a_vocabulary(room, tmp_path):
    pytest.importorskip("transformers")
    from gsffkit.priors.encoders import load_text_encoder

    from .conftest import build_clip_text

    enc_dir = build_clip_text(tmp_path / "clip")  # 24-d projection
    names = tmp_path / "names.txt"
    names.write_text("chair\ntable\nlamp\n")
    d = tmp_path / "feats"
    d.mkdir()
    for i, a in enumerate(_maps(m=24)):
        np.save(d / f"{i}.npy", a)
    prior, _ = cached_priors("features", room, tmp_path / "c", options={"path": str(d), "names": str(names),
                                                                        "text_encoder": str(enc_dir)})
    enc = load_text_encoder(str(enc_dir), "cpu")
    assert prior.vocabulary.names == ("chair", "table", "lamp") and prior.vocabulary.encoder == enc.name
    np.testing.assert_allclose(prior.vocabulary.embeddings, enc.encode(["chair", "table", "lamp"]), atol=1e-3)
    with pytest.raises(PriorError, match="gives 24-d embeddings but the features are 5-d"):
        d5 = tmp_path / "f5"
        d5.mkdir()
        for i, a in enumerate(_maps()):
            np.save(d5 / f"{i}.npy", a)
        cached_priors("features", room, tmp_path / "c5", options={"path": str(d5), "names": str(names),
                                                                  "text_encoder": str(enc_dir)})
    assert not (tmp_path / "c5").exists() or not any((tmp_path / "c5").iterdir())
