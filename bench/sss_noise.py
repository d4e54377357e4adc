"""Noise, bias and time of the `sss` preset's light-transport options. Writes one JSON object.

    python -m bench.sss_noise --scale 1.0 --ref-spp 16384 0 --ref-chunk-spp 256 --ref-seconds 1500 \
        --cache /tmp/sss_refs --save /tmp/sss_options \
        --options matched_d256_spp16_oidn matched_sim_d256_spp24_oidn matched_sim_gum_d256_spp24_oidn \
        --out bench/results/sss_noise_1280x720.json
    python -m bench.sss_noise --scale 1.0 --ref-spp 16384 0 --ref-chunk-spp 128 --ref-seconds 780 \
        --translucent-gingiva-reference --cache /tmp/sss_refs \
        --options matched_sim_gum_d256_rr32_spp24_oidn matched_sim_gum_d256_rr32_spp32_oidn \
        --out /tmp/sss_noise_gum.json               # the preset's choice, against its own reference
    python -m bench.sss_noise --scale 1.0 --ref-spp 2048 0 --ref-chunk-spp 128 --ref-seconds 1100 \
        --translucent-gingiva-reference --similarity-reference --cache /tmp/sss_refs --save /tmp/sss_split \
        --options matched_sim_gum_d256_rr32_spp32_oidn matched_sim_gum_d256_rr32_spp32_split_clean_oidn \
        --out bench/results/sss_noise_split.json     # the split denoiser, against the preset's own model
    python -m bench.sss_noise --options list          # the options and their overrides

One sample of the scene (`--scene`, `--index`) is drawn once; every option renders that same sample
(same geometry, camera, LED pose and materials) with `synth.render.RenderWorker`, and is scored on
the *linear radiance of the image pass before the sensor model* (`Passes.image_linear`, already
resampled into the distorted image; the sensor adds its own noise on purpose, which must not count).
Options use the exact enamel medium and an opaque gingiva unless they name the similarity relation
('sim') or a translucent gingiva ('gum'), so that the references (exact, opaque gingiva) fit them.

Metric (per option, over the target tooth's mask M, on Rec. 709 luminance Y). Each option is
rendered twice (`--repeats 2`) with different seeds, Y_1 and Y_2:

    relative_noise   = sqrt(mean_k var_M(Y_k - Y_ref) - var_ref) / mean_M(Y_ref)
    relative_mc_noise = sqrt(var_M(Y_1 - Y_2) / 2) / mean_M(Y_ref)
    relative_structural_error = sqrt(relative_noise^2 - relative_mc_noise^2)
    relative_bias    = mean_k mean_M(Y_k - Y_ref) / mean_M(Y_ref)
    var_ref          = var_M(Y_ref_a - Y_ref_b) / 4

`relative_noise` is the target's "std/mean of pixel values inside the tooth mask, against a high-spp
reference": the per-pixel spread of the error of one render, with the reference's own noise
(var_ref; its halves are independent, so var(Y_ref) per pixel = var(a - b) / 4) subtracted. It has
two parts: `relative_mc_noise`, the Monte Carlo noise left after denoising, measured without any
reference (the two renders differ only by it); and `relative_structural_error`, what the denoiser
(blur) and the option's model (similarity relation) change against the exact converged image.
`reference_noise_share` = var_ref / var_M(Y - Y_ref) says how much of the measured spread was the
reference's: near 1 the subtraction is a small difference of large numbers and the noise figure is
fragile; then trust `relative_mc_noise`. `without_reference_outliers` repeats the pair scores
without the 0.1 % of mask pixels where the reference's halves differ most (fireflies in one half;
`_calm`): a converged volumetric reference is heavy-tailed, and with `--similarity-reference` a
dozen pixels held 90 % of var_ref. `top1pct_share_of_error_variance` (per render) is the
share of the error's variance held by its 1 % largest pixels (heavy tails: fireflies).

Y_ref is the *un-denoised* mean of two independent halves (`--ref-spp` each at most,
`--ref-seconds` at most; seeds other than the options') of the converged transport of the option's
boundary model (render.sss_boundary; spot LED, max_depth 256, no Russian roulette, exact medium,
opaque gingiva, or the translucent one with `--translucent-gingiva-reference`). Only the canvas rectangle under the tooth mask is rendered (`_reference`), which
buys ~3x the spp per second of a full frame (the rest of the frame is cheap; the tooth and its
neighbours' volumetric paths dominate). `relative_bias_vs_dielectric` (when the refracting
reference is rendered, `--ref-spp M D` with D > 0) compares with the refracting boundary's converged
image, so it includes the index-matched model's own error; that reference's `against_dielectric`
gives the model error alone (global, and rms over 9x9-pixel block means).

Seconds: 'seconds' is the option's render of one sample at the benchmark size (image, diffuse and
guide passes, geometry ray casts, denoising; after a warm-up render that compiles the kernels) of
the first repeat; `seconds_split` splits it into the image pass, the diffuse pass, the geometry
rays and the guide pass + OIDN; 'seconds_1280x720' scales the Mitsuba and denoiser parts by the
pixel ratio. `load_average_1min` is the machine's load before and after: the other jobs on the 2
cores change every time, so compare options within one run.
"""

