"""eval's subcommands: `toothbench evaluate PRED GT`."""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np
import trimesh

from eval.appearance import APPEARANCE_KEYS, dataset_appearance, summarize_appearance
from eval.calibration import NORMAL_WITHIN_1, NORMAL_WITHIN_2, load_sigma, sigma_path
from eval.compare import compare_runs, load_tolerances, read_results
from eval.evaluation import evaluate
from eval.prediction import load_prediction
from eval.sim_to_real import format_sim_to_real, sim_to_real
from eval.suite import run_suite
from eval.suite_config import load_suite
from synth.cli import nonnegative_int, percentile, positive_float, positive_int
from synth.core.camera import Camera
from synth.core.dataset import SampleFile
from synth.core.errors import InputError
from synth.core.meshio import UNIT_SCALES, load_mesh

__all__ = ["register"]


def _at_least_100(text: str) -> int:
    value = positive_int(text)
    if value < 100:
        raise argparse.ArgumentTypeError(f"{text} should be at least 100 (samples per surface)")
    return value


def register(subparsers: argparse._SubParsersAction, *, formatter_class: type) -> None:
    """Add eval's commands to the top-level parser."""
    p = subparsers.add_parser(
        "evaluate", help="score a reconstruction against its ground-truth mesh",
        formatter_class=formatter_class,
        description="Align PRED onto GT (similarity + ICP, unless --no-align), cut the occlusal ROI "
                    "(z >= the ROI percentile of GT's heights, in GT's tooth frame, +Z occlusal) and "
                    "compute the seed paper's metrics from symmetric point-to-surface distances of "
                    "area-uniform samples.",
        epilog="uncertainty (optional): pred.sigma.npy beside pred.ply, or --sigma FILE, is a 1-D .npy\n"
               "array of one standard deviation per PLY vertex, in the PLY's vertex order and in PRED's\n"
               "units (mm under the method contract): how far the true surface may lie from that vertex,\n"
               "along the normal, after the alignment. Scored over the ROI vertices (the 'uncertainty'\n"
               "object of --json): the fraction within 1 and 2 sigma of GT (calibrated: 0.683 and 0.954),\n"
               "the rank correlation of sigma and error, the mean sigma.\n\n"
               "example:\n  toothbench evaluate pred.ply DATASET/samples/0000/tooth.ply --json")
    p.add_argument("pred", type=Path, help="prediction: mesh (PLY/OBJ/STL) or point cloud (PLY)")
    p.add_argument("gt", type=Path, help="ground-truth mesh in its tooth frame (e.g. tooth.ply)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--camera", type=Path, default=None, metavar="camera.json",
                   help="PRED is in this camera's frame (what 'toothbench reconstruct' writes): map it "
                   "into GT's tooth frame with inv(T_cam_world) first. Found by itself when PRED's "
                   ".json says it is in a camera frame and GT is a dataset sample's tooth.ply")
    p.add_argument("--sigma", type=Path, default=None, metavar="FILE.npy",
                   help="per-vertex standard deviations of PRED to score (see below). Default: "
                   "PRED.sigma.npy when it lies beside PRED (pred.ply -> pred.sigma.npy)")
    p.add_argument("--no-sigma", action="store_true",
                   help="do not score a PRED.sigma.npy that lies beside PRED")
    p.add_argument("--no-align", action="store_true",
                   help="score in the given frames (a calibrated camera: scale errors count)")
    p.add_argument("--n-samples", type=_at_least_100, default=20000, help="samples per whole surface")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the surface sampling")
    p.add_argument("--roi-percentile", type=percentile, default=70.0,
                   help="occlusal ROI: keep z >= this percentile of GT heights")
    p.add_argument("--tau", type=positive_float, default=0.5, help="DSC tolerance, mm")
    p.add_argument("--pred-units", default="mm", choices=sorted(UNIT_SCALES),
                   help="units of PRED (converted to mm)")
    p.add_argument("--gt-units", default="auto", choices=["auto", *sorted(UNIT_SCALES)],
                   help="units of GT ('auto': mm, and a mesh that looks like metres or micrometres "
                   "is refused)")
    p.set_defaults(func=_cmd_evaluate)

    c = subparsers.add_parser(
        "compare", help="the regression check: compare a run against a baseline run",
        formatter_class=formatter_class,
        description="Pair the cases of RUN and BASELINE_RUN by their parameter columns and flag each "
                    "metric whose mean paired change is worse than its absolute AND relative "
                    "tolerance AND noise_k standard errors of the paired change. Exits 1 on a "
                    "regression, a case that newly fails, or a comparison that cannot vouch for RUN: "
                    "baseline cases missing from it (see --allow-missing), nothing paired, a metric "
                    "that is NaN or absent in RUN, runs of different suites. 0 otherwise.",
        epilog="tolerances file (TOML):\n  noise_k = 2.0\n  [metrics.rmsd_mm]\n  abs = 0.01\n"
               "  rel = 0.03\n\nexample:\n  toothbench compare baselines/nightly runs/2026-12-13")
    c.add_argument("baseline", type=Path, metavar="BASELINE_RUN", help="run folder (or results file)")
    c.add_argument("run", type=Path, metavar="RUN", help="run folder (or results file)")
    c.add_argument("--tolerances", type=Path, default=None, help="TOML file of tolerances")
    c.add_argument("--json", action="store_true", help="print the comparison as JSON")
    c.add_argument("--allow-missing", action="store_true",
                   help="baseline cases missing from RUN are listed but do not fail it")
    c.set_defaults(func=_cmd_compare)

    a = subparsers.add_parser(
        "appearance", help="colour, highlight, fissure and gingiva statistics of datasets",
        formatter_class=formatter_class,
        description="Measure every sample of each DATASET inside its tooth mask the same way for photos "
                    "and renders (eval.appearance): enamel CIELAB mean and spread, highlight share and "
                    "blob sizes, fissure valley response and contrast, gingiva CIELAB; print the mean "
                    "per dataset side by side.",
        epilog="example:\n  toothbench appearance runs/real/datasets/photos-* runs/twins/datasets/twins-*")
    a.add_argument("datasets", type=Path, nargs="+", metavar="DATASET")
    a.add_argument("--json", action="store_true", help="print JSON (per sample and the means) instead")
    a.set_defaults(func=_cmd_appearance)

    r = subparsers.add_parser(
        "sim2real", help="a run on real photographs against the run on their digital twins",
        formatter_class=formatter_class,
        description="Pair the cases of REAL_RUN (a suite over [photos]) and TWIN_RUN (the same suite "
                    "with photos.twin_scene) by sample, method and ablation; print per method the "
                    "mean metric on real and on twins and their difference, and whether the twins "
                    "rank the methods and the cases as the photos do (Kendall's tau).",
        epilog="example:\n  toothbench sim2real runs/real_photos runs/real_photos_twins")
    r.add_argument("real", type=Path, metavar="REAL_RUN", help="run folder (or results file)")
    r.add_argument("twin", type=Path, metavar="TWIN_RUN", help="run folder (or results file)")
    r.add_argument("--metric", default="rmsd_mm", help="the metric column compared")
    r.add_argument("--json", action="store_true", help="print JSON instead of a table")
    r.set_defaults(func=_cmd_sim2real)

    s = subparsers.add_parser(
        "suite", help="run a benchmark suite: teeth x seeds x individuals x views x methods x ablations",
        formatter_class=formatter_class,
        description="Generate or reuse the datasets of SUITE.toml, run every method on every sample, "
                    "score each case, and write RUN/results.csv, results.parquet, summary.json and "
                    "report.html. Predictions are PLYs in the camera frame, mapped into the tooth "
                    "frame with inv(T_cam_world) before scoring. Schema: eval.suite's docstring; "
                    "examples: scenes/suites/.",
        epilog="example:\n  toothbench suite scenes/suites/smoke.toml --out runs/smoke\n"
               "  toothbench suite scenes/suites/smoke.toml --out runs/smoke --resume\n"
               "  # on a cluster (workers on machines that mount this file system at the same paths):\n"
               "  dask scheduler &    # prints tcp://HOST:8786\n"
               "  dask worker tcp://HOST:8786 --nthreads 1 &    # one per core group, on each machine\n"
               "  toothbench suite scenes/suites/nightly.toml --out runs/nightly --scheduler tcp://HOST:8786")
    s.add_argument("suite", type=Path, metavar="SUITE.toml", help="suite file")
    s.add_argument("--out", required=True, type=Path, metavar="RUN", help="run folder")
    s.add_argument("--resume", action="store_true", help="continue a run: finished cases are kept")
    s.add_argument("--retry-errors", action="store_true", help="with --resume, redo failed cases")
    s.add_argument("--workers", type=positive_int, default=1, help="cases at once (and render processes)")
    s.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="render the datasets and run the cases on the workers of this dask.distributed "
                   "scheduler; they must see this machine's file system at the same paths (the run "
                   "folder, the datasets, the suite's folder: checked before a case runs). This "
                   "process alone writes the datasets, cases.jsonl and the tables; Ctrl-C keeps the "
                   "finished cases for --resume. Start workers with `dask worker tcp://HOST:PORT "
                   "--nthreads 1`; needs dask[distributed]")
    s.add_argument("--data-dir", type=Path, default=None,
                   help="dataset folder (default: the suite's data_dir, else RUN/datasets)")
    s.add_argument("--no-report", action="store_true", help="skip report.html")
    s.set_defaults(func=_cmd_suite)


