"""Benchmark: a grid of reconstruction switches on a validation split, scored like a suite.

Choosing a reconstruction parameter (`lambda2`, `n_modes`, ...) belongs on datasets no suite
scores. This script runs each method with every combination of the given switch values on every
sample of the given datasets (oracle segmentation), maps each output into the ground truth's frame
(inv(T_cam_world)) and scores it with `eval.evaluation.evaluate` (RMSD after the local similarity
alignment, the suites' headline metric), then reports the mean RMSD per (method, switches) and how
often each beats `mean-shape` on the same sample. Writes one JSON file.

    python bench/recon_sweep.py --dataset DIR [--dataset DIR ...] --methods contour-ssm proposed \
        --grid lambda2=0.08,1,8 --grid n_modes=3,5,10 [--ssm sjtu|FILE] --out sweep.json

The datasets are `toothbench generate` folders (e.g. those of `bench/fit_causes.py --render`: the
default scene, seed 700, which no suite uses); `mean-shape` is always run once per sample, with the
default switches, as the reference row. A method other than the seed paper's three (``learned-prior``,
say) runs through the method registry on a staged copy of the sample's contract files, as a suite
runs it; when it writes a per-vertex sigma beside its PLY, the row also holds its calibration
(`eval.calibration`), and the row's ``info`` the numbers of the method's own info
(`method_numbers`: ``relief.energy_end``, say), for studies of what predicts a case's error. A
method that reads the sample's other views (``sibling_views``, e.g. ``two-view``) gets them staged
as a suite stages them (`eval.suite._stage`): the same sample id in each other given dataset of the
same scene (but for its camera view) and seed, so give the datasets of both views.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from eval.evaluation import evaluate  # noqa: E402
from eval.suite import _stage  # noqa: E402
from eval.suite_results import pose_columns  # noqa: E402
from recon.method_registry import CONTRACT_FILES, SampleInputs, wants_sibling_views  # noqa: E402
from recon.methods import get_method  # noqa: E402
from recon.methods_builtin import resolve_ssm  # noqa: E402
from recon.reconstruction import METHODS, reconstruct  # noqa: E402
from synth.core.camera import Camera  # noqa: E402
from synth.core.dataset import SampleFile, decode  # noqa: E402
from synth.core.errors import InputError  # noqa: E402
from synth.core.io import atomic_write  # noqa: E402
from synth.core.meshio import load_mesh  # noqa: E402
from synth.core.options import option_value  # noqa: E402
from synth.core.reader import Dataset  # noqa: E402


def parse_grid(items: list[str]) -> dict[str, list]:
    """``["lambda2=0.08,1", "n_modes=3"]`` -> ``{"lambda2": [0.08, 1], "n_modes": [3]}``.

    Raises
    ------
    InputError
        For an item without ``=`` or without values.
    """
    grid: dict[str, list] = {}
    for item in items:
        key, sep, values = item.partition("=")
        if not sep or not key or not values.strip(","):
            raise InputError(f"--grid {item!r}: expected KEY=V1,V2,... (e.g. lambda2=0.08,1,8)")
        grid[key.strip()] = [option_value(v.strip()) for v in values.split(",") if v.strip()]
    return grid


def combinations(grid: dict[str, list]) -> list[dict]:
    """Every combination of the grid's values, in the grid's order (one empty dict for no grid)."""
    keys = list(grid)
    return [dict(zip(keys, values)) for values in itertools.product(*(grid[k] for k in keys))]


def summarize(rows: list[dict]) -> list[dict]:
    """Per (method, switches): cases, mean RMSD, the cases where it is below mean-shape's on the same
    sample and the ratio of the means on those samples, the cases whose pose rotation error is at
    most 5 degrees and the median of that error, the pose flips, and (for methods that write a sigma)
    the mean calibration scores."""
    reference = {r["sample"]: r["rmsd_mm"] for r in rows if r["method"] == "mean-shape"}
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["method"], json.dumps(r["switches"], sort_keys=True)), []).append(r)
    out = []
    for (method, switches), group in groups.items():
        rmsd = np.array([r["rmsd_mm"] for r in group])
        paired = [(r["rmsd_mm"], reference[r["sample"]]) for r in group if r["sample"] in reference]
        rotation = np.array([r.get("pose_rotation_deg", np.nan) for r in group], dtype=float)
        entry = {"method": method, "switches": json.loads(switches), "n": len(group),
                 "rmsd_mean_mm": round(float(rmsd.mean()), 4),
                 "rmsd_median_mm": round(float(np.median(rmsd)), 4),
                 "beats_mean_shape": sum(a < b for a, b in paired),
                 "vs_mean_shape_mm": (round(float(np.mean([a - b for a, b in paired])), 4)
                                      if paired else None),
                 "ratio_to_mean_shape": (round(float(np.mean([a for a, _ in paired])
                                                     / np.mean([b for _, b in paired])), 4)
                                         if paired else None),
                 "rotation_le_5deg": int(np.sum(rotation <= 5.0)),
                 "rotation_median_deg": (round(float(np.nanmedian(rotation)), 2)
                                         if np.isfinite(rotation).any() else None),
                 "pose_flips": int(sum(bool(r.get("pose_flip")) for r in group))}
        scored = [r["uncertainty"] for r in group if r.get("uncertainty")]
        if scored:
            for key in ("sigma_within_1", "sigma_within_2", "sigma_error_corr"):
                values = np.array([np.nan if u.get(key) is None else u[key] for u in scored], dtype=float)
                entry[f"{key}_mean"] = round(float(np.nanmean(values)), 4)
            factors = sorted({f for u in scored for f in u.get("within_by_scale", {})}, key=float)
            entry["within_by_scale_mean"] = {
                f: [round(float(np.mean([u["within_by_scale"][f][j] for u in scored
                                         if f in u.get("within_by_scale", {})])), 4) for j in (0, 1)]
                for f in factors}
        out.append(entry)
    return sorted(out, key=lambda s: (s["method"], s["rmsd_mean_mm"]))


def _score(mesh, camera: Camera, gt, n_samples: int, sigma: np.ndarray | None = None) -> dict:
    mesh = mesh.copy()
    mesh.apply_transform(np.linalg.inv(camera.T_cam_world))
    kwargs = {"sigma": sigma} if sigma is not None else {}
    ev = evaluate(mesh, gt, align=True, n_samples=n_samples, seed=0, **kwargs)
    out = {"rmsd_mm": float(ev.metrics.rmsd_mm)}
    out.update({k: v for k, v in pose_columns(ev).items() if k in ("pose_rotation_deg", "pose_flip")})
    scores = ev.as_json().get("uncertainty")
    if scores:
        # coverage had the sigmas been scaled by each factor: chooses a calibration scale
        d, s = ev.uncertainty.distances_mm, ev.uncertainty.sigma_mm
        scores["within_by_scale"] = {f"{f:g}": [round(float(np.mean(d <= f * s)), 4),
                                                round(float(np.mean(d <= 2 * f * s)), 4)]
                                     for f in SIGMA_FACTORS} if len(d) else {}
        out["uncertainty"] = scores
    return out


#: Sigma scale factors whose coverage each row records (`_score`).
SIGMA_FACTORS = (0.5, 0.6, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.15, 1.2, 1.25, 1.3, 1.4,
                 1.5, 1.6, 2.0)


def view_groups(folders: list[Path]) -> dict[Path, tuple[int, dict[int, Path]]]:
    """For each dataset folder, its camera view and the folders of the same scene (but for the view)
    and seed by view: where a sample's other views are.

    Raises
    ------
    InputError
        If two folders (or one folder twice) are the same view of the same scene and seed.
    """
    keys: list[tuple[Path, str, int]] = []
    for folder in folders:
        info = json.loads((Path(folder) / "dataset.json").read_text())
        scene = json.loads(json.dumps(info["scene"]))
        view = int(scene["camera"].pop("view"))
        key = json.dumps({"scene": scene, "seed": info.get("seed")}, sort_keys=True)
        keys.append((Path(folder), key, view))
    groups: dict[str, dict[int, Path]] = {}
    for folder, key, view in keys:
        if view in groups.setdefault(key, {}):
            raise InputError(f"--dataset {folder} and {groups[key][view]} are both view {view} of the same "
                             "scene and seed; give each view once")
        groups[key][view] = folder
    return {folder: (view, groups[key]) for folder, key, view in keys}


def _run_registered(name: str, sample: Path, tooth: int, options: dict, work: Path, *,
                    view: int | None = None, siblings: dict[int, Path] | None = None):
    """A registered method on a staged copy of the sample's contract files (and, for a method with
    ``sibling_views``, those of `siblings`, view -> sample folder): (mesh, sigma or None, the numbers
    of its info, `method_numbers`).

    Raises
    ------
    InputError
        For a method that reads other views when `siblings` is empty.
    """
    import trimesh

    method = get_method(name)
    if wants_sibling_views(method) and not siblings:
        raise InputError(f"method {name!r} reads the same sample in another view, but no --dataset of "
                         f"another view of {sample.parent.parent} (same scene and seed) was given")
    staged = work / "input"
    _stage(sample, staged, CONTRACT_FILES, siblings=siblings if wants_sibling_views(method) else None)
    out = work / "pred.ply"
    out.unlink(missing_ok=True)
    out.with_suffix(".sigma.npy").unlink(missing_ok=True)
    result = method(SampleInputs.from_folder(staged, tooth=tooth, view=view), out, options=options)
    sigma_path = out.with_suffix(".sigma.npy")
    return (trimesh.load(out, process=False), (np.load(sigma_path) if sigma_path.is_file() else None),
            method_numbers(getattr(result, "info", None) or {}))


def method_numbers(info: dict, prefix: str = "") -> dict[str, float]:
    """The finite numbers of a method's info, nested keys joined by '.' (lists and text left out)."""
    out: dict[str, float] = {}
    for key, value in info.items():
        if isinstance(value, dict):
            out.update(method_numbers(value, f"{prefix}{key}."))
        elif isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value):
            out[f"{prefix}{key}"] = float(value)
    return out


