"""evaluate_run end to end on a hand-built run whose metrics are known in advance."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gsffkit.errors import EvalError
from gsffkit.eval import AteProtocol, ate, evaluate_run
from tests.helpers import fakerun


@pytest.fixture(scope="module")
def gmap():
    return fakerun.make_map()


def test_exact_trajectory_and_known_image_offsets(tmp_path, gmap):
    poses = fakerun.gt_poses(8)
    store = fakerun.make_source(gmap, poses, rgb_offset=0.1, depth_offset=0.02)
    run = fakerun.make_run(tmp_path, gmap, poses)
    m = evaluate_run(run, store, every=5, render_settings=fakerun.settings())
    assert m.ate_rmse_cm == pytest.approx(0.0, abs=1e-9)
    assert [a.protocol.frames for a in m.ate] == ["all"]  # 2 keyframes < 3: keyframe ATE unavailable
    assert any(u.name == "ate[keyframes]" for u in m.unavailable)
    assert m.render.psnr_db == pytest.approx(20.0, abs=1e-3)  # rgb offset 0.1 on every valid pixel
    assert m.render.depth_l1_cm == pytest.approx(2.0, abs=1e-3)
    assert [f.index for f in m.render.frames] == [0, 5]
    assert m.semantic.miou == pytest.approx(1.0) and m.semantic.pixel_accuracy == pytest.approx(1.0)
    assert m.semantic.classes_used == (1, 2)
    assert any(u.name == "lpips" for u in m.unavailable)
    # the camera only translates: no rotation scale, and the reason is listed
    assert m.rotation_scale is None
    assert any(u.name == "rotation_scale" and "does not rotate" in u.reason for u in m.unavailable)
    saved = json.loads((run / "metrics.json").read_text())
    assert saved["ate"][0]["protocol"] == {"frames": "all", "align": "se3", "stat": "rmse",
                                            "positions": "camera_center"}
    assert saved["render"]["psnr_db"] == pytest.approx(m.render.psnr_db)
    md = (run / "report" / "report.md").read_text()
    assert "ATE RMSE [all]" in md and "LPIPS | unavailable" in md and "mIoU" in md
    assert json.loads((run / "report" / "report.json").read_text())["config"]["preset"] == "test"


def test_perturbed_trajectory_matches_ate_and_keyframes(tmp_path, gmap):
    poses = fakerun.gt_poses(8)
    rng = np.random.default_rng(0)
    est = poses.copy()
    est[:, :3, 3] += rng.normal(scale=0.01, size=(8, 3))
    store = fakerun.make_source(gmap, poses, invalid=(3,))
    run = fakerun.make_run(tmp_path, gmap, est, keyframes=(0, 2, 5, 7))
    m = evaluate_run(run, store, every=4, render_settings=fakerun.settings())
    valid = np.ones(8, bool)
    valid[3] = False
    want = ate(est, poses, valid=valid)
    assert m.ate[0].value_m == pytest.approx(want.value_m, rel=1e-12)
    assert m.ate[0].num_invalid_gt == 1 and m.ate[0].num_used == 7
    kf = ate(est, poses, keyframes=[0, 2, 5, 7], protocol=AteProtocol(frames="keyframes"))
    assert m.ate[1].value_m == pytest.approx(kf.value_m, rel=1e-12)
    assert m.rpe.num_pairs == 5  # pairs (2,3) and (3,4) skipped
    # wrong poses -> rendered images differ -> finite PSNR below the exact case
    assert 5 < m.render.psnr_db < 60


def test_rotation_scale_of_an_under_rotating_run(tmp_path, gmap):
    # the camera yaws 2 degrees a frame, the run's trajectory 1.8: rotation scale 0.9 in the
    # metrics, metrics.json and the report
    poses = fakerun.gt_poses(8)
    est = poses.copy()
    for i in range(8):
        for T, deg in ((poses, 2.0), (est, 1.8)):
            a = np.radians(deg * i)
            T[i, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    store = fakerun.make_source(gmap, poses)
    run = fakerun.make_run(tmp_path, gmap, est)
    m = evaluate_run(run, store, every=5, render_settings=fakerun.settings())
    assert m.rotation_scale == pytest.approx(0.9, abs=1e-9)
    assert json.loads((run / "metrics.json").read_text())["rotation_scale"] == pytest.approx(0.9, abs=1e-9)
    assert "| Rotation scale | 0.900 |" in (run / "report" / "report.md").read_text()


def test_store_at_higher_resolution_is_resized_like_the_run(tmp_path, gmap):
    poses = fakerun.gt_poses(6)
    store = fakerun.make_source(gmap, poses, rgb_offset=0.1, depth_offset=0.02, upsample=2)
    run = fakerun.make_run(tmp_path, gmap, poses, extra={"downscale": 2})
    m = evaluate_run(run, store, every=5, render_settings=fakerun.settings())
    assert m.render.resolution == (fakerun.W, fakerun.H)
    assert m.render.psnr_db == pytest.approx(20.0, abs=1e-3)
    assert m.render.depth_l1_cm == pytest.approx(2.0, abs=1e-3)
    assert m.semantic.miou == pytest.approx(1.0)


def test_inconsistent_run_is_rejected(tmp_path, gmap):
    poses = fakerun.gt_poses(6)
    run = fakerun.make_run(tmp_path, gmap, poses)
    store = fakerun.make_source(gmap, poses[:4], with_labels=False)
    with pytest.raises(EvalError, match="not in the store"):
        evaluate_run(run, store, render_settings=fakerun.settings(), write=False)


def test_render_settings_default_to_the_runs_own(tmp_path, gmap):
    # the run's far plane (1 m) culls the whole plane at 2 m: depth renders as 0 everywhere, so
    # depth L1 equals the mean GT depth; the defaults (far 100 m) would give ~0
    poses = fakerun.gt_poses(2)
    store = fakerun.make_source(gmap, poses)
    run = fakerun.make_run(tmp_path, gmap, poses, config={"engine": {"render": {"backend": "torch", "far": 1.0}}})
    m = evaluate_run(run, store, write=False)
    gt = store[0].depth
    assert m.render.depth_l1_cm == pytest.approx(100 * gt[gt > 0].mean(), rel=1e-4)
    assert m.render.backend == "torch"


def test_depth_l1_reads_depth_as_the_runs_mapping_fitted_it(tmp_path, gmap):
    """A run whose mapping fitted depth / alpha (config.json engine.mapping.normalised_depth) is
    scored on depth / alpha; other runs on the renderer's un-normalised depth (SplaTAM)."""
    import torch

    from gsffkit.engine.gaussians import GaussianMap

    thin = GaussianMap(means=gmap.means, log_scales=gmap.log_scales,
                       opacity_logits=torch.full_like(gmap.opacity_logits, -0.5), colors=gmap.colors,
                       features=gmap.features, created_at=gmap.created_at)
    poses = fakerun.gt_poses(2)
    store = fakerun.make_source(thin, poses)  # GT depth: the un-normalised render
    out = fakerun.render_frame(thin, poses[0])
    gt = store[0].depth
    a = out.alpha.numpy()
    assert 0.5 < float(np.median(a[gt > 0])) < 0.95
    expected_plain_gap = 100 * np.abs(out.depth.numpy() / np.maximum(a, 1e-8) - gt)[(gt > 0) & (a >= 0.5)].mean()
    assert expected_plain_gap > 1.0  # the two conventions differ by centimetres here
    expected = 100 * np.abs(np.where(a >= 0.5, out.depth.numpy() / a, 0) - gt)[gt > 0].mean()
    engine = {"render": {"backend": "torch"}, "mapping": {"normalised_depth": True}}
    m = evaluate_run(fakerun.make_run(tmp_path / "n", thin, poses, config={"engine": engine}), store, write=False)
    assert m.render.depth_normalised and m.render.frames[0].depth_l1_cm == pytest.approx(expected, rel=1e-4)
    assert "divided by alpha" in m.render.to_dict()["protocols"]["depth_l1"]
    plain = evaluate_run(fakerun.make_run(tmp_path / "p", thin, poses), store, write=False)
    assert not plain.render.depth_normalised and plain.render.depth_l1_cm == pytest.approx(0.0, abs=1e-3)
