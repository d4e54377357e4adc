"""Benchmark of the one-pass image + diffuse integrator (`synth.one_pass`, `RenderWorker(one_pass=True)`)
against the two path-traced passes: seconds per sample at equal noise of both outputs. Writes JSON.

    python bench/one_pass.py --scene default --n 2 --spp 32 --out bench/results/one_pass.json

Per scene sample (sample_scene(config, i), i < n) and method, two renders with independent render seeds;
the per-pixel noise variance of each output is ``(a - b)^2 / 2`` of the two linear images
(`Passes.image_linear`, `diffuse_linear`), averaged over the target tooth's pixels ('tooth') and over
every surface pixel ('surface'). The methods alternate render by render, so a change of the machine's
load hits both. Variance goes as 1/spp, so the one-pass renderer reaches the two-pass noise of both
outputs at ``k = max(var_one / var_two over image and diffuse)`` times the spp, and its equal-noise time
is its time scaled by k: `equal_noise_mitsuba_ratio` = k * mitsuba_one / mitsuba_two (Mitsuba seconds:
the path-traced render(s) and the geometry ray casts; scaling the ray casts too makes it conservative
for k > 1) and `equal_noise_sample_ratio` = (total_one + (k - 1) * mitsuba_one) / total_two (the whole
`RenderWorker.render`); `equal_noise_cpu_ratio` = k * cpu_one / cpu_two, with this process's CPU
seconds per render (less affected than wall time by other processes on a shared machine). Times are
medians over the renders. The first render of each method (kernel compilation) is not timed.

`bare_mitsuba`: the machine's bare Mitsuba rate, Mitsuba's `path` (max_depth 4) on `mi.cornell_box()` at
1280x720 and --spp, in million camera samples per second (best of two renders after a warm-up): a
yardstick for comparing timings across machines and loads. `load_avg` (os.getloadavg) is read at the
start and the end.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _bare_rate(mi, *, spp: int) -> dict:
    scene_dict = mi.cornell_box()
    scene_dict["sensor"]["film"].update(width=1280, height=720)
    scene_dict["integrator"] = {"type": "path", "max_depth": 4}
    scene = mi.load_dict(scene_dict)
    np.array(mi.render(scene, spp=1, seed=0))  # compile
    times = []
    for seed in (1, 2):
        t = time.perf_counter()
        np.array(mi.render(scene, spp=spp, seed=seed))
        times.append(time.perf_counter() - t)
    best = min(times)
    return {"scene": "mi.cornell_box() 1280x720, path max_depth 4", "spp": spp, "seconds": times,
            "msamples_per_s": 1280 * 720 * spp / best / 1e6}


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)  # every thread of this process
    return usage.ru_utime + usage.ru_stime


def _render(worker, sample, seed: int):
    """`worker.render` of `sample` with render seed `seed`; its timings gain 'cpu' (process CPU s)."""
    s = copy.copy(sample)
    s.params = {**sample.params, "seeds": {**sample.params["seeds"], "render": seed}}
    cpu = _cpu_s()
    passes = worker.render(s)
    passes.timings["cpu"] = _cpu_s() - cpu
    return passes


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="default")
    parser.add_argument("--n", type=int, default=2, help="scene samples")
    parser.add_argument("--spp", type=int, default=32)
    parser.add_argument("--scale", type=float, default=None, help="override render.scale")
    parser.add_argument("--out", type=Path, default=Path("bench/results/one_pass.json"))
    args = parser.parse_args(argv)

    from synth.render import RenderWorker
    from synth.scene import sample_scene
    from synth.scene_config import load_scene

    load_start = os.getloadavg()
    config = load_scene(args.scene)
    if args.scale is not None:
        config = config.model_copy(update={"render": config.render.model_copy(update={"scale": args.scale})})
    workers = {"one_pass": RenderWorker(config, spp=args.spp, one_pass=True),
               "two_pass": RenderWorker(config, spp=args.spp)}
    import mitsuba as mi

    bare = _bare_rate(mi, spp=args.spp)
    print(f"bare Mitsuba: {bare['msamples_per_s']:.2f} Msamples/s", file=sys.stderr)
    samples = [sample_scene(config, i) for i in range(args.n)]
    for name, worker in workers.items():  # compile
        t = time.perf_counter()
        _render(worker, samples[0], 999)
        print(f"{name}: first render {time.perf_counter() - t:.1f} s", file=sys.stderr)
    rows = []
    for i, sample in enumerate(samples):
        renders = {name: [] for name in workers}
        for rep in range(2):
            order = list(workers) if (2 * i + rep) % 2 == 0 else list(workers)[::-1]
            for name in order:
                passes = _render(workers[name], sample, 1000 * (i + 1) + rep)
                renders[name].append(passes)
                print(f"sample {i} rep {rep} {name}: total {passes.timings['total']:.2f} s, mitsuba "
                      f"{passes.timings['mitsuba']:.2f} s", file=sys.stderr)
        labels = renders["two_pass"][0].labels
        regions = {"tooth": labels == sample.fdi, "surface": renders["two_pass"][0].depth > 0}
        row = {"sample": i}
        for name, (a, b) in renders.items():
            pairs = {out: (getattr(a, out + "_linear"), getattr(b, out + "_linear"))
                     for out in ("image", "diffuse")}
            row[name] = {
                "total_s": [p.timings["total"] for p in (a, b)],
                "mitsuba_s": [p.timings["mitsuba"] for p in (a, b)],
                "cpu_s": [p.timings["cpu"] for p in (a, b)],
                "variance": {out: {reg: float(np.square(x - y)[m].mean() / 2) for reg, m in regions.items()}
                             for out, (x, y) in pairs.items()},
                "mean": {out: {reg: float((x + y)[m].mean() / 2) for reg, m in regions.items()}
                         for out, (x, y) in pairs.items()},
            }
        rows.append(row)

    def avg(name, key):  # median over the renders: the shared machine's load comes in bursts
        return float(np.median([t for r in rows for t in r[name][key]]))

    summary = {}
    for reg in ("tooth", "surface"):
        ratios = {out: float(np.mean([r["one_pass"]["variance"][out][reg] for r in rows])
                             / np.mean([r["two_pass"]["variance"][out][reg] for r in rows]))
                  for out in ("image", "diffuse")}
        k = max(ratios.values())
        summary[reg] = {
            "variance_ratio_one_over_two": ratios, "spp_factor_for_equal_noise": k,
            "equal_noise_mitsuba_ratio": k * avg("one_pass", "mitsuba_s") / avg("two_pass", "mitsuba_s"),
            "equal_noise_sample_ratio": (avg("one_pass", "total_s") + (k - 1) * avg("one_pass", "mitsuba_s"))
            / avg("two_pass", "total_s"),
            "equal_noise_cpu_ratio": k * avg("one_pass", "cpu_s") / avg("two_pass", "cpu_s"),
        }
    cam = samples[0].camera
    result = {
        "scene": args.scene, "spp": args.spp, "n": args.n, "width": cam.width, "height": cam.height,
        "variant": workers["two_pass"].variant, "cpu_count": os.cpu_count(),
        "load_avg_start": load_start, "load_avg_end": os.getloadavg(), "bare_mitsuba": bare,
        "seconds_per_sample": {name: avg(name, "total_s") for name in workers},
        "mitsuba_seconds_per_sample": {name: avg(name, "mitsuba_s") for name in workers},
        "cpu_seconds_per_sample": {name: avg(name, "cpu_s") for name in workers},
        "equal_spp_mitsuba_ratio": avg("one_pass", "mitsuba_s") / avg("two_pass", "mitsuba_s"),
        "equal_noise": summary, "target_equal_noise_ratio": 0.6, "per_sample": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(json.dumps({k: v for k, v in result.items() if k != "per_sample"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
