"""recon's subcommands: `toothbench ssm build` and `toothbench ssm info`."""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction, *, formatter_class: type) -> None:
    """Add recon's commands to the top-level parser."""
    ssm = subparsers.add_parser(
        "ssm", help="build or inspect a statistical shape model of one tooth type",
        formatter_class=formatter_class,
        description="Statistical shape models (the seed paper's template construction): curvature-"
                    "adaptive NICP of a reference member onto every library member, then PCA.")
    sub = ssm.add_subparsers(dest="ssm_command", metavar="SUBCOMMAND", required=True)
    b = sub.add_parser(
        "build", help="build an SSM from a library of homologous teeth",
        formatter_class=formatter_class,
        description="Normalise every member (pose, AABB diagonal to L0), cut its occlusal part at "
                    "Z_th, sample 20,000 points, keep 2000 by farthest-point sampling, rebuild a "
                    "mesh by screened Poisson (depth 8), register a seeded reference member onto "
                    "every member by curvature-adaptive NICP and run PCA.",
        epilog="library specs:\n  FOLDER            meshes of one tooth type (local frame, mm)\n"
               "  procedural[:N]    N procedural individuals\n"
               "  ssm:PATH[:N]      N re-meshed samples of the sjtu-teeth SSM in PATH\n\n"
               "example:\n  toothbench ssm build --tooth 26 --library procedural:50 --out ssm26.npz")
    b.add_argument("--tooth", type=int, required=True, help="FDI number of the tooth type")
    b.add_argument("--library", required=True, help="library spec (see below)")
    b.add_argument("--out", type=Path, required=True, help="SSM file to write (.npz)")
    b.add_argument("--seed", type=int, default=0, help="seed of the reference choice and sampling")
    b.add_argument("--n", type=int, default=None, help="members (overrides the spec's :N)")
    b.add_argument("--m", type=int, default=2000, help="farthest-point samples per member")
    b.add_argument("--constant-stiffness", action="store_true",
                   help="conventional NICP (w_ij = 1) instead of curvature-adaptive stiffness")
    b.add_argument("--z-method", choices=("percentile", "contour"), default="percentile",
                   help="occlusal threshold Z_th")
    b.add_argument("--mean-rerun", action="store_true",
                   help="register again with the first pass's mean as the reference")
    b.add_argument("--workers", type=int, default=None, help="processes (default: up to 2)")
    b.add_argument("--strict", action="store_true", help="fail on a member whose NICP does not converge")
    b.set_defaults(func=_cmd_build)
    i = sub.add_parser("info", help="print an SSM file's modes, variance explained, sizes, provenance",
                       formatter_class=formatter_class)
    i.add_argument("file", type=Path, help="SSM file (.npz)")
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.set_defaults(func=_cmd_info)


def _cmd_build(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from recon.ssm import BuildOptions, build_ssm, load_library, save_ssm

    bars: dict[str, tqdm] = {}

    def progress(stage: str, done: int, total: int) -> None:
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = tqdm(total=total, desc=stage, unit="tooth", file=sys.stderr)
        bar.update(done - bar.n)

    lib_bar = tqdm(desc="library", unit="tooth", file=sys.stderr)
    library = load_library(args.library, fdi=args.tooth, n=args.n, seed=args.seed,
                           progress=lib_bar.update)
    lib_bar.close()
    options = BuildOptions(seed=args.seed, m=args.m, adaptive=not args.constant_stiffness,
                           z_method=args.z_method, mean_rerun=args.mean_rerun,
                           workers=args.workers, strict=args.strict)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = build_ssm(library, options=options, progress=progress)
    for bar in bars.values():
        bar.close()
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    path = save_ssm(result.ssm, args.out)
    ssm = result.ssm
    print(f"wrote {path}: tooth {ssm.fdi}, {len(library.members)} members, {ssm.n_points} vertices, "
          f"{ssm.n_modes} modes; NICP residual median {np.median(result.rms_mm):.4f} mm; "
          f"{result.seconds['total']:.1f} s")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from recon.ssm import load_ssm
    from recon.ssm.quality import compactness

    ssm = load_ssm(args.file)
    cum = compactness(ssm.variances)
    k95 = int(np.searchsorted(cum, 0.95) + 1) if len(cum) else 0
    info = {"file": str(args.file), "fdi": ssm.fdi, "n_points": ssm.n_points,
            "n_faces": int(len(ssm.faces)), "n_modes": ssm.n_modes, "z_th": ssm.z_th,
            "l0_mm": ssm.l0_mm, "variances_mm2": [float(v) for v in ssm.variances[:10]],
            "cumulative_variance": [float(c) for c in cum[:10]], "modes_for_95pct": k95,
            "sigma_mm": {"min": float(ssm.sigma.min()), "median": float(np.median(ssm.sigma)),
                         "max": float(ssm.sigma.max())},
            "provenance": ssm.provenance}
    if args.json:
        print(json.dumps(info, allow_nan=False))
        return 0
    print(f"{args.file}: tooth {ssm.fdi}, {ssm.n_points} vertices, {len(ssm.faces)} faces, "
          f"{ssm.n_modes} modes, Z_th {ssm.z_th:.3f} mm, L0 {ssm.l0_mm:.3f} mm")
    print("  variance explained (cumulative): "
          + ", ".join(f"{k + 1}: {c:.1%}" for k, c in enumerate(cum[:8])) + f"; 95% at {k95} modes")
    print(f"  sigma_i: min {ssm.sigma.min():.3f}, median {np.median(ssm.sigma):.3f}, "
          f"max {ssm.sigma.max():.3f} mm")
    prov = ssm.provenance
    if "library" in prov:
        print(f"  library: {prov['library'].get('spec')} ({prov['library'].get('n')} members), "
              f"reference {prov['reference']['name']}, seed {prov['options']['seed']}, "
              f"adaptive {prov['options']['adaptive']}")
        for w in prov.get("warnings", []):
            print(f"  warning: {w}")
    else:
        print(f"  provenance: {json.dumps(prov)}")
    return 0
