"""Accuracy of the ``mesh`` export against the synthetic scene's true geometry (results:
benchmarks/results/mesh_accuracy.md).

    python -m benchmarks.mesh_accuracy [--run RUN_FOLDER] [--work DIR] [--voxel 0.02 0.01]

The run (default: the demo run, built as in :mod:`benchmarks.exports`) must be of a synthetic
scene with the generator's default options apart from size and frame count, so
``open_synthetic`` rebuilds the same triangles; the script checks that its poses equal the
store's ground truth. The true mesh is moved into the run's world by first-frame alignment
(est_0 @ inv(gt_0)), so tracking drift counts as error, as it does for a user.

Protocol (the usual mesh metrics, as in NICE-SLAM / SplaTAM's mesh evaluation):
- true surface: points sampled uniformly by area on the scene's triangles (about one per
  ``--spacing`` squared), kept where some processed frame sees them (projects inside the image
  with its depth within 1 cm of the stored ground-truth depth): unseen surface cannot be
  reconstructed and is not counted;
- accuracy: mean distance from each mesh vertex to the true mesh (exact point-to-triangle
  distance, Open3D RaycastingScene); completeness: mean distance from each true-surface
  sample to the exported mesh (exact, likewise); precision / recall at 1 and 5 cm: the
  fraction of vertices / samples within the threshold; F-score = 2PR / (P + R);
- label accuracy: share of vertices within 5 cm of the true mesh whose label equals the
  class of the closest true triangle.

Same-run baseline: the map's Gaussian centres as a point cloud, with the same protocol
(completeness from the samples to the nearest centre).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, spacing: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """(points [M, 3], triangle index [M]) uniform by area, about 1 / spacing^2 per m^2."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    m = int(np.ceil(area.sum() / spacing ** 2))
    tri = rng.choice(len(triangles), size=m, p=area / area.sum())
    u, v = rng.random(m), rng.random(m)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    pts = a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri])
    return pts, tri


def visible(points: np.ndarray, frames, tol: float = 0.01) -> np.ndarray:
    """Mask of points some frame sees (inside the image, depth within ``tol`` of its GT depth)."""
    from gsffkit.geometry import invert_se3, project_to_pixels

    seen = np.zeros(len(points), bool)
    for fr in frames:
        idx, u, v, z = project_to_pixels(points, invert_se3(fr.cam_to_world), fr.intrinsics, 1e-3)
        d = np.asarray(fr.depth)[v, u]
        seen[idx[(d > 0) & (np.abs(d - z) < tol)]] = True
    return seen


def _raycaster(vertices: np.ndarray, triangles: np.ndarray):
    import open3d as o3d
    import open3d.core as o3c

    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3c.Tensor(vertices.astype(np.float32)), o3c.Tensor(triangles.astype(np.uint32)))
    return sc


def _dist(sc, pts: np.ndarray) -> np.ndarray:
    import open3d.core as o3c

    return sc.compute_distance(o3c.Tensor(pts.astype(np.float32))).numpy().astype(np.float64)


def scores(acc_d: np.ndarray, comp_d: np.ndarray) -> dict:
    out = {"accuracy_cm": 100 * acc_d.mean(), "accuracy_median_cm": 100 * np.median(acc_d),
           "completeness_cm": 100 * comp_d.mean(), "completeness_median_cm": 100 * np.median(comp_d)}
    for t in (0.01, 0.05):
        p, r = float((acc_d < t).mean()), float((comp_d < t).mean())
        k = f"{round(t * 100)}cm"
        out |= {f"precision_{k}": p, f"recall_{k}": r, f"fscore_{k}": 2 * p * r / (p + r) if p + r else 0.0}
    return out


