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
default switches, as the reference row.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from eval.evaluation import evaluate  # noqa: E402
from recon.methods_builtin import resolve_ssm  # noqa: E402
from recon.reconstruction import reconstruct  # noqa: E402
from synth.core.camera import Camera  # noqa: E402
from synth.core.dataset import SampleFile, decode  # noqa: E402
from synth.core.errors import InputError  # noqa: E402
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
    """Per (method, switches): cases, mean RMSD, and the cases where it is below mean-shape's on
    the same sample."""
    reference = {r["sample"]: r["rmsd_mm"] for r in rows if r["method"] == "mean-shape"}
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["method"], json.dumps(r["switches"], sort_keys=True)), []).append(r)
    out = []
    for (method, switches), group in groups.items():
        rmsd = np.array([r["rmsd_mm"] for r in group])
        paired = [(r["rmsd_mm"], reference[r["sample"]]) for r in group if r["sample"] in reference]
        out.append({"method": method, "switches": json.loads(switches), "n": len(group),
                    "rmsd_mean_mm": round(float(rmsd.mean()), 4),
                    "rmsd_median_mm": round(float(np.median(rmsd)), 4),
                    "beats_mean_shape": sum(a < b for a, b in paired),
                    "vs_mean_shape_mm": (round(float(np.mean([a - b for a, b in paired])), 4)
                                         if paired else None)})
    return sorted(out, key=lambda s: (s["method"], s["rmsd_mean_mm"]))


def _score(rec, camera: Camera, gt, n_samples: int) -> float:
    mesh = rec.mesh.copy()
    mesh.apply_transform(np.linalg.inv(camera.T_cam_world))
    return float(evaluate(mesh, gt, align=True, n_samples=n_samples, seed=0).metrics.rmsd_mm)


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
    for folder in args.dataset:
        dataset = Dataset(folder)
        for sample in dataset:
            path = sample.folder
            camera = Camera.load(path / SampleFile.CAMERA)
            image = decode(path / SampleFile.IMAGE)
            mask = decode(path / SampleFile.MASK) > 0
            gt = load_mesh(path / SampleFile.TOOTH, units="mm")
            ssm = resolve_ssm(args.ssm, sample.tooth_fdi)
            runs = [("mean-shape", {})] + [(m, c) for m in args.methods for c in combinations(grid)]
            for method, switches in runs:
                rec = reconstruct(image, camera, ssm, method=method,
                                  options={"segmenter": "oracle", **switches}, oracle_mask=mask)
                rows.append({"sample": str(path), "tooth": sample.tooth_fdi, "method": method,
                             "switches": switches, "rmsd_mm": _score(rec, camera, gt, args.n_samples)})
            print(f"{path}: {len(runs)} runs, {time.perf_counter() - t0:.0f} s", flush=True)
    out["rows"] = rows
    out["summary"] = summarize(rows)
    out["by_tooth"] = {str(t): summarize([r for r in rows if r["tooth"] == t])
                       for t in sorted({r["tooth"] for r in rows})}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    out["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    for s in out["summary"]:
        print(json.dumps(s))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