def _cmd_appearance(args: argparse.Namespace) -> int:
    per = {str(d): dataset_appearance(d) for d in args.datasets}
    means = {d: summarize_appearance(v.values()) for d, v in per.items()}
    if args.json:
        print(json.dumps({"per_sample": per, "mean": means}, indent=1))
        return 0
    names = list(means)
    print("| statistic | " + " | ".join(Path(n).name for n in names) + " |")
    print("|---|" + "---|" * len(names))
    for key in APPEARANCE_KEYS:
        print(f"| {key} | " + " | ".join(f"{means[n][key]:.4g}" for n in names) + " |")
    return 0


def _cmd_sim2real(args: argparse.Namespace) -> int:
    result = sim_to_real(args.real, args.twin, metric=args.metric)
    print(json.dumps(result, indent=1) if args.json else format_sim_to_real(result))
    return 0


def _prediction_frame(pred_path: Path) -> str | None:
    """The frame PRED's .json (written beside it by `toothbench reconstruct`) says it is in."""
    meta = pred_path.with_suffix(".json")
    if not meta.is_file():
        return None
    try:
        frame = json.loads(meta.read_text()).get("frame")
    except (ValueError, UnicodeDecodeError, AttributeError):
        return None
    return frame if isinstance(frame, str) else None


