"""report/index.html: every section and figure present, self-contained (no network, PNG data
URIs that decode), the figures drawn from the evaluation's own numbers and images, LPIPS's
"not computed" reasons, and the page opened in headless chromium (screenshot, every image
decoded, no console error) through a small DevTools-protocol client over --remote-debugging-pipe.
"""

from __future__ import annotations

import base64
import dataclasses
import fcntl
import html.parser
import io
import json
import os
import select
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from gsffkit.errors import EvalError, MissingExtraError
from gsffkit.eval import evaluate_run
from gsffkit.eval.html import SECTIONS
from gsffkit.eval.plots import figures_for
from gsffkit.eval.report import metrics_table
from gsffkit.runinfo import read_run_info
from tests.helpers import fakerun

PIL = pytest.importorskip("PIL.Image", reason="Pillow (a matplotlib dependency) reads the PNGs back")
pytest.importorskip("matplotlib", reason="the report's figures need the eval extra's matplotlib")

ALL_FIGURES = ["trajectory", "ate", "render", "images", "iou", "confusion", "quality", "timings"]
N = 8  # processed frames
DEGRADED = 5  # the frame the fake tracking-quality record flags


def _quality():
    per = [{"position": i, "index": i, "residual": None if i == 0 else 0.01 * (1 + i % 3),
            "inlier_ratio": None if i == 0 else (0.4 if i == DEGRADED else 0.95), "iterations": 4 + i,
            "converged": True, "degraded": "inliers" if i == DEGRADED else ""} for i in range(N)]
    return {"frames": N, "degraded_frames": 1, "first_degraded_index": DEGRADED, "median_inlier_ratio": 0.95,
            "min_inlier_ratio": 0.4, "not_converged": 0, "rule": "A frame is flagged when its ratio is low.",
            "per_frame": per}


class _Page(html.parser.HTMLParser):
    """Tags and attributes of a page, read with the standard library's HTML parser."""

    def __init__(self):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data):
        self.text.append(data)

    def find(self, tag):
        return [a for t, a in self.tags if t == tag]


def _parse(text: str) -> _Page:
    p = _Page()
    p.feed(text)
    return p


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """A perturbed trajectory (so ATE per frame is not zero), one invalid GT pose, semantics,
    timings and a tracking-quality record with one degraded frame; evaluated on frames 0, 2, 4, 6."""
    root = tmp_path_factory.mktemp("report")
    gmap = fakerun.make_map()
    poses = fakerun.gt_poses(N)
    est = poses.copy()
    est[:, :3, 3] += np.random.default_rng(1).normal(scale=0.004, size=(N, 3))
    src = fakerun.make_source(gmap, poses, rgb_offset=0.1, depth_offset=0.02, invalid=(3,))
    run = fakerun.make_run(root, gmap, est, keyframes=(0, 3, 6),
                           extra={"resolution": [fakerun.W, fakerun.H], "tracking_quality": _quality()},
                           config={"engine": {"render": {"backend": "torch"},
                                              "tracking": {"quality_min_inliers": 0.5}}})
    info = json.loads((run / "run.json").read_text())
    info["timings_s"] = {"tracking": 0.6, "mapping": 1.5, "features": 0.2, "total": 2.4}
    (run / "run.json").write_text(json.dumps(info))
    m = evaluate_run(run, src, every=2)
    page = (run / "report" / "index.html").read_text()
    return {"run": run, "metrics": m, "html": page, "source": src, "est": est, "gt": poses}


