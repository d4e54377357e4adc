"""Yang, Wang & Ahuja 2010: real-time highlight removal by bilateral filtering of the maximum chromaticity.

With chromaticity ``sigma_c = I_c / sum(I)`` the diffuse pixels of one body colour share their
maximum chromaticity ``Lambda_max``; specular light (white) lowers ``sigma_max`` towards 1/3. The
approximate diffuse chromaticity ``lambda_c = (sigma_c - sigma_min) / (1 - 3 sigma_min)`` does not
depend on the specular amount, so a joint bilateral filter of ``sigma_max`` guided by ``lambda_max``
only averages pixels of the same body colour. Iterating ``sigma_max <- max(sigma_max,
JBF(sigma_max; lambda_max))`` spreads each colour's diffuse maximum chromaticity into its highlights;
the iteration stops when the filter raises no pixel by more than `threshold` (the paper's 0.03; the
test comes before the update). The specular amount then follows from the dichromatic model::

    s = (max_c I_c - sigma_max * sum(I)) / (1 - 3 sigma_max),     D = clip(I - s, 0, 1)

Two methods:

- ``yang2010`` (`yang2010_separate`): the paper, with the parameters of the authors' C++ and of the
  SIHR toolbox: spatial sigma 0.25 x the image's smaller side, range sigma 0.04, threshold 0.03. The
  joint bilateral filter is the bilateral grid of Chen, Paris & Durand (2007) with sampling equal to
  the sigmas (the filter SIHR uses; the paper uses Yang's O(1) filter, another approximation of the
  same filter). ``s`` is not clipped (the paper's formula), ``D`` is clipped to [0, 1] per channel.
  It matches SIHR's ``Yang2010.m`` on tests/recon/data/sihr to >= 40 dB (README, highlight table).
- ``yang2010-enamel`` (`yang2010_enamel`): tuned for enamel crops, not the paper. Changed: a fixed
  spatial sigma in pixels (8), the filter's weights restricted to the tooth mask, the threshold 0.003
  (0.03 leaves 4.4/255 mean error in the highlights of the synthetic test images against 0.85/255),
  the test after the update, and ``s`` clipped to [0, min_c I_c] so that ``D`` stays >= 0 without
  per-channel clipping; the filter is a piecewise-linear one (Durand & Dorsey 2002, as Yang's O(1)).

Limits (measured in tests/recon/test_highlight_methods.py): where the body colour is near white
(enamel), ``3 Lambda_max - 1`` is small, so small chromaticity errors (noise, 8-bit coding) become
large errors in ``s``: the method is ill-posed there (see `recon.highlight_methods`).

References
----------
Yang Q, Wang S, Ahuja N. Real-time specular highlight removal using bilateral filtering. ECCV 2010,
LNCS 6314, 87-100 (the specular-invariant lambda_max, the iterated joint bilateral filter).
Chen J, Paris S, Durand F. Real-time edge-aware image processing with the bilateral grid. SIGGRAPH 2007.
Yang Q, Tan KH, Ahuja N. Real-time O(1) bilateral filtering. CVPR 2009.
Durand F, Dorsey J. Fast bilateral filtering for the display of high-dynamic-range images.
SIGGRAPH 2002.
Ramos V. SIHR: a MATLAB/GNU Octave toolbox for single image highlight removal. J Open Source
Software 2020, 5(45):1822 (the reference implementation compared with: tests/recon/data/sihr).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from recon.highlight_methods._common import (
    Separation,
    channel_max,
    channel_min,
    channel_sum,
    check_positive,
    check_rgb,
    finish,
    prepare,
    run_separation,
)
from recon.highlight_methods.registry import HighlightResult, register_highlight_method
from synth.core.errors import InputError

__all__ = ["yang2010", "yang2010_separate", "yang2010_enamel", "bilateral_grid", "joint_bilateral"]

_EPS = 1e-6


def _round_half_up(x: np.ndarray) -> np.ndarray:
    # MATLAB's round (half away from zero) for the non-negative grid coordinates
    return np.floor(x + 0.5).astype(np.int64)


class _BilateralGrid:
    """The bilateral grid of one guide image: what does not depend on the values, computed once."""

    def __init__(self, guide: np.ndarray, *, sigma_s_px: float, sigma_r: float, guide_min: float,
                 guide_max: float):
        guide = np.asarray(guide, np.float64)
        h, w = guide.shape
        pad = 3            # floor(2 * derived sigma) + 1, derived sigma = sigma / sampling = 1 cell
        self.shape = (int(np.floor((h - 1) / sigma_s_px)) + 1 + 2 * pad,
                      int(np.floor((w - 1) / sigma_s_px)) + 1 + 2 * pad,
                      int(np.floor((guide_max - guide_min) / sigma_r)) + 1 + 2 * pad)
        gw, gd = self.shape[1:]
        rows, cols = np.arange(h) / sigma_s_px, np.arange(w) / sigma_s_px
        depth = (guide - guide_min) / sigma_r
        self.cell = (((_round_half_up(rows)[:, None] + pad) * gw + _round_half_up(cols)[None, :] + pad) * gd
                     + _round_half_up(depth) + pad).ravel()
        self.count = self._blur(np.bincount(self.cell, minlength=int(np.prod(self.shape))).astype(float))
        # trilinear interpolation at (row / s + pad, col / s + pad, guide / r + pad): the corner
        # below each pixel, the 8 corners as offsets from it, the weights separable in space
        r, c, d = rows + pad, cols + pad, depth + pad
        r0, c0, d0 = np.floor(r).astype(np.int64), np.floor(c).astype(np.int64), np.floor(d).astype(np.int64)
        self.base = ((r0 * gw)[:, None] + c0[None, :]) * gd + d0
        self.fd = d - d0
        fr, fc = (r - r0)[:, None], (c - c0)[None, :]
        self.spatial = [(dr * gw * gd + dc * gd, wr * wc) for dr, wr in ((0, 1 - fr), (1, fr))
                        for dc, wc in ((0, 1 - fc), (1, fc))]

    def _blur(self, cells: np.ndarray) -> np.ndarray:
        grid = cells.reshape(self.shape)
        taps = np.exp(-0.5 * np.array([1.0, 0.0, 1.0]))           # the separable 3x3x3 Gaussian
        for axis in range(3):
            grid = ndimage.correlate1d(grid, taps, axis=axis, mode="constant")
        return grid.ravel()

    def filter(self, values: np.ndarray) -> np.ndarray:
        data = self._blur(np.bincount(self.cell, weights=np.asarray(values, np.float64).ravel(),
                                      minlength=self.count.size))
        grid = np.divide(data, self.count, out=np.zeros_like(data), where=self.count != 0)
        out = np.zeros(values.shape)
        for offset, weight in self.spatial:
            index = self.base + offset
            near = grid[index]
            out += weight * (near + self.fd * (grid[index + 1] - near))
        return out


def bilateral_grid(values: np.ndarray, guide: np.ndarray, *, sigma_s_px: float, sigma_r: float,
                   guide_min: float = 0.0, guide_max: float = 1.0) -> np.ndarray:
    """Joint bilateral filter of `values` guided by `guide`, by the bilateral grid.

    The pixels are summed into a 3-D grid (rows, columns, guide) with cells `sigma_s_px` x
    `sigma_s_px` x `sigma_r` (each pixel into its nearest cell), the sums and counts are blurred by the
    3x3x3 Gaussian of sigma one cell, divided, and read back at each pixel by trilinear interpolation.

    Parameters
    ----------
    values, guide : (h, w) float
    sigma_s_px : float
        Spatial sigma (and cell size), pixels.
    sigma_r : float
        Range sigma (and cell size), guide units.
    guide_min, guide_max : float
        The guide's range (the grid's extent along the guide).

    Returns
    -------
    (h, w) float64

    References
    ----------
    Chen, Paris & Durand, SIGGRAPH 2007 (module docstring); Paris S, Durand F, A fast approximation of
    the bilateral filter using a signal processing approach, ECCV 2006.
    """
    grid = _BilateralGrid(guide, sigma_s_px=sigma_s_px, sigma_r=sigma_r, guide_min=guide_min,
                          guide_max=guide_max)
    return grid.filter(values)


def yang2010_separate(rgb: np.ndarray, *, sigma_s_share: float = 0.25, sigma_r: float = 0.04,
                      threshold: float = 0.03, max_iter: int = 1000) -> Separation:
    """Yang et al. 2010 on a float image (module docstring), the reference's parameters as defaults.

    Parameters
    ----------
    rgb : (h, w, 3) float
        Linear RGB in [0, 1] (the dichromatic model is linear), white (or white-balanced) light.
    sigma_s_share : float
        Spatial sigma of the joint bilateral filter as a share of the image's smaller side (the
        authors' C++ and SIHR: 0.25).
    sigma_r : float
        Range sigma on ``lambda_max`` (the paper's 0.04).
    threshold : float
        Stop when the filter raises no pixel's ``sigma_max`` by more than this (the paper's 0.03).
    max_iter : int
        Iteration cap (the paper has none; 1000 is never reached on the test images).

    Returns
    -------
    Separation
        `info`: ``iterations`` (filter passes, the last one the one that changed nothing).

    Raises
    ------
    InputError
        If `rgb` is not an (h, w, 3) image in [0, 1] or an option is out of range.

    References
    ----------
    Yang, Wang & Ahuja, ECCV 2010 (module docstring).
    """
    rgb = check_rgb(rgb, method="yang2010")
    for name, value in (("sigma_s_share", sigma_s_share), ("sigma_r", sigma_r), ("threshold", threshold)):
        check_positive(name, value, method="yang2010")
    if int(max_iter) < 1:
        raise InputError(f"highlight method 'yang2010': max_iter={max_iter!r}; expected at least 1")
    total, i_max = channel_sum(rgb), channel_max(rgb)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_max = np.nan_to_num(i_max / total, nan=0.0)      # black pixels: sigma = 0
        s_min = np.nan_to_num(channel_min(rgb) / total, nan=0.0)
        # max_c lambda_c, lambda_c = (sigma_c - sigma_min) / (3 (1/3 - sigma_min)); grey pixels 1/3
        den = 3 * (1 / 3 - s_min)
        lam_max = np.where(den > 0, (s_max - s_min) / den, np.where(s_max == s_min, 1 / 3, 1.0))
    lam_max = np.clip(lam_max, 0.0, 1.0)                    # (rounding at grey pixels)
    sigma_s = sigma_s_share * min(rgb.shape[:2])
    grid = _BilateralGrid(lam_max, sigma_s_px=sigma_s, sigma_r=sigma_r, guide_min=0.0, guide_max=1.0)
    iterations = 0
    while iterations < int(max_iter):
        iterations += 1
        filtered = grid.filter(s_max)
        if not (filtered - s_max > threshold).any():
            break
        s_max = np.maximum(s_max, filtered)
    den = 1 - 3 * s_max
    with np.errstate(divide="ignore", invalid="ignore"):
        spec = (i_max - s_max * total) / den
    if (den == 0).any():
        spec[den == 0] = spec[den != 0].max() if (den != 0).any() else 0.0
    return Separation(np.clip(rgb - spec[..., None], 0.0, 1.0), {"iterations": iterations})


@register_highlight_method("yang2010")
def yang2010(image: np.ndarray, mask: np.ndarray | None = None, *, sigma_s_share: float = 0.25,
             sigma_r: float = 0.04, threshold: float = 0.03, max_iter: int = 1000, linear: bool = True,
             detect_share: float = 0.2) -> HighlightResult:
    """Yang et al. 2010 on the mask's bounding box (`yang2010_separate`, the paper's parameters).

    Parameters
    ----------
    image : (H, W, 3) uint8
        sRGB image; decoded to linear RGB when `linear` (the paper's model is linear).
    mask : (H, W) bool, optional
        Tooth pixels (default: the whole image); the method runs on their bounding box, the result
        replaces the mask's pixels only.
    sigma_s_share, sigma_r, threshold, max_iter
        See `yang2010_separate`.
    linear : bool
    detect_share : float
        `detected`: removed specular luminance above this share of the pixel's luminance.

    Returns
    -------
    HighlightResult
        `params` holds the options and `iterations`.

    Raises
    ------
    InputError
        On a bad image or mask, or options out of range.

    References
    ----------
    Yang, Wang & Ahuja, ECCV 2010 (module docstring).
    """
    options = {"sigma_s_share": sigma_s_share, "sigma_r": sigma_r, "threshold": threshold,
               "max_iter": max_iter}
    return run_separation(image, mask, yang2010_separate, "yang2010", options, linear=linear,
                          detect_share=detect_share)


class _JointBilateral:
    """The layers of `joint_bilateral` for one guide and weight: what does not depend on the values
    (the range weights, their blurred sums, the interpolation weights), computed once."""

    def __init__(self, guide: np.ndarray, *, sigma_s_px: float, sigma_r: float,
                 weight: np.ndarray | None = None):
        guide = guide.astype(np.float32)
        weight = np.ones(guide.shape, np.float32) if weight is None else weight.astype(np.float32)
        self.sigma_s_px = sigma_s_px
        self.layers: list[tuple[tuple[slice, slice], tuple[slice, slice], np.ndarray, np.ndarray,
                                np.ndarray, np.ndarray]] = []
        used = guide[weight > 0]
        self.empty = used.size == 0
        if self.empty:
            return
        # the layers span the guide's 0.5-99.5th percentiles (noise makes a few outliers that would
        # double the layer count); the pixels beyond use the end layers
        lo, hi = (float(v) for v in np.percentile(used, [0.5, 99.5]))
        n = max(2, int(np.ceil((hi - lo) / sigma_r)) + 1)
        levels = np.linspace(lo, hi if hi > lo else lo + sigma_r, n).astype(np.float32)
        step = levels[1] - levels[0]
        position = np.clip((guide - lo) / step, 0, n - 1)
        # a layer is read only where the guide lies next to its level; the blur is computed on that
        # region's bounding box grown by the kernel's radius (OpenCV's: 4 sigma), which gives the
        # same sums there as over the whole image
        h, w = guide.shape
        radius = int(np.ceil(4 * sigma_s_px)) + 1
        for k, level in enumerate(levels):
            near = np.abs(position - k) < 1
            if not near.any():
                continue
            rows, cols = np.flatnonzero(near.any(1)), np.flatnonzero(near.any(0))
            r0, r1 = rows[0], rows[-1] + 1
            c0, c1 = cols[0], cols[-1] + 1
            outer = (slice(max(0, r0 - radius), min(h, r1 + radius)),
                     slice(max(0, c0 - radius), min(w, c1 + radius)))
            inner = (slice(r0 - outer[0].start, r1 - outer[0].start),
                     slice(c0 - outer[1].start, c1 - outer[1].start))
            region = (slice(r0, r1), slice(c0, c1))
            g = guide[outer]
            wk = weight[outer] * np.exp(-0.5 * ((g - level) / sigma_r) ** 2)
            den = cv2.GaussianBlur(wk, (0, 0), sigma_s_px, borderType=cv2.BORDER_REFLECT)[inner]
            alpha = 1.0 - np.abs(position[region] - k)
            coefficient = np.where(near[region], alpha, 0.0).astype(np.float32)
            self.layers.append((outer, (region, inner), wk, np.maximum(den, 1e-8), den <= 1e-8, coefficient))

    def filter(self, values: np.ndarray) -> np.ndarray:
        values = values.astype(np.float32)
        if self.empty:
            return values.copy()
        out = np.zeros_like(values)
        for outer, (region, inner), wk, den, hollow, coefficient in self.layers:
            num = cv2.GaussianBlur(np.multiply(wk, values[outer]), (0, 0), self.sigma_s_px,
                                   borderType=cv2.BORDER_REFLECT)[inner]
            np.divide(num, den, out=num)
            np.copyto(num, values[region], where=hollow)
            np.multiply(coefficient, num, out=num)
            out[region] += num
        return out


def joint_bilateral(values: np.ndarray, guide: np.ndarray, *, sigma_s_px: float, sigma_r: float,
                    weight: np.ndarray | None = None) -> np.ndarray:
    """Joint bilateral filter of `values` with range weights from `guide` (piecewise-linear).

    Parameters
    ----------
    values, guide : (h, w) float32
    sigma_s_px : float
        Spatial Gaussian sigma, pixels.
    sigma_r : float
        Range Gaussian sigma, in guide units; the layers are `sigma_r` apart.
    weight : (h, w) float32, optional
        Per-pixel weight (0 excludes a pixel: outside the tooth).

    Returns
    -------
    (h, w) float32
    """
    return _JointBilateral(guide, sigma_s_px=sigma_s_px, sigma_r=sigma_r, weight=weight).filter(values)


@register_highlight_method("yang2010-enamel")
def yang2010_enamel(image: np.ndarray, mask: np.ndarray | None = None, *, sigma_s_px: float = 8.0,
                    sigma_r: float = 0.04, tol: float = 0.003, max_iter: int = 50, linear: bool = True,
                    detect_share: float = 0.2) -> HighlightResult:
    """Yang et al.'s iteration tuned for enamel crops (module docstring: what changed versus the paper).

    Parameters
    ----------
    image : (H, W, 3) uint8
        sRGB image.
    mask : (H, W) bool, optional
        Tooth pixels (default: the whole image); the filter uses only these.
    sigma_s_px : float
        Spatial sigma of the bilateral filter, pixels (the paper: 0.25 x the image's smaller side).
    sigma_r : float
        Range sigma on ``lambda_max`` (the paper's 0.04).
    tol : float
        Stop when no pixel's ``sigma_max`` rises by more than this. The paper stops at 0.03; on the
        synthetic test images that leaves 4.4/255 mean error in the highlights against 0.85/255 at
        0.003 (the default here).
    max_iter : int
        Iteration cap.
    linear : bool
        Decode sRGB to linear RGB first (the dichromatic model is linear).
    detect_share : float
        `detected`: removed specular luminance above this share of the pixel's luminance.

    Returns
    -------
    HighlightResult
        `params` holds the options and `iterations`.

    Raises
    ------
    InputError
        On a bad image or mask, or options out of range.

    References
    ----------
    Yang, Wang & Ahuja, ECCV 2010 (module docstring).
    """
    for name, value in (("sigma_s_px", sigma_s_px), ("sigma_r", sigma_r), ("tol", tol)):
        check_positive(name, value, method="yang2010-enamel")
    if int(max_iter) < 1:
        raise InputError(f"highlight method 'yang2010-enamel': max_iter={max_iter!r}; expected at least 1")
    prep = prepare(image, mask, linear=linear)
    params = {"sigma_s_px": sigma_s_px, "sigma_r": sigma_r, "tol": tol, "max_iter": max_iter}
    rgb, inside = prep.rgb, prep.inside
    if not inside.any():
        return finish(prep, rgb, np.zeros(rgb.shape[:2]), "yang2010-enamel", {**params, "iterations": 0},
                      detect_share=detect_share)
    total = channel_sum(rgb)
    valid = inside & (total > 3 * _EPS)
    sigma = rgb / np.maximum(total, _EPS)[..., None]
    s_min, s_max = channel_min(sigma), channel_max(sigma)
    # lambda_max: specular-invariant approximation of the diffuse maximum chromaticity
    lam = np.where(1 - 3 * s_min > _EPS, (s_max - s_min) / np.maximum(1 - 3 * s_min, _EPS), 0.0)
    lam = lam.astype(np.float32)
    weight = valid.astype(np.float32)
    s_max = np.where(valid, s_max, 1 / 3).astype(np.float32)
    iterations = 0
    bilateral = _JointBilateral(lam, sigma_s_px=sigma_s_px, sigma_r=sigma_r, weight=weight)
    for iterations in range(1, int(max_iter) + 1):
        filtered = bilateral.filter(s_max)
        raised = np.where(valid, np.maximum(s_max, filtered), s_max)
        change = float((raised - s_max).max())
        s_max = raised
        if change < tol:
            break
    denom = 3 * s_max - 1          # > 0: Lambda_max lies in [1/3, 1]
    spec = np.where(valid & (denom > 1e-3),
                    (s_max * total - channel_max(rgb)) / np.maximum(denom, 1e-3), 0.0)
    spec = np.clip(spec, 0.0, channel_min(rgb))   # D >= 0: never remove more than the smallest channel
    diffuse = rgb - spec[..., None]
    return finish(prep, diffuse, spec, "yang2010-enamel", {**params, "iterations": iterations},
                  detect_share=detect_share)
