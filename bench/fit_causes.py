"""Benchmark: why the silhouette fit (contour-ssm) loses to the aligned mean shape, split by cause.

On unseen teeth the seed paper's silhouette fit (`recon.reconstruction`, step 5: the SSM's first
`n_modes` coefficients and the similarity pose fitted to the mask's outline) scores worse than the
aligned mean it starts from. Per case (a sample of a rendered dataset: oracle segmentation, the sjtu
SSM of the tooth), this script scores with `eval.evaluation.evaluate` (RMSD, mm, after the local
similarity alignment, the suites' metric; every surface subdivided as the methods' outputs are and
mapped into the ground truth's tooth frame with inv(T_cam_world)):

- ``mean_shape``, ``contour_ssm``: the two methods as `recon.reconstruction.reconstruct` runs them;
- ``oracle_fit``: `recon.ssm.fit.fit_ssm` of the same SSM to the ground-truth mesh, same modes (the
  best these modes can do; the gap is contour_ssm minus oracle_fit);
- occluded outline parts: ``full_silhouette`` (align and fit to the ground-truth tooth rendered alone
  through the same camera, `recon.align.render_silhouette`, instead of the visible crown of
  mask.png), ``full_silhouette_symmetric`` (the same, squared outline term on both sides);
- mesial-distal ambiguity: the roll about the tooth axis of each fitted pose against the oracle's
  (`twist_deg`), ``true_roll_start`` (the fit started from the oracle's rotation) and
  ``true_roll_window`` (the alignment's roll search held within `--roll-window-deg` of the true
  image direction of mesial, then the fit);
- scale/depth ambiguity: ``true_scale_depth`` (the fit with the oracle's scale and the camera z of
  its shape's centroid held, the hook of `recon.reconstruction._fit_shape`);
- all three at once: ``all_oracle_inputs`` (full silhouette, true rotation start, true scale/depth);
- mode coupling: per-mode coefficient error (sigma units) against the oracle's, and the surfaces
  ``oracle_pose_fitted_b`` (the oracle's pose, the fit's coefficients), ``fitted_pose_oracle_b``
  and ``oracle_pose_mean`` (the oracle's pose, b = 0).

The summary holds the mean RMSD of each variant per tooth and overall, and the share of the gap
(contour_ssm - oracle_fit) each variant removes, `gap_share`, computed on the means.

Datasets: `--dataset DIR` (repeatable) names existing ones; otherwise `--render` generates the
default scene for each of `--teeth` x `--views` at `--seed` with `--n` samples and `--spp` (the
geometry pass, and so mask.png, depth and tooth.ply, do not depend on spp) into `--data-dir`,
completing a folder already there. The suites use seeds 0-2 and individuals 0-2; pick a seed they
do not (700+) for a validation split.

    python bench/fit_causes.py --render --teeth 26 45 --views 1 2 --seed 700 --n 6 \
        --data-dir /tmp/fitcauses/data --out bench/results/fit_causes.json

Measured: 3 min for one case, and 58 min for 24 cases in two processes, on 2 cores shared at a load
of 10-12 (the 12 evaluations dominate; `--n-samples 10000` halves them). To run in parallel, one
process per dataset group, then join their rows:

    python bench/fit_causes.py --dataset DIR_26_V1 --dataset DIR_26_V2 --out t26.json &
    python bench/fit_causes.py --dataset DIR_45_V1 --dataset DIR_45_V2 --out t45.json
    python bench/fit_causes.py --rows-from t26.json --rows-from t45.json --out fit_causes.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from eval.evaluation import evaluate  # noqa: E402
from recon.align import align_template, mesial_quadrant, render_silhouette  # noqa: E402
from recon.methods_builtin import resolve_ssm, sjtu_ssm_dir  # noqa: E402
from recon.reconstruction import _fit_shape, parse_options, reconstruct  # noqa: E402
from recon.ssm.fit import UPRIGHT_DEG, fit_ssm  # noqa: E402
from synth.core.camera import Camera  # noqa: E402
from synth.core.dataset import SampleFile, decode  # noqa: E402
from synth.core.meshio import load_mesh  # noqa: E402
from synth.core.transform import Similarity  # noqa: E402
from synth.teeth.ssm import load_real_ssm  # noqa: E402

#: The variants of a case, in the order of the table.
VARIANTS = ("mean_shape", "contour_ssm", "oracle_fit", "full_silhouette", "full_silhouette_symmetric",
            "true_roll_start", "true_roll_window", "true_scale_depth", "all_oracle_inputs",
            "oracle_pose_fitted_b", "fitted_pose_oracle_b", "oracle_pose_mean")


def twist_deg(rotation: np.ndarray, reference: np.ndarray) -> float:
    """The roll about the template's +Z (tooth) axis that takes `reference` to `rotation`, degrees.

    The relative rotation ``reference.T @ rotation`` (in the template frame) is split into a twist
    about +Z followed by a swing about an axis in the XY plane (swing-twist decomposition); the
    twist's angle is returned, in (-180, 180]. A molar placed mesial for distal reads near +-180.

    Parameters
    ----------
    rotation, reference : (3, 3) float
        Template-to-camera rotations (fitted, true).

    Returns
    -------
    float
    """
    x, y, z, w = Rotation.from_matrix(np.asarray(reference).T @ np.asarray(rotation)).as_quat()
    angle = math.degrees(2.0 * math.atan2(z, w))
    angle = (angle + 180.0) % 360.0 - 180.0
    return 180.0 if angle == -180.0 else angle


def gap_share(contour: float, oracle: float, variant: float) -> float:
    """Share of the gap (contour - oracle) that `variant` removes: 1 reaches the oracle, 0 changes
    nothing, negative makes it worse; nan when the gap is under 1e-9 mm."""
    gap = contour - oracle
    return float("nan") if abs(gap) < 1e-9 else (contour - variant) / gap


def _render(teeth: list[int], views: list[int], seed: int, n: int, spp: int, data_dir: Path) -> list[Path]:
    from synth.generation import generate
    from synth.scene_config import load_scene, scene_from_dict

    out = []
    for tooth in teeth:
        for view in views:
            data = load_scene("default").model_dump(mode="json")
            data["tooth"]["fdi"], data["camera"]["view"] = tooth, view
            config = scene_from_dict(data, source=f"default scene (tooth {tooth}, view {view})")
            folder = data_dir / f"default-t{tooth}-v{view}-s{seed}"
            t = time.perf_counter()
            generate(config, folder, n=n, seed=seed, spp=spp, resume=folder.exists())
            print(f"rendered {folder} in {time.perf_counter() - t:.0f} s", flush=True)
            out.append(folder)
    return out


def _world_surface(ssm, b: np.ndarray, pose_cam: Similarity, T_world_cam: Similarity,
                   subdivide: int) -> trimesh.Trimesh:
    """The SSM shape b at the template-to-camera pose, subdivided like the methods' outputs, in the
    ground truth's frame."""
    vertices = ssm.shape(b) if len(b) else ssm.mean.copy()
    faces = ssm.faces
    for _ in range(subdivide):
        vertices, faces = trimesh.remesh.subdivide_loop(vertices, faces)
    return trimesh.Trimesh(T_world_cam.apply(pose_cam.apply(vertices)), faces, process=False)