def test_every_section_and_figure_is_present(report):
    m, page = report["metrics"], _parse(report["html"])
    ids = [a.get("id") for t, a in page.tags if t == "section"]
    assert ids == [sid for sid, _ in SECTIONS]
    imgs = page.find("img")
    assert [a["id"] for a in imgs] == [f"img-{k}" for k in ALL_FIGURES]
    assert [a["content"] for a in page.find("meta") if a.get("name") == "gsffkit-figures"] == [str(len(ALL_FIGURES))]
    assert page.find("svg") == []
    text = " ".join(page.text)
    for name, value, proto in metrics_table(m):  # every metric of report.md, with its protocol
        assert name in text and value in text and proto in text
    assert "not computed: no weights given" in text  # LPIPS without weights
    for stage in ("tracking", "mapping", "features", "evaluation"):
        assert stage in text
    assert "A frame is flagged when its ratio is low." in text and "inliers" in text  # the degraded frame's row
    for line in (report["run"] / "report" / "report.md").read_text().splitlines():
        if line.startswith("| ") and "---" not in line and "protocol" not in line:
            first = line.split("|")[1].strip().replace("\\|", "|")
            assert first in text, first  # report.md's rows (summary, metrics, IoU, timings, config) are all here


def test_page_is_self_contained_and_images_are_pngs(report):
    page = _parse(report["html"])
    assert page.find("link") == [] and all("src" not in a for a in page.find("script"))
    for tag, attrs in page.tags:
        for key in ("src", "href"):
            if key in attrs:
                v = attrs[key]
                assert not v.startswith(("http:", "https:", "//", "file:")), (tag, v)
                assert key == "src" or v.startswith("#"), v  # only in-page links
    assert "url(" not in report["html"] and "@import" not in report["html"]
    for a in page.find("img"):
        prefix = "data:image/png;base64,"
        assert a["src"].startswith(prefix)
        data = base64.b64decode(a["src"][len(prefix):], validate=True)
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        im = PIL.open(io.BytesIO(data))
        im.verify()  # Pillow's own check of the chunks and CRCs
        im = PIL.open(io.BytesIO(data))
        assert im.size[0] == 900 and 100 < im.size[1] < 1000, im.size
        assert np.asarray(im.convert("L")).std() > 5  # not a blank canvas


def test_figures_use_the_evaluations_numbers_and_images(report):
    m, src = report["metrics"], report["source"]
    td = m.details.trajectory
    valid = np.ones(N, bool)
    valid[3] = False
    assert np.isnan(td.error_m[3]) and np.isfinite(td.error_m[valid]).all()
    # the per-frame errors are the ones the headline ATE is the RMSE of
    assert np.sqrt(np.mean(td.error_m[valid] ** 2)) == pytest.approx(m.ate[0].value_m, rel=1e-12)
    al = m.ate[0].alignment
    want = np.linalg.norm(al.apply_points(report["est"][:, :3, 3]) - report["gt"][:, :3, 3], axis=1)
    np.testing.assert_allclose(td.error_m[valid], want[valid], rtol=1e-12)
    assert td.keyframe.tolist() == [i in (0, 3, 6) for i in range(N)]
    ims = m.details.images
    assert [f.index for f in ims] == [0, 2, 4, 6]  # report_frames=4 of the 4 evaluated frames
    for f in ims:
        np.testing.assert_array_equal(f.gt_rgb, src[f.index].rgb)
        np.testing.assert_array_equal(f.gt_labels, src[f.index].labels)
        assert f.rgb.shape == f.gt_rgb.shape and f.labels.shape == f.gt_labels.shape
    info = read_run_info(report["run"])
    assert figures_for(m, info) == ALL_FIGURES
    no_extras = dataclasses.replace(info, extra={}, timings_s={})
    assert figures_for(m, no_extras) == [k for k in ALL_FIGURES if k not in ("quality", "timings")]


def test_image_capture_is_capped_in_size():
    from gsffkit.eval.records import FrameImages

    rgb = torch.rand(480, 640, 3)
    depth = torch.rand(480, 640)
    lab = np.random.default_rng(0).integers(0, 5, (480, 640)).astype(np.int32)
    f = FrameImages.capture(7, rgb, rgb, depth, depth, lab, lab, max_width=320)
    assert f.gt_rgb.shape == (240, 320, 3) and f.depth.shape == (240, 320) and f.labels.dtype == np.int32
    assert set(np.unique(f.labels)) <= set(range(5))  # nearest: no blended class ids
    np.testing.assert_allclose(f.gt_rgb.mean(), float(rgb.mean()), atol=1e-3)  # area averaging


