"""The compiled paths of two highlight methods against direct computations written out here:
yamamoto2019's window search and refinement (equal, bit for bit) and yang2010-enamel's joint bilateral
filter (its B-spline Gaussian against OpenCV's 65-tap GaussianBlur, within the stated bounds)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from recon.highlight import remove_highlights
from recon.highlight_methods._common import (
    channel_max,
    channel_min,
    channel_sum,
    linear_to_srgb,
    prepare,
)
from recon.highlight_methods.shen2013 import shen2013_separate
from recon.highlight_methods.yamamoto2019 import _GREY, _most_similar, otsu_level, yamamoto2019_refine
from recon.highlight_methods.yang2010 import _JointBilateral, _spatial_design, joint_bilateral
from synth.core.errors import InputError


# --- yamamoto2019: the search and the refinement, bit for bit -------------------------------------

def reference_most_similar(rgb, consistency, rows, cols, half, omega):
    """Each window in column-major order (cut to the image), strict improvement: the first minimiser."""
    h, w, _ = rgb.shape
    found = []
    for r, c in zip(rows, cols):
        best, at = np.inf, (r, c)
        for qc in range(c - half, c + half + 1):
            for qr in range(r - half, r + half + 1):
                if 0 <= qr < h and 0 <= qc < w:
                    d = rgb[r, c] - rgb[qr, qc]
                    phi = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) * omega + consistency[qr, qc]
                    if phi < best:
                        best, at = phi, (qr, qc)
        found.append(at)
    return np.array(found, int).reshape(-1, 2).T


def columns_first(rgb):
    return np.ascontiguousarray(rgb.transpose(2, 1, 0))


@pytest.mark.parametrize("shape, half", [((12, 17), 3), ((9, 7), 20), ((16, 16), 0)])
def test_window_search_equals_the_search_written_out(shape, half):
    rng = np.random.default_rng(1)
    # 4 levels a channel and a consistency that is often 0: many exact ties and zeros
    rgb = rng.integers(0, 4, shape + (3,)) / 3.0
    consistency = np.where(rng.random(shape) < 0.5, 0.0, rng.random(shape) * 0.01)
    rows, cols = np.nonzero(rng.random(shape) < 0.4)
    expected = reference_most_similar(rgb, consistency, rows, cols, half, 0.3)
    got = _most_similar(columns_first(rgb), consistency, rows, cols, half=half, omega=0.3)
    assert np.array_equal(got[0], expected[0]) and np.array_equal(got[1], expected[1])
    # a case that can fail: some pixel's answer is not the pixel itself
    assert half == 0 or np.any((expected[0] != rows) | (expected[1] != cols))


def reference_refine(rgb, diffuse, omega=0.3, k=10.0, epsilon=0.2, max_iter=5):
    """yamamoto2019_refine written with plain numpy and `reference_most_similar`."""
    kernel = np.full((3, 3), -k / 9)
    kernel[1, 1] = 1 + k - k / 9

    def emphasise(image):
        return np.clip(cv2.filter2D(image, cv2.CV_64F, kernel, borderType=cv2.BORDER_REFLECT), 0, 1)

    theta = emphasise(rgb)
    current, previous = diffuse.copy(), diffuse.copy()
    specular = np.clip(rgb - current, 0, 1)
    iterations = 0
    while True:
        up_d = emphasise(current)
        up = np.clip(up_d + emphasise(specular), 0, 1)
        errors = (up_d > theta).all(-1)
        n_specular = int(((specular @ _GREY) > otsu_level(specular[..., 0])).sum())
        if n_specular == 0:
            break
        window = 2 * int(np.ceil(np.sqrt(n_specular) / 2)) + 1
        half = (window + 1) // 2 - 1
        rows, cols = np.nonzero(errors)
        consistency = (1 - omega) * ((theta - up) ** 2).sum(-1)
        best_r, best_c = reference_most_similar(rgb, consistency, rows, cols, half, omega)
        current[rows, cols] = previous[best_r, best_c]
        iterations += 1
        specular = np.clip(rgb - current, 0, 1)
        if np.sqrt(np.mean((current - previous) ** 2)) < epsilon or iterations >= max_iter:
            break
        previous = current.copy()
    return current


@pytest.mark.parametrize("epsilon, max_iter", [(0.2, 5), (1e-12, 3)])
def test_refinement_equals_the_refinement_written_out(epsilon, max_iter):
    rng = np.random.default_rng(2)
    h, w = 24, 30
    yy, xx = np.mgrid[:h, :w]
    body = np.stack([0.5 + 0.2 * np.sin(xx / 5), 0.4 + 0.1 * np.cos(yy / 4), 0.3 + 0 * xx], -1)
    lobe = 0.4 * np.exp(-((xx - 14) ** 2 + (yy - 11) ** 2) / 18.0)
    rgb = np.clip(body + lobe[..., None] + rng.normal(0, 0.01, body.shape), 0, 1)
    diffuse = shen2013_separate(rgb).diffuse
    got = yamamoto2019_refine(rgb, diffuse, epsilon=epsilon, max_iter=max_iter)
    assert got.info["corrected"] > 0                  # the search ran
    assert got.info["iterations"] == (1 if epsilon == 0.2 else max_iter)
    assert np.array_equal(got.diffuse, reference_refine(rgb, diffuse, epsilon=epsilon, max_iter=max_iter))


# --- yang2010-enamel: the joint bilateral filter ---------------------------------------------------

def reference_joint_bilateral(values, guide, sigma_s_px, sigma_r, weight):
    """The piecewise-linear filter with OpenCV's Gaussian on whole float64 images."""
    used = guide[weight > 0]
    lo, hi = np.percentile(used, [0.5, 99.5])
    n = max(2, int(np.ceil((hi - lo) / sigma_r)) + 1)
    levels = np.linspace(lo, hi if hi > lo else lo + sigma_r, n)
    position = np.clip((guide - lo) / (levels[1] - levels[0]), 0, n - 1)
    out = np.zeros(values.shape)
    for k, level in enumerate(levels):
        wk = weight * np.exp(-0.5 * ((guide - level) / sigma_r) ** 2)
        num = cv2.GaussianBlur(wk * values, (0, 0), sigma_s_px, borderType=cv2.BORDER_REFLECT)
        den = cv2.GaussianBlur(wk, (0, 0), sigma_s_px, borderType=cv2.BORDER_REFLECT)
        layer = np.where(den > 1e-8, num / np.maximum(den, 1e-8), values)
        out += np.clip(1 - np.abs(position - k), 0, None) * layer
    return out


