"""Text priors end to end on tiny random GroundingDINO / SAM / CLIP-text models (real loading
and inference code), oracle-text against its definition, and the bad-folder / vocabulary errors."""

from __future__ import annotations

import numpy as np
import pytest

from gsffkit.errors import PriorError
from gsffkit.priors import cached_priors, make_producer
from gsffkit.priors.cache import read_manifest
from gsffkit.priors.encoders import load_text_encoder
from gsffkit.priors.text import nms

pytest.importorskip("transformers")


@pytest.fixture(scope="module")
def room():
    from gsffkit.io.synthetic import open_synthetic

    return open_synthetic("room", width=64, height=48, num_frames=3)


def test_text_priors_end_to_end(room, tiny_models, tmp_path):
    opts = {**{k: str(v) for k, v in tiny_models.items()}, "box_threshold": 0.0, "max_detections": 5,
            "device": "cpu", "batch": 2}
    prior, res = cached_priors("text", room, tmp_path, options=opts)
    assert not res.cached and res.frames_computed == 3
    enc = load_text_encoder(str(tiny_models["text_encoder"]), "cpu")
    names = room.info.class_names
    voc = prior.vocabulary
    assert prior.kind == "features" and voc.names == names and voc.encoder == enc.name
    assert prior.feature_dim == enc.dim == 24
    # fp16 storage of the unit embeddings
    np.testing.assert_allclose(voc.embeddings, enc.encode(list(names)), atol=1e-3)
    m = read_manifest(res.path)
    assert m["encoder"] == enc.name and m["output"] == "features"
    assert all(0 < r["masks"] <= 5 for r in m["frames"])
    with np.load(res.path / m["frames"][0]["file"]) as z:
        ids, labels, scores = z["mask_ids"], z["labels"], z["scores"]
    assert ids.dtype == np.int16 and ids.shape == (48, 64)
    assert set(labels) <= set(range(1, len(names)))  # void is never assigned
    pf = prior.get(0)
    assert pf.features.shape == (48, 64, 24) and pf.features.dtype == np.float32
    k = ids.astype(int)
    hit = k >= 0
    np.testing.assert_allclose(pf.features[hit], voc.embeddings[labels[k[hit]]])
    assert (pf.features[~hit] == 0).all() and (pf.confidence[~hit] == 0).all()
    np.testing.assert_allclose(pf.confidence[hit], scores[k[hit]])
    again = make_producer("text", room, **opts)
    from gsffkit.priors.cache import build_cache

    assert build_cache(again, room, tmp_path).cached


def test_text_priors_chunk_long_vocabularies(room, tiny_models, tmp_path):
    names = tmp_path / "names.txt"
    names.write_text("\n".join(f"object number {i}" for i in range(30)) + "\n")
    p = make_producer("text", room, **{k: str(v) for k, v in tiny_models.items()}, vocab=str(names),
                      prompt_names=7, device="cpu")
    p.prepare()
    assert len(p._chunks) == 5
    covered = sorted(i for _, spans in p._chunks for i, _ in spans)
    assert covered == list(range(30))


def test_missing_and_wrong_model_folders(room, tiny_models, tmp_path, monkeypatch):
    monkeypatch.delenv("GSFFKIT_DETECTOR", raising=False)
    with pytest.raises(PriorError, match="pass -o detector=PATH or set GSFFKIT_DETECTOR"):
        make_producer("text", room, segmenter=str(tiny_models["segmenter"]))
    with pytest.raises(PriorError, match="does not exist"):
        make_producer("text", room, detector=str(tmp_path / "gone"), segmenter=str(tiny_models["segmenter"]))
    with pytest.raises(PriorError, match="holds a 'sam' model, not GroundingDINO") as e:
        make_producer("text", room, detector=str(tiny_models["segmenter"]), segmenter=str(tiny_models["segmenter"]))
    assert "\n" not in str(e.value)
    monkeypatch.setenv("GSFFKIT_DETECTOR", str(tiny_models["detector"]))
    monkeypatch.setenv("GSFFKIT_SEGMENTER", str(tiny_models["segmenter"]))
    assert make_producer("text", room).detector_dir.name == "gdino"


@pytest.mark.parametrize("text,match", [("chair\n\ntable\n", "empty name on line 2"),
                                        ("chair\ntable\nChair\n", "'Chair' on line 3 repeats line 1")])
def test_bad_vocabulary_files(room, tiny_models, tmp_path, text, match):
    f = tmp_path / "v.txt"
    f.write_text(text)
    with pytest.raises(PriorError, match=match):
        make_producer("oracle-text", room, vocab=str(f), text_encoder=str(tiny_models["text_encoder"]))
    assert [p.name for p in tmp_path.iterdir()] == ["v.txt"]


def test_builtin_vocabularies_are_clean():
    from gsffkit.priors.vocab import BUILTIN, check_names

    for name, names in BUILTIN.items():
        assert check_names(names, name) == names
    assert len(BUILTIN["scannet20"]) == 20 and len(BUILTIN["nyu40"]) == 40


def test_oracle_text_follows_its_definition(room, tiny_models, tmp_path):
    enc = str(tiny_models["text_encoder"])
    clean, _ = cached_priors("oracle-text", room, tmp_path, options={"missed": 0, "swap": 0, "jitter": 0,
                                                                      "min_area": 0, "text_encoder": enc})
    voc = clean.vocabulary
    lab = np.asarray(room[1].labels)
    pf = clean.get(1)
    # no corruption: every labelled pixel holds its own class's embedding (label index == class id)
    np.testing.assert_allclose(pf.features[lab > 0], voc.embeddings[lab[lab > 0]])
    assert (pf.confidence[lab == 0] == 0).all() and (pf.confidence[lab > 0] == 1).all()
    noisy, _ = cached_priors("oracle-text", room, tmp_path, options={"missed": 0.5, "swap": 0.0, "jitter": 0,
                                                                      "min_area": 0, "text_encoder": enc})
    got = noisy.get(1)
    covered = got.confidence > 0
    assert covered.sum() < (lab > 0).sum()  # missed regions leave holes
    np.testing.assert_allclose(got.features[covered], voc.embeddings[lab[covered]])


def test_nms_keeps_the_best_of_overlapping_boxes():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 10, 10], [20, 20, 30, 30]], float)
    assert nms(boxes, np.array([0.5, 0.9, 0.1]), 0.5).tolist() == [1, 2]
