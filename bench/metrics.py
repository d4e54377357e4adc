"""Benchmark: the seed paper's metrics on 20,000 x 20,000 surface samples of a real crown pair.

Times the metric computation (sampling, point-to-surface distances both ways, metrics; target at
most 0.5 s on 2 cores), the similarity alignment on its own, and alongside them the vertex-to-vertex
distance-matrix approach (every vertex against every vertex, as in reference 7's public code) on the
same pair, with how far its values differ from the point-to-surface ones.

The pair: patient0's crown 26 and the mirror image of its crown 16 (same patient, left and right),
both in their tooth local frames, aligned by the evaluation's similarity ICP.

    python bench/metrics.py --out bench/results/metrics.json [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.distance import cdist

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from eval.alignment import align_similarity  # noqa: E402
from eval.metrics import metrics_from_distances, surface_distances  # noqa: E402

CROWNS = Path(os.environ.get("TOOTHBENCH_SHARED", REPO.parent / "shared")) / "data/sjtu-teeth/crowns/patient0"


def _crown(fdi: int, mirror: bool = False) -> trimesh.Trimesh:
    mesh = trimesh.load(CROWNS / f"Ref_Mesh_Tag=0_FDI={fdi}.obj", process=False)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    v = np.c_[v[:, 0], v[:, 2], -v[:, 1]]  # upper jaw: data (left, up, anterior) -> local frame
    faces = np.asarray(mesh.faces)
    if mirror:
        v[:, 0] *= -1
        faces = faces[:, ::-1]
    mesh = trimesh.Trimesh(v, faces, process=False)
    mesh.vertices -= mesh.centroid
    return mesh


def _best_of(repeats: int, fn):
    times, value = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        value = fn()
        times.append(time.perf_counter() - start)
    return min(times), float(np.median(times)), value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "bench/results/metrics.json")
    parser.add_argument("--n-samples", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    if not CROWNS.exists():
        print(f"skipped: needs {CROWNS} (the shared data beside the checkout)", file=sys.stderr)
        return 0

    gt = _crown(26)
    pred = _crown(16, mirror=True)
    n = args.n_samples
    align_similarity(pred, gt)  # first use: Open3D's start-up, not the alignment's cost
    # the global alignment as it runs (screened starts, Levenberg-Marquardt final ICP) and, in the same
    # sitting, the exhaustive plain search it replaced; the metrics after each
    t_align, t_align_median, alignment = _best_of(args.repeats, lambda: align_similarity(pred, gt))
    t_plain, t_plain_median, plain = _best_of(
        args.repeats, lambda: align_similarity(pred, gt, solver="plain", screen_keep=None))

    def aligned_metrics(transform):
        moved = pred.copy()
        moved.vertices = transform.apply(pred.vertices)
        s = trimesh.sample.sample_surface(moved, n, seed=1)[0]
        t = trimesh.sample.sample_surface(gt, n, seed=0)[0]
        return metrics_from_distances(surface_distances(s, gt), surface_distances(t, moved))

    fast_metrics, plain_metrics = aligned_metrics(alignment.transform), aligned_metrics(plain.transform)
    pred.vertices = alignment.transform.apply(pred.vertices)

    def point_to_surface():
        s = trimesh.sample.sample_surface(pred, n, seed=1)[0]
        t = trimesh.sample.sample_surface(gt, n, seed=0)[0]
        return metrics_from_distances(surface_distances(s, gt), surface_distances(t, pred))

    def vertex_to_vertex():
        d = cdist(pred.vertices, gt.vertices)
        return metrics_from_distances(d.min(axis=1), d.min(axis=0))

    best, median, p2s = _best_of(args.repeats, point_to_surface)
    v_best, v_median, v2v = _best_of(args.repeats, vertex_to_vertex)
    keys = ("rmsd_mm", "assd_mm", "hd_mm", "cd_mm2", "dsc")
    result = {
        "benchmark": "metrics",
        "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "processor": platform.processor() or platform.machine()},
        "pair": "patient0 crown 26 vs mirrored crown 16, similarity-ICP aligned",
        "n_samples": n,
        "target_s": 0.5,
        "point_to_surface": {"best_s": best, "median_s": median, "metrics": p2s.as_dict()},
        "alignment_s": t_align,
        "alignment_median_s": t_align_median,
        "alignment_target_s": 0.5,
        "alignment": {"scale": alignment.transform.scale, "rotation_deg": alignment.transform.rotation_deg,
                      "rmse_mm": alignment.rmse_mm, "iterations": alignment.iterations,
                      "start": alignment.start},
        "alignment_exhaustive_plain": {"best_s": t_plain, "median_s": t_plain_median,
                                       "iterations": plain.iterations, "start": plain.start,
                                       "rmse_mm": plain.rmse_mm},
        "alignment_ratio": t_align / t_plain,
        "aligned_metrics_minus_exhaustive_plain": {
            k: getattr(fast_metrics, k) - getattr(plain_metrics, k) for k in ("rmsd_mm", "assd_mm", "hd_mm",
                                                                               "cd_mm2", "dsc")},
        "vertex_to_vertex": {"n_vertices": [len(pred.vertices), len(gt.vertices)], "best_s": v_best,
                             "median_s": v_median, "metrics": v2v.as_dict()},
        "vertex_minus_surface": {k: getattr(v2v, k) - getattr(p2s, k) for k in keys},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"metrics on {n} x {n} samples: best {best:.3f} s, median {median:.3f} s (target 0.5 s); "
          f"alignment {t_align:.2f} s (target 0.5 s; the exhaustive plain search {t_plain:.2f} s, "
          f"ratio {t_align / t_plain:.2f}; RMSD after each {fast_metrics.rmsd_mm:.4f} / "
          f"{plain_metrics.rmsd_mm:.4f} mm)")
    print(f"{'':8s} {'surface':>10s} {'vertex':>10s}")
    for k in keys:
        print(f"{k:8s} {getattr(p2s, k):10.4f} {getattr(v2v, k):10.4f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