def random_guide(rng, shape):
    guide = cv2.GaussianBlur(rng.uniform(0.1, 0.5, shape), (0, 0), 2.0)
    return guide + rng.normal(0, 0.01, shape)


@pytest.mark.parametrize("shape, sigma", [((40, 57), 8.0), ((13, 9), 8.0), ((2, 3), 8.0), ((30, 44), 3.0),
                                          ((30, 44), 5.5), ((70, 90), 12.0)])
def test_joint_bilateral_matches_the_filter_with_opencvs_gaussian(shape, sigma):
    rng = np.random.default_rng(3)
    guide = random_guide(rng, shape)
    weight = (rng.random(shape) > 0.1).astype(float)
    values = rng.uniform(0.3, 0.6, shape)
    expected = reference_joint_bilateral(values, guide, sigma, 0.04, weight)
    got = joint_bilateral(values.astype(np.float32), guide.astype(np.float32), sigma_s_px=sigma, sigma_r=0.04,
                          weight=weight.astype(np.float32))
    # measured: <= 8.5e-6 (sigma 3, the direct kernel: 1.7e-7, float32 rounding); the values span 0.3
    assert np.abs(got - expected).max() < 2e-5


@pytest.mark.parametrize("sigma", [4.0, 5.0, 8.0, 12.0])
def test_the_spatial_blur_is_opencvs_gaussian_within_its_bound(sigma):
    """A constant guide leaves one layer: the filter is blur(values) / blur(1), here of a point at a
    corner, on an edge and inside (the borders reflect as OpenCV's)."""
    h, w = 70, 83
    bilateral = _JointBilateral(np.full((h, w), 0.2, np.float32), sigma_s_px=sigma, sigma_r=0.04)
    assert _spatial_design(sigma)[0] >= 2    # the B-spline grid, not the direct kernel
    for point in ((0, 0), (35, 0), (30, 40), (31, 41), (69, 60)):
        values = np.zeros((h, w), np.float32)
        values[point] = 1.0
        expected = cv2.GaussianBlur(values, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
        # _spatial_design: <= 7e-4 of the peak along each axis; measured <= 1.34e-3 of it in 2-D
        assert np.abs(bilateral.filter(values) - expected).max() < 2e-3 * expected.max()


def test_raise_to_is_max_of_the_values_and_the_filter_and_keeps_its_copy():
    rng = np.random.default_rng(4)
    shape = (37, 51)
    guide = random_guide(rng, shape).astype(np.float32)
    at = rng.random(shape) > 0.2
    bilateral = _JointBilateral(guide, sigma_s_px=8.0, sigma_r=0.04, weight=at.astype(np.float32), at=at)
    values = rng.uniform(0.3, 0.6, shape).astype(np.float32)
    expected = values.copy()
    for _ in range(3):                      # the second and third calls use the copy the first kept
        step = np.maximum(expected, bilateral.filter(expected))
        rise = float((step - expected).max())
        assert bilateral.raise_to(values) == rise and rise > 0
        expected = step
        assert np.array_equal(values, expected)
    full = _JointBilateral(guide, sigma_s_px=8.0, sigma_r=0.04, weight=at.astype(np.float32))
    filtered = bilateral.filter(values)
    assert np.array_equal(filtered[~at], values[~at])                  # outside `at`: the values back
    assert np.array_equal(filtered[at], full.filter(values)[at])       # inside: the whole filter's
    with pytest.raises(InputError, match="C-contiguous float32"):
        bilateral.raise_to(values.astype(np.float64))


def reference_yang2010_enamel(image, sigma_s_px=8.0, sigma_r=0.04, tol=0.003, max_iter=50):
    """yang2010-enamel on the whole image, with `reference_joint_bilateral`."""
    rgb = prepare(image, None, linear=True).rgb.astype(np.float64)
    total = channel_sum(rgb)
    valid = total > 3e-6
    sigma = rgb / np.maximum(total, 1e-6)[..., None]
    s_min, s_max = channel_min(sigma), channel_max(sigma)
    lam = np.where(1 - 3 * s_min > 1e-6, (s_max - s_min) / np.maximum(1 - 3 * s_min, 1e-6), 0.0)
    s_max = np.where(valid, s_max, 1 / 3)
    for _ in range(max_iter):
        filtered = reference_joint_bilateral(s_max, lam, sigma_s_px, sigma_r, valid.astype(float))
        raised = np.where(valid, np.maximum(s_max, filtered), s_max)
        change, s_max = (raised - s_max).max(), raised
        if change < tol:
            break
    denom = 3 * s_max - 1
    spec = np.where(valid & (denom > 1e-3), (s_max * total - channel_max(rgb)) / np.maximum(denom, 1e-3), 0)
    return linear_to_srgb(rgb - np.clip(spec, 0, channel_min(rgb))[..., None])


def test_yang2010_enamel_matches_the_iteration_with_opencvs_gaussian():
    rng = np.random.default_rng(5)
    h, w = 60, 80
    yy, xx = np.mgrid[:h, :w]
    body = np.where((xx < 40)[..., None], [0.55, 0.42, 0.30], [0.35, 0.30, 0.45])
    body = body * (0.8 + 0.2 * yy / h)[..., None]
    lobes = (0.3 * np.exp(-((xx - 20) ** 2 + (yy - 25) ** 2) / 20)
             + 0.25 * np.exp(-((xx - 60) ** 2 + (yy - 40) ** 2) / 30))
    image = linear_to_srgb(body + lobes[..., None] + rng.normal(0, 0.002, body.shape))
    got = remove_highlights(image, None, method="yang2010-enamel").image.astype(int)
    expected = reference_yang2010_enamel(image).astype(int)
    assert np.abs(got - image).max() > 20                   # it removed highlights
    assert np.abs(got - expected).max() <= 1 and np.mean(got != expected) < 1e-3     # measured: equal