def evaluate(run: Path, voxels: list[float], spacing: float, every: int) -> dict:
    from scipy.spatial import cKDTree

    from gsffkit.export.mesh import MeshOptions, fuse_mesh
    from gsffkit.export.scene import load_scene
    from gsffkit.geometry import invert_se3
    from gsffkit.io.synthetic import open_synthetic

    scene = load_scene(run)
    store = scene.store
    ex = store.info.extra or {}
    name = scene.info.sequence.split("/", 1)[1]
    src = open_synthetic(name, width=store.info.intrinsics.width, height=store.info.intrinsics.height,
                         num_frames=len(store))
    gt_store = np.stack([store[i].cam_to_world for i in range(len(store))])
    if not np.allclose(src.poses, gt_store, atol=1e-9):
        raise SystemExit(f"open_synthetic({name!r}) does not rebuild this store's scene (options {ex}); "
                         "the benchmark needs a default-option synthetic scene")
    gm = src.mesh()
    traj = scene.trajectory.cam_to_world
    p0 = 0
    align = traj[p0] @ invert_se3(gt_store[scene.info.frame_indices[p0]])
    verts = gm.vertices @ align[:3, :3].T + align[:3, 3]
    rng = np.random.default_rng(0)
    pts, tri = sample_surface(gm.vertices, gm.triangles, spacing, rng)
    frames = [store[i] for i in scene.info.frame_indices[::every]]
    seen = visible(pts, frames)
    pts = pts[seen] @ align[:3, :3].T + align[:3, 3]
    truth = _raycaster(verts, gm.triangles)
    out = {"run": str(run), "sequence": scene.info.sequence, "frames": len(scene.info.frame_indices),
           "keyframes": len(scene.info.keyframe_indices), "gaussians": len(scene.gmap),
           "samples": int(seen.sum()), "samples_total": int(len(seen)), "spacing_m": spacing, "rows": []}

    def label_acc(points: np.ndarray, labels: np.ndarray, d: np.ndarray) -> float:
        import open3d.core as o3c

        cp = truth.compute_closest_points(o3c.Tensor(points.astype(np.float32)))
        cls = gm.triangle_class[cp["primitive_ids"].numpy().astype(np.int64)]
        near = d < 0.05
        return float((labels[near] == cls[near]).mean())

    # baseline: the Gaussian centres
    means = scene.gmap.means.numpy().astype(np.float64)
    acc = _dist(truth, means)
    comp = cKDTree(means).query(pts)[0]
    row = {"what": "Gaussian centres (baseline)", "vertices": len(means), "faces": 0, "seconds": 0.0,
           **scores(acc, comp), "label_accuracy": label_acc(means, scene.labels, acc)}
    out["rows"].append(row)
    for vs in voxels:
        t0 = time.perf_counter()
        mesh = fuse_mesh(scene, MeshOptions(voxel_size=vs))
        sec = time.perf_counter() - t0
        acc = _dist(truth, mesh.vertices)
        comp = _dist(_raycaster(mesh.vertices, mesh.faces), pts)
        row = {"what": f"mesh, voxel {vs * 100:g} cm", "voxel_m": vs, "vertices": len(mesh.vertices),
               "faces": len(mesh.faces), "seconds": sec, "views": mesh.views, **scores(acc, comp),
               "label_accuracy": label_acc(mesh.vertices, mesh.labels, acc)}
        out["rows"].append(row)
    scene.close()
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, default=None, help="run folder (default: build/reuse the demo run)")
    ap.add_argument("--work", type=Path, default=None, help="workspace for the demo run (default: temporary)")
    ap.add_argument("--voxel", type=float, nargs="+", default=[0.02, 0.01])
    ap.add_argument("--spacing", type=float, default=0.005, help="true-surface sample spacing in metres")
    ap.add_argument("--every", type=int, default=1, help="visibility from every k-th processed frame")
    args = ap.parse_args(argv)
    from benchmarks.exports import ensure_demo_run
    from benchmarks.machine import describe

    with tempfile.TemporaryDirectory(prefix="gsffkit-bench-ws-") as tmp:
        run = args.run or ensure_demo_run(args.work or Path(tmp))
        res = evaluate(run, args.voxel, args.spacing, args.every)
    print(f"machine: {describe()}")
    print(f"run: {res['sequence']}, {res['frames']} frames, {res['keyframes']} keyframes, {res['gaussians']} "
          f"Gaussians; {res['samples']} of {res['samples_total']} true-surface samples seen")
    print("| geometry | vertices | fusion (s) | accuracy (cm) | completeness (cm) | P / R / F @1 cm | "
          "P / R / F @5 cm | label accuracy |")
    print("|---|---|---|---|---|---|---|---|")
    for r in res["rows"]:
        print(f"| {r['what']} | {r['vertices']} | {r['seconds']:.2f} | {r['accuracy_cm']:.2f} "
              f"(median {r['accuracy_median_cm']:.2f}) | {r['completeness_cm']:.2f} "
              f"(median {r['completeness_median_cm']:.2f}) | "
              f"{r['precision_1cm']:.3f} / {r['recall_1cm']:.3f} / {r['fscore_1cm']:.3f} | "
              f"{r['precision_5cm']:.3f} / {r['recall_5cm']:.3f} / {r['fscore_5cm']:.3f} | "
              f"{100 * r['label_accuracy']:.1f} % |")
    print(json.dumps({"machine": describe(), **res}), file=sys.stderr)


if __name__ == "__main__":
    main()
