"""Benchmark of dataset generation: seconds per sample, harness overhead beyond Mitsuba's own calls,
samples per hour, and peak RSS with its growth over N samples. Writes one JSON object.

    python bench/render.py --scene default --n 10 --spp 32 --out bench_render.json
    python bench/render.py --scene default --n 100 --scale 0.25 --spp 8 --out bench_rss.json  # RSS growth

`--scale` overrides render.scale (RSS runs at reduced resolution); `--preset` overrides the preset.
RSS is read from /proc/self/status after every sample; growth = (last - after first) / after first,
and over the second half of the run (after the allocators have warmed up). Single readings scatter
by a few MiB (whichever transient buffers are resident at that moment), so two steadier measures
come with them: `rss_growth_median_fraction`, the median of the last 10 readings against the median
of the first 10 after sample 0, and `rss_slope_second_half_mib_per_sample`, a least-squares slope
over the second half (a leak shows as a positive slope; the glibc heap's warm-up over the first
samples does not).

'mitsuba' time = the two path-traced renders, the parameter writes for the diffuse pass and the
geometry ray casts (`Passes.timings['mitsuba']`); overhead = (wall - mitsuba) / wall, where wall
includes sampling the scene (procedural teeth, gingiva), parameter updates, resampling, the sensor
model and writing the sample folder. `overhead_excluding_sampling_fraction` leaves out sampling the
scene as well ((wall - mitsuba - sample) / wall): what the harness adds beyond Mitsuba and beyond
making the content (a procedural crown at 0.08 mm takes 0.15-0.4 s; a mesh-file source less). The
first sample (kernel compilation) is reported apart.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="default")
    parser.add_argument("--n", type=int, default=10)
    parser.add_argument("--spp", type=int, default=32)
    parser.add_argument("--scale", type=float, default=None, help="override render.scale")
    parser.add_argument("--preset", default=None, help="override the preset ('fast' or 'sss')")
    parser.add_argument("--out", type=Path, default=Path("bench_render.json"))
    args = parser.parse_args(argv)

    from synth.dataset import DatasetWriter
    from synth.generate import dataset_info, render_sample
    from synth.mitsuba_env import choose_variant
    from synth.render import RenderWorker
    from synth.scene import load_scene

    config = load_scene(args.scene)
    if args.scale is not None:
        config = config.model_copy(update={"render": config.render.model_copy(update={"scale": args.scale})})
    if args.preset is not None:
        config = config.model_copy(update={"preset": args.preset})
    variant = choose_variant()
    worker = RenderWorker(config, spp=args.spp)
    rows, rss = [], []
    with tempfile.TemporaryDirectory() as tmp:
        writer = DatasetWriter(Path(tmp) / "ds", dataset_info(config, seed=config.seed, spp=args.spp,
                                                              scene_file=args.scene, variant=variant))
        for i in range(args.n + 1):
            t0 = time.perf_counter()
            sid, files, record, timings = render_sample(worker, config, i)
            t1 = time.perf_counter()
            writer.write_sample(sid, files, record)
            timings["write"] = time.perf_counter() - t1
            wall = time.perf_counter() - t0
            rows.append({"wall_s": wall, **timings})
            rss.append(_rss_mib())
            print(f"sample {i}: {wall:.2f} s (mitsuba {timings['mitsuba']:.2f} s), RSS {rss[-1]:.0f} MiB",
                  file=sys.stderr)
    steady = rows[1:]
    wall = sum(r["wall_s"] for r in steady) / len(steady)
    mitsuba = sum(r["mitsuba"] for r in steady) / len(steady)
    parts = {k: sum(r[k] for r in steady) / len(steady) for k in ("sample", "update", "post", "write")}
    half = max(1, len(rss) // 2)
    window = max(1, min(10, (len(rss) - 1) // 2))
    first, last = statistics.median(rss[1:1 + window] or rss), statistics.median(rss[-window:])
    tail = rss[half:]
    slope = statistics.linear_regression(range(len(tail)), tail).slope if len(tail) > 1 else 0.0
    result = {
        "scene": args.scene, "preset": config.preset, "spp": args.spp, "n_timed": len(steady), "variant": variant,
        "width": round(1280 * config.render.scale), "height": round(720 * config.render.scale),
        "first_sample_s": rows[0]["wall_s"],
        "seconds_per_sample": wall, "mitsuba_seconds_per_sample": mitsuba,
        "overhead_fraction": (wall - mitsuba) / wall, "overhead_parts_s": parts,
        "overhead_excluding_sampling_fraction": (wall - mitsuba - parts["sample"]) / wall,
        "samples_per_hour": 3600 / wall,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss_after_first_mib": rss[1] if len(rss) > 1 else rss[0], "rss_last_mib": rss[-1],
        "rss_growth_fraction": (rss[-1] - rss[1]) / rss[1] if len(rss) > 1 else 0.0,
        "rss_growth_second_half_fraction": (rss[-1] - rss[half]) / rss[half],
        "rss_growth_median_fraction": (last - first) / first,
        "rss_slope_second_half_mib_per_sample": slope,
        "rss_mib": rss,
        "per_sample": rows,
    }
    args.out.write_text(json.dumps(result, indent=1))
    print(json.dumps({k: v for k, v in result.items() if k != "per_sample"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
