"""Benchmark: seconds per 1280x720 image for each registered highlight-removal method.

Runs each method on one 1280x720 image (a rendered sample from --dataset when given, else a
synthetic dichromatic tooth-like image with a disk mask covering ~45% of the frame), with OpenCV
and the BLAS limited to --threads threads (default 2, the target machine), and writes JSON:
``{"image": ..., "threads": 2, "methods": {name: {"median_s": median, "runs": [...],
"target_s": 1.0, "meets_target": bool, "note": ...}}}``. The target is 1 s per image for the
classical methods; none is slow by design here.

    python bench/highlight.py --out bench/results/highlight.json [--dataset DATASET] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def _image(dataset: str | None):
    import numpy as np

    if dataset:
        from synth.core.dataset import SampleFile, decode, read_manifest, sample_folder

        record = read_manifest(dataset)[0]
        folder = sample_folder(dataset, record)
        image, mask = decode(folder / SampleFile.IMAGE), decode(folder / SampleFile.MASK) > 0
        if image.shape[:2] != (720, 1280):
            raise SystemExit(f"{folder}/image.png is {image.shape[:2]}; the benchmark needs 1280x720")
        return image, mask, str(folder)
    from recon.highlight_methods._common import linear_to_srgb

    h, w = 720, 1280
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    r = np.hypot(xx - w / 2, yy - h / 2)
    mask = r < 0.42 * w
    shade = 0.25 + 0.3 * np.cos(np.clip(r / (0.42 * w), 0, 1) * np.pi / 2)
    diffuse = shade[..., None] * np.array([0.86, 0.82, 0.72], np.float32)
    rng = np.random.default_rng(0)
    lobes = np.zeros((h, w), np.float32)
    for _ in range(40):
        cx, cy, s = rng.uniform(200, 1080), rng.uniform(100, 620), rng.uniform(2, 10)
        lobes += 0.5 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
    image = linear_to_srgb(diffuse + lobes[..., None] + rng.normal(0, 0.003, diffuse.shape))
    return image, mask, "synthetic 1280x720 enamel-like image, 40 white lobes"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench/results/highlight.json")
    parser.add_argument("--dataset", help="use the first sample of this 1280x720 dataset")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--methods", nargs="*", help="default: every registered method but command")
    args = parser.parse_args(argv)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)
    import cv2

    cv2.setNumThreads(args.threads)
    from recon.highlight import remove_highlights
    from recon.highlight_methods.registry import available_highlight_methods

    image, mask, source = _image(args.dataset)
    methods = args.methods or [m for m in available_highlight_methods() if m != "command"]
    results = {}
    for name in methods:
        remove_highlights(image, mask, method=name)          # warm-up (imports, caches)
        runs = []
        for _ in range(args.repeat):
            start = time.perf_counter()
            remove_highlights(image, mask, method=name)
            runs.append(time.perf_counter() - start)
        median = sorted(runs)[len(runs) // 2]
        results[name] = {"median_s": median, "runs": runs, "target_s": 1.0,
                         "meets_target": median <= 1.0, "note": ""}
        print(f"{name:10s} {median:7.3f} s", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"image": source, "shape": list(image.shape), "mask_px": int(mask.sum()),
                               "threads": args.threads, "cpu_count": os.cpu_count(),
                               "python": sys.version.split()[0], "methods": results}, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