from __future__ import annotations

import argparse
import json
import os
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
    for spp in (8, 16, 24, 32, 48):
        for dn in ("raw", "oidn"):
            opts[f"matched_sim_d256_spp{spp}_{dn}"] = {"render": {**_MATCH, **_FULL, "sss_similarity": True,
                                                                  "spp": spp,
                                                                  "denoise": "oidn" if dn == "oidn" else "none"}}
    opts["matched_sim_d256_spp32_dif16_oidn"] = {"render": {**_MATCH, **_FULL, "sss_similarity": True,
                                                            "spp": 32, "diffuse_spp": 16, "denoise": "oidn"}}
    opts["matched_d256_spp16_dif8_oidn"] = {"render": {**_MATCH, **_FULL, "spp": 16, "diffuse_spp": 8,
                                                       "denoise": "oidn"}}
    for spp in (16, 24, 32):
        opts[f"matched_sim_gum_d256_spp{spp}_oidn"] = {
            "render": {**_MATCH, **_FULL, "sss_similarity": True, "spp": spp, "denoise": "oidn"},
            "gingiva": {"translucent": True}}
    for rr, spp in ((32, 24), (64, 24), (32, 32)):
        opts[f"matched_sim_gum_d256_rr{rr}_spp{spp}_oidn"] = {
            "render": {**_MATCH, "max_depth": 256, "rr_depth": rr, "sss_similarity": True, "spp": spp,
                       "denoise": "oidn"}, "gingiva": {"translucent": True}}
    for spp in (24, 32):  # the split denoiser (render.denoise_split, denoise_clean_aux)
        for split, clean, tag in ((True, "all", "split_clean"), (True, "none", "split"),
                                  (False, "all", "clean"), (True, "specular", "split_sclean")):
            opts[f"matched_sim_gum_d256_rr32_spp{spp}_{tag}_oidn"] = {
                "render": {**_MATCH, "max_depth": 256, "rr_depth": 32, "sss_similarity": True, "spp": spp,
                           "denoise": "oidn", "denoise_split": split, "denoise_clean_aux": clean},
                "gingiva": {"translucent": True}}
    opts["matched_gum_d256_spp16_oidn"] = {"render": {**_MATCH, **_FULL, "spp": 16, "denoise": "oidn"},
                                           "gingiva": {"translucent": True}}
    opts["matched_area1mm_d256_spp8_oidn"] = {"render": {**_MATCH, **_FULL, "spp": 8, "denoise": "oidn"},
                                              "light": {"kind": "area", "radius_mm": 1.0}}
    return opts


def _luminance(rgb: np.ndarray) -> np.ndarray:
    from synth.sensor import luminance

    return luminance(rgb).astype(np.float64)


