"""Tiny per-format dataset layouts written into tmp_path, with the arrays they contain.

Every writer returns a :class:`Written` holding exactly what went to disk (uint8 RGB,
uint16 raw depth, labels, cam_to_world, timestamps) in frame order, plus the reader options
a test needs for the tiny image size. PNG everywhere unless the format mandates JPEG.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from gsffkit.geometry import matrix_to_quat, wxyz_to_xyzw

W, H = 16, 12


@dataclass
class Written:
    root: Path
    rgb: list[np.ndarray] = field(default_factory=list)  # uint8 HxWx3, RGB order
    depth: list[np.ndarray] = field(default_factory=list)  # uint16 raw
    poses: list[np.ndarray | None] = field(default_factory=list)  # float64 4x4 cam_to_world
    labels: list[np.ndarray] = field(default_factory=list)  # raw ids as written
    timestamps: list[float] = field(default_factory=list)
    color_files: list[Path] = field(default_factory=list)
    depth_files: list[Path] = field(default_factory=list)
    options: dict = field(default_factory=dict)  # reader options for the tiny size


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def random_rgb(g: np.random.Generator, w: int = W, h: int = H) -> np.ndarray:
    return g.integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def random_depth(g: np.random.Generator, w: int = W, h: int = H, lo: int = 500, hi: int = 60000) -> np.ndarray:
    d = g.integers(lo, hi, size=(h, w), dtype=np.uint16)
    d[0, 0] = 0  # one invalid pixel per frame
    return d


def random_pose(g: np.random.Generator) -> np.ndarray:
    """A random rigid cam_to_world (Rodrigues of a random axis-angle, random translation)."""
    w = g.normal(size=3)
    th = np.linalg.norm(w)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = g.normal(size=3)
    return T


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), rgb[:, :, ::-1].copy())


def write_gray(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def write_matrix_lines(path: Path, poses: list[np.ndarray]) -> None:
    path.write_text("".join(" ".join(repr(float(v)) for v in T.reshape(-1)) + "\n" for T in poses))


def write_matrix(path: Path, M: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, M, fmt="%.18e")


def truncate(path: Path, keep: float = 0.5) -> None:
    """Cut a file to ``keep`` of its length (a truncated image)."""
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _tiny_intrinsics(w: int, h: int) -> dict:
    return dict(fx=20.0, fy=21.0, cx=w / 2 - 0.5, cy=h / 2 - 0.5, width=w, height=h)


# ----------------------------------------------------------------------------- TUM


def write_tum(tmp_path: Path, n: int = 5, name: str = "rgbd_dataset_freiburg3_office", with_gt: bool = True,
              depth_shift: float = 0.01, period: float = 1 / 30, w: int = W, h: int = H, seed: int = 0) -> Written:
    """rgb.txt/depth.txt/groundtruth.txt; depth stamps shifted by ``depth_shift`` s; GT at 100 Hz
    spanning the sequence. ``poses`` are the GT samples nearest each colour stamp."""
    g = rng(seed)
    root = tmp_path / name
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    out = Written(root, options=_tiny_intrinsics(w, h))
    t0 = 1305031102.0
    rgb_lines, depth_lines = ["# color images", "# file: 'x.bag'", "# timestamp filename"], ["# depth"]
    for i in range(n):
        t = t0 + i * period
        td = t + depth_shift
        rgb, dep = random_rgb(g, w, h), random_depth(g, w, h)
        cf, df = root / "rgb" / f"{t:.6f}.png", root / "depth" / f"{td:.6f}.png"
        write_rgb(cf, rgb)
        write_gray(df, dep)
        rgb_lines.append(f"{t:.6f} rgb/{cf.name}")
        depth_lines.append(f"{td:.6f} depth/{df.name}")
        out.rgb.append(rgb)
        out.depth.append(dep)
        out.timestamps.append(float(f"{t:.6f}"))
        out.color_files.append(cf)
        out.depth_files.append(df)
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    if with_gt:
        gt_ts = np.arange(t0 - 0.02, t0 + n * period + 0.02, 0.01)
        gt = [random_pose(g) for _ in gt_ts]
        lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
        for t, T in zip(gt_ts, gt):
            q = wxyz_to_xyzw(matrix_to_quat(T[:3, :3]))
            lines.append(f"{t:.4f} " + " ".join(repr(float(v)) for v in [*T[:3, 3], *q]))
        (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
        gts = np.array([float(f"{t:.4f}") for t in gt_ts])
        for t in out.timestamps:
            out.poses.append(gt[int(np.argmin(np.abs(gts - t)))])
    else:
        out.poses = [None] * n
    return out


# ----------------------------------------------------------------------------- Replica


def write_replica(tmp_path: Path, n: int = 4, traj_lines: int | None = None, cam_params: str | None = "parent",
                  w: int = W, h: int = H, scene: str = "office0", seed: int = 1) -> Written:
    """results/frame%06d.jpg + depth%06d.png + traj.txt (``traj_lines`` poses, default n);
    cam_params.json in the 'parent', the 'scene' folder, or none."""
    g = rng(seed)
    root = tmp_path / "Replica" / scene
    (root / "results").mkdir(parents=True)
    out = Written(root)
    poses = [random_pose(g) for _ in range(traj_lines if traj_lines is not None else n)]
    write_matrix_lines(root / "traj.txt", poses)
    for i in range(n):
        rgb, dep = random_rgb(g, w, h), random_depth(g, w, h)
        cf, df = root / "results" / f"frame{i:06d}.jpg", root / "results" / f"depth{i:06d}.png"
        write_rgb(cf, rgb)
        write_gray(df, dep)
        out.rgb.append(cv2.imread(str(cf))[:, :, ::-1].copy())  # JPEG: what the decoder gives
        out.depth.append(dep)
        out.poses.append(poses[i] if i < len(poses) else None)
        out.timestamps.append(i / 30.0)
        out.color_files.append(cf)
        out.depth_files.append(df)
    cam = {"camera": {"w": w, "h": h, "fx": 10.0, "fy": 10.0, "cx": w / 2 - 0.5, "cy": h / 2 - 0.5, "scale": 6553.5}}
    if cam_params == "parent":
        (root.parent / "cam_params.json").write_text(json.dumps(cam))
    elif cam_params == "scene":
        (root / "cam_params.json").write_text(json.dumps(cam))
    else:
        out.options = _tiny_intrinsics(w, h)
    return out


# ----------------------------------------------------------------------------- Replica semantic


def write_replica_semantic(tmp_path: Path, layout: str = "sni", n: int = 3, w: int = W, h: int = H,
                           ids: tuple[int, ...] = (0, 3, 7, 12), seed: int = 2, sequence: str = "Sequence_1") -> Written:
    """One of the three layouts; labels drawn from ``ids``; frames numbered 0..n-1."""
    g = rng(seed)
    scene = tmp_path / "room0"
    root = scene / sequence if layout == "semantic-nerf" else scene
    if layout == "sgs":
        dirs = ("frames", "depths", "semantic_ids")
        names = ("frame{:06d}.jpg", "depth{:06d}.png", "semantic_id{:06d}.png")
    else:
        dirs = ("rgb", "depth", "semantic_class")
        names = ("rgb_{}.png", "depth_{}.png", "semantic_class_{}.png")
    for d in dirs:
        (root / d).mkdir(parents=True)
    out = Written(scene, options=_tiny_intrinsics(w, h))
    poses = [random_pose(g) for _ in range(n)]
    write_matrix_lines(root / ("traj_w_c.txt" if layout == "semantic-nerf" else "traj.txt"), poses)
    for i in range(n):
        rgb, dep = random_rgb(g, w, h), random_depth(g, w, h)
        lab = g.choice(np.array(ids, np.uint8), size=(h, w)).astype(np.uint8)
        cf, df, lf = (root / d / nm.format(i) for d, nm in zip(dirs, names))
        write_rgb(cf, rgb)
        write_gray(df, dep)
        write_gray(lf, lab)
        out.rgb.append(cv2.imread(str(cf))[:, :, ::-1].copy())
        out.depth.append(dep)
        out.labels.append(lab.astype(np.int32))
        out.poses.append(poses[i])
        out.timestamps.append(i / 30.0)
        out.color_files.append(cf)
        out.depth_files.append(df)
    return out


# ----------------------------------------------------------------------------- ScanNet

TSV_HEADER = "id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyuClass\tnyu40class\n"


def write_scannet(tmp_path: Path, n: int = 3, color_size=(32, 24), depth_size=(16, 12), labels: bool = True,
                  tsv: str | None = "parent", nan_pose_at: int | None = None, seed: int = 3) -> Written:
    """color/<i>.jpg, depth/<i>.png, pose/<i>.txt, intrinsic/*.txt, label-filt/<i>.png (raw ids
    1, 2, 40, 999 at colour resolution) and a tsv mapping 1->1, 2->5, 40->39 (999 absent)."""
    g = rng(seed)
    root = tmp_path / "scans" / "scene0000_00"
    for d in ("color", "depth", "pose", "intrinsic"):
        (root / d).mkdir(parents=True)
    cw, ch = color_size
    dw, dh = depth_size
    Kc = np.array([[40.0, 0, cw / 2 - 0.5, 0], [0, 41.0, ch / 2 - 0.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    Kd = np.array([[19.0, 0, dw / 2 - 0.5, 0], [0, 20.0, dh / 2 - 0.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    write_matrix(root / "intrinsic" / "intrinsic_color.txt", Kc)
    write_matrix(root / "intrinsic" / "intrinsic_depth.txt", Kd)
    out = Written(root, options=dict(color_width=cw, color_height=ch, width=dw, height=dh))
    for i in range(n):
        rgb, dep = random_rgb(g, cw, ch), random_depth(g, dw, dh)
        cf, df = root / "color" / f"{i}.jpg", root / "depth" / f"{i}.png"
        write_rgb(cf, rgb)
        write_gray(df, dep)
        T = random_pose(g)
        if nan_pose_at == i:
            T = np.full((4, 4), -np.inf)
        write_matrix(root / "pose" / f"{i}.txt", T)
        out.rgb.append(cv2.imread(str(cf))[:, :, ::-1].copy())
        out.depth.append(dep)
        out.poses.append(None if nan_pose_at == i else T)
        out.timestamps.append(i / 30.0)
        out.color_files.append(cf)
        out.depth_files.append(df)
        if labels:
            lab = g.choice(np.array([0, 1, 2, 40, 999], np.uint16), size=(ch, cw)).astype(np.uint16)
            write_gray(root / "label-filt" / f"{i}.png", lab)
            out.labels.append(lab.astype(np.int32))
    if tsv is not None:
        where_ = root.parent if tsv == "parent" else root
        rows = [(1, "wall", 1, "wall"), (2, "chair", 5, "chair"), (40, "otherprop", 39, "otherfurniture")]
        (where_ / "scannetv2-labels.combined.tsv").write_text(
            TSV_HEADER + "".join(f"{i}\t{c}\t{c}\t10\t{nyu}\t0\t{c}\t{cls}\n" for i, c, nyu, cls in rows))
    return out


# ----------------------------------------------------------------------------- 7-Scenes


def write_7scenes(tmp_path: Path, n: int = 3, layout: str = "original", seqs: tuple[str, ...] = ("seq-01",),
                  invalid_65535: bool = True, w: int = W, h: int = H, seed: int = 4) -> Written:
    """Original (scene/seq-XX/frame-N.color.png) or 3dmatch (scene/frame-N.color.jpg +
    camera-intrinsics.txt). Frame 0's depth has a 65535 pixel. Data of the first sequence."""
    g = rng(seed)
    scene = tmp_path / "redkitchen"
    out = Written(scene)
    folders = [scene / s for s in seqs] if layout == "original" else [scene]
    for k, folder in enumerate(folders):
        folder.mkdir(parents=True)
        for i in range(n):
            rgb, dep = random_rgb(g, w, h), random_depth(g, w, h)
            if invalid_65535 and i == 0:
                dep[1, 1] = 65535
            ext = "png" if layout == "original" else "jpg"
            cf, df = folder / f"frame-{i:06d}.color.{ext}", folder / f"frame-{i:06d}.depth.png"
            write_rgb(cf, rgb)
            write_gray(df, dep)
            T = random_pose(g)
            write_matrix(folder / f"frame-{i:06d}.pose.txt", T)
            if k == 0:
                out.rgb.append(cv2.imread(str(cf))[:, :, ::-1].copy())
                out.depth.append(dep)
                out.poses.append(T)
                out.timestamps.append(i / 30.0)
                out.color_files.append(cf)
                out.depth_files.append(df)
    if layout == "3dmatch":
        write_matrix(scene / "camera-intrinsics.txt", np.array([[12.0, 0, 7.5], [0, 12.0, 5.5], [0, 0, 1]]))
    else:
        out.options = dict(width=w, height=h, cx=w / 2, cy=h / 2)
    return out


# ----------------------------------------------------------------------------- plain folder


def write_folder(tmp_path: Path, n: int = 3, stems: list[str] | None = None, depth_stems: list[str] | None = None,
                 intrinsics: str | None = "json", poses: str | None = "dir", w: int = W, h: int = H,
                 seed: int = 5) -> Written:
    """rgb/<stem>.png + depth/<stem>.png (+ intrinsics.json|.txt, pose/<stem>.txt or groundtruth.txt)."""
    g = rng(seed)
    root = tmp_path / "capture"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    stems = stems or [f"{i:04d}" for i in range(n)]
    depth_stems = depth_stems or stems
    out = Written(root)
    for i, (s, ds) in enumerate(zip(stems, depth_stems)):
        rgb, dep = random_rgb(g, w, h), random_depth(g, w, h)
        cf, df = root / "rgb" / f"{s}.png", root / "depth" / f"{ds}.png"
        write_rgb(cf, rgb)
        write_gray(df, dep)
        out.rgb.append(rgb)
        out.depth.append(dep)
        out.color_files.append(cf)
        out.depth_files.append(df)
        T = random_pose(g)
        out.poses.append(T if poses else None)
        if poses == "dir":
            write_matrix(root / "pose" / f"{s}.txt", T)
    if poses == "tum":
        lines = []
        for s, T in zip(stems, out.poses):
            q = wxyz_to_xyzw(matrix_to_quat(T[:3, :3]))
            lines.append(f"{float(s):.6f} " + " ".join(repr(float(v)) for v in [*T[:3, 3], *q]))
        (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    if intrinsics == "json":
        (root / "intrinsics.json").write_text(json.dumps({"fx": 20.0, "fy": 21.0, "cx": 7.5, "cy": 5.5}))
    elif intrinsics == "txt":
        write_matrix(root / "intrinsics.txt", np.array([[20.0, 0, 7.5], [0, 21.0, 5.5], [0, 0, 1]]))
    return out


def expected_depth(raw: np.ndarray, scale: float, invalid=()) -> np.ndarray:
    """The reference conversion: float32(raw) / float32(scale), invalid markers -> 0."""
    d = raw.astype(np.float32) / np.float32(scale)
    for v in invalid:
        d[raw == v] = 0
    return d


def expected_rgb(rgb_u8: np.ndarray) -> np.ndarray:
    return rgb_u8.astype(np.float32) / np.float32(255)