def _rmsd(mesh: trimesh.Trimesh, gt: trimesh.Trimesh, n_samples: int) -> float:
    return float(evaluate(mesh, gt, align=True, n_samples=n_samples, seed=0).as_json()["rmsd_mm"])


def run_case(sample: Path, *, tooth: int, n_samples: int = 20000, roll_window_deg: float = 15.0) -> dict:
    """Every variant of the module docstring on one sample (mask.png, camera.json, tooth.ply)."""
    camera = Camera.load(sample / SampleFile.CAMERA)
    image = decode(sample / SampleFile.IMAGE)
    mask_png = decode(sample / SampleFile.MASK) > 0
    gt = load_mesh(sample / SampleFile.TOOTH, units="mm")
    ssm = resolve_ssm("sjtu", tooth)
    opts = parse_options("contour-ssm", {"segmenter": "oracle"})
    n_modes = min(opts.n_modes, ssm.n_modes)
    K = camera.K
    T_cam_world = Similarity.from_matrix(camera.T_cam_world)
    T_world_cam = Similarity.from_matrix(np.linalg.inv(camera.T_cam_world))
    timings: dict[str, float] = {}

    t = time.perf_counter()
    rec = reconstruct(image, camera, ssm, method="contour-ssm", options={"segmenter": "oracle"},
                      oracle_mask=mask_png)
    visible = rec.mask
    timings["contour_ssm_s"] = time.perf_counter() - t
    template = ssm.mesh()
    prior = mesial_quadrant(camera.T_cam_world)
    alignment = align_template(template, visible, K, mesial_prior=prior)

    t = time.perf_counter()
    oracle = fit_ssm(load_real_ssm(sjtu_ssm_dir(), tooth), gt, n_modes=n_modes, max_tilt_deg=UPRIGHT_DEG)
    timings["oracle_fit_s"] = time.perf_counter() - t
    b_true = np.asarray(oracle.coefficients, dtype=np.float64)
    pose_true = T_cam_world.compose(Similarity(oracle.scale, oracle.rotation, oracle.translation))
    depth_true = float(pose_true.apply(ssm.shape(b_true).mean(axis=0)[None])[0, 2])

    full = render_silhouette(np.asarray(gt.vertices), np.asarray(gt.faces), K, T_cam_world, visible.shape)
    robust = opts.occlusion_px if opts.occlusion == "robust" else None

    def fit(mask, start: Similarity, **hold) -> tuple[Similarity, np.ndarray]:
        return _fit_shape(ssm, start, mask, K, n_modes=n_modes, lambda2=opts.lambda2,
                          robust_px=hold.pop("robust_px", robust), **hold)

    def true_rotation_start(pose: Similarity) -> Similarity:
        # keep where the aligned pose put the template's centroid, turn it to the true rotation
        c = ssm.mean.mean(axis=0)
        return Similarity(pose.scale, pose_true.rotation,
                          pose.apply(c[None])[0] - pose.scale * pose_true.rotation @ c)

    poses: dict[str, tuple[Similarity, np.ndarray]] = {
        "mean_shape": (alignment.pose, np.zeros(0)),
        "contour_ssm": (rec.pose, rec.coefficients),
        "oracle_pose_mean": (pose_true, np.zeros(0))}
    t = time.perf_counter()
    composed = fit(visible, alignment.pose)
    timings["composed_fit_s"] = time.perf_counter() - t
    full_alignment = align_template(template, full, K, mesial_prior=prior)
    poses["full_silhouette"] = fit(full, full_alignment.pose)
    poses["full_silhouette_symmetric"] = fit(full, full_alignment.pose, robust_px=None)
    poses["true_roll_start"] = fit(visible, true_rotation_start(alignment.pose))
    seen = pose_true.rotation[:2, 1]
    window = align_template(template, visible, K, mesial_prior=seen / max(np.linalg.norm(seen), 1e-12),
                            prior_window_deg=roll_window_deg)
    poses["true_roll_window"] = fit(visible, window.pose)
    poses["true_scale_depth"] = fit(visible, alignment.pose, scale=pose_true.scale, depth_mm=depth_true)
    poses["all_oracle_inputs"] = fit(full, true_rotation_start(full_alignment.pose), scale=pose_true.scale,
                                     depth_mm=depth_true)
    poses["oracle_pose_fitted_b"] = (pose_true, rec.coefficients)
    poses["fitted_pose_oracle_b"] = (rec.pose, b_true)

    t = time.perf_counter()
    rmsd = {name: _rmsd(_world_surface(ssm, b, pose, T_world_cam, opts.subdivide), gt, n_samples)
            for name, (pose, b) in poses.items()}
    oracle_mesh = _world_surface(ssm, b_true, pose_true, T_world_cam, opts.subdivide)
    rmsd["oracle_fit"] = _rmsd(oracle_mesh, gt, n_samples)
    timings["evaluate_s"] = time.perf_counter() - t

    sd = np.sqrt(np.maximum(ssm.variances[:n_modes], 1e-12))
    b_fit = np.r_[rec.coefficients, np.zeros(n_modes - len(rec.coefficients))]
    rolls = {name: twist_deg(pose.rotation, pose_true.rotation) for name, (pose, _) in poses.items()
             if name not in ("oracle_pose_mean", "oracle_pose_fitted_b")}
    rolls["alignment"] = twist_deg(alignment.pose.rotation, pose_true.rotation)
    angle = {name: float(np.degrees(Rotation.from_matrix(pose_true.rotation.T @ pose.rotation).magnitude()))
             for name, (pose, _) in poses.items()}
    return {
        "sample": str(sample), "tooth": tooth, "view": None, "rmsd_mm": {k: rmsd[k] for k in VARIANTS},
        "roll_deg": rolls, "rotation_error_deg": angle,
        "scale": {name: pose.scale for name, (pose, _) in poses.items()}, "scale_true": pose_true.scale,
        "depth_true_mm": depth_true,
        "depth_mm": {name: float(pose.apply(ssm.shape(b).mean(axis=0)[None] if len(b) else
                                            ssm.mean.mean(axis=0)[None])[0, 2])
                     for name, (pose, b) in poses.items()},
        "coefficients_sigma": {"contour_ssm": (b_fit / sd).tolist(), "oracle_fit": (b_true / sd).tolist(),
                               "full_silhouette": (poses["full_silhouette"][1] / sd).tolist(),
                               "all_oracle_inputs": (poses["all_oracle_inputs"][1] / sd).tolist()},
        "coefficient_error_sigma": ((b_fit - b_true) / sd).tolist(),
        "oracle_fit": {"rms_mm": oracle.rms_mm, "start": oracle.start, "converged": oracle.converged,
                       "rotation_deg": float(np.degrees(Rotation.from_matrix(oracle.rotation).magnitude()))},
        "composed_matches_reconstruct": bool(np.allclose(composed[1], rec.coefficients, atol=1e-9)
                                             and np.allclose(composed[0].matrix, rec.pose.matrix, atol=1e-9)),
        "occluded_share": float(1.0 - np.count_nonzero(full & visible) / max(np.count_nonzero(full), 1)),
        "visible_outside_full_px": int(np.count_nonzero(visible & ~full)),
        "iou_alignment": alignment.iou, "iou_contour_ssm": rec.iou, "timings": timings,
    }


