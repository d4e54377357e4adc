"""The published highlight-removal methods (recon.highlight_methods), checked where their assumptions
hold: synthetic dichromatic images, linear RGB, white specular, locally constant body colours."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from recon.highlight import remove_highlights
from recon.highlight_methods.registry import available_highlight_methods
from recon.highlight_methods._common import linear_to_srgb, srgb_to_linear
from synth.core.errors import InputError

PUBLISHED = ("yang2010", "shen2013", "shen2008")
OPTIONS = {"yang2010": {}, "shen2013": {"n_clusters": 4}, "shen2008": {"n_colours": 4}}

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
    assert set(PUBLISHED) | {"command"} <= set(available_highlight_methods())


def test_srgb_coding_round_trips_every_8bit_value():
    values = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, -1)
    assert np.array_equal(linear_to_srgb(srgb_to_linear(values)), values)


@pytest.mark.parametrize("method", PUBLISHED)
def test_method_recovers_the_diffuse_layer_of_a_dichromatic_image(method, tmp_path):
    image, diffuse, specular = dichromatic(COLOURS)
    before = np.abs(image.astype(float) - diffuse)[specular].mean()
    options = dict(OPTIONS[method])
    if method == "yang2010":
        options["tol"] = 1e-3     # run the iteration to convergence
    out = remove_highlights(image, None, method=method, **options).image
    error = np.abs(out.astype(float) - diffuse)
    # bound: mean abs error < 1/255 in the specular regions (input: ~23/255), 99th percentile < 4/255
    # (8-bit coding of the input and the truth is the error left), and the diffuse-only pixels kept
    # (mean < 1/255).
    if not (error[specular].mean() < 1.0 and np.percentile(error[specular], 99) < 4.0
            and error[~specular].mean() < 1.0):
        import cv2

        cv2.imwrite(str(tmp_path / f"{method}.png"), np.hstack([image, out, diffuse])[..., ::-1])
        pytest.fail(f"{method}: error in highlights mean {error[specular].mean():.2f}/255, p99 "
                    f"{np.percentile(error[specular], 99):.1f}, elsewhere {error[~specular].mean():.2f}"
                    f" (input {before:.1f}); panels in {tmp_path}")
    assert before > 15


@pytest.mark.parametrize("method", PUBLISHED)
def test_method_detects_the_specular_lobes(method):
    image, diffuse, specular = dichromatic(COLOURS)
    result = remove_highlights(image, None, method=method, **OPTIONS[method])
    strong = specular & (np.abs(image.astype(int) - diffuse).max(-1) > 30)   # > 30/255 of highlight
    assert (result.detected & strong).sum() / strong.sum() > 0.9
    assert (result.detected & ~specular).sum() / max(result.detected.sum(), 1) < 0.05


@pytest.mark.parametrize("method", PUBLISHED)
def test_method_on_near_white_enamel_is_measured_not_trusted(method, capsys):
    """Documents the ill-posedness (`recon.highlight_methods`): diffuse and specular chromaticities nearly
    coincide.

    Measured here (mean abs error in the highlights, /255; input 17.4; noise-free / with 0.3% linear
    Gaussian noise): yang2010 4.6 / 5.7, shen2013 4.6 / 5.6, shen2008 5.5 / 11.8, against < 1 on the
    coloured image. No bound is asserted; rendered teeth are scored by `toothbench highlight`.
    """
    for noise_seed, label in ((None, "clean"), (1, "noisy")):
        image, diffuse, specular = dichromatic(ENAMEL)
        if noise_seed is not None:
            rng = np.random.default_rng(noise_seed)
            image = linear_to_srgb(srgb_to_linear(image) + rng.normal(0, 0.003, image.shape))
        out = remove_highlights(image, None, method=method, **OPTIONS[method]).image
        error = np.abs(out.astype(float) - diffuse)[specular].mean()
        before = np.abs(image.astype(float) - diffuse)[specular].mean()
        with capsys.disabled():
            print(f"\n[enamel, {label}] {method}: highlight MAE {error:.2f}/255 (input {before:.2f})")
        assert np.isfinite(error) and out.shape == image.shape


@pytest.mark.parametrize("method", PUBLISHED)
def test_method_leaves_pixels_outside_the_mask_unchanged(method):
    image, _, _ = dichromatic(COLOURS)
    mask = np.zeros(image.shape[:2], bool)
    mask[10:50, 20:70] = True
    out = remove_highlights(image, mask, method=method).image
    assert np.array_equal(out[~mask], image[~mask])
    empty = remove_highlights(image, np.zeros_like(mask), method=method)
    assert np.array_equal(empty.image, image) and not empty.detected.any()


@pytest.mark.parametrize("method, option, value, match", [
    ("yang2010", "sigma_r", 0.0, "sigma_r=0.0"),
    ("yang2010", "max_iter", 0, "max_iter=0"),
    ("shen2013", "n_clusters", 0, "n_clusters=0"),
    ("shen2013", "ratio_percentile", 100.0, "ratio_percentile=100"),
    ("shen2008", "n_colours", 0, "n_colours=0"),
    ("shen2008", "saturated_percentile", 100.0, "saturated_percentile=100"),
])
def test_bad_options_raise_input_error(method, option, value, match):
    image, _, _ = dichromatic(COLOURS, h=20, w=20)
    with pytest.raises(InputError, match=match):
        remove_highlights(image, None, method=method, **{option: value})


def test_bad_image_raises_input_error():
    with pytest.raises(InputError, match="expected \\(H, W, 3\\) uint8"):
        remove_highlights(np.zeros((8, 8), np.uint8), None, method="yang2010")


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
