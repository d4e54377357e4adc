"""Benchmark of dataset generation: seconds per sample, harness overhead beyond Mitsuba's own calls,
samples per hour, and peak RSS with its growth over N samples. Writes one JSON object.

    python bench/render.py --scene default --n 10 --spp 32 --out bench_render.json
    python bench/render.py --scene default --n 100 --scale 0.25 --spp 8 --out bench_rss.json  # RSS growth
    python bench/render.py --scene default --n 10 --spp 32 --serial --out bench_serial.json

`--scale` overrides render.scale (RSS runs at reduced resolution); `--preset` overrides the preset.
RSS is read from /proc/self/status after every sample; growth = (last - after first) / after first,
and over the second half of the run (after the allocators have warmed up). Single readings scatter
by a few MiB (whichever transient buffers are resident at that moment), so two steadier measures
come with them: `rss_growth_median_fraction`, the median of the last 10 readings against the median
of the first 10 after sample 0, and `rss_slope_second_half_mib_per_sample`, a least-squares slope
over the second half (a leak shows as a positive slope; the glibc heap's warm-up over the first
samples does not).

'mitsuba' time = the two path-traced renders, the parameter writes for the diffuse pass and the
geometry ray casts (`Passes.timings['mitsuba']`; zeroing non-finite pixels counts as 'post' since
the geometry pass evaluates its outputs in one kernel, before that as 'mitsuba'). Samples go through
`synth.generation.pipelined_samples` as `toothbench generate` runs them: the next scene is sampled in
the background, by default (`--background process`) in a nice-19 process while this sample renders,
or (`--background thread`) in a thread while this sample is post-processed and written; `--serial`
samples each scene on the main path instead (`render_sample`). Compare the 'mitsuba' seconds of the
modes in one sitting: background work that slowed the render would show there.
`children_rss_mib` is the resident memory of the child processes (the background sampler) after
every sample, next to this process's `rss_mib`. wall (`seconds_per_sample`) = time from one sample's
files being written to the next one's, so work overlapped with the main path counts once; overhead
= (wall - mitsuba) / wall, which includes sampling the scene (procedural teeth, gingiva) as far as it
is not hidden, parameter updates, resampling, the sensor model and writing the sample folder.
`overhead_parts_s`: seconds per sample of each part on its own thread: 'sample' (in the background
when pipelined, wall time: the nice-19 process takes ~4 s to sample a scene on the cycles a 1280x720
render leaves idle; on the main path, with freeing the previous sample's memory, when serial),
'sample_wait' (what the main path spent on sampling: waiting for the scene and freeing memory;
= 'sample' when serial), 'update' (of which 'update_accel' is Mitsuba's `params.update()`,
mostly its BVH rebuild), 'post', 'write'. Overlapped parts slow one another down on 2
cores, so when pipelined the parts do not add up to wall - mitsuba.
`overhead_excluding_sampling_fraction` = (wall - mitsuba - sample_wait) / wall: what the harness
adds beyond Mitsuba and beyond making the content (a procedural crown at 0.08 mm takes 0.15-0.4 s; a
mesh-file source less); for a serial run this is the older definition (wall - mitsuba - sample) / wall.
`overhead_serial_sum_fraction` = sum of the parts / (mitsuba + sum of the parts): the overhead the
same parts would give one after another. The first sample (kernel compilation) is reported apart.
`cpu_seconds_per_sample`: CPU time of this process (every thread) per sample, and `cores_busy` =
that / wall: below the core count, cores were idle (or taken by other processes) during the run.
Timings on a shared machine are noisy: compare `--serial` and the default in one sitting.
"""

from __future__ import annotations

import argparse
import json
import os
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


def _children_rss_mib() -> float:
    """VmRSS summed over this process's child processes (the background sampler, the resource tracker)."""
    me, total = str(os.getpid()), 0.0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if fields[1] == me:
                for line in (stat.parent / "status").read_text().splitlines():
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1]) / 1024
        except (OSError, IndexError):
            continue
    return total