def _sample_rows(sample, view: int, siblings: dict[int, Path], args, grid: dict, work: Path) -> list[dict]:
    """The rows of one sample: `mean-shape`, then every method at every grid point, scored."""
    path = sample.folder
    camera = Camera.load(path / SampleFile.CAMERA)
    image = decode(path / SampleFile.IMAGE)
    mask = decode(path / SampleFile.MASK) > 0
    gt = load_mesh(path / SampleFile.TOOTH, units="mm")
    ssm = resolve_ssm(args.ssm, sample.tooth_fdi)
    rows = []
    runs = [("mean-shape", {})] + [(m, c) for m in args.methods for c in combinations(grid)]
    for method, switches in runs:
        options = {"segmenter": "oracle", **switches}
        if method in METHODS:
            mesh = reconstruct(image, camera, ssm, method=method, options=options, oracle_mask=mask).mesh
            sigma, numbers = None, {}
        else:
            mesh, sigma, numbers = _run_registered(method, path, sample.tooth_fdi,
                                                   {"ssm": args.ssm, **options}, work, view=view,
                                                   siblings=siblings)
        rows.append({"sample": str(path), "tooth": sample.tooth_fdi, "view": view, "method": method,
                     "switches": switches, **_score(mesh, camera, gt, args.n_samples, sigma),
                     **({"info": numbers} if numbers else {})})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, action="append", required=True,
                        help="a dataset folder (repeat)")
    parser.add_argument("--methods", nargs="+", default=["contour-ssm", "proposed"])
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                        help="a reconstruction switch and its values (repeat)")
    parser.add_argument("--ssm", default="sjtu", help="'sjtu' or an SSM file ('{tooth}' allowed)")
    parser.add_argument("--n-samples", type=int, default=20000, help="evaluate's samples per surface")
    parser.add_argument("--out", type=Path, default=REPO / "bench/results/recon_sweep.json")
    args = parser.parse_args(argv)
    grid = parse_grid(args.grid)
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    out: dict = {"datasets": [str(d) for d in args.dataset], "grid": grid, "ssm": args.ssm,
                 "cpus": os.cpu_count(), "load_average_at_start": [round(x, 2) for x in os.getloadavg()]}
    rows = []
    groups = view_groups(args.dataset)
    with tempfile.TemporaryDirectory(prefix="recon_sweep_") as scratch:
        for folder in args.dataset:
            view, by_view = groups[Path(folder)]
            for sample in Dataset(folder):
                siblings = {v: Path(f) / "samples" / sample.folder.name
                            for v, f in by_view.items() if v != view}
                mine = _sample_rows(sample, view, siblings, args, grid, Path(scratch))
                rows += mine
                print(f"{sample.folder}: {len(mine)} runs, {time.perf_counter() - t0:.0f} s", flush=True)
    out["rows"] = rows
    out["summary"] = summarize(rows)
    out["by_tooth"] = {str(t): summarize([r for r in rows if r["tooth"] == t])
                       for t in sorted({r["tooth"] for r in rows})}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    out["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(args.out, json.dumps(out, indent=1))
    for s in out["summary"]:
        print(json.dumps(s))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