def test_report_without_semantics_says_why(tmp_path):
    gmap = fakerun.make_map(n_side=8)
    poses = fakerun.gt_poses(3)
    src = fakerun.make_source(gmap, poses, with_labels=False)
    run = fakerun.make_run(tmp_path, gmap, poses)
    m = evaluate_run(run, src, every=2, render_settings=fakerun.settings())
    page = (run / "report" / "index.html").read_text()
    assert [a["id"] for a in _parse(page).find("img")] == [
        "img-trajectory", "img-ate", "img-render", "img-images", "img-timings"]
    assert "No semantic figure: the store has no labels." in page
    assert m.semantic is None


def test_report_without_ground_truth_or_map_says_why(tmp_path):
    gmap = fakerun.make_map(n_side=8)
    poses = fakerun.gt_poses(4)
    src = fakerun.make_source(gmap, poses, invalid=(0, 1, 2, 3))
    run = fakerun.make_run(tmp_path, gmap, poses)
    m = evaluate_run(run, src, every=2, render_settings=fakerun.settings())
    page = _parse((run / "report" / "index.html").read_text())
    assert "img-ate" not in [a["id"] for a in page.find("img")] and "img-trajectory" in [
        a["id"] for a in page.find("img")]
    assert "No ATE per frame: the sequence has no valid ground-truth pose." in " ".join(page.text)
    assert "not aligned: no ground truth" in " ".join(page.text) and np.isnan(m.details.trajectory.error_m).all()
    shutil.rmtree(run / "checkpoint")
    evaluate_run(run, src, every=2, render_settings=fakerun.settings())
    page = _parse((run / "report" / "index.html").read_text())
    text = " ".join(page.text)
    assert [a["id"] for a in page.find("img")] == ["img-trajectory", "img-timings"]
    assert "No rendering figure: no map checkpoint at" in text and "No semantic figure: no map checkpoint" in text


def test_report_of_a_two_frame_run_says_why_there_is_no_ate(tmp_path):
    gmap = fakerun.make_map(n_side=6)
    poses = fakerun.gt_poses(2)
    run = fakerun.make_run(tmp_path, gmap, poses, keyframes=(0,))
    evaluate_run(run, fakerun.make_source(gmap, poses), every=1, render_settings=fakerun.settings())
    page = _parse((run / "report" / "index.html").read_text())
    assert "No ATE per frame: alignment needs at least 3 positions, got 2 (param=frames)." in " ".join(page.text)
    assert "img-trajectory" in [a["id"] for a in page.find("img")]


def test_report_without_matplotlib_keeps_the_tables(tmp_path, monkeypatch):
    import gsffkit.eval.report as report_mod

    def missing(*a, **k):
        raise MissingExtraError("the HTML report's figures need matplotlib: pip install 'gsffkit[eval]'")

    monkeypatch.setattr(report_mod, "draw_figures", missing)
    gmap = fakerun.make_map(n_side=8)
    poses = fakerun.gt_poses(2)
    run = fakerun.make_run(tmp_path, gmap, poses)
    evaluate_run(run, fakerun.make_source(gmap, poses), every=1, render_settings=fakerun.settings())
    page = _parse((run / "report" / "index.html").read_text())
    text = " ".join(page.text)
    assert page.find("img") == [] and "pip install 'gsffkit[eval]'" in text and "PSNR" in text


