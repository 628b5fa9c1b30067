"""Feature priors (paper eq. 11-12): the 1x1 decoder, its checkpoint, and label decoding."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gsffkit.engine import checkpoint as ckpt
from gsffkit.engine import features as feat
from gsffkit.engine import mapping
from gsffkit.engine.features import FeatureConfig, FeatureDecoder, FeatureView
from gsffkit.engine.gaussians import GaussianMap
from gsffkit.engine.mapping import MappingConfig
from gsffkit.engine.render import RenderSettings
from gsffkit.engine.slam import FrameTracked, run_slam
from gsffkit.errors import PriorError
from gsffkit.structures import Intrinsics, PriorFrame, Vocabulary
from tests.helpers.slam_config import tiny_config

INTR = Intrinsics(30.0, 30.0, 12.0, 8.0, 24, 16)
SETTINGS = RenderSettings()


def unit_rows(n: int, m: int, seed: int) -> np.ndarray:
    e = np.random.default_rng(seed).normal(size=(n, m)).astype(np.float32)
    return e / np.linalg.norm(e, axis=1, keepdims=True)


class EmbeddingPriors:
    """A test-side feature prior: each GT label id -> a fixed random unit vector (void: confidence 0)."""

    kind = "features"
    num_classes = 0

    def __init__(self, source, names, dim: int = 8, seed: int = 0, every: int = 1):
        self.source, self.feature_dim, self.every = source, dim, every
        self.vocabulary = Vocabulary(tuple(names), unit_rows(len(names), dim, seed), "fake:unit-rows")

    def get(self, index: int) -> PriorFrame | None:
        if index % self.every:
            return None
        lab = np.asarray(self.source[index].labels)
        return PriorFrame(index, features=self.vocabulary.embeddings[lab],
                          confidence=(lab > 0).astype(np.float32))


def toy_map(feature_dim: int = 4) -> tuple[GaussianMap, torch.Tensor]:
    H, W = INTR.height, INTR.width
    gmap, _ = mapping.grow(GaussianMap.empty(feature_dim), torch.full((H, W, 3), 0.5), torch.full((H, W), 2.0),
                           INTR, torch.eye(4), None, MappingConfig(rho_pc=1.0, init_opacity_logit=3.0),
                           torch.Generator().manual_seed(0), 0)
    labels = torch.ones(H, W, dtype=torch.int64)
    labels[:, W // 2:] = 2
    return gmap, labels


def inner_mask(labels: torch.Tensor) -> torch.Tensor:
    W = labels.shape[1]
    inner = torch.zeros_like(labels, dtype=torch.bool)
    inner[2:-2, 2:W // 2 - 2] = True
    inner[2:-2, W // 2 + 2:-2] = True
    return inner


def test_decoder_learns_a_known_linear_map_and_geometry_stays_bit_identical():
    N, M = 4, 6
    gmap, labels = toy_map(N)
    # targets from a known linear map of a known per-region field: t = A g + c
    g = torch.Generator().manual_seed(3)
    A, c = torch.randn(M, N, generator=g), torch.randn(M, generator=g) * 0.1
    field = torch.tensor([[0.0] * N, [1.0, 0.0, 0.5, 0.0], [0.0, 1.0, 0.0, -0.5]])
    target = field[labels] @ A.T + c
    conf = torch.ones(labels.shape)
    conf[0, :] = 0.0  # a row with confidence 0: ignored
    target[0, :] = 100.0
    geom = {k: v.clone() for k, v in gmap.tensors().items() if k != "features"}
    dec = FeatureDecoder.new(N, M, seed=0)
    view = FeatureView(INTR, torch.eye(4), target, conf)
    new, dec2, stats = feat.optimise_feature_priors(gmap, dec, [view], FeatureConfig(iterations=150, lr=0.05,
                                                                                       decoder_lr=0.05),
                                                    SETTINGS, torch.Generator().manual_seed(0))
    assert stats.renders == 150
    for k, v in geom.items():
        assert torch.equal(getattr(new, k), v), k  # the feature gradient never reaches geometry
    out = mapping.render_map(new, INTR, torch.eye(4), SETTINGS, render_features=True)
    decoded = dec2(out.features)
    inner = inner_mask(labels)
    err = (decoded[inner] - target[inner]).abs().mean()
    scale = target[inner].abs().mean()
    assert float(err) < 0.05 * float(scale)
    assert not torch.equal(dec2.weight, dec.weight) and int(dec2.adam["step"]) == 150
    # confidence 0 pixels did not pull the map toward their 100s
    assert float(decoded[0].abs().max()) < 10.0


def test_feature_loss_hand_computed():
    d = torch.tensor([[[1.0, 2.0], [0.0, 0.0]]])  # [1, 2, 2]
    t = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]])
    conf = torch.tensor([[0.25, 0.75]])
    expected = (0.25 * 1.5 + 0.75 * 1.0) / 1.0
    assert float(feat.feature_loss(d, t, conf)) == pytest.approx(expected)
    assert float(feat.feature_loss(d, t, None)) == pytest.approx(1.25)
    assert float(feat.feature_loss(d, t, torch.zeros(1, 2))) == 0.0


def test_eq12_softmax_hand_computed():
    decoded = torch.tensor([[0.6, 0.8, 0.0]])
    q = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)
    z = [math.exp(0.6), math.exp(0.8), math.exp(0.0)]
    p = feat.vocabulary_probabilities(decoded, q)
    assert p[0].tolist() == pytest.approx([v / sum(z) for v in z], rel=1e-6)
    # per Gaussian: decode each Gaussian's feature, then eq. 12
    dec = FeatureDecoder(torch.eye(3)[:, :2], torch.tensor([0.0, 0.0, 0.1]), {})
    per_g = feat.vocabulary_probabilities(dec(torch.tensor([[0.6, 0.8]])), q)
    z = [math.exp(0.6), math.exp(0.8), math.exp(0.1)]
    assert per_g[0].tolist() == pytest.approx([v / sum(z) for v in z], rel=1e-6)


def test_vocabulary_class_ids_by_name_and_void_never_predicted():
    ids = feat.vocabulary_class_ids(["void", "Trash bin", "chair", "unicorn"], ["void", "chair", "trash_bin"])
    assert ids.tolist() == [0, 2, 1, -1]
    q = np.eye(4, dtype=np.float32)
    decoded = torch.tensor([[1.0, 0.2, 0.1, 0.0], [0.0, 0.1, 0.2, 0.9]])  # void / unmatched highest
    assert feat.decode_vocabulary_labels(decoded, q, ids).tolist() == [2, 1]
    with pytest.raises(PriorError, match="vocabulary"):
        feat.decode_vocabulary_labels(decoded, q, np.array([0, -1, -1, -1]))


def test_feature_view_resolution_and_bad_input():
    w2c = torch.eye(4)
    small = PriorFrame(7, features=np.ones((8, 12, 3), np.float32), confidence=np.ones((8, 12), np.float32))
    v = feat.feature_view(small, INTR, w2c, 3)
    assert (v.intrinsics.width, v.intrinsics.height) == (12, 8) and v.intrinsics.fx == pytest.approx(15.0)
    big = np.zeros((32, 48, 3), np.float32)
    big[:, 24:] = 1.0
    v = feat.feature_view(PriorFrame(7, features=big), INTR, w2c, 3)
    assert v.intrinsics == INTR and tuple(v.target.shape) == (16, 24, 3) and v.confidence is None
    assert float(v.target[:, :11].max()) == 0.0 and float(v.target[:, 13:].min()) == 1.0
    assert feat.feature_view(PriorFrame(7), INTR, w2c, 3) is None
    nan = np.ones((8, 12, 3), np.float32)
    nan[0, 0, 0] = np.nan
    for pf, what in ((PriorFrame(7, features=nan), "NaN"), (PriorFrame(7, features=np.ones((8, 12, 4), np.float32)),
                                                            "shape"),
                     (PriorFrame(7, features=np.ones((8, 12, 3), np.int32)), "float"),
                     (PriorFrame(7, features=np.ones((8, 12, 3), np.float32), confidence=np.full((8, 12), 2.0)),
                      r"\[0, 1\]")):
        with pytest.raises(PriorError, match=what) as exc:
            feat.feature_view(pf, INTR, w2c, 3)
        assert "frame=7" in str(exc.value)


def test_check_prior_accepts_features():
    feat.check_prior("features", 0, 16, 8)
    with pytest.raises(PriorError, match="feature_dim"):
        feat.check_prior("features", 0, 16, 0)


@pytest.fixture(scope="module")
def room8():
    from gsffkit.io.synthetic import CLASS_NAMES, open_synthetic

    src = open_synthetic("room", width=64, height=48, num_frames=8)
    return src, [src[i].observation() for i in range(len(src))], CLASS_NAMES


class Kill(Exception):
    pass


def test_feature_prior_run_checkpoint_round_trip_and_bit_identical_resume(room8, tmp_path):
    src, obs, names = room8
    cfg = tiny_config(**{"keyframes.max_interval": 3})
    full = run_slam(obs, EmbeddingPriors(src, names), cfg, checkpoint_dir=tmp_path / "a")
    assert full.decoder is not None and full.decoder.vocabulary.names == tuple(names)
    assert full.counts.get("feature_renders", 0) > 0
    loaded = ckpt.load_decoder(tmp_path / "a")
    for k, v in full.decoder.tensors().items():
        assert torch.equal(v, loaded.tensors()[k]), k
    assert loaded.vocabulary.encoder == "fake:unit-rows"

    def killer(ev):
        if isinstance(ev, FrameTracked) and ev.position == 4:
            raise Kill()

    with pytest.raises(Kill):
        run_slam(obs, EmbeddingPriors(src, names), cfg, callback=killer, checkpoint_dir=tmp_path / "b")
    resumed = run_slam(obs, EmbeddingPriors(src, names), cfg, checkpoint_dir=tmp_path / "b", resume=True)
    assert np.array_equal(full.world_to_cam, resumed.world_to_cam)
    for k, v in full.gmap.tensors().items():
        assert torch.equal(v, getattr(resumed.gmap, k)), k
    for k, v in full.decoder.tensors().items():
        assert torch.equal(v, resumed.decoder.tensors()[k]), k
    # a label-prior run writes no decoder
    run_slam(obs[:2], None, cfg, checkpoint_dir=tmp_path / "c")
    assert ckpt.load_decoder(tmp_path / "c") is None and not (tmp_path / "c" / ckpt.DECODER).exists()


def test_damaged_decoder_file_is_one_line_error(room8, tmp_path):
    src, obs, names = room8
    run_slam(obs[:2], EmbeddingPriors(src, names), tiny_config(), checkpoint_dir=tmp_path)
    p = tmp_path / ckpt.DECODER
    data = bytearray(p.read_bytes())
    data[-1] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(Exception, match="decoder.safetensors") as exc:
        ckpt.load_decoder(tmp_path)
    assert "\n" not in str(exc.value)


def test_eval_decodes_a_feature_prior_run_through_eq12_by_class_name(tmp_path):
    """A run whose decoder maps one-hot features onto vocabulary embeddings listed in another order
    than the store's class ids: eval's mIoU is exact only if entries are mapped by name."""
    import json

    from safetensors.torch import save_file

    from gsffkit.eval import evaluate_run
    from tests.helpers.fakerun import gt_poses, make_map, make_run, make_source

    poses = gt_poses(3)
    store = make_source(make_map(), poses)  # GT labels: 1 left (x < 0), 2 right
    gmap = make_map()
    cls = torch.where(gmap.means[:, 0] < 0, 1, 2)
    gmap.features = torch.nn.functional.one_hot(cls, 4).float()
    run = make_run(tmp_path, gmap, poses, num_classes=0)
    names = ("right", "void", "left")  # not the store's id order
    emb = np.eye(3, 5, dtype=np.float32)
    weight = torch.zeros(5, 4)
    weight[:, 1], weight[:, 2] = torch.as_tensor(emb[2]), torch.as_tensor(emb[0])  # left -> "left", right -> "right"
    dec = FeatureDecoder(weight, torch.zeros(5), {}, Vocabulary(names, emb, "fake"))
    save_file(dec.tensors(), str(run / "checkpoint" / ckpt.DECODER))
    (run / "checkpoint" / "state.json").write_text(json.dumps(
        {"decoder": {"in_dim": 4, "out_dim": 5, "vocabulary": list(names), "encoder": "fake"}}))
    m = evaluate_run(run, store, every=1, write=False)
    assert m.semantic is not None and m.semantic.miou == pytest.approx(1.0)
    assert m.semantic.num_pixels > 0
    # swapping the two columns swaps every prediction: IoU 0
    weight[:, 1], weight[:, 2] = torch.as_tensor(emb[0]), torch.as_tensor(emb[2])
    save_file(FeatureDecoder(weight, torch.zeros(5), {}, dec.vocabulary).tensors(), str(run / "checkpoint" / ckpt.DECODER))
    assert evaluate_run(run, store, every=1, write=False).semantic.miou == pytest.approx(0.0)