def _camera_for(args: argparse.Namespace) -> Path | None:
    """The camera.json to map PRED out of, or None when PRED is in the tooth frame already."""
    if args.camera is not None:
        return args.camera
    frame = _prediction_frame(args.pred)
    if frame is None or not frame.startswith("camera"):
        return None
    beside = args.gt.parent / SampleFile.CAMERA
    if beside.is_file():
        print(f"toothbench evaluate: note: {args.pred.with_suffix('.json')} says the prediction is in "
              f"the camera frame; mapping it into the tooth frame with {beside}", file=sys.stderr)
        return beside
    raise InputError(f"{args.pred.with_suffix('.json')} says the prediction is in the {frame} frame, and "
                     f"no camera.json lies beside {args.gt}; pass --camera camera.json (the sample's) to "
                     "map it into the tooth frame")


def _to_tooth_frame(pred, camera_path: Path):
    T = Camera.load(camera_path).T_cam_world
    inverse = np.linalg.inv(T)
    if isinstance(pred, trimesh.Trimesh):
        moved = pred.copy()
        moved.vertices = np.asarray(pred.vertices) @ inverse[:3, :3].T + inverse[:3, 3]
        return moved
    return np.asarray(pred) @ inverse[:3, :3].T + inverse[:3, 3]


def _overlap_warning(pred, gt: trimesh.Trimesh) -> str | None:
    """A warning when PRED and GT do not overlap at all in the given frames."""
    points = np.asarray(pred.vertices if isinstance(pred, trimesh.Trimesh) else pred)
    lo, hi = gt.bounds
    margin = 0.25 * float(np.linalg.norm(gt.extents))
    if np.any(points.max(0) < lo - margin) or np.any(points.min(0) > hi + margin):
        gap = float(np.linalg.norm(points.mean(0) - np.asarray(gt.centroid)))
        return (f"the prediction does not overlap the ground truth in the given frames (centroids "
                f"{gap:.1f} mm apart): it is probably in another frame; a 'toothbench reconstruct' "
                "output is in the camera frame: pass --camera camera.json")
    return None


def _sigma_for(args: argparse.Namespace) -> Path | None:
    """The sigma file to score: --sigma, else PRED.sigma.npy beside PRED (unless --no-sigma)."""
    if args.sigma is not None and args.no_sigma:
        raise InputError(f"--sigma {args.sigma} and --no-sigma contradict each other; pass one of them")
    if args.sigma is not None or args.no_sigma:
        return args.sigma
    beside = sigma_path(args.pred)
    if beside.is_file():
        print(f"toothbench evaluate: note: scoring the per-vertex sigma in {beside} (--no-sigma: do not)",
              file=sys.stderr)
        return beside
    return None