# ----------------------------------------------------------------------------- LPIPS
def test_lpips_reasons_and_weights_validation(tmp_path, monkeypatch):
    from gsffkit.eval.lpips import ENV_VAR, lpips_status, resolve_weights

    monkeypatch.delenv(ENV_VAR, raising=False)
    assert resolve_weights(None) is None
    assert lpips_status(None).reason.startswith("not computed: no weights given")
    with pytest.raises(EvalError, match=r"not found \(path=.*nope.pth, param=--lpips-weights\)"):
        resolve_weights(tmp_path / "nope.pth")
    with pytest.raises(EvalError, match="must be a file"):
        resolve_weights(tmp_path)
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(EvalError, match="not a readable state dict"):
        resolve_weights(tmp_path / "junk.pth")
    torch.save({"note": "no tensors"}, tmp_path / "empty.pth")
    with pytest.raises(EvalError, match="holds no tensor"):
        resolve_weights(tmp_path / "empty.pth")
    good = tmp_path / "alex.pth"
    torch.save({"features.0.weight": torch.zeros(64, 3, 11, 11)}, good)
    monkeypatch.setenv(ENV_VAR, str(good))
    assert resolve_weights(None) == good  # the environment variable
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "gone.pth"))
    with pytest.raises(EvalError, match=f"param={ENV_VAR}"):
        resolve_weights(None)
    reason = lpips_status(good).reason
    import importlib.util

    if importlib.util.find_spec("torchvision") is None:
        assert reason == "not computed: torchvision missing (weights alex.pth given)"
    else:
        assert reason.startswith("not computed:") and "alex.pth" in reason


def test_bad_lpips_weights_fail_before_anything_is_written(tmp_path):
    gmap = fakerun.make_map(n_side=8)
    poses = fakerun.gt_poses(2)
    run = fakerun.make_run(tmp_path, gmap, poses)
    with pytest.raises(EvalError, match="LPIPS weights file not found"):
        evaluate_run(run, fakerun.make_source(gmap, poses), lpips_weights=tmp_path / "missing.pth",
                     render_settings=fakerun.settings())
    assert not (run / "metrics.json").exists() and not (run / "report").exists()


# ----------------------------------------------------------------------------- the browser
def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        if shutil.which(name):
            return shutil.which(name)
    return None