def _config_for(base, option: dict[str, dict[str, Any]]):
    """The scene with an option's render overrides; the exact enamel medium unless the option asks
    for the similarity relation, and an opaque gingiva unless it asks for a translucent one."""
    render = {"diffuse_spp": None, "sss_similarity": False, "denoise_split": False,
              "denoise_clean_aux": "none", **option.get("render", {})}
    gum = base.gingiva.material
    materials = {**base.materials, gum: base.materials[gum].model_copy(
        update={"translucent": False, **option.get("gingiva", {})})}
    return base.model_copy(update={"render": base.render.model_copy(update=render), "materials": materials})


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
    from synth.canvas import remap
    from synth.render import RenderWorker

    worker = RenderWorker(config)
    captured, split = {}, {}
    denoise, render_pass, geometry = worker._denoise, worker._render, worker._geometry

    def capture(image, diffuse, seed):
        captured["image"] = remap(image, worker._maps)
        t0 = time.perf_counter()
        out = denoise(image, diffuse, seed)
        split["guides_and_oidn"] = time.perf_counter() - t0
        return out

    def timed_render(spp, seed):
        t0 = time.perf_counter()
        out = render_pass(spp, seed)
        split["diffuse" if "image" in split else "image"] = time.perf_counter() - t0
        return out

    def timed_geometry(cam):
        t0 = time.perf_counter()
        out = geometry(cam)
        split["geometry"] = time.perf_counter() - t0
        return out

    worker._denoise, worker._render, worker._geometry = capture, timed_render, timed_geometry
    if warm:
        spp, dspp = worker.spp, worker.diffuse_spp
        worker.spp = worker.diffuse_spp = 1
        worker.render(sample)
        worker.spp, worker.diffuse_spp = spp, dspp
    split.clear()
    passes = worker.render(sample)
    passes.timings = {**passes.timings, "split": dict(split)}
    return passes, captured.get("image", passes.image_linear)