def _cmd_evaluate(args: argparse.Namespace) -> int:
    pred = load_prediction(args.pred, units=args.pred_units)
    gt = load_mesh(args.gt, units=args.gt_units)
    sigma_file = _sigma_for(args)
    sigma = None
    if sigma_file is not None:
        n_vertices = len(pred.vertices) if isinstance(pred, trimesh.Trimesh) else len(pred)
        sigma = load_sigma(sigma_file, n_vertices) * UNIT_SCALES[args.pred_units]
    camera = _camera_for(args)
    if camera is not None:
        pred = _to_tooth_frame(pred, camera)
    warning = _overlap_warning(pred, gt) if args.no_align else None
    if warning:
        warnings.warn(warning, stacklevel=1)
    result = evaluate(pred, gt, align=not args.no_align, n_samples=args.n_samples, seed=args.seed,
                      roi_percentile=args.roi_percentile, tau_mm=args.tau, sigma=sigma)
    out = result.as_json()
    out["pred"], out["gt"] = str(args.pred), str(args.gt)
    out["camera"] = str(camera) if camera is not None else None
    out["sigma"] = str(sigma_file) if sigma_file is not None else None
    if args.json:
        print(json.dumps(out, allow_nan=False))
        return 0
    m = result.metrics
    print(f"{args.pred} vs {args.gt}")
    if result.pred_is_point_cloud:
        print("  note: the prediction is a point cloud; distances to it are to its nearest points")
    print(f"  alignment: scale {out['scale']:.4f}, rotation {out['rotation_deg']:.2f} deg, translation "
          f"{math.hypot(*out['translation_mm']):.3f} mm" + ("" if out["aligned"] else " (not aligned)"))
    print(f"  ROI: z >= {result.z_th_mm:.3f} mm ({args.roi_percentile:g}th percentile), "
          f"{m.n_pred} predicted and {m.n_gt} ground-truth samples")
    print(f"  RMSD {m.rmsd_mm:.3f} mm   ASSD {m.assd_mm:.3f} mm   HD {m.hd_mm:.3f} mm   "
          f"CD {m.cd_mm2:.3f} mm2   DSC@{m.dsc_tau_mm:g} {m.dsc:.3f}")
    print("  DSC at " + ", ".join(f"{k} mm: {v:.3f}" for k, v in m.dsc_at.items()))
    u = result.uncertainty
    if u is not None:
        def text(value: float) -> str:
            return "undefined" if math.isnan(value) else f"{value:.3f}"

        print(f"  sigma ({u.sigma_n} ROI vertices): within 1 sigma {text(u.sigma_within_1)} (calibrated "
              f"{NORMAL_WITHIN_1:.3f}), within 2 sigma {text(u.sigma_within_2)} ({NORMAL_WITHIN_2:.3f}); "
              f"rank corr. with the error {text(u.sigma_error_corr)}; mean {text(u.sigma_mean_mm)} mm")
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    tolerances, noise_k = (load_tolerances(args.tolerances) if args.tolerances else (None, 2.0))
    result = compare_runs(read_results(args.baseline), read_results(args.run), tolerances=tolerances,
                          noise_k=noise_k, allow_missing=args.allow_missing)
    if args.json:
        out = asdict(result)
        for m in out["metrics"]:
            m["tolerance"] = dict(m["tolerance"])
        out["regressed"] = result.regressed
        print(json.dumps(out, default=str))
        return 1 if result.regressed else 0
    for problem in result.problems:
        print(f"FAIL: {problem}")
    for note in result.notes:
        print(f"note: {note}")
    print(f"cases paired by {', '.join(result.key_columns) or '(nothing)'}")
    print(f"{'metric':12s} {'n':>4s} {'baseline':>10s} {'new':>10s} {'worse by':>10s} {'+-SE':>8s} "
          f"{'abs tol':>8s} {'rel tol':>8s}  verdict")
    for m in result.metrics:
        print(f"{m.metric:12s} {m.n_pairs:4d} {m.baseline_mean:10.4f} {m.new_mean:10.4f} {m.worse:10.4f} "
              f"{m.se:8.4f} {m.tolerance.abs:8.3g} {m.tolerance.rel:8.3g}  "
              f"{'REGRESSED' if m.regressed else 'ok'}")
        if m.regressed:
            for case in result.worst_cases[m.metric]:
                print(f"    worst: {case}")
    for label, cases in (("newly failing", result.newly_failing), ("new (not in baseline)", result.new_cases),
                         ("missing (only in baseline)", result.missing_cases)):
        if cases:
            print(f"{len(cases)} case(s) {label}:")
            for case in cases[:20]:
                print(f"    {case}")
    print("REGRESSION" if result.regressed else "no regression")
    return 1 if result.regressed else 0


def _cmd_suite(args: argparse.Namespace) -> int:
    suite = load_suite(args.suite)
    result = run_suite(suite, args.out, base=args.suite.resolve().parent, resume=args.resume,
                       workers=args.workers, scheduler=args.scheduler, data_dir=args.data_dir,
                       retry_errors=args.retry_errors,
                       report=not args.no_report)
    failed = int((result.table["status"] != "ok").sum()) if len(result.table) else 0
    print(f"{result.n_cases} cases ({result.n_run} run now, {result.n_skipped} already done, {failed} "
          f"failed) in {result.seconds:.1f} s; results in {result.run / 'results.csv'}"
          + (f"; report: {result.report}" if result.report else ""))
    return 0