class Browser:
    """Headless chromium driven over the DevTools protocol on --remote-debugging-pipe
    (commands on the child's fd 3, replies and events on fd 4, each JSON message ending in NUL)."""

    def __init__(self, exe: str, profile: Path, width: int = 1000, height: int = 800):
        to_child, self._w = os.pipe()
        self._r, from_child = os.pipe()

        def fds():  # put the pipe ends on fds 3 and 4 of the child
            a = fcntl.fcntl(to_child, fcntl.F_DUPFD, 10)
            b = fcntl.fcntl(from_child, fcntl.F_DUPFD, 10)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.proc = subprocess.Popen(
            [exe, "--headless", "--disable-gpu", "--no-sandbox", "--remote-debugging-pipe", "--no-first-run",
             f"--user-data-dir={profile}", f"--window-size={width},{height}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            preexec_fn=fds, pass_fds=(3, 4, to_child, from_child))
        os.close(to_child)
        os.close(from_child)
        self._buf, self._id, self.events = b"", 0, []
        try:
            self._attach()
        except BaseException:
            self.close()
            raise

    def _attach(self) -> None:
        deadline = time.monotonic() + 30
        while True:  # the first tab can appear a moment after the browser answers
            page = next((t for t in self.call("Target.getTargets")["targetInfos"] if t["type"] == "page"), None)
            if page is not None or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        if page is None:
            raise RuntimeError("chromium opened no page")
        self.session = self.call("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True})["sessionId"]
        for domain in ("Page", "Runtime", "Log"):
            self.call(f"{domain}.enable", session=True)

    def _message(self, deadline: float) -> dict:
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("chromium did not answer in time")
            if select.select([self._r], [], [], left)[0]:
                chunk = os.read(self._r, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed its DevTools pipe")
                self._buf += chunk
        msg, self._buf = self._buf.split(b"\0", 1)
        return json.loads(msg)

    def call(self, method: str, params: dict | None = None, session: bool = False, timeout: float = 30) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = self.session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            reply = self._message(deadline)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def wait_for(self, method: str, timeout: float = 30) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            hit = next((e for e in self.events if e.get("method") == method), None)
            if hit is not None:
                return hit
            self.events.append(self._message(deadline))

    def open(self, url: str) -> None:
        self.events = [e for e in self.events if e.get("method") != "Page.loadEventFired"]
        self.call("Page.navigate", {"url": url}, session=True)
        self.wait_for("Page.loadEventFired")

    def evaluate(self, expression: str):
        r = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True}, session=True)
        return r["result"].get("value")

    def screenshot(self) -> bytes:
        size = self.call("Page.getLayoutMetrics", session=True)["cssContentSize"]
        shot = self.call("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True, "clip": {
            "x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1}}, session=True)
        return base64.b64decode(shot["data"])

    def console_errors(self) -> list[str]:
        out = []
        for e in self.events:
            p = e.get("params", {})
            if e.get("method") == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append("console." + p["type"] + ": " + " ".join(str(a.get("value")) for a in p.get("args", [])))
            elif e.get("method") == "Runtime.exceptionThrown":
                out.append("exception: " + p.get("exceptionDetails", {}).get("text", ""))
            elif e.get("method") == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                out.append("log: " + p["entry"].get("text", ""))
        return out

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout=5)
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._w)
        os.close(self._r)


PAGE_STATE = ("JSON.stringify({imgs: Array.from(document.images).map(i => [i.id, i.complete, i.naturalWidth]),"
              " svgs: document.querySelectorAll('svg').length, ok: document.body.dataset.figuresOk,"
              " broken: document.body.dataset.figuresBroken,"
              " warning: document.getElementById('figure-warning') ? document.getElementById('figure-warning').hidden"
              " : null})")


@pytest.fixture
def browser(tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("chromium is not installed (scripts/setup.sh installs it with apt where it can)")
    b = Browser(exe, tmp_path / "profile")
    yield b
    b.close()


def test_report_renders_in_chromium(report, browser, tmp_path):
    path = report["run"] / "report" / "index.html"
    browser.open(path.resolve().as_uri())
    state = json.loads(browser.evaluate(PAGE_STATE))
    assert [i[0] for i in state["imgs"]] == [f"img-{k}" for k in ALL_FIGURES] and state["svgs"] == 0
    assert all(complete and width == 900 for _, complete, width in state["imgs"]), state["imgs"]
    assert state["ok"] == str(len(ALL_FIGURES)) and state["broken"] == "" and state["warning"] is True
    shot = browser.screenshot()
    (tmp_path / "report.png").write_bytes(shot)
    im = PIL.open(io.BytesIO(shot))
    assert im.size[0] >= 900 and im.size[1] > 3000  # the whole page, figures stacked
    assert np.asarray(im.convert("L")).std() > 20
    assert browser.console_errors() == []


def test_the_browser_check_sees_broken_images_and_errors(browser, tmp_path):
    """The same checks on a page with a corrupt PNG, a console.error and an exception must fail."""
    from gsffkit.eval.html import CHECK_SCRIPT

    bad = tmp_path / "bad.html"
    bad.write_text('<!DOCTYPE html><html><body><p id="figure-warning" hidden></p>'
                   '<img class="figure" id="img-x" src="data:image/png;base64,iVBORw0KGgoAAAAbad">'
                   f'<script>{CHECK_SCRIPT}console.error("deliberate");</script>'
                   "<script>null.boom();</script></body></html>")
    browser.open(bad.as_uri())
    state = json.loads(browser.evaluate(PAGE_STATE))
    assert state["imgs"] == [["img-x", True, 0]] and state["ok"] == "0" and state["broken"] == "img-x"
    assert state["warning"] is False  # the page shows its warning
    errors = browser.console_errors()
    assert any("deliberate" in e for e in errors) and any(e.startswith("exception") for e in errors)
