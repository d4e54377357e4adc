"""Realism benchmark: how well does the real-population SSM explain generated crowns?

For each tooth type that both the teeth source (default: the procedural generator) and the sjtu-teeth
SSM have, generate crowns (seeds 0..n-1), fit the real SSM of the same FDI to each (similarity plus at
most 30 modes within 3 sigma, `recon.ssm.fit.fit_ssm`) and record the residual surface distance and how
far the coefficients had to go. A generated crown the real SSM fits to <= 0.35 mm RMS within
3 sigma is taken as "looks like a real tooth of that type". Also compared: crown dimensions of the
generated crowns against one real patient's crowns and the SSM mean, and, as a control, the same fit on
the real patient0 crowns (probably in the SSM's training set, so expected to be very small).

Usage::

    python bench/realism.py --out bench/results/realism.json [--n 20] [--teeth 26,36]
    python bench/realism.py --source ssm:../shared/data/sjtu-teeth/ssm --n 3   # end-to-end check

Needs ``../shared/data/sjtu-teeth`` (or ``$TOOTHBENCH_SHARED/data/sjtu-teeth``); without it the
benchmark writes a JSON saying it was skipped and why, and exits 0.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

# Each fit is many small dense solves; threaded BLAS/OpenMP on a shared 2-core machine spends more time
# spinning than computing (measured: 6.8 s vs 1.5 s per fit under load), so run single-threaded unless
# the caller says otherwise. Must precede the numpy import.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

DEFAULT_TEETH = (26, 16, 36, 46, 25, 27, 45, 44)
TARGET = {"rms_mm": 0.35, "sigma": 3.0}
TRAINING_SET_NOTE = ("The patient0 crowns fit this SSM's mean to about 0.1-0.17 mm RMS and "
                     "are probably members of its training set: the control's residuals are optimistic "
                     "and show the fitter's floor, not how well the SSM generalises.")


def _shared_root() -> Path:
    return Path(os.environ.get("TOOTHBENCH_SHARED", REPO.parent / "shared"))


def _machine() -> dict:
    import open3d
    import scipy
    import trimesh

    return {"platform": platform.platform(), "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "numpy": np.__version__, "scipy": scipy.__version__, "trimesh": trimesh.__version__,
            "open3d": open3d.__version__,
            "threads": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}}


def _dims(mesh) -> dict:
    """Crown dimensions in the local frame: MD = Y extent, BL = X extent, height = Z extent, mm."""
    ext = np.asarray(mesh.extents, dtype=float)
    return {"mesiodistal_mm": float(ext[1]), "buccolingual_mm": float(ext[0]),
            "crown_height_mm": float(ext[2])}


def _stats(values) -> dict:
    a = np.asarray(values, dtype=float)
    return {"mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()), "max": float(a.max())}


def _fit_record(fit, seconds: float) -> dict:
    return {"rms_mm": fit.rms_mm, "mean_mm": fit.mean_mm, "max_mm": fit.max_mm,
            "max_abs_sigma": float(np.abs(fit.coefficients_sigma).max()) if fit.n_modes else 0.0,
            "at_bound": bool(fit.n_modes and np.abs(fit.coefficients_sigma).max() >= fit.max_sigma - 1e-6),
            "n_at_bound": int(np.sum(np.abs(fit.coefficients_sigma) >= fit.max_sigma - 1e-6)),
            "mahalanobis": float(np.linalg.norm(fit.coefficients_sigma)),
            "scale": fit.scale, "rotation_deg": fit.rotation_deg, "iterations": fit.iterations,
            "converged": fit.converged, "start": fit.start, "seconds": seconds}


def _summary(records: list[dict], target: dict) -> dict:
    rms = np.array([r["rms_mm"] for r in records])
    inside = np.array([not r["at_bound"] for r in records])
    return {"n": len(records), "rms_mm_mean": float(rms.mean()), "rms_mm_max": float(rms.max()),
            "mean_mm_mean": float(np.mean([r["mean_mm"] for r in records])),
            "max_mm_max": float(np.max([r["max_mm"] for r in records])),
            "fraction_rms_within_target": float(np.mean(rms <= target["rms_mm"])),
            "fraction_inside_sigma": float(inside.mean()),
            "fraction_realistic": float(np.mean((rms <= target["rms_mm"]) & inside)),
            "max_abs_sigma_max": float(np.max([r["max_abs_sigma"] for r in records])),
            "n_at_bound_mean": float(np.mean([r["n_at_bound"] for r in records])),
            "mahalanobis_mean": float(np.mean([r["mahalanobis"] for r in records])),
            "fraction_converged": float(np.mean([r["converged"] for r in records])),
            "scale_mean": float(np.mean([r["scale"] for r in records]))}


def _real_crown(crowns_dir: Path, fdi: int):
    import trimesh

    from synth.teeth import ssm as ssm_mod

    path = crowns_dir / f"Ref_Mesh_Tag=0_FDI={fdi}.obj"
    if not path.is_file():
        return None
    mesh = trimesh.load(path, process=False)
    mesh.vertices = mesh.vertices @ ssm_mod._local_from_sjtu(fdi).T
    mesh.apply_translation(-mesh.center_mass)
    return mesh


def run(args: argparse.Namespace) -> dict:
    from tqdm import tqdm

    from recon.ssm import fit as fit_mod
    from synth.core import fdi as fdi_mod
    from synth.teeth import ssm as ssm_mod
    from synth.teeth.sources import source_from_spec

    shared = Path(args.shared) if args.shared else _shared_root()
    ssm_dir = shared / "data" / "sjtu-teeth" / "ssm"
    crowns_dir = shared / "data" / "sjtu-teeth" / "crowns" / "patient0"
    result: dict = {"benchmark": "realism", "target": dict(TARGET),
                    "command": " ".join([Path(sys.executable).name, *sys.argv]),
                    "machine": _machine(), "source": args.source, "n_per_type": args.n,
                    "fit": {"n_modes": args.n_modes, "max_sigma": args.max_sigma,
                            "iterations": args.iterations,
                            "residual": "symmetric point-to-surface, 20k area-uniform samples per "
                                        "surface, RMS/mean/max over both directions pooled"},
                    "definitions": {
                        "fraction_rms_within_target": "share of crowns with RMS <= target rms_mm",
                        "fraction_inside_sigma": "share of crowns whose fitted coefficients all stay "
                                                 "strictly inside the sigma box (none pinned at the "
                                                 "bound, i.e. the fit did not want to leave it)",
                        "fraction_realistic": "both at once",
                        "mahalanobis": "|b / sigma| over the fitted modes; for a real tooth drawn from "
                                       "the SSM's population its expected value is about "
                                       "sqrt(n_modes) (5.5 for 30 modes)",
                        "dimensions": "local frame: mesiodistal = Y extent, buccolingual = X extent, "
                                      "crown height = Z extent (AABB), mm"},
                    "control_note": TRAINING_SET_NOTE}
    if not ssm_dir.is_dir():
        result["skipped"] = (f"needs the sjtu-teeth SSM at {ssm_dir} (the shared data beside the "
                             "checkout; set TOOTHBENCH_SHARED to the folder holding data/, or pass "
                             "--shared)")
        return result

    source = source_from_spec(args.source)
    have_ssm = set(ssm_mod.available_teeth(ssm_dir))
    have_src = set(source.available())
    teeth, skipped = [], {}
    for fdi in args.teeth:
        if fdi not in have_src:
            skipped[str(fdi)] = f"the source {source.spec!r} does not generate tooth {fdi}"
        elif fdi not in have_ssm:
            skipped[str(fdi)] = f"the SSM folder {ssm_dir} has no model of tooth {fdi}"
        else:
            teeth.append(fdi)
    result["skipped_teeth"] = skipped

    per_type: dict = {}
    total = len(teeth) * (args.n + (0 if args.no_control else 1))
    bar = tqdm(total=total, desc="realism", unit="fit", file=sys.stderr)
    t_all = time.perf_counter()
    for fdi in teeth:
        ssm = ssm_mod.load_real_ssm(ssm_dir, fdi)
        crowns, dims = [], []
        for seed in range(args.n):
            t0 = time.perf_counter()
            tooth = source.sample(fdi, seed)
            t_gen = time.perf_counter() - t0
            t0 = time.perf_counter()
            fit = fit_mod.fit_ssm(ssm, tooth.mesh, n_modes=args.n_modes, max_sigma=args.max_sigma,
                                  iterations=args.iterations, seed=seed)
            rec = {"seed": seed, **_fit_record(fit, time.perf_counter() - t0),
                   "generate_seconds": t_gen, "dimensions": _dims(tooth.mesh),
                   "watertight": tooth.watertight, "n_vertices": len(tooth.mesh.vertices)}
            crowns.append(rec)
            dims.append(rec["dimensions"])
            bar.update(1)
            bar.set_postfix(tooth=fdi, rms=f"{fit.rms_mm:.3f}")
        wheeler = fdi_mod.crown_dimensions(fdi)
        entry = {"summary": _summary(crowns, TARGET), "crowns": crowns,
                 "dimensions": {
                     "generated": {k: _stats([d[k] for d in dims]) for k in dims[0]},
                     "ssm_mean": _dims(ssm.mesh()),
                     "wheeler": {"mesiodistal_mm": wheeler.mesiodistal_mm,
                                 "buccolingual_mm": wheeler.buccolingual_mm,
                                 "crown_height_mm": wheeler.crown_height_mm}}}
        real = _real_crown(crowns_dir, fdi)
        if real is not None:
            entry["dimensions"]["real_patient0"] = _dims(real)
        if not args.no_control:
            if real is None:
                entry["control_patient0"] = {"skipped": f"no crown of tooth {fdi} in {crowns_dir}"}
            else:
                t0 = time.perf_counter()
                fit = fit_mod.fit_ssm(ssm, real, n_modes=args.n_modes, max_sigma=args.max_sigma,
                                      iterations=args.iterations)
                entry["control_patient0"] = {**_fit_record(fit, time.perf_counter() - t0),
                                             "note": TRAINING_SET_NOTE}
            bar.update(1)
        per_type[str(fdi)] = entry
    bar.close()
    result["per_type"] = per_type
    result["seconds"] = time.perf_counter() - t_all
    if per_type:
        allc = [c for e in per_type.values() for c in e["crowns"]]
        result["overall"] = _summary(allc, TARGET)
        result["overall"]["fit_seconds_mean"] = float(np.mean([c["seconds"] for c in allc]))
    return result


def _table(result: dict) -> str:
    if "skipped" in result:
        return f"realism benchmark skipped: {result['skipped']}"
    head = (f"{'FDI':>4} {'n':>3} {'RMS mean':>9} {'RMS max':>8} {'<=0.35':>7} {'in3sig':>7} "
            f"{'scale':>6} | {'MD gen':>11} {'MD real':>7} | {'BL gen':>11} {'BL real':>7} | "
            f"{'H gen':>11} {'H real':>6} | {'ctrl RMS':>8}")
    title = (f"source: {result['source']}   target: RMS <= {TARGET['rms_mm']} mm within "
             f"{TARGET['sigma']} sigma")
    lines = [title, head, "-" * len(head)]
    for fdi, e in result["per_type"].items():
        s, d = e["summary"], e["dimensions"]
        real = d.get("real_patient0", {})
        cols = []
        for k in ("mesiodistal_mm", "buccolingual_mm", "crown_height_mm"):
            g = d["generated"][k]
            cols.append(f"{g['mean']:5.2f}+-{g['std']:4.2f} {real.get(k, float('nan')):6.2f}")
        ctrl = e.get("control_patient0", {}).get("rms_mm", float("nan"))
        lines.append(f"{fdi:>4} {s['n']:>3} {s['rms_mm_mean']:9.3f} {s['rms_mm_max']:8.3f} "
                     f"{s['fraction_rms_within_target']:7.2f} {s['fraction_inside_sigma']:7.2f} "
                     f"{s['scale_mean']:6.3f} | {cols[0]} | {cols[1]} | {cols[2]} | {ctrl:8.3f}")
    for fdi, why in result.get("skipped_teeth", {}).items():
        lines.append(f"{fdi:>4} skipped: {why}")
    lines.append("control (ctrl RMS): real patient0 crowns, probably in the SSM's training set "
                 "(optimistic)")
    return "\n".join(lines)


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "realism.json",
                   help="JSON file to write (default bench/results/realism.json)")
    p.add_argument("--n", type=int, default=20, help="crowns per tooth type, seeds 0..n-1")
    p.add_argument("--teeth", type=lambda s: [int(x) for x in s.split(",") if x.strip()],
                   default=list(DEFAULT_TEETH), help="comma-separated FDI numbers")
    p.add_argument("--source", default="procedural",
                   help="teeth source spec: 'procedural' (default) or 'ssm:PATH'")
    p.add_argument("--shared", default=None,
                   help="folder holding data/sjtu-teeth (default $TOOTHBENCH_SHARED or ../shared)")
    p.add_argument("--n-modes", type=int, default=30, help="SSM modes fitted (default 30)")
    p.add_argument("--max-sigma", type=float, default=TARGET["sigma"],
                   help="coefficient bound, standard deviations (default 3)")
    p.add_argument("--iterations", type=int, default=60,
                   help="fit_ssm iterations (default 60; foreign shapes keep improving slowly past it, "
                        "so residuals at 60 are upper bounds: about 20%% lower at 200)")
    p.add_argument("--no-control", action="store_true", help="skip the patient0 control fits")
    args = p.parse_args(argv)
    if args.n < 1:
        p.error(f"--n {args.n}: expected at least 1 crown per type")
    return args


def main(argv: list[str] | None = None) -> int:
    from synth.core.errors import InputError

    args = _parse(argv)
    try:
        result = run(args)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(args.out.suffix + ".tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(args.out)
    print(_table(result))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