def summarize(rows: list[dict]) -> dict:
    """Mean RMSD of each variant, the share of the gap each removes, the roll statistics and the
    mean absolute coefficient error per mode, for the rows given."""
    mean = {v: float(np.mean([r["rmsd_mm"][v] for r in rows])) for v in VARIANTS}
    shares = {v: gap_share(mean["contour_ssm"], mean["oracle_fit"], mean[v]) for v in VARIANTS}
    rolls = np.array([r["roll_deg"]["contour_ssm"] for r in rows])
    coef = np.abs(np.array([r["coefficient_error_sigma"] for r in rows]))
    return {"n": len(rows), "rmsd_mm_mean": mean,
            "rmsd_mm_median": {v: float(np.median([r["rmsd_mm"][v] for r in rows])) for v in VARIANTS},
            "gap_share": shares,
            "contour_ssm_roll_deg": {"abs_mean": float(np.mean(np.abs(rolls))),
                                     "n_over_135": int(np.count_nonzero(np.abs(rolls) > 135)),
                                     "n_over_20": int(np.count_nonzero(np.abs(rolls) > 20)),
                                     "alignment_abs_mean": float(np.mean(np.abs(
                                         [r["roll_deg"]["alignment"] for r in rows])))},
            "coefficient_abs_error_sigma_per_mode": coef.mean(axis=0).tolist(),
            "occluded_share_mean": float(np.mean([r["occluded_share"] for r in rows]))}


