"""Benchmark: seconds per 1280x720 image for each registered highlight-removal method.

Runs each method on one 1280x720 image (a rendered sample from --dataset when given, else a
synthetic dichromatic tooth-like image with a disk mask covering ~45% of the frame), in two ways:
``crop``, with the tooth mask (the methods of `recon.highlight_methods` work on the mask's bounding
box: the lab's path), and ``frame``, without a mask (the whole 1280x720 frame). OpenCV, the BLAS and
the compiled loops (numba) are limited to --threads threads (default 2, the target machine). Writes
JSON::

    {"image": ..., "threads": 2, "methods": {name: {"crop": {"median_s": ..., "cpu_s": ...,
     "runs": [...], "target_s": 1.0, "meets_target": bool, "note": ...}, "frame": {...}}}}

``median_s`` is wall-clock, ``cpu_s`` the process CPU time of the median run (the machine may be
shared: wall time then exceeds CPU time), ``load`` the 1-minute load average when the runs ended
(``os.getloadavg``; compare timings only at similar load, or old and new code in the same run). The
target is 1 s per image for the classical methods; ``akashi2016``, the slow one, runs once per path.
``akashi2016`` needs thousands of matrix-factorisation updates over every pixel; on the frame it is
timed over --akashi-updates updates and a fifth of them, and the full run extrapolated to the updates
the crop needed (``estimated: true``). A method that fails is recorded with its error in ``note``.

    python bench/highlight.py --out bench/results/highlight.json [--dataset DATASET] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

NOT_CLASSICAL = ("command", "onnx", "toothbench-cnn")   # need a program or a model file

if not __package__:
    # run as `python bench/highlight.py`: bench/ leads sys.path and its recon.py would shadow the
    # recon package; put the repository there instead
    _here = Path(__file__).resolve().parent
    sys.path[:] = [str(_here.parent)] + [p for p in sys.path if Path(p or ".").resolve() != _here]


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


def _warm_up_options(name: str) -> dict:
    """Options that keep the warm-up short (one update for akashi2016)."""
    return {"max_iter": 1} if name == "akashi2016" else {}


def _time(run, repeat: int) -> tuple[list[float], list[float], object]:
    walls, cpus, result = [], [], None
    for _ in range(repeat):
        wall, cpu = time.perf_counter(), time.process_time()
        result = run()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return walls, cpus, result


def _entry(walls: list[float], cpus: list[float], note: str = "", **extra) -> dict:
    order = sorted(range(len(walls)), key=walls.__getitem__)
    median = order[len(order) // 2]
    return {"median_s": walls[median], "cpu_s": cpus[median], "runs": walls, "target_s": 1.0,
            "meets_target": walls[median] <= 1.0, "load": round(os.getloadavg()[0], 2), "note": note,
            **extra}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench/results/highlight.json")
    parser.add_argument("--dataset", help="use the first sample of this 1280x720 dataset")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--methods", nargs="*", help="default: every registered classical method")
    parser.add_argument("--akashi-updates", type=int, default=100,
                        help="updates timed for akashi2016 on the frame (and a fifth of them, for the "
                             "fixed cost; default 100)")
    args = parser.parse_args(argv)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ[var] = str(args.threads)
    import cv2

    cv2.setNumThreads(args.threads)
    from recon.highlight import remove_highlights
    from recon.highlight_methods.registry import available_highlight_methods

    image, mask, source = _image(args.dataset)
    methods = args.methods or [m for m in available_highlight_methods() if m not in NOT_CLASSICAL]
    results = {}
    for name in methods:
        results[name] = {}
        try:
            # warm-up: imports and compiled code (numba's cache); no mask, so the method runs
            remove_highlights(image[:64, :64], None, method=name, **_warm_up_options(name))
        except Exception as error:  # noqa: BLE001  (recorded, the other methods still run)
            results[name] = {"error": f"{type(error).__name__}: {error}"}
            print(f"{name:16s} failed: {error}", flush=True)
            continue
        crop_updates = None
        for path, region in (("crop", mask), ("frame", None)):
            slow = name == "akashi2016"
            if name == "akashi2016" and path == "frame" and crop_updates:
                # the per-update cost from two runs (the fixed cost of a run, the sRGB decoding and
                # the start, cancels), extrapolated to the updates the crop needed
                few, more = max(1, args.akashi_updates // 5), args.akashi_updates
                (w1,), (c1,), _ = _time(lambda: remove_highlights(image, None, method=name,
                                                                  max_iter=few - 1), 1)
                (w2,), (c2,), result = _time(lambda: remove_highlights(image, None, method=name,
                                                                       max_iter=more - 1), 1)
                per_wall, per_cpu = (w2 - w1) / (more - few), (c2 - c1) / (more - few)
                extra = crop_updates - few
                entry = _entry([w1 + per_wall * extra], [c1 + per_cpu * extra],
                               f"runs of {few} and {more} updates, extrapolated to the {crop_updates} the "
                               f"crop needed ({per_wall * 1e3:.1f} ms an update)", estimated=True,
                               timed_s=w1 + w2, update_s=per_wall)
            else:
                walls, cpus, result = _time(lambda: remove_highlights(image, region, method=name),
                                            1 if slow else args.repeat)
                entry = _entry(walls, cpus)
                if name == "akashi2016":
                    crop_updates = int(result.params.get("iterations", 0)) + 1
                    entry["note"] = f"{crop_updates} updates"
            results[name][path] = entry
            print(f"{name:16s} {path:5s} {entry['median_s']:8.3f} s wall {entry['cpu_s']:8.3f} s cpu"
                  f"  load {entry['load']:5.2f}{'  (estimated)' if entry.get('estimated') else ''}",
                  flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    box = [int(v) for v in (mask.any(1).sum(), mask.any(0).sum())]
    out.write_text(json.dumps({"image": source, "shape": list(image.shape), "mask_px": int(mask.sum()),
                               "crop_hw": box, "threads": args.threads, "cpu_count": os.cpu_count(),
                               "python": sys.version.split()[0], "methods": results}, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
