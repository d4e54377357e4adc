"""Benchmark of the SSM build: registration accuracy on known truth, SSM quality, adaptive vs
constant stiffness, speed. Writes one JSON file.

Run:  .venv/bin/python -m bench.ssm --n 50 --out bench/results/ssm.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

import numpy as np

from recon.ssm import BuildOptions, build_ssm, load_library
from recon.ssm.quality import compactness, correspondence_error, generalisation, specificity

_SSM_DIR = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "sjtu-teeth" / "ssm"


def _quality(result) -> dict:
    reg = result.registered
    return {"compactness": [round(float(c), 4) for c in compactness(result.ssm.variances)[:10]],
            "generalisation_mm_vs_k": [round(float(g), 4) for g in generalisation(reg, max_modes=10)],
            "specificity_mm_vs_k": [round(float(s), 4)
                                    for s in specificity(reg, n_random=200, max_modes=10)],
            "nicp_rms_mm_median": float(np.median(result.rms_mm)),
            "nicp_rms_mm_max": float(np.max(result.rms_mm)),
            "seconds": {k: round(v, 2) for k, v in result.seconds.items()},
            "n_warnings": len(result.warnings)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=50)
    parser.add_argument("--tooth", type=int, default=26)
    parser.add_argument("--ssm-dir", type=Path, default=_SSM_DIR)
    parser.add_argument("--out", type=Path, default=Path("bench/results/ssm.json"))
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    out: dict = {"n": args.n, "tooth": args.tooth, "cpus": os.cpu_count(), "libraries": {}}
    for spec in (f"ssm:{args.ssm_dir}:{args.n}", f"procedural:{args.n}"):
        t = time.perf_counter()
        library = load_library(spec, fdi=args.tooth)
        entry: dict = {"library_seconds": round(time.perf_counter() - t, 2)}
        for adaptive in (True, False):
            result = build_ssm(library, options=BuildOptions(adaptive=adaptive))
            q = _quality(result)
            if library.truth is not None:
                q["truth"] = correspondence_error(result, library).summary()
            entry["adaptive" if adaptive else "constant"] = q
            print(spec.split(":")[0], adaptive, json.dumps(q), flush=True)
        out["libraries"][spec.split(":")[0]] = entry
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
