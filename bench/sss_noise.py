"""Noise, bias and time of the `sss` preset's light-transport options. Writes one JSON object.

    python -m bench.sss_noise --scale 0.25 --ref-spp 512 256 --cache /tmp/sss_refs \
        --out bench/results/sss_noise.json
    python -m bench.sss_noise --scale 1.0 --ref-spp 64 16 --cache /tmp/sss_refs \
        --options matched_d256_spp8_oidn matched_d256_spp16_oidn dielectric_d16_spp24_oidn \
        --out bench/results/sss_noise_1280x720.json
    python -m bench.sss_noise --options list          # the options and their overrides

One sample of the scene (`--scene`, `--index`) is drawn once; every option renders that same sample
(same geometry, camera, LED pose and materials) with `synth.render.RenderWorker`, and is scored on
the *linear radiance of the image pass before the sensor model* (`Passes.image_linear`, already
resampled into the distorted image; the sensor adds its own noise on purpose, which must not count).

Metric (per option, over the target tooth's mask M, on Rec. 709 luminance Y):

    e = Y_option - Y_ref                     (per pixel)
    relative_bias  = mean_M(e) / mean_M(Y_ref)
    relative_noise = sqrt(max(var_M(e) - var_ref, 0)) / mean_M(Y_ref)
    var_ref        = var_M(Y_ref_a - Y_ref_b) / 4

Y_ref is the *un-denoised* mean of two independent renders (`--ref-spp` each, seeds other than the
options') of the converged transport of the option's boundary model (render.sss_boundary; spot LED,
max_depth 256, no Russian roulette). `var_ref` is the variance the reference's own noise adds to
var_M(e) (the halves are independent, so var(Y_ref) per pixel = var(a - b) / 4) and is subtracted,
so the reference need not be noise-free. A denoised option's "noise" therefore includes what the
denoiser blurs away (its error against the converged image); `relative_bias` is the global
brightness error (truncated paths, another light); `relative_rmse` = sqrt(noise^2 + bias^2).
`relative_bias_vs_dielectric` compares with the refracting boundary's converged image instead, so it
includes the index-matched model's own error; each reference's `against_dielectric` gives that
model error alone (global, and rms over 9x9-pixel block means, which suppress the references' noise).

Seconds: 'seconds' is the option's render of one sample at the benchmark size (image, diffuse and
guide passes, geometry ray casts, denoising; after a warm-up render that compiles the kernels);
'seconds_1280x720' scales the Mitsuba and denoiser parts by the pixel ratio (both are linear in the
pixel count). Run `--scale 1.0` to measure at full size directly; 320x180 overstates the denoised
noise (the image is less smooth per pixel there). The machine's other load changes every time:
compare options within one run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

# name -> {"render": RenderConfig overrides, "light": light overrides, "material": enamel overrides}
_DIEL = {"sss_boundary": "dielectric"}
_MATCH = {"sss_boundary": "matched"}
_FULL = {"max_depth": 256, "rr_depth": 256}  # no truncation, no Russian roulette


def _options() -> dict[str, dict[str, dict[str, Any]]]:
    opts: dict[str, dict[str, dict[str, Any]]] = {
        # the preset before this benchmark: refracting boundary, spot LED, max_depth 16, 24 spp
        "dielectric_d16_spp24_oidn": {"render": {**_DIEL, "spp": 24, "max_depth": 16, "rr_depth": 5,
                                                 "denoise": "oidn"}},
        "dielectric_d16_spp24_raw": {"render": {**_DIEL, "spp": 24, "max_depth": 16, "rr_depth": 5,
                                                "denoise": "none"}},
        "dielectric_d256_spp16_oidn": {"render": {**_DIEL, **_FULL, "spp": 16, "denoise": "oidn"}},
        "dielectric_area1mm_d256_spp16_oidn": {"render": {**_DIEL, **_FULL, "spp": 16, "denoise": "oidn"},
                                               "light": {"kind": "area", "radius_mm": 1.0}},
        "dielectric_rough0.7_d256_spp16_oidn": {"render": {**_DIEL, **_FULL, "spp": 16, "denoise": "oidn"},
                                                "material": {"enamel_roughness": 0.7}},
    }
    for spp in (4, 8, 16, 24, 32):
        for dn in ("raw", "oidn"):
            opts[f"matched_d256_spp{spp}_{dn}"] = {"render": {**_MATCH, **_FULL, "spp": spp,
                                                              "denoise": "oidn" if dn == "oidn" else "none"}}
    for rr in (5, 16):
        opts[f"matched_d256_rr{rr}_spp8_oidn"] = {"render": {**_MATCH, "max_depth": 256, "rr_depth": rr,
                                                             "spp": 8, "denoise": "oidn"}}
    opts["matched_d64_spp8_oidn"] = {"render": {**_MATCH, "max_depth": 64, "rr_depth": 64, "spp": 8,
                                                "denoise": "oidn"}}
    opts["matched_d256_spp8_oidn_aov16"] = {"render": {**_MATCH, **_FULL, "spp": 8, "denoise": "oidn",
                                                       "aov_spp": 16}}
    opts["matched_area1mm_d256_spp8_oidn"] = {"render": {**_MATCH, **_FULL, "spp": 8, "denoise": "oidn"},
                                              "light": {"kind": "area", "radius_mm": 1.0}}
    return opts


def _luminance(rgb: np.ndarray) -> np.ndarray:
    from synth.sensor import luminance

    return luminance(rgb).astype(np.float64)


def _config_for(base, option: dict[str, dict[str, Any]]):
    render = {"diffuse_spp": None, **option.get("render", {})}
    return base.model_copy(update={"render": base.render.model_copy(update=render)})


def _sample_for(sample, option: dict[str, dict[str, Any]], seed_offset: int = 0):
    import copy

    s = copy.copy(sample)
    s.params = copy.deepcopy(sample.params)
    s.params["light"].update(option.get("light", {}))
    for name in {s.params["tooth"]["material"], s.params["neighbours"]["material"]}:
        s.params["materials"][name].update(option.get("material", {}))
    s.params["seeds"]["render"] = int(s.params["seeds"]["render"]) + seed_offset
    return s


def _render(config, sample, *, warm: bool = True):
    """(Passes, raw image_linear before denoising) of one option; warm-up render first."""
    from synth.camera import remap
    from synth.render import RenderWorker

    worker = RenderWorker(config)
    captured = {}
    denoise = worker._denoise

    def capture(image, diffuse, seed):
        captured["image"] = remap(image, worker._maps)
        return denoise(image, diffuse, seed)

    worker._denoise = capture
    if warm:
        spp, dspp = worker.spp, worker.diffuse_spp
        worker.spp = worker.diffuse_spp = 1
        worker.render(sample)
        worker.spp, worker.diffuse_spp = spp, dspp
    passes = worker.render(sample)
    return passes, captured.get("image", passes.image_linear)


def _score(y: np.ndarray, ref: np.ndarray, var_ref: float, mask: np.ndarray) -> dict[str, float]:
    e = (y - ref)[mask]
    mean = float(ref[mask].mean())
    noise = float(np.sqrt(max(e.var() - var_ref, 0.0))) / mean
    bias = float(e.mean()) / mean
    return {"relative_noise": noise, "relative_bias": bias,
            "relative_rmse": float(np.hypot(noise, bias)),
            "relative_error_std_uncorrected": float(e.std()) / mean}


def _reference(base, sample, boundary: str, spp: int, cache: Path | None = None):
    """Two independent un-denoised halves of the converged image of a boundary model (spot LED,
    max_depth 256, no Russian roulette): (Y_ref, var_ref, mask, seconds). With `cache`, the halves
    are kept in (and read back from) an .npz named by scene, sample, size, model and spp."""
    opt = {"render": {"sss_boundary": boundary, **_FULL, "spp": spp, "diffuse_spp": 1, "denoise": "none"}}
    t0 = time.perf_counter()
    file = None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        file = cache / (f"{base.name}_{sample.index}_{sample.camera.width}x{sample.camera.height}_"
                        f"{boundary}_{spp}.npz")
        if file.exists():
            z = np.load(file)
            return 0.5 * (z["a"] + z["b"]), float(z["var_ref"]), z["mask"], float(z["seconds"])
    halves = []
    for k in (1, 2):
        passes, _ = _render(_config_for(base, opt), _sample_for(sample, opt, seed_offset=1000 * k), warm=k == 1)
        halves.append(_luminance(passes.image_linear))
        print(f"reference {boundary} half {k}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    mask = passes.mask > 0
    var_ref = float(((halves[0] - halves[1])[mask]).var()) / 4
    seconds = time.perf_counter() - t0
    if file is not None:
        np.savez_compressed(file, a=halves[0], b=halves[1], var_ref=var_ref, mask=mask, seconds=seconds)
    return 0.5 * (halves[0] + halves[1]), var_ref, mask, seconds


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="sss")
    parser.add_argument("--index", type=int, default=0, help="sample index of the scene")
    parser.add_argument("--scale", type=float, default=0.25, help="render.scale (0.25: 320x180)")
    parser.add_argument("--ref-spp", type=int, nargs=2, default=(512, 256), metavar=("MATCHED", "DIELECTRIC"),
                        help="spp of each reference half, per boundary model")
    parser.add_argument("--options", nargs="*", default=None, help="option names (default: all); "
                        "'list' prints them")
    parser.add_argument("--cache", type=Path, default=None, help="folder keeping the references "
                        "(.npz) between runs")
    parser.add_argument("--out", type=Path, default=Path("bench_sss_noise.json"))
    args = parser.parse_args(argv)

    opts = _options()
    if args.options == ["list"]:
        print("\n".join(f"{k}: {v}" for k, v in opts.items()))
        return 0
    names = args.options or list(opts)
    unknown = [n for n in names if n not in opts]
    if unknown:
        parser.error(f"unknown option(s) {unknown}; known: {sorted(opts)}")

    from synth.mitsuba_env import choose_variant
    from synth.scene import load_scene, sample_scene

    variant = choose_variant()
    base = load_scene(args.scene)
    base = base.model_copy(update={"render": base.render.model_copy(update={"scale": args.scale})})
    sample = sample_scene(base, args.index)
    npix = sample.camera.width * sample.camera.height
    full = 1280 * 720 / npix

    def boundary_of(name):
        return opts[name].get("render", {}).get("sss_boundary", base.render.sss_boundary)

    refs, ref_info = {}, {}
    for boundary, spp in zip(("matched", "dielectric"), args.ref_spp):
        if any(boundary_of(n) == boundary for n in names) or boundary == "dielectric":
            refs[boundary] = _reference(base, sample, boundary, spp, args.cache)
            y, var_ref, mask, sec = refs[boundary]
            ref_info[boundary] = {"spp_per_half": spp, "seconds": sec,
                                  "relative_noise_per_pixel": float(np.sqrt(var_ref)) / float(y[mask].mean()),
                                  "mean_luminance": float(y[mask].mean())}
    truth, _, mask, _ = refs["dielectric"]
    model_bias = {}
    for boundary, (y, _, _, _) in refs.items():
        # the boundary model's own error against the refracting one: global, and per 9x9 block
        # (block means suppress the references' noise; what is left is structure)
        blocks = lambda im: cv2.blur(np.where(mask, im, 0), (9, 9)) / np.maximum(cv2.blur(mask * 1.0, (9, 9)), 1e-9)
        inner = cv2.erode(mask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
        d = (blocks(y) - blocks(truth))[inner] / truth[mask].mean()
        model_bias[boundary] = {"relative_bias": float(y[mask].mean() / truth[mask].mean() - 1),
                                "relative_block_rms_9px": float(np.sqrt((d ** 2).mean()))}
        ref_info[boundary].update({"against_dielectric": model_bias[boundary]})
    rows = []
    for name in names:
        opt = opts[name]
        boundary = boundary_of(name)
        ref, var_ref, _, _ = refs[boundary]
        passes, raw = _render(_config_for(base, opt), _sample_for(sample, opt))
        t = passes.timings
        y = _luminance(passes.image_linear)
        row = {"option": name, **opt, "reference": boundary, "seconds": t["total"],
               "seconds_1280x720": t["update"] + t["post"] + (t["mitsuba"] + t["denoise"]) * full,
               "denoise_seconds": t["denoise"], **_score(y, ref, var_ref, mask),
               "relative_bias_vs_dielectric": float(y[mask].mean() / truth[mask].mean() - 1)}
        if opt.get("render", {}).get("denoise") == "oidn":
            row["raw"] = _score(_luminance(raw), ref, var_ref, mask)
        row["diffuse_over_image_mean"] = float(_luminance(passes.diffuse_linear)[mask].mean() / y[mask].mean())
        rows.append(row)
        print(f"{name}: {row['seconds']:.1f} s ({row['seconds_1280x720']:.0f} s at 1280x720), "
              f"noise {row['relative_noise']:.4f}, bias {row['relative_bias']:+.4f} "
              f"(vs dielectric {row['relative_bias_vs_dielectric']:+.4f})", file=sys.stderr, flush=True)
        args.out.write_text(json.dumps(_result(args, variant, sample, mask, ref_info, rows), indent=1))
    print(json.dumps(rows, indent=1))
    return 0


def _result(args, variant, sample, mask, ref_info, rows) -> dict[str, Any]:
    return {
        "scene": args.scene, "index": args.index, "variant": variant,
        "width": sample.camera.width, "height": sample.camera.height, "mask_pixels": int(mask.sum()),
        "references": ref_info,
        "metric": "relative_noise = sqrt(var_M(Y - Y_ref) - var_ref) / mean_M(Y_ref), relative_bias = "
                  "mean_M(Y - Y_ref) / mean_M(Y_ref); Y: Rec. 709 luminance of the linear image pass "
                  "before the sensor model, M: the target tooth's mask, Y_ref: the un-denoised converged "
                  "image of the option's boundary model",
        "options": rows,
    }


if __name__ == "__main__":
    sys.exit(main())
