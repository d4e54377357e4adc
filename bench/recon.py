"""Benchmark: seconds per single-view reconstruction, per method and stage (target: at most 3 s on
2 cores, not counting a SAM encoder).

Reads the samples of a dataset (`--dataset DIR`, e.g. one of a suite's RUN/datasets/*), or renders `--n`
samples of the default scene for `--tooth` into a temporary folder first. Every method of
`recon.reconstruction.METHODS`, and ``learned-prior``, ``shading-pose`` (`recon.learned_prior`) and
``shading-relief`` (`recon.relief`; target 10 s; their time includes the per-vertex sigma), runs
`--repeats` times on every sample with the oracle mask (the segmentation is then a copy; pass
`--segmenter classical` to time GrabCut too), each run with the per-process memo of alignments and fits
emptied first (`recon.memo`: a suite's second method on a sample recalls the first one's); the JSON
holds the median and maximum seconds per method and the median of each stage's time.

    python bench/recon.py --out bench/results/recon.json [--dataset DIR] [--ssm sjtu] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from recon.learned_prior import reconstruct_learned  # noqa: E402
from recon.methods_builtin import resolve_ssm  # noqa: E402
from recon.memo import clear_memos  # noqa: E402
from recon.reconstruction import METHODS, reconstruct  # noqa: E402
from recon.relief import reconstruct_relief  # noqa: E402
from synth.core.camera import Camera  # noqa: E402
from synth.core.dataset import SampleFile, decode  # noqa: E402


#: The methods beyond the paper timed here (`recon.learned_prior`), by their ``align`` option.
BEYOND = {"learned-prior": "silhouette", "shading-pose": "shading", "shading-relief": "relief"}


def _render(tooth: int, n: int, folder: Path) -> Path:
    from synth.generation import generate
    from synth.scene_config import load_scene

    config = load_scene("default")
    config = config.model_copy(update={"tooth": config.tooth.model_copy(update={"fdi": tooth})})
    generate(config, folder, n=n, seed=0, spp=16, workers=1)
    return folder


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "bench/results/recon.json", help="JSON to write")
    parser.add_argument("--dataset", type=Path, help="dataset folder (default: render --n samples)")
    parser.add_argument("--tooth", type=int, default=26, help="FDI number of the dataset's target")
    parser.add_argument("--n", type=int, default=2, help="samples to render without --dataset")
    parser.add_argument("--ssm", default="sjtu", help="SSM spec: 'sjtu' or a .npz path ({tooth} allowed)")
    parser.add_argument("--segmenter", default="oracle", choices=["oracle", "classical"])
    parser.add_argument("--repeats", type=int, default=3, help="runs per method and sample")
    parser.add_argument("--methods", nargs="+", default=[*METHODS, *BEYOND],
                        choices=[*METHODS, *BEYOND], help="methods to time")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset or _render(args.tooth, args.n, Path(tmp) / "data")
        samples = sorted(p for p in (dataset / "samples").iterdir() if (p / SampleFile.IMAGE).is_file())
        if not samples:
            parser.error(f"{dataset}/samples holds no sample with an image.png")
        ssm = resolve_ssm(args.ssm, args.tooth)
        runs: dict[str, list[dict]] = {m: [] for m in args.methods}
        for sample in samples:
            camera = Camera.load(sample / SampleFile.CAMERA)
            image = decode(sample / SampleFile.IMAGE)
            mask = decode(sample / SampleFile.MASK) > 0
            reconstruct(image, camera, ssm, method="mean-shape", options={"segmenter": "oracle"},
                        oracle_mask=mask)  # warm-up: imports, first kernels
            for method in args.methods:
                for _ in range(args.repeats):
                    clear_memos()      # each run pays for its alignment and fit (recon.memo)
                    t = time.perf_counter()
                    if method == "shading-relief":
                        options = {"ssm": args.ssm, "segmenter": args.segmenter}
                        _, _, info = reconstruct_relief(image, camera, options, tooth=args.tooth,
                                                        oracle_mask=mask)
                        timings = info["timings"]
                    elif method in BEYOND:
                        _, _, info = reconstruct_learned(image, camera, {"ssm": args.ssm,
                                                                         "segmenter": args.segmenter,
                                                                         "align": BEYOND[method]},
                                                         tooth=args.tooth, oracle_mask=mask)
                        timings = info["timings"]
                    else:
                        timings = reconstruct(image, camera, ssm, method=method,
                                              options={"segmenter": args.segmenter}, oracle_mask=mask).timings
                    total = time.perf_counter() - t
                    runs[method].append({"sample": sample.name, "total_s": total, **timings})
                    print(f"{method:12s} {sample.name} {total:6.2f} s", flush=True)

    summary = {}
    for method, rows in runs.items():
        totals = np.array([r["total_s"] for r in rows])
        stages = sorted({k for r in rows for k in r} - {"sample", "total_s"})
        target = 10.0 if method in BEYOND else 3.0
        summary[method] = {"median_s": float(np.median(totals)), "max_s": float(totals.max()),
                           "target_s": target, "within_target": bool(np.median(totals) <= target),
                           "stages_median_s": {k: float(np.median([r.get(k, 0.0) for r in rows]))
                                               for k in stages}}
    report = {"benchmark": "recon", "dataset": str(args.dataset or "rendered default scene"),
              "tooth": args.tooth, "ssm": args.ssm, "segmenter": args.segmenter, "samples": len(samples),
              "repeats": args.repeats, "methods": summary, "runs": runs,
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                          "loadavg_1min": os.getloadavg()[0]}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    for method, s in summary.items():
        print(f"{method:12s} median {s['median_s']:.2f} s  max {s['max_s']:.2f} s  "
              + "  ".join(f"{k} {v:.2f}" for k, v in s["stages_median_s"].items()))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