def _median_growth(values: list[float], window: int) -> float:
    """Median of the last `window` readings against the median of the first `window` after sample 0."""
    first = statistics.median(values[1:1 + window] or values)
    return (statistics.median(values[-window:]) - first) / first if first else 0.0


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)  # every thread of this process
    return usage.ru_utime + usage.ru_stime


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="default")
    parser.add_argument("--n", type=int, default=10)
    parser.add_argument("--spp", type=int, default=32)
    parser.add_argument("--scale", type=float, default=None, help="override render.scale")
    parser.add_argument("--preset", default=None, help="override the preset ('fast' or 'sss')")
    parser.add_argument("--out", type=Path, default=Path("bench_render.json"))
    parser.add_argument("--serial", action="store_true",
                        help="sample each scene on the main path (no background sampling)")
    parser.add_argument("--background", choices=("process", "thread"), default="process",
                        help="where the next scene is sampled when pipelined (synth.generation."
                        "pipelined_samples): a nice-19 process during the render (default), or a "
                        "thread after the Mitsuba calls")
    args = parser.parse_args(argv)

    from synth.core.dataset import DatasetWriter
    from synth.generation import dataset_info, pipelined_samples, render_sample
    from synth.mitsuba_env import choose_variant
    from synth.render import RenderWorker
    from synth.scene_config import load_scene

    config = load_scene(args.scene)
    if args.scale is not None:
        config = config.model_copy(update={"render": config.render.model_copy(update={"scale": args.scale})})
    if args.preset is not None:
        config = config.model_copy(update={"preset": args.preset})
    variant = choose_variant()
    worker = RenderWorker(config, spp=args.spp)
    indices = list(range(args.n + 1))
    if args.serial:
        samples = (render_sample(worker, config, i) for i in indices)
    else:
        samples = pipelined_samples(worker, config, indices, background=args.background)
    rows, rss, child_rss = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        writer = DatasetWriter(Path(tmp) / "ds", dataset_info(config, seed=config.seed, spp=args.spp,
                                                              scene_file=args.scene, variant=variant))
        t_end, cpu_end = time.perf_counter(), _cpu_s()
        for i, (sid, files, record, timings) in enumerate(samples):
            t1 = time.perf_counter()
            writer.write_sample(sid, files, record)
            timings["write"] = time.perf_counter() - t1
            wall = time.perf_counter() - t_end  # previous sample written -> this one written
            t_end += wall
            cpu = _cpu_s() - cpu_end
            cpu_end += cpu
            timings["cpu_s"] = cpu
            timings.setdefault("sample_wait", timings["sample"])
            rows.append({"wall_s": wall, **timings})
            rss.append(_rss_mib())
            child_rss.append(_children_rss_mib())
            print(f"sample {i}: {wall:.2f} s (mitsuba {timings['mitsuba']:.2f} s), RSS {rss[-1]:.0f} MiB",
                  file=sys.stderr)
    steady = rows[1:]
    wall = sum(r["wall_s"] for r in steady) / len(steady)
    mitsuba = sum(r["mitsuba"] for r in steady) / len(steady)
    parts = {k: sum(r[k] for r in steady) / len(steady)
             for k in ("sample", "sample_wait", "update", "update_accel", "post", "write")}
    half = max(1, len(rss) // 2)
    window = max(1, min(10, (len(rss) - 1) // 2))
    tail = rss[half:]
    slope = statistics.linear_regression(range(len(tail)), tail).slope if len(tail) > 1 else 0.0
    result = {
        "scene": args.scene, "preset": config.preset, "spp": args.spp, "n_timed": len(steady), "variant": variant,
        "pipelined": not args.serial, "background": None if args.serial else args.background,
        "width": round(1280 * config.render.scale), "height": round(720 * config.render.scale),
        "first_sample_s": rows[0]["wall_s"],
        "seconds_per_sample": wall, "mitsuba_seconds_per_sample": mitsuba,
        "overhead_fraction": (wall - mitsuba) / wall, "overhead_parts_s": parts,
        "overhead_excluding_sampling_fraction": (wall - mitsuba - parts["sample_wait"]) / wall,
        "overhead_serial_sum_fraction": sum(parts[k] for k in ("sample", "update", "post", "write"))
        / (mitsuba + sum(parts[k] for k in ("sample", "update", "post", "write"))),
        "samples_per_hour": 3600 / wall,
        "cpu_seconds_per_sample": sum(r["cpu_s"] for r in steady) / len(steady),
        "cores_busy": sum(r["cpu_s"] for r in steady) / len(steady) / wall,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss_after_first_mib": rss[1] if len(rss) > 1 else rss[0], "rss_last_mib": rss[-1],
        "rss_growth_fraction": (rss[-1] - rss[1]) / rss[1] if len(rss) > 1 else 0.0,
        "rss_growth_second_half_fraction": (rss[-1] - rss[half]) / rss[half],
        "rss_growth_median_fraction": _median_growth(rss, window),
        "rss_slope_second_half_mib_per_sample": slope,
        "rss_mib": rss,
        "children_rss_mib": child_rss, "children_peak_rss_mib": max(child_rss),
        "children_rss_growth_median_fraction": _median_growth(child_rss, window),
        "total_rss_growth_median_fraction": _median_growth([a + b for a, b in zip(rss, child_rss)], window),
        "per_sample": rows,
    }
    args.out.write_text(json.dumps(result, indent=1))
    print(json.dumps({k: v for k, v in result.items() if k != "per_sample"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
