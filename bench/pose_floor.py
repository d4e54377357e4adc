"""Benchmark: the floor under the pose criterion (rotation within 5 deg) of a single-view method.

The suites read a prediction's pose error as the rotation of the local similarity alignment that
brings its surface onto the ground truth (`eval.evaluation`). That reading mixes two things: where
the method put the crown, and how its shape differs from the truth (a wrong shape at the right pose
is still turned by the alignment). Per case (a sample of a rendered dataset, oracle segmentation,
the sjtu SSM of its tooth), this script scores, with `eval.evaluation.evaluate` (pose rotation and
RMSD; surfaces in the ground truth's frame through inv(T_cam_world)):

- ``method``: the method's own output (`--method`, ``shading-relief`` or ``shading-pose``, at its
  defaults);
- ``oracle``: `recon.ssm.fit.fit_ssm` of the SSM's first 10 modes to tooth.ply, at its own pose (the
  score's floor for these modes);
- ``oracle_shape_from_method_pose`` and ``oracle_shape_from_true_pose``: the oracle's shape held, the
  pose refitted to the mask's outline (`recon.learned_prior.refit`, the methods' pose refit) from
  the method's pose and from the oracle's: how near the outline puts a crown whose shape is right;
- ``method_surface_at_true_pose``: the method's own surface (relief included) moved from its pose to
  the oracle's: what the score reads for a right pose with the method's shape.

The summary gives, per variant and tooth, the cases, the median rotation, the count within 5 deg
and the mean RMSD.

With ``--tilt-grid``, also whether the shading pins the tilt when the shape is right: the ground
truth's surface (tooth.ply) and the oracle's shape, each at the true pose, tilted about the
camera's x and y axes through its centroid on a grid of +-10 deg in steps of 2 deg; the tilt of the
lowest `recon.shading` energy (image.png undistorted, inside the undistorted mask, the nominal LED,
as `shading-pose` scores) is how far the shading would move a right pose (``tilt`` in each row,
``tilt_summary`` beside the summary). About 30 s more per case.

With ``--tilt-estimate`` (``--method shading-relief``, then run with ``tilt_gain = 0``: the relief
alone), also how well the shading's tilt estimate of the relief's start
(`recon.shading.shading_tilt_estimate` on ``shading-pose``'s surface, as the method's ``tilt_gain``
reads it) predicts the tilt the output needs: the camera-frame rotation
vector of the output's local alignment (``tilt_estimate`` in each row); ``tilt_estimate_summary``
gives the correlation and the least-squares slope (with an offset) of the needed tilt on the
estimate about each axis, and the cases within 5 deg had the output been turned by each of
`GAINS` times the estimate (the alignment's rotation R read as R C^-1 for the turn C). About 3 s
more per case.

    python bench/pose_floor.py --dataset DIR [--dataset DIR ...] --samples 4 --out pose_floor.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.evaluation import evaluate  # noqa: E402
from recon.learned_prior import FIT_OPTIONS, reconstruct_learned, refit  # noqa: E402
from recon.methods_builtin import resolve_ssm, sjtu_ssm_dir  # noqa: E402
from recon.reconstruction import parse_options  # noqa: E402
from recon.relief import START_DEFAULTS, TILT_STEP_DEG, reconstruct_relief  # noqa: E402
from recon.shading import (ShadingTarget, shading_tilt_estimate, shape_vertices, tilt,  # noqa: E402
                           tilt_about)
from recon.ssm.fit import UPRIGHT_DEG, fit_ssm  # noqa: E402
from synth.core.camera import Camera  # noqa: E402
from synth.core.dataset import SampleFile, decode  # noqa: E402
from synth.core.errors import InputError  # noqa: E402
from synth.core.io import atomic_write  # noqa: E402
from synth.core.meshio import load_mesh  # noqa: E402
from synth.core.progress import progress_bar  # noqa: E402
from synth.core.transform import Similarity  # noqa: E402
from synth.teeth.ssm import load_real_ssm  # noqa: E402

#: The scored surfaces of each case (module docstring).
VARIANTS = ("method", "oracle", "oracle_shape_from_method_pose", "oracle_shape_from_true_pose",
            "method_surface_at_true_pose")
#: The single-view methods this script runs.
METHODS = ("shading-relief", "shading-pose")
#: The pose criterion, deg.
WITHIN_DEG = 5.0
#: The shares of the tilt estimate that ``--tilt-estimate`` scores.
GAINS = (0.0, 0.25, 0.5, 0.75, 1.0)
#: ``--tilt-grid``'s tilts about the camera's x and y axes, deg.
TILT_GRID_DEG = tuple(float(a) for a in np.arange(-10.0, 10.01, 2.0))


def shading_tilt(target: ShadingTarget, vertices: np.ndarray, faces: np.ndarray,
                 grid_deg: tuple[float, ...] = TILT_GRID_DEG) -> dict[str, float]:
    """The tilt of `vertices` (camera frame, mm) about the camera's x and y axes through their
    centroid, on the grid `grid_deg` x `grid_deg`, of the lowest shading energy: ``x_deg``,
    ``y_deg``, their ``angle_deg`` (the rotation's angle) and the energies at no tilt and at the
    best."""
    grid = np.asarray(grid_deg, dtype=np.float64)
    energies = np.array([[target.energy(tilt_about(vertices, ax, ay)[0], faces) for ay in grid]
                         for ax in grid])
    i, j = np.unravel_index(int(np.argmin(energies)), energies.shape)
    k = int(np.argmin(np.abs(grid)))                      # the grid's tilt nearest none
    return {"x_deg": float(grid[i]), "y_deg": float(grid[j]),
            "angle_deg": float(np.degrees(Rotation.from_matrix(tilt(grid[i], grid[j])).magnitude())),
            "energy_untilted": float(energies[k, k]), "energy_best": float(energies[i, j])}


def moved_to(vertices: np.ndarray, start: Similarity, end: Similarity) -> np.ndarray:
    """`vertices` (a surface placed by the pose `start`) placed by `end` instead: end o start^-1."""
    return end.compose(start.inverse()).apply(np.asarray(vertices, dtype=np.float64))


def _score(vertices: np.ndarray, faces: np.ndarray, camera: Camera, gt: trimesh.Trimesh,
           n_samples: int) -> dict[str, float]:
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    mesh.apply_transform(np.linalg.inv(camera.T_cam_world))
    ev = evaluate(mesh, gt, align=True, n_samples=n_samples, seed=0)
    return {"rotation_deg": float(ev.pose.rotation_deg), "rmsd_mm": float(ev.metrics.rmsd_mm),
            "rotvec_cam_deg": camera_rotvec_deg(ev.alignment.transform.rotation, camera).tolist()}


def camera_rotvec_deg(rotation: np.ndarray, camera: Camera) -> np.ndarray:
    """A rotation of the ground truth's frame (an alignment's) as a rotation vector in the camera's
    frame, deg."""
    to_camera = np.asarray(camera.T_cam_world, dtype=np.float64)[:3, :3]
    return Rotation.from_matrix(to_camera @ np.asarray(rotation) @ to_camera.T).as_rotvec(degrees=True)


def turned_error_deg(needed_rotvec_deg, turn_x_deg: float, turn_y_deg: float) -> float:
    """The rotation left (deg) when an output whose local alignment rotates it by `needed_rotvec_deg`
    (camera frame) is first turned by `recon.shading.tilt` (`turn_x_deg`, `turn_y_deg`): R C^-1."""
    needed = Rotation.from_rotvec(np.asarray(needed_rotvec_deg, dtype=np.float64), degrees=True)
    return float(np.degrees((needed * Rotation.from_matrix(tilt(turn_x_deg, turn_y_deg)).inv()).magnitude()))


def run_case(sample: Path, *, tooth: int, method: str = "shading-relief", n_samples: int = 10000,
             tilt_grid: bool = False, tilt_estimate: bool = False) -> dict:
    """Every variant of the module docstring on one sample (image.png, camera.json, mask.png,
    tooth.ply; with `tilt_grid` also the shading's tilts, with `tilt_estimate` the start's tilt
    estimate, of the module docstring)."""
    sample = Path(sample)
    camera = Camera.load(sample / SampleFile.CAMERA)
    image = decode(sample / SampleFile.IMAGE)
    mask = decode(sample / SampleFile.MASK) > 0
    gt = load_mesh(sample / SampleFile.TOOTH, units="mm")
    options = {"ssm": "sjtu", "segmenter": "oracle"}
    if method == "shading-relief":
        # with --tilt-estimate, the relief alone: the tilt its output needs without the method's turn
        relief_options = {**options, "tilt_gain": 0.0} if tilt_estimate else options
        result, _, _ = reconstruct_relief(image, camera, relief_options, tooth=tooth, oracle_mask=mask)
    else:
        result, _, _ = reconstruct_learned(image, camera, {**options, "align": "shading"}, tooth=tooth,
                                           oracle_mask=mask)
    ssm = resolve_ssm("sjtu", tooth)
    k = min(int(FIT_OPTIONS["n_modes"]), ssm.n_modes)
    oracle = fit_ssm(load_real_ssm(sjtu_ssm_dir(), tooth), gt, n_modes=k, max_tilt_deg=UPRIGHT_DEG)
    b_true = np.asarray(oracle.coefficients, dtype=np.float64)[:k]
    pose_true = Similarity.from_matrix(camera.T_cam_world).compose(
        Similarity(oracle.scale, oracle.rotation, oracle.translation))
    sd = np.sqrt(np.maximum(ssm.variances[:k], 1e-12))
    defaults = parse_options("proposed", {})
    robust, levels = defaults.occlusion_px, defaults.subdivide
    # the oracle's shape in its own frame, subdivided as the methods' outputs are
    fine, fine_faces = shape_vertices(ssm, b_true, Similarity.identity(), levels=levels)

    def oracle_at(pose: Similarity) -> dict[str, float]:
        return _score(pose.apply(fine), fine_faces, camera, gt, n_samples)

    mesh = result.mesh
    rows = {
        "method": _score(np.asarray(mesh.vertices), np.asarray(mesh.faces), camera, gt, n_samples),
        "oracle": oracle_at(pose_true),
        "oracle_shape_from_method_pose": oracle_at(
            refit(ssm, result.pose, b_true / sd, result.mask, camera.K, robust_px=robust)[0]),
        "oracle_shape_from_true_pose": oracle_at(
            refit(ssm, pose_true, b_true / sd, result.mask, camera.K, robust_px=robust)[0]),
        "method_surface_at_true_pose": _score(moved_to(mesh.vertices, result.pose, pose_true),
                                              np.asarray(mesh.faces), camera, gt, n_samples),
    }
    out = {"sample": str(sample), "tooth": tooth, "method": method, "variants": rows,
           "oracle_fit_rms_mm": float(oracle.rms_mm)}
    if tilt_estimate:
        if method != "shading-relief":
            raise InputError(f"--tilt-estimate reads shading-relief's start; --method is {method}")
        start_options = {**START_DEFAULTS, **options, "align": "shading"}
        start, _, _ = reconstruct_learned(image, camera, start_options, tooth=tooth, oracle_mask=mask)
        start_target = ShadingTarget(cv2.undistort(image, camera.K, camera.dist), start.mask, camera.K)
        x_deg, y_deg = shading_tilt_estimate(start_target, start.mesh.vertices, start.mesh.faces,
                                             step_deg=TILT_STEP_DEG)
        out["tilt_estimate"] = {"x_deg": x_deg, "y_deg": y_deg,
                                "needed_rotvec_deg": rows["method"]["rotvec_cam_deg"]}
    if tilt_grid:
        target = ShadingTarget(cv2.undistort(image, camera.K, camera.dist), result.mask, camera.K)
        truth = Similarity.from_matrix(camera.T_cam_world).apply(np.asarray(gt.vertices))
        out["tilt"] = {"ground_truth": shading_tilt(target, truth, np.asarray(gt.faces)),
                       "oracle_shape": shading_tilt(target, pose_true.apply(fine), fine_faces)}
    return out


def summarize_tilts(rows: list[dict]) -> dict:
    """Per surface of ``--tilt-grid``: cases, median angle of the best tilt (deg), cases within
    `WITHIN_DEG`."""
    out = {}
    for name in ("ground_truth", "oracle_shape"):
        angles = np.array([r["tilt"][name]["angle_deg"] for r in rows if "tilt" in r], dtype=np.float64)
        if len(angles):
            out[name] = {"n": int(len(angles)), "angle_median_deg": float(np.median(angles)),
                         "within_5deg": int(np.count_nonzero(angles <= WITHIN_DEG))}
    return out


def summarize_tilt_estimates(rows: list[dict]) -> dict:
    """``--tilt-estimate``'s summary (module docstring): cases, correlation and slope of the needed
    tilt on the estimate about x and y, and the cases within `WITHIN_DEG` at each of `GAINS`."""
    rows = [r["tilt_estimate"] for r in rows if "tilt_estimate" in r]
    if len(rows) < 3:
        return {"n": len(rows)}
    estimate = np.array([[r["x_deg"], r["y_deg"]] for r in rows], dtype=np.float64)
    needed = np.array([r["needed_rotvec_deg"] for r in rows], dtype=np.float64)
    out: dict = {"n": len(rows)}
    for axis, name in enumerate("xy"):
        out[f"corr_{name}"] = float(np.corrcoef(estimate[:, axis], needed[:, axis])[0, 1])
        out[f"slope_{name}"] = float(np.polyfit(estimate[:, axis], needed[:, axis], 1)[0])
    out["within_5deg_at_gain"] = {
        str(g): int(sum(turned_error_deg(n, g * e[0], g * e[1]) <= WITHIN_DEG
                        for n, e in zip(needed, estimate))) for g in GAINS}
    return out


def summarize(rows: list[dict]) -> dict:
    """Per tooth ("all" for every row) and variant: cases, median rotation (deg), cases within
    `WITHIN_DEG`, mean RMSD (mm)."""
    groups: dict[str, list[dict]] = {"all": rows}
    for row in rows:
        groups.setdefault(str(row["tooth"]), []).append(row)
    out: dict[str, dict] = {}
    for name, members in groups.items():
        out[name] = {}
        for variant in VARIANTS:
            rot = np.array([r["variants"][variant]["rotation_deg"] for r in members], dtype=np.float64)
            rmsd = np.array([r["variants"][variant]["rmsd_mm"] for r in members], dtype=np.float64)
            out[name][variant] = {"n": int(len(rot)), "rotation_median_deg": float(np.median(rot)),
                                  "within_5deg": int(np.count_nonzero(rot <= WITHIN_DEG)),
                                  "rmsd_mean_mm": float(rmsd.mean())}
    return out


def _samples(folder: Path, n: int) -> list[Path]:
    root = folder / "samples"
    samples = sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
    if not samples:
        raise InputError(f"--dataset {folder}: no samples/<id>/ folders; give a dataset that toothbench "
                         "generate or a suite wrote")
    return samples[:n]


def _tooth(sample: Path) -> int:
    scene = sample / SampleFile.SCENE
    try:
        return int(json.loads(scene.read_text())["tooth"]["fdi"])
    except (OSError, ValueError, KeyError, TypeError):
        raise InputError(f"{scene}: no tooth.fdi; expected the scene.json a dataset sample holds") from None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, action="append", required=True,
                        help="a dataset folder (repeat)")
    parser.add_argument("--samples", type=int, default=4, help="the first N samples of each dataset")
    parser.add_argument("--method", choices=METHODS, default="shading-relief")
    parser.add_argument("--n-samples", type=int, default=10000, help="evaluate's samples per surface")
    parser.add_argument("--tilt-grid", action="store_true",
                        help="also the shading's best tilt of the true surface and the oracle's shape")
    parser.add_argument("--tilt-estimate", action="store_true",
                        help="also how well the start's shading tilt estimate predicts the needed tilt "
                             "(shading-relief only)")
    parser.add_argument("--out", type=Path, required=True, help="JSON to write")
    args = parser.parse_args(argv)
    if args.tilt_estimate and args.method != "shading-relief":
        parser.error(f"--tilt-estimate reads shading-relief's start; --method is {args.method}")
    try:
        cases = [(s, _tooth(s)) for d in args.dataset for s in _samples(d, args.samples)]
    except InputError as error:
        parser.error(str(error))
    t0 = time.perf_counter()
    rows = []
    for sample, tooth in progress_bar(cases, desc="pose floor", unit="case"):
        rows.append(run_case(sample, tooth=tooth, method=args.method, n_samples=args.n_samples,
                             tilt_grid=args.tilt_grid, tilt_estimate=args.tilt_estimate))
    report = {"method": args.method, "datasets": [str(d) for d in args.dataset], "rows": rows,
              "summary": summarize(rows), "seconds": time.perf_counter() - t0}
    if args.tilt_grid:
        report["tilt_summary"] = summarize_tilts(rows)
    if args.tilt_estimate:
        report["tilt_estimate_summary"] = summarize_tilt_estimates(rows)
    atomic_write(args.out, json.dumps(report, indent=1))
    for name, variants in report["summary"].items():
        for variant, s in variants.items():
            print(f"{name:4s} {variant:31s} n {s['n']:3d}  median {s['rotation_median_deg']:5.1f} deg  "
                  f"within 5 deg {s['within_5deg']:3d}  RMSD {s['rmsd_mean_mm']:.3f} mm")
    for name, t in report.get("tilt_summary", {}).items():
        print(f"tilt {name:13s} n {t['n']:3d}  median {t['angle_median_deg']:5.1f} deg  within 5 deg "
              f"{t['within_5deg']:3d}")
    if "tilt_estimate_summary" in report:
        t = report["tilt_estimate_summary"]
        line = f"tilt estimate n {t['n']:3d}"
        if "corr_x" in t:
            line += (f"  corr x {t['corr_x']:.2f} y {t['corr_y']:.2f}  slope x {t['slope_x']:.2f} y "
                     f"{t['slope_y']:.2f}  within 5 deg by gain {t['within_5deg_at_gain']}")
        print(line)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
