"""The published highlight-removal methods (recon.highlight_methods): each method named for a paper
against the reference implementation's output (SIHR, stored in tests/recon/data/sihr), known answers
where the papers' assumptions hold (synthetic dichromatic images, linear RGB, white specular, locally
constant body colours), the enamel variants on synthetic images, and the errors."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.highlight import remove_highlights
from recon.highlight_methods._common import linear_to_srgb, srgb_to_linear
from recon.highlight_methods.akashi2016 import akashi2016_separate
from recon.highlight_methods.registry import available_highlight_methods
from recon.highlight_methods.shen2008 import shen2008_separate
from recon.highlight_methods.shen2009 import largest_region, shen2009_separate
from recon.highlight_methods.shen2013 import shen2013_separate
from recon.highlight_methods.tan2005 import tan2005_separate
from recon.highlight_methods.yamamoto2019 import otsu_level, yamamoto2019_refine
from recon.highlight_methods.yang2010 import yang2010_separate
from recon.highlight_methods.yoon2006 import yoon2006_separate
from synth.core.errors import InputError

SIHR = Path(__file__).parent / "data" / "sihr"
IMAGES = ("tooth_a", "tooth_b", "chromatic")
FAITHFUL = ("yang2010", "shen2013", "shen2009", "shen2008", "akashi2016", "yamamoto2019", "tan2005",
            "yoon2006")
ENAMEL_VARIANTS = ("yang2010-enamel", "shen2013-enamel", "dichromatic-lsq")
OPTIONS = {"yang2010-enamel": {}, "shen2013-enamel": {"n_clusters": 4}, "dichromatic-lsq": {"n_colours": 4}}
MIN_PSNR_DB = 40.0          # ours against the reference, on the whole small image


def read_png16(path: Path) -> np.ndarray:
    """A 16-bit RGB PNG of tests/recon/data/sihr as (h, w, 3) float64 in [0, 1] (value / 65535)."""
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float64) / 65535


def psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR of two float images, both clipped to [0, 1] (peak 1)."""
    mse = float(np.mean((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(1 / mse)


def weyl_uniform(n: int, start: int = 0) -> np.ndarray:
    """The numbers of tests/recon/data/sihr/weyl/rand.m: frac(k * 0.618...), k = start + 1 ... start + n."""
    x = np.arange(start + 1, start + n + 1, dtype=np.float64) * 0.6180339887498949
    return x - np.floor(x)


def sihr_akashi_start(h: int, w: int, rank: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """The start SIHR's Akashi2016 drew through weyl/rand.m: H = 254 rand(R, N) + 1, then W_d."""
    n = h * w
    h0 = (254 * weyl_uniform(rank * n) + 1).reshape(rank, n, order="F")      # pixels column-major
    w_d = (254 * weyl_uniform(3 * (rank - 1), rank * n) + 1).reshape(3, rank - 1, order="F")
    return h0.reshape(rank, w, h).transpose(0, 2, 1), w_d


def ours(method: str, rgb: np.ndarray) -> np.ndarray:
    """Our float function for `method` with its default (the reference's) parameters."""
    if method == "akashi2016":
        return akashi2016_separate(rgb, init=sihr_akashi_start(*rgb.shape[:2])).diffuse
    if method == "yamamoto2019":
        return yamamoto2019_refine(rgb, shen2013_separate(rgb).diffuse).diffuse
    return {"yang2010": yang2010_separate, "shen2013": shen2013_separate, "shen2009": shen2009_separate,
            "shen2008": shen2008_separate, "tan2005": tan2005_separate,
            "yoon2006": yoon2006_separate}[method](rgb).diffuse


# the reference output each method is held to: SIHR's, with Shen2013.m line 158 corrected where
# shen2013 is involved and Yoon2006.m line 58 for yoon2006 (their modules document the bugs)
REFERENCE = {"yang2010": "yang2010", "shen2013": "shen2013fixed", "shen2009": "shen2009",
             "shen2008": "shen2008", "akashi2016": "akashi2016", "yamamoto2019": "yamamoto2019fixed",
             "tan2005": "tan2005", "yoon2006": "yoon2006fixed"}


@pytest.mark.parametrize("image", IMAGES)
@pytest.mark.parametrize("method", [m for m in FAITHFUL if m != "akashi2016"])
def test_method_reproduces_the_sihr_reference(method, image, tmp_path):
    rgb = read_png16(SIHR / "inputs" / f"{image}.png")
    reference = read_png16(SIHR / "outputs" / f"{image}_{REFERENCE[method]}.png")
    out = ours(method, rgb)
    assert out.shape == rgb.shape
    score = psnr_db(out, reference)
    if score < MIN_PSNR_DB:
        panels = np.hstack([rgb, np.clip(out, 0, 1), reference])
        cv2.imwrite(str(tmp_path / f"{method}_{image}.png"), linear_to_srgb(panels)[..., ::-1])
        pytest.fail(f"{method} on {image}: {score:.1f} dB against SIHR (input, ours, SIHR in {tmp_path})")


@pytest.mark.parametrize("image", [pytest.param("tooth_a"), pytest.param("tooth_b", marks=pytest.mark.slow),
                                   pytest.param("chromatic", marks=pytest.mark.slow)])
def test_akashi2016_reproduces_the_sihr_reference_from_the_same_start(image):
    """~1.5 s an image: thousands of updates. With SIHR's stopping rule (the unsquared norm) the match
    is to the 16-bit coding of the stored output (> 100 dB); with the paper's it stops a few hundred
    updates apart, > 55 dB."""
    rgb = read_png16(SIHR / "inputs" / f"{image}.png")
    reference = read_png16(SIHR / "outputs" / f"{image}_akashi2016.png")
    assert psnr_db(ours("akashi2016", rgb), reference) >= MIN_PSNR_DB


def test_shen2013_differs_from_sihr_by_its_line_158_only():
    """On tooth_b, SIHR's Shen2013.m (nearest-mean search started from cluster 2) splits the clusters
    differently: ours matches SIHR with that line corrected, not SIHR as it stands (35.7 dB)."""
    rgb = read_png16(SIHR / "inputs" / "tooth_b.png")
    out = shen2013_separate(rgb).diffuse
    assert psnr_db(out, read_png16(SIHR / "outputs" / "tooth_b_shen2013fixed.png")) > 100
    assert psnr_db(out, read_png16(SIHR / "outputs" / "tooth_b_shen2013.png")) < 38


@pytest.mark.parametrize("image", IMAGES)
def test_yoon2006_differs_from_sihr_by_its_line_58_only(image):
    """SIHR's Yoon2006.m skips the pairs at the row ends of the image read row by row while its pairs
    run down the columns: ours skips the column ends and matches SIHR with that line corrected (not
    SIHR as it stands: 36 dB on the teeth, 51 dB on chromatic), and SIHR's indices with
    ``column_ends=False`` (75-107 dB)."""
    rgb = read_png16(SIHR / "inputs" / f"{image}.png")
    fixed = read_png16(SIHR / "outputs" / f"{image}_yoon2006fixed.png")
    as_is = read_png16(SIHR / "outputs" / f"{image}_yoon2006.png")
    out = yoon2006_separate(rgb).diffuse
    assert psnr_db(out, fixed) > 60 and psnr_db(out, as_is) < 55
    assert psnr_db(yoon2006_separate(rgb, column_ends=False).diffuse, as_is) > 60


def test_tan2005_delta_of_the_paper_cancels_the_specular_free_scale_and_the_reference_does_not():
    """On one diffuse colour (maximum chromaticity c = 0.56) the specular-free image is the input
    scaled by a = (3c - 1) / (3 * 0.6 - 1) = 0.85. The paper's Delta (difference of logarithms) is 0:
    no pixel is labelled specular, one pass for each of the 51 epsilons. The reference's (logarithm
    of differences) is |log a| = 0.16: below that epsilon (0.16 ... 0.01, 16 values) every pixel is
    labelled and a second pass finds them all noise. Both leave the image unchanged; both remove most
    of a white lobe."""
    image, _, _ = _disk(lobe=False)
    paper, reference = tan2005_separate(image, log_difference=False), tan2005_separate(image)
    assert paper.info["passes"] == 51 and reference.info["passes"] == 51 + 16
    assert np.abs(paper.diffuse - image).max() < 1e-8
    image, diffuse, lobe = _disk()
    before = np.abs(image - diffuse)[lobe].mean()
    out = tan2005_separate(image, log_difference=False).diffuse
    assert np.abs(out - diffuse)[lobe].mean() < 0.25 * before


def test_tan2005_leaves_black_pixels_unchanged_where_the_reference_writes_nan():
    """A saturated red (chromaticities r 0.8, g 0.1: not a boundary to black, whose g step is 0.1)
    next to black: the mechanism moves the black pixel, of maximum chromaticity 0, which divides by
    zero (SIHR: NaN, spreading); ours leaves it black and the output finite."""
    rgb = np.tile(np.array([0.8, 0.1, 0.1]), (6, 8, 1))
    rgb[:, 4] = 0.0
    out = tan2005_separate(rgb).diffuse
    assert np.isfinite(out).all() and (out[:, 4] == 0).all()


def _patch(*, lobe: bool = True, h: int = 32, w: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One body colour (0.7, 0.35, 0.2) under smooth shading, plus (`lobe`) a white Gaussian lobe.

    Returns the image and its diffuse layer, (h, w, 3) float64 linear RGB, and the (h, w) lobe region.
    """
    yy, xx = np.mgrid[:h, :w].astype(np.float64)
    shade = 0.6 + 0.3 * np.cos((xx / w - 0.5) * 2) * np.cos((yy / h - 0.5) * 2)
    diffuse = shade[..., None] * np.array([0.7, 0.35, 0.2])
    spec = 0.35 * np.exp(-((xx - 0.4 * w) ** 2 + (yy - 0.45 * h) ** 2) / (2 * 3.0 ** 2)) * lobe
    return np.clip(diffuse + spec[..., None], 0, 1), diffuse, spec > 1e-3


def _disk(*, lobe: bool = True, h: int = 32, w: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`_patch`'s colour on a disk over a black background (what Shen 2008's classes assume: many dark
    pixels), plus a white lobe."""
    yy, xx = np.mgrid[:h, :w].astype(np.float64)
    inside = (xx - w / 2) ** 2 + (yy - h / 2) ** 2 < (0.35 * w) ** 2
    shade = np.where(inside, 0.55 + 0.25 * np.cos((xx / w - 0.5) * 2), 0.0)
    diffuse = shade[..., None] * np.array([0.7, 0.35, 0.2])
    spec = 0.35 * np.exp(-((xx - 0.45 * w) ** 2 + (yy - 0.45 * h) ** 2) / (2 * 2.5 ** 2)) * lobe
    return np.clip(diffuse + spec[..., None], 0, 1), diffuse, spec > 1e-3


@pytest.mark.parametrize("method", ["yang2010", "shen2013", "shen2008", "yamamoto2019", "tan2005",
                                    "yoon2006"])
def test_method_returns_a_diffuse_only_image_unchanged(method):
    """One body colour, no specular part: Yang's maximum chromaticity is already the body colour's,
    Shen 2013's intensity ratio is the same at every pixel, Shen 2008's pixels are multiples of the
    body colour, Yamamoto's correction finds no specular pixel, Tan's neighbours share their maximum
    chromaticity (noise, not moved) and Yoon's ratios equal those of the two-band image. (Shen 2009
    and Akashi 2016 change such an image: the first takes its brightest pixels as specular, the
    second approximates.)"""
    image, _, _ = _patch(lobe=False)
    assert np.abs(ours(method, image) - image).max() < 1e-8


# (image, bound): the mean abs error in the lobe must fall below `bound` x the input's (0.115 or 0.060)
LOBE_CASES = {"yang2010": (_patch, 0.35), "shen2013": (_disk, 0.01), "shen2009": (_patch, 0.25),
              "shen2008": (_disk, 0.2), "akashi2016": (_patch, 0.2), "yamamoto2019": (_disk, 0.02),
              "tan2005": (_disk, 0.3), "yoon2006": (_patch, 0.01)}


@pytest.mark.parametrize("method", FAITHFUL)
def test_method_removes_a_white_lobe_from_a_single_colour_patch(method):
    """Measured: yang2010 0.27 (it stops at the paper's threshold 0.03), shen2013 0.004, shen2009 0.19,
    shen2008 0.15, akashi2016 0.12, yamamoto2019 0.013, tan2005 0.23, yoon2006 0.0006 of the input's
    error."""
    make, bound = LOBE_CASES[method]
    image, diffuse, lobe = make()
    out = akashi2016_separate(image).diffuse if method == "akashi2016" else ours(method, image)
    before = np.abs(image - diffuse)[lobe].mean()
    assert np.abs(out - diffuse)[lobe].mean() < bound * before


def test_registered_methods_run_the_float_functions_on_the_mask_box_in_linear_rgb():
    image, _, _ = dichromatic(COLOURS, h=40, w=48)
    mask = np.zeros(image.shape[:2], bool)
    mask[6:30, 8:40] = True
    mask[6, 8] = False                                  # a pixel of the box outside the mask
    crop = srgb_to_linear(image[6:30, 8:40]).astype(np.float64)
    for method in ("yang2010", "shen2013", "shen2009", "shen2008", "yamamoto2019", "tan2005", "yoon2006"):
        result = remove_highlights(image, mask, method=method)
        expected = linear_to_srgb(np.clip(ours(method, crop), 0, 1))
        assert np.array_equal(result.image[6:30, 8:40][mask[6:30, 8:40]], expected[mask[6:30, 8:40]]), method
        assert np.array_equal(result.image[~mask], image[~mask]) and result.method == method
    result = remove_highlights(image, mask, method="akashi2016", max_iter=20, seed=3)
    assert result.params["iterations"] == 20 and result.params["seed"] == 3
    assert np.array_equal(result.image[~mask], image[~mask])


# Four body colours of varied chromaticity (red, green, blue, yellow). Their specular-invariant
# maximum chromaticities lambda_max (Yang 2010) are 1.0, 0.84, 0.68 and 0.52: 4 sigma_r apart, so the
# bilateral filter does not mix neighbouring colours (an assumption of Yang's method).
COLOURS = [(0.9, 0.18, 0.18), (0.317, 0.9, 0.18), (0.18, 0.518, 0.9), (0.844, 0.9, 0.18)]
# Near-white enamel tones (scenes/default.toml's enamel_color range): diffuse ~ specular chromaticity.
ENAMEL = [(0.86, 0.82, 0.72), (0.84, 0.80, 0.68), (0.88, 0.83, 0.74), (0.85, 0.81, 0.70)]


def dichromatic(colours, *, h=120, w=160, seed=0, peak=0.4):
    """A dichromatic image built from known layers, in linear RGB, coded to sRGB 8-bit.

    Diffuse: four quadrants of constant body colour under smooth shading (max channel 0.2-0.5).
    Specular: one white Gaussian lobe (sigma 5 px, `peak` linear) inside each quadrant.

    Returns (image, diffuse) as (h, w, 3) uint8 sRGB and the (h, w) bool specular region (lobe > 0.01).
    """
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    shade = 0.35 + 0.15 * np.cos((xx / w - 0.5) * 2) * np.cos((yy / h - 0.5) * 2)
    colours = np.asarray(colours, np.float32)
    albedo = colours[(yy >= h / 2).astype(int) * 2 + (xx >= w / 2).astype(int)]
    diffuse = shade[..., None] * albedo / albedo.max(-1, keepdims=True)
    rng = np.random.default_rng(seed)
    lobe = np.zeros((h, w), np.float32)
    for cy in (h / 4, 3 * h / 4):
        for cx in (w / 4, 3 * w / 4):
            cx2, cy2 = cx + rng.uniform(-5, 5), cy + rng.uniform(-5, 5)
            lobe += peak * np.exp(-((xx - cx2) ** 2 + (yy - cy2) ** 2) / (2 * 5.0 ** 2))
    return linear_to_srgb(diffuse + lobe[..., None]), linear_to_srgb(diffuse), lobe > 0.01


def test_the_published_methods_are_registered_by_name():
    assert set(FAITHFUL) | set(ENAMEL_VARIANTS) | {"command"} <= set(available_highlight_methods())


def test_srgb_coding_round_trips_every_8bit_value():
    values = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, -1)
    assert np.array_equal(linear_to_srgb(srgb_to_linear(values)), values)


@pytest.mark.parametrize("method", ENAMEL_VARIANTS)
def test_enamel_variant_recovers_the_diffuse_layer_of_a_dichromatic_image(method, tmp_path):
    image, diffuse, specular = dichromatic(COLOURS)
    before = np.abs(image.astype(float) - diffuse)[specular].mean()
    options = dict(OPTIONS[method])
    if method == "yang2010-enamel":
        options["tol"] = 1e-3     # run the iteration to convergence
    out = remove_highlights(image, None, method=method, **options).image
    error = np.abs(out.astype(float) - diffuse)
    # bound: mean abs error < 1/255 in the specular regions (input: ~23/255), 99th percentile < 4/255
    # (8-bit coding of the input and the truth is the error left), and the diffuse-only pixels kept
    # (mean < 1/255).
    if not (error[specular].mean() < 1.0 and np.percentile(error[specular], 99) < 4.0
            and error[~specular].mean() < 1.0):
        cv2.imwrite(str(tmp_path / f"{method}.png"), np.hstack([image, out, diffuse])[..., ::-1])
        pytest.fail(f"{method}: error in highlights mean {error[specular].mean():.2f}/255, p99 "
                    f"{np.percentile(error[specular], 99):.1f}, elsewhere {error[~specular].mean():.2f}"
                    f" (input {before:.1f}); panels in {tmp_path}")
    assert before > 15


@pytest.mark.parametrize("method", ENAMEL_VARIANTS)
def test_enamel_variant_detects_the_specular_lobes(method):
    image, diffuse, specular = dichromatic(COLOURS)
    result = remove_highlights(image, None, method=method, **OPTIONS[method])
    strong = specular & (np.abs(image.astype(int) - diffuse).max(-1) > 30)   # > 30/255 of highlight
    assert (result.detected & strong).sum() / strong.sum() > 0.9
    assert (result.detected & ~specular).sum() / max(result.detected.sum(), 1) < 0.05


@pytest.mark.parametrize("method", ENAMEL_VARIANTS + FAITHFUL[:4])
def test_method_on_near_white_enamel_is_measured_not_trusted(method, capsys):
    """Documents the ill-posedness (`recon.highlight_methods`): diffuse and specular chromaticities nearly
    coincide.

    Measured here (mean abs error in the highlights, /255; input 17.4; noise-free / with 0.3% linear
    Gaussian noise): yang2010-enamel 4.6 / 5.7, shen2013-enamel 4.6 / 5.6, dichromatic-lsq 5.5 / 11.8,
    against < 1 on the coloured image. The papers' methods: yang2010 17.4 / 17.4 (the filter raises no
    pixel by the paper's 0.03: it stops at once), shen2013 17.4 / 17.4 (no pixel's range exceeds the
    mean minimum: no cluster gets a ratio), shen2009 5.2 / 5.2, shen2008 17.0 / 16.1. No bound is
    asserted; rendered teeth are scored by `toothbench highlight`.
    """
    for noise_seed, label in ((None, "clean"), (1, "noisy")):
        image, diffuse, specular = dichromatic(ENAMEL)
        if noise_seed is not None:
            rng = np.random.default_rng(noise_seed)
            image = linear_to_srgb(srgb_to_linear(image) + rng.normal(0, 0.003, image.shape))
        out = remove_highlights(image, None, method=method, **OPTIONS.get(method, {})).image
        error = np.abs(out.astype(float) - diffuse)[specular].mean()
        before = np.abs(image.astype(float) - diffuse)[specular].mean()
        with capsys.disabled():
            print(f"\n[enamel, {label}] {method}: highlight MAE {error:.2f}/255 (input {before:.2f})")
        assert np.isfinite(error) and out.shape == image.shape


@pytest.mark.parametrize("method", ENAMEL_VARIANTS + FAITHFUL)
def test_method_leaves_pixels_outside_the_mask_unchanged(method):
    image, _, _ = dichromatic(COLOURS)
    mask = np.zeros(image.shape[:2], bool)
    mask[10:50, 20:70] = True
    options = {"max_iter": 30} if method == "akashi2016" else {}
    out = remove_highlights(image, mask, method=method, **options).image
    assert np.array_equal(out[~mask], image[~mask])
    empty = remove_highlights(image, np.zeros_like(mask), method=method)
    assert np.array_equal(empty.image, image) and not empty.detected.any()


@pytest.mark.parametrize("method, option, value, match", [
    ("yang2010", "sigma_s_share", 0.0, "sigma_s_share=0.0; expected a number above 0"),
    ("yang2010", "max_iter", 0, "max_iter=0; expected at least 1"),
    ("shen2013", "th_percent", 1.0, r"th_percent=1.0; expected a share in \[0, 1\)"),
    ("shen2013", "th_chroma", -0.1, "th_chroma=-0.1; expected a number above 0"),
    ("shen2009", "nu", -1.0, "nu=-1.0; expected a number >= 0"),
    ("shen2009", "region_share", 1.0, r"region_share=1.0; expected a number in \(0, 1.0\)"),
    ("shen2009", "ring_px", 0, "ring_px=0; expected at least 1"),
    ("shen2008", "threshold_chroma", 0.0, "threshold_chroma=0.0; expected a number above 0"),
    ("shen2008", "dark", 1.5, r"dark=1.5; expected a number in \(0, 1.0\)"),
    ("akashi2016", "n_colours", 0, "n_colours=0; expected at least 1"),
    ("akashi2016", "lam", -1.0, "lam=-1.0; expected a number >= 0"),
    ("akashi2016", "max_iter", -1, "max_iter=-1; expected at least 0"),
    ("akashi2016", "tol", 0.0, "tol=0.0; expected a number above 0"),
    ("yamamoto2019", "base", "nope", r"base='nope'; expected one of \['shen2008'"),
    ("yamamoto2019", "omega", 1.5, r"omega=1.5; expected a weight in \[0, 1\]"),
    ("yamamoto2019", "max_iter", 0, "max_iter=0; expected at least 1"),
    ("yamamoto2019", "k", 0.0, "k=0.0; expected a number above 0"),
    ("tan2005", "lambda_", 0.3, r"lambda_=0.3; expected a maximum chromaticity in \(1/3, 1\)"),
    ("tan2005", "epsilon_step", 0.0, "epsilon_step=0.0; expected a number above 0"),
    ("tan2005", "noise", -0.1, "noise=-0.1; expected a number >= 0"),
    ("yoon2006", "threshold_r", -0.1, "threshold_r=-0.1; expected a number >= 0"),
    ("yoon2006", "min_step", 0.0, "min_step=0.0; expected a number above 0"),
    ("yoon2006", "max_passes", 0, "max_passes=0; expected at least 1"),
    ("yang2010-enamel", "sigma_r", 0.0, "sigma_r=0.0"),
    ("yang2010-enamel", "max_iter", 0, "max_iter=0"),
    ("shen2013-enamel", "n_clusters", 0, "n_clusters=0"),
    ("shen2013-enamel", "ratio_percentile", 100.0, "ratio_percentile=100"),
    ("dichromatic-lsq", "n_colours", 0, "n_colours=0"),
    ("dichromatic-lsq", "saturated_percentile", 100.0, "saturated_percentile=100"),
])
def test_bad_options_raise_input_error(method, option, value, match):
    image, _, _ = dichromatic(COLOURS, h=20, w=20)
    with pytest.raises(InputError, match=f"'{method}': {match}" if option != "base" else match):
        remove_highlights(image, None, method=method, **{option: value})


@pytest.mark.parametrize("method", FAITHFUL)
def test_bad_image_raises_input_error(method):
    with pytest.raises(InputError, match="expected \\(H, W, 3\\) uint8"):
        remove_highlights(np.zeros((8, 8), np.uint8), None, method=method)


SEPARATE = {"yang2010": yang2010_separate, "shen2013": shen2013_separate, "shen2009": shen2009_separate,
            "shen2008": shen2008_separate, "akashi2016": akashi2016_separate,
            "yamamoto2019": lambda rgb: yamamoto2019_refine(rgb, rgb), "tan2005": tan2005_separate,
            "yoon2006": yoon2006_separate}


@pytest.mark.parametrize("method", FAITHFUL)
def test_float_functions_refuse_other_than_an_rgb_image_in_0_1(method):
    with pytest.raises(InputError, match=rf"{method}: rgb is \(4, 4\); expected \(h, w, 3\) with h, w >= 2"):
        SEPARATE[method](np.zeros((4, 4)))
    with pytest.raises(InputError, match=rf"{method}: rgb is \(1, 4, 3\); expected \(h, w, 3\)"):
        SEPARATE[method](np.zeros((1, 4, 3)))
    with pytest.raises(InputError, match=r"values in \[255, 255\]; expected floats in \[0, 1\]: divide"):
        SEPARATE[method](np.full((4, 4, 3), 255.0))
    with pytest.raises(InputError, match=r"rgb holds NaN; expected floats in \[0, 1\]"):
        SEPARATE[method](np.full((4, 4, 3), np.nan))


def test_akashi2016_and_yamamoto2019_check_their_extra_inputs():
    rgb = np.full((4, 5, 3), 0.5)
    with pytest.raises(InputError, match=r"init shapes \(7, 5, 4\), \(3, 6\); expected H \(7, 4, 5\)"):
        akashi2016_separate(rgb, init=(np.ones((7, 5, 4)), np.ones((3, 6))))
    with pytest.raises(InputError, match="init holds values <= 0; multiplicative updates need a positive"):
        akashi2016_separate(rgb, init=(np.zeros((7, 4, 5)), np.ones((3, 6))))
    with pytest.raises(InputError, match=r"diffuse is \(4, 4, 3\), expected \(4, 5, 3\) to match rgb"):
        yamamoto2019_refine(rgb, np.zeros((4, 4, 3)))


def test_the_helpers_follow_the_reference_tie_and_threshold_rules():
    # two regions of equal size: the one met first down the columns (the right-hand one starts in
    # row 0, the left-hand one in row 3, but the left one's column comes first)
    found = np.zeros((6, 6), bool)
    found[3:5, 0:2] = True
    found[0:2, 3:5] = True
    assert largest_region(found)[3, 0] and not largest_region(found)[0, 3]
    # Otsu's level as GNU Octave 7.3's image package 2.14 computes it, otsuthresh(imhist(v)) (values
    # printed by Octave): two grey levels (every split between them is optimal: their mean), and the
    # squares of 500 Weyl numbers
    assert otsu_level(np.r_[np.full(50, 40 / 255), np.full(50, 200 / 255)]) == 0.46862745098039216
    assert otsu_level(weyl_uniform(500) ** 2) == 0.40784313725490196


def test_command_method_runs_an_external_program(tmp_path):
    script = tmp_path / "invert.py"
    script.write_text("import sys, cv2\nimage = cv2.imread(sys.argv[1])\n"
                      "cv2.imwrite(sys.argv[2], 255 - image)\n")
    image, _, _ = dichromatic(COLOURS, h=24, w=32)
    out = remove_highlights(image, None, method="command", template=f"{{python}} {script} {{in}} {{out}}")
    assert np.array_equal(out.image, 255 - image) and out.method == "command"


def test_command_method_errors_name_the_problem(tmp_path):
    image, _, _ = dichromatic(COLOURS, h=24, w=32)
    with pytest.raises(InputError, match="must contain \\{in\\} and"):
        remove_highlights(image, None, method="command", template="cp {in} x.png")
    with pytest.raises(InputError, match="exit status 3"):
        remove_highlights(image, None, method="command",
                          template=f"{sys.executable} -c 'import sys; sys.exit(3)' {{in}} {{out}}")
    with pytest.raises(InputError, match="wrote no readable image"):
        remove_highlights(image, None, method="command", template="true {in} {out}")
    with pytest.raises(InputError, match=r"unknown placeholder\(s\) \['nope'\]"):
        remove_highlights(image, None, method="command", template="true {in} {out} {nope}")
    with pytest.raises(InputError, match="highlight method 'command': could not start '/no/such/program'"):
        remove_highlights(image, None, method="command", template="/no/such/program {in} {out}")


@pytest.mark.parametrize("name", [m for m in available_highlight_methods()
                                  if m not in ("command", "onnx", "toothbench-cnn")])
def test_every_classical_method_leaves_a_black_image_black_without_nan(name):
    # no neighbour to compare, no colour to factorise: yoon2006 indexed an empty pair list and
    # akashi2016 divided 0 by 0 here
    black = np.zeros((24, 32, 3), np.uint8)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        result = remove_highlights(black, None, method=name)
    assert result.image.shape == black.shape and result.image.max() == 0