def _report(rows: list[dict], args: argparse.Namespace, t0: float) -> dict:
    """The JSON of the rows so far (written after every case, so an interrupted run keeps them)."""
    report = {"benchmark": "fit_causes", "variants": list(VARIANTS), "rows": rows,
              "summary": {"all": summarize(rows) if rows else {},
                          **{f"tooth_{t}": summarize([r for r in rows if r["tooth"] == t])
                             for t in sorted({r["tooth"] for r in rows})}},
              "split": sorted({(r["dataset"], r["seed"], r["view"], r["individual"]) for r in rows}),
              "options": {"n_samples": args.n_samples, "roll_window_deg": args.roll_window_deg,
                          "ssm": "sjtu", "segmenter": "oracle", "evaluate_align": True},
              "elapsed_s": time.perf_counter() - t0,
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                          "loadavg": list(os.getloadavg())}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "bench/results/fit_causes.json",
                        help="JSON to write")
    parser.add_argument("--dataset", type=Path, action="append", default=[],
                        help="dataset folder (repeatable)")
    parser.add_argument("--render", action="store_true", help="generate (or complete) the datasets first")
    parser.add_argument("--teeth", type=int, nargs="+", default=[26, 45])
    parser.add_argument("--views", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--seed", type=int, default=700, help="dataset seed (the suites use 0-2)")
    parser.add_argument("--n", type=int, default=4, help="samples (individuals) per dataset")
    parser.add_argument("--spp", type=int, default=1, help="render spp (the masks do not depend on it)")
    parser.add_argument("--data-dir", type=Path, default=Path("/tmp/fitcauses/data"))
    parser.add_argument("--n-samples", type=int, default=20000, help="evaluate's samples per surface")
    parser.add_argument("--roll-window-deg", type=float, default=15.0,
                        help="true_roll_window: the roll search's half-width about the true mesial")
    parser.add_argument("--rows-from", type=Path, action="append", default=[],
                        help="JSON of an earlier run whose rows to include (repeatable; e.g. to join "
                        "runs made in parallel)")
    args = parser.parse_args(argv)

    datasets = list(args.dataset)
    if args.render:
        datasets += _render(args.teeth, args.views, args.seed, args.n, args.spp, args.data_dir)
    if not datasets and not args.rows_from:
        parser.error("give --dataset DIR, --render or --rows-from JSON")
    rows = [row for path in args.rows_from for row in json.loads(path.read_text())["rows"]]
    t0 = time.perf_counter()
    report = _report(rows, args, t0)
    for dataset in datasets:
        manifest = [json.loads(line) for line in (dataset / "manifest.jsonl").read_text().splitlines()
                    if line.strip()]
        info = json.loads((dataset / "dataset.json").read_text())
        for entry in manifest[:args.n]:
            sample = dataset / "samples" / entry["id"]
            tooth = int(entry["tooth"])
            row = run_case(sample, tooth=tooth, n_samples=args.n_samples,
                           roll_window_deg=args.roll_window_deg)
            row.update(view=int(entry["view"]), seed=int(info["seed"]), individual=int(entry["index"]),
                       dataset=str(dataset))
            rows.append(row)
            r = row["rmsd_mm"]
            print(f"t{tooth} {sample.name}: mean {r['mean_shape']:.3f} contour {r['contour_ssm']:.3f} "
                  f"oracle {r['oracle_fit']:.3f} full {r['full_silhouette']:.3f} "
                  f"roll {r['true_roll_start']:.3f} scale {r['true_scale_depth']:.3f} "
                  f"all {r['all_oracle_inputs']:.3f} (roll {row['roll_deg']['contour_ssm']:+.0f} deg)",
                  flush=True)
            report = _report(rows, args, t0)
    print(json.dumps(report["summary"]["all"]["rmsd_mm_mean"], indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