def _score(y: np.ndarray, ref: np.ndarray, var_ref: float, mask: np.ndarray) -> dict[str, float]:
    e = (y - ref)[mask]
    mean = float(ref[mask].mean())
    noise = float(np.sqrt(max(e.var() - var_ref, 0.0))) / mean
    bias = float(e.mean()) / mean
    # heavy tail: the share of sum (e - mean e)^2 held by the 1 % largest squared errors
    sq = np.sort((e - e.mean()) ** 2)[::-1]
    return {"relative_noise": noise, "relative_bias": bias,
            "relative_rmse": float(np.hypot(noise, bias)),
            "relative_error_std_uncorrected": float(e.std()) / mean,
            "top1pct_share_of_error_variance": float(sq[:max(len(sq) // 100, 1)].sum() / max(sq.sum(), 1e-30))}


def _pair_score(y1: np.ndarray, y2: np.ndarray, ref: np.ndarray, var_ref: float,
                mask: np.ndarray) -> dict[str, float]:
    """Scores of two independent renders of one option (seeds differ)."""
    mean = float(ref[mask].mean())
    total = 0.5 * ((y1 - ref)[mask].var() + (y2 - ref)[mask].var()) - var_ref
    mc = 0.5 * float((y1 - y2)[mask].var())
    return {"relative_noise": float(np.sqrt(max(total, 0.0))) / mean,
            "relative_mc_noise": float(np.sqrt(mc)) / mean,
            "relative_structural_error": float(np.sqrt(max(total - mc, 0.0))) / mean,
            "relative_bias": float(0.5 * ((y1 - ref)[mask].mean() + (y2 - ref)[mask].mean())) / mean,
            "reference_noise_share": float(var_ref / max(total + var_ref, 1e-30))}


def _reference(base, sample, boundary: str, spp: int, cache: Path | None = None, *,
               chunk_spp: int = 128, max_seconds: float | None = None, translucent_gingiva: bool = False,
               similarity: bool = False):
    """Two independent un-denoised halves of the converged image of a boundary model (spot LED,
    max_depth 256, no Russian roulette): (Y_ref, var_ref, mask, seconds, spp per half).

    Only the canvas rectangle that the tooth mask's pixels read from (`distortion_maps`, plus 2 px)
    is rendered, through a second sensor with a cropped film (same pose and intrinsics), in chunks of
    `chunk_spp` with their own seeds; even chunks make half a, odd ones half b. A 1280x720 tooth
    covers a few % of the canvas, so this gives ~20x the spp of a full-frame reference for the same
    time. `max_seconds` stops after the last complete pair of chunks past it. With `cache`, the
    halves are kept in (and read back from) an .npz named by scene, sample, size, model and spp."""
    from synth.canvas import mitsuba_sensor, remap

    opt = {"render": {"sss_boundary": boundary, **_FULL, "spp": 1, "diffuse_spp": 1, "denoise": "none",
                      "sss_similarity": similarity},
           "gingiva": {"translucent": translucent_gingiva}}
    file = None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        file = cache / (f"{base.name}_{sample.index}_{sample.camera.width}x{sample.camera.height}_"
                        f"{boundary}_{spp}{'_gum' if translucent_gingiva else ''}{'_sim' if similarity else ''}"
                        "_crop.npz")
        if file.exists():
            z = np.load(file)
            return (0.5 * (z["a"] + z["b"]), float(z["var_ref"]), z["mask"], float(z["seconds"]),
                    int(z["spp_per_half"]), _calm(z["a"], z["b"], z["mask"]))
    from synth.render import RenderWorker, zero_nonfinite

    t0 = time.perf_counter()
    worker = RenderWorker(_config_for(base, opt))
    s = _sample_for(sample, opt, seed_offset=1000)
    passes = worker.render(s)  # builds and updates the scene, gives the mask
    mask = passes.mask > 0
    mi = worker._mi
    map_x, map_y = worker._maps
    grow = cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    x0, x1 = int(np.floor(map_x[grow].min())) - 1, int(np.ceil(map_x[grow].max())) + 2
    y0, y1 = int(np.floor(map_y[grow].min())) - 1, int(np.ceil(map_y[grow].max())) + 2
    W, H = worker._canvas.width, worker._canvas.height
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    sensor = mitsuba_sensor(worker._canvas, sample.camera.T_cam_world)
    crop = mi.load_dict({
        "type": "perspective", "fov": sensor["fov"], "fov_axis": "x",
        "principal_point_offset_x": sensor["principal_point_offset_x"],
        "principal_point_offset_y": sensor["principal_point_offset_y"],
        "to_world": mi.ScalarTransform4f(sensor["to_world"]), "near_clip": 0.5, "far_clip": 1000.0,
        "film": {"type": "hdrfilm", "width": W, "height": H, "crop_offset_x": x0, "crop_offset_y": y0,
                 "crop_width": x1 - x0, "crop_height": y1 - y0, "rfilter": {"type": "box"},
                 "pixel_format": "rgb"},
        "sampler": {"type": "independent", "sample_count": chunk_spp}})
    sums = [np.zeros((y1 - y0, x1 - x0, 3)), np.zeros((y1 - y0, x1 - x0, 3))]
    chunks = 0
    seed0 = int(s.params["seeds"]["render"]) % (2 ** 31)
    while chunks < 2 * max(spp // chunk_spp, 1):
        img = np.array(mi.render(worker._scene, sensor=crop, spp=chunk_spp, seed=seed0 + 7 + chunks),
                       dtype=np.float32)[..., :3]
        zero_nonfinite(img)
        sums[chunks % 2] += img
        chunks += 1
        if chunks % 2 == 0:
            print(f"reference {boundary}: {chunks * chunk_spp // 2} spp per half, "
                  f"{time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
            if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
                break
    per_half = chunks // 2 * chunk_spp
    halves = []
    for total in sums:
        canvas = np.zeros((H, W, 3), np.float32)
        canvas[y0:y1, x0:x1] = total / (chunks // 2)  # mi.render returns each chunk's mean
        halves.append(_luminance(remap(canvas, worker._maps)))
    var_ref = float(((halves[0] - halves[1])[mask]).var()) / 4
    seconds = time.perf_counter() - t0
    if file is not None:
        np.savez_compressed(file, a=halves[0], b=halves[1], var_ref=var_ref, mask=mask, seconds=seconds,
                            spp_per_half=per_half, crop=np.array([x0, y0, x1, y1]))
    return (0.5 * (halves[0] + halves[1]), var_ref, mask, seconds, per_half,
            _calm(halves[0], halves[1], mask))


def _calm(a: np.ndarray, b: np.ndarray, mask: np.ndarray, share: float = 0.001) -> tuple[np.ndarray, float]:
    """(pixels, var_ref) of the mask without the `share` of its pixels where the reference's halves
    differ most: a volumetric reference's own noise is heavy-tailed (a few pixels with a firefly in
    one half can hold most of var_ref), and scoring without them shows that the subtraction of
    var_ref, not the option, made the figure."""
    d = np.abs(a - b)
    cut = np.quantile(d[mask], 1 - share)
    calm = mask & (d <= cut)
    return calm, float(((a - b)[calm]).var()) / 4


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="sss")
    parser.add_argument("--index", type=int, default=0, help="sample index of the scene")
    parser.add_argument("--scale", type=float, default=0.25, help="render.scale (0.25: 320x180)")
    parser.add_argument("--ref-spp", type=int, nargs=2, default=(512, 256), metavar=("MATCHED", "DIELECTRIC"),
                        help="spp of each reference half, per boundary model (DIELECTRIC 0: skip "
                        "the refracting reference and the bias against it)")
    parser.add_argument("--ref-chunk-spp", type=int, default=128, help="spp per reference chunk")
    parser.add_argument("--ref-seconds", type=float, default=None, help="stop a reference after "
                        "this long (at a complete pair of chunks) even short of --ref-spp")
    parser.add_argument("--translucent-gingiva-reference", action="store_true", help="render the "
                        "references with the translucent gingiva (score the 'gum' options)")
    parser.add_argument("--similarity-reference", action="store_true", help="render the references "
                        "with the similarity relation (render.sss_similarity) instead of the exact "
                        "medium: the converged image of the preset's own model, so that the score is "
                        "its noise and denoiser error alone, without the model's difference")
    parser.add_argument("--repeats", type=int, default=2, choices=(1, 2), help="independent renders "
                        "per option (2: Monte Carlo noise from their difference, no reference needed)")
    parser.add_argument("--options", nargs="*", default=None, help="option names (default: all); "
                        "'list' prints them")
    parser.add_argument("--cache", type=Path, default=None, help="folder keeping the references "
                        "(.npz) between runs")
    parser.add_argument("--save", type=Path, default=None, help="folder for each option's luminance "
                        "images (.npz: y per repeat, raw, mask), to score again against another reference")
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
    from synth.scene import sample_scene
    from synth.scene_config import load_scene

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
        if spp > 0 and (any(boundary_of(n) == boundary for n in names) or boundary == "dielectric"):
            load0 = os.getloadavg()[0]
            refs[boundary] = _reference(base, sample, boundary, spp, args.cache,
                                        chunk_spp=args.ref_chunk_spp, max_seconds=args.ref_seconds,
                                        translucent_gingiva=args.translucent_gingiva_reference,
                                        similarity=args.similarity_reference)
            y, var_ref, mask, sec, per_half, (calm, var_calm) = refs[boundary]
            ref_info[boundary] = {"spp_per_half": per_half, "seconds": sec, "crop": True,
                                  "load_average_1min": [load0, os.getloadavg()[0]],
                                  "relative_noise_per_pixel": float(np.sqrt(var_ref)) / float(y[mask].mean()),
                                  "mean_luminance": float(y[mask].mean()),
                                  "relative_noise_per_pixel_without_outliers":
                                      float(np.sqrt(var_calm)) / float(y[mask].mean()),
                                  "outlier_pixels": int(mask.sum() - calm.sum())}
    truth = refs["dielectric"][0] if "dielectric" in refs else None
    mask = next(iter(refs.values()))[2]
    for boundary, (y, *_) in refs.items():
        if truth is None:
            break
        # the boundary model's own error against the refracting one: global, and per 9x9 block
        # (block means suppress the references' noise; what is left is structure)
        blocks = lambda im: cv2.blur(np.where(mask, im, 0), (9, 9)) / np.maximum(cv2.blur(mask * 1.0, (9, 9)), 1e-9)
        inner = cv2.erode(mask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
        d = (blocks(y) - blocks(truth))[inner] / truth[mask].mean()
        ref_info[boundary]["against_dielectric"] = {
            "relative_bias": float(y[mask].mean() / truth[mask].mean() - 1),
            "relative_block_rms_9px": float(np.sqrt((d ** 2).mean()))}
    rows = []
    for name in names:
        opt = opts[name]
        boundary = boundary_of(name)
        ref, var_ref, _, _, _, (calm, var_calm) = refs[boundary]
        load0 = os.getloadavg()[0]
        renders = [_render(_config_for(base, opt), _sample_for(sample, opt, seed_offset=7919 * k))
                   for k in range(args.repeats)]
        passes, raw = renders[0]
        if args.save is not None:
            args.save.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(args.save / f"{name}.npz", mask=mask, raw=_luminance(raw),
                                y=np.stack([_luminance(r[0].image_linear) for r in renders]),
                                dif=np.stack([_luminance(r[0].diffuse_linear) for r in renders]))
        t = passes.timings
        y = _luminance(passes.image_linear)
        row = {"option": name, **opt, "reference": boundary, "seconds": t["total"],
               "seconds_1280x720": t["update"] + t["post"] + (t["mitsuba"] + t["denoise"]) * full,
               "seconds_split": t["split"], "seconds_all_repeats": [r[0].timings["total"] for r in renders],
               "load_average_1min": [load0, os.getloadavg()[0]],
               "denoise_seconds": t["denoise"], "first_render": _score(y, ref, var_ref, mask)}
        if args.repeats == 2:
            y2 = _luminance(renders[1][0].image_linear)
            row.update(_pair_score(y, y2, ref, var_ref, mask))
            row["without_reference_outliers"] = _pair_score(y, y2, ref, var_calm, calm)
        else:
            row.update({k: row["first_render"][k] for k in ("relative_noise", "relative_bias")})
        if truth is not None:
            row["relative_bias_vs_dielectric"] = float(y[mask].mean() / truth[mask].mean() - 1)
        if opt.get("render", {}).get("denoise") == "oidn":
            row["raw"] = _score(_luminance(raw), ref, var_ref, mask)
            if args.repeats == 2:
                row["raw"].update(_pair_score(_luminance(raw), _luminance(renders[1][1]), ref, var_ref, mask))
        row["diffuse_over_image_mean"] = float(_luminance(passes.diffuse_linear)[mask].mean() / y[mask].mean())
        rows.append(row)
        print(f"{name}: {row['seconds']:.1f} s ({row['seconds_1280x720']:.0f} s at 1280x720; split "
              + ", ".join(f"{k} {v:.1f}" for k, v in t["split"].items())
              + f"), noise {row['relative_noise']:.4f} (MC {row.get('relative_mc_noise', float('nan')):.4f}), "
              f"bias {row['relative_bias']:+.4f}, load {load0:.1f}", file=sys.stderr, flush=True)
        args.out.write_text(json.dumps(_result(args, variant, sample, mask, ref_info, rows), indent=1))
    print(json.dumps(rows, indent=1))
    return 0


def _result(args, variant, sample, mask, ref_info, rows) -> dict[str, Any]:
    return {
        "scene": args.scene, "index": args.index, "variant": variant,
        "width": sample.camera.width, "height": sample.camera.height, "mask_pixels": int(mask.sum()),
        "references": ref_info,
        "metric": "relative_noise = sqrt(mean_k var_M(Y_k - Y_ref) - var_ref) / mean_M(Y_ref); "
                  "relative_mc_noise = sqrt(var_M(Y_1 - Y_2) / 2) / mean_M(Y_ref); relative_bias = "
                  "mean_k mean_M(Y_k - Y_ref) / mean_M(Y_ref); Y_k: Rec. 709 luminance of the linear "
                  "image pass before the sensor model of repeat k (independent seeds), M: the target "
                  "tooth's mask, Y_ref: the un-denoised converged image (exact medium, opaque gingiva) "
                  "of the option's boundary model; see the bench/sss_noise.py docstring",
        "options": rows,
    }


if __name__ == "__main__":
    sys.exit(main())
