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
  per-channel clipping; the filter is a piecewise-linear one (Durand & Dorsey 2002, as Yang's O(1)):
  range layers ``sigma_r`` apart, each blurred by the spatial Gaussian and read at the pixels near its
  level. The spatial Gaussian is OpenCV's (8 sigma + 1 taps, reflected borders) as approximated by a
  cubic B-spline splat onto a grid ``h = min(4, floor(sigma / 2))`` pixels apart, a small convolution
  there and a B-spline slice back (`joint_bilateral`). At sigma 8 the kernel differs from OpenCV's by
  <= 7e-4 of its peak along an axis; on a 1280x720 frame the filter's output by <= 1.2e-4 (mean 2e-6)
  and the method's 8-bit output from the direct 65-tap blur's by 1/255 in 6e-5 of the pixels (91 dB;
  equal on the test images of tests/recon/data/sihr). Cost: ~15 ms an iteration on such a frame (the
  direct blur: 250 ms), ~1 ms on a tooth crop.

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

import functools

import numba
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


# The joint bilateral filter of yang2010-enamel: the piecewise-linear layers (Durand & Dorsey 2002),
# each layer's spatial Gaussian by a cubic B-spline splat onto a grid `h` pixels apart, a small
# convolution there and a cubic B-spline slice back (the kernel those three make is fitted to OpenCV's
# GaussianBlur kernel by least squares, `_spatial_design`). Borders reflect as OpenCV's BORDER_REFLECT.
# Columns are kept "deinterleaved": row r of an array of shape (H, h, M) holds at [r, b, m] the image
# column reflect(c0 + h m + b), so that the splat along a row reads contiguous memory. Grid node n of
# an axis sits at pixel h n; the coarse arrays are indexed from the first node they hold.


def _cubic_bspline(x: np.ndarray) -> np.ndarray:
    ax = np.abs(np.asarray(x, np.float64))
    return np.where(ax < 1, 2 / 3 - ax ** 2 + ax ** 3 / 2, np.where(ax < 2, (2 - ax) ** 3 / 6, 0.0))


def _opencv_gaussian(sigma: float) -> np.ndarray:
    """The kernel of ``cv2.GaussianBlur(float image, (0, 0), sigma)``: cvRound(8 sigma + 1) | 1 taps."""
    radius = ((int(np.rint(8 * sigma + 1)) | 1) - 1) // 2
    t = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-t ** 2 / (2 * sigma ** 2))
    return g / g.sum()


@functools.lru_cache(maxsize=8)
def _spatial_design(sigma: float) -> tuple[int, np.ndarray, np.ndarray]:
    """Grid step h, splat taps s (cubic B-spline at j / h, |j| < 2h) and coarse kernel C of the
    spatial Gaussian of sigma `sigma` pixels.

    h = min(4, floor(sigma / 2)) (h = 1 below sigma 4: no splat, C is OpenCV's kernel itself, exact).
    C (symmetric, ceil(radius / h) taps a side, radius = OpenCV's 4 sigma) is the least-squares fit of
    the 1-D kernel ``K(p, q) = sum_{n, m} s(p - h n) C(n - m) s(q - h m)`` to OpenCV's ``g(p - q)`` over
    one period of p (K is h-periodic) and every q. Its largest error, a share of g's peak: 7e-4 at
    sigma = 2h (4, 6, 8), 2.5e-4 to 3.5e-4 at sigma = 2.5h, 1.3e-4 from sigma 12 on.
    """
    g = _opencv_gaussian(sigma)
    radius = (g.size - 1) // 2
    h = min(4, max(1, int(sigma // 2)))
    if h == 1:
        return 1, np.ones(1, np.float32), g.astype(np.float32)
    reach = 2 * h - 1
    s = _cubic_bspline(np.arange(-reach, reach + 1) / h)
    half = -(-radius // h)
    p = np.arange(h)
    span = radius + 2 * reach + h * half + h
    q = np.arange(-span, h + span)
    nodes = np.arange(-span // h - half - 2, (h + span) // h + half + 3)

    def basis(x: np.ndarray) -> np.ndarray:
        d = x[:, None] - h * nodes[None, :]
        return np.where(np.abs(d) <= reach, s[np.clip(d + reach, 0, 2 * reach)], 0.0)

    bp, bq = basis(p), basis(q)
    columns = [(bp @ (np.eye(nodes.size, k=lag) + (np.eye(nodes.size, k=-lag) if lag else 0)) @ bq.T).ravel()
               for lag in range(half + 1)]
    d = p[:, None] - q[None, :]
    target = np.where(np.abs(d) <= radius, g[np.clip(d + radius, 0, 2 * radius)], 0.0).ravel()
    c = np.linalg.lstsq(np.array(columns).T, target, rcond=None)[0]
    return h, s.astype(np.float32), np.concatenate([c[:0:-1], c]).astype(np.float32)


def _reflect_index(i: int, n: int) -> int:
    """OpenCV's BORDER_REFLECT (fedcba|abcdefgh|hgfedc), repeated for axes shorter than the reach."""
    if n == 1:
        return 0
    while i < 0 or i >= n:
        i = -i - 1 if i < 0 else 2 * n - 1 - i
    return i


_reflect = numba.njit(cache=True)(_reflect_index)


@numba.njit(cache=True, fastmath={"contract"})
def _splat_rows(values, weights, s, h, rows0, rows1, c0, c1, x, out):
    """out[r, c0:c1 + 1] for rows rows0..rows1: the products weights * values of row r (deinterleaved)
    splatted along the row onto grid columns c0..c1 (the 4 taps of each phase b: j = b + h a; the
    grid needs h <= 4 phases of 4 taps, 16 in all: fewer phases pad with zero taps)."""
    reach = (s.size - 1) // 2
    lead = -(-reach // h)
    amin = (-reach) // h
    m0 = c0 + lead + amin
    nm = c1 + lead + reach // h - m0 + 1
    nc = c1 - c0 + 1
    taps = np.zeros(16, np.float32)
    offs = np.zeros(16, np.int64)
    for b in range(h):
        a_lo = -((reach + b) // h)
        for t in range(4):
            a = a_lo + t
            j = b + h * a
            inside = -reach <= j <= reach
            taps[4 * b + t] = s[j + reach] if inside else 0.0
            offs[4 * b + t] = b * x.shape[1] + (a if inside else a_lo) - amin
    flat = x.ravel()
    q0, q1, q2, q3 = (flat[offs[0]:offs[0] + nc], flat[offs[1]:offs[1] + nc], flat[offs[2]:offs[2] + nc],
                      flat[offs[3]:offs[3] + nc])
    q4, q5, q6, q7 = (flat[offs[4]:offs[4] + nc], flat[offs[5]:offs[5] + nc], flat[offs[6]:offs[6] + nc],
                      flat[offs[7]:offs[7] + nc])
    q8, q9, q10, q11 = (flat[offs[8]:offs[8] + nc], flat[offs[9]:offs[9] + nc],
                        flat[offs[10]:offs[10] + nc], flat[offs[11]:offs[11] + nc])
    q12, q13, q14, q15 = (flat[offs[12]:offs[12] + nc], flat[offs[13]:offs[13] + nc],
                          flat[offs[14]:offs[14] + nc], flat[offs[15]:offs[15] + nc])
    e0, e1, e2, e3, e4, e5, e6, e7 = taps[0], taps[1], taps[2], taps[3], taps[4], taps[5], taps[6], taps[7]
    e8, e9, e10, e11, e12, e13, e14, e15 = (taps[8], taps[9], taps[10], taps[11], taps[12], taps[13],
                                            taps[14], taps[15])
    for r in range(rows0, rows1 + 1):
        for b in range(h):
            wr, vr, xb = weights[r, b, m0:m0 + nm], values[r, b, m0:m0 + nm], x[b, :nm]
            for m in range(nm):
                xb[m] = np.float32(wr[m]) * vr[m]
        row = out[r, c0:c1 + 1]
        for ci in range(nc):
            row[ci] = (e0 * q0[ci] + e1 * q1[ci] + e2 * q2[ci] + e3 * q3[ci] + e4 * q4[ci] + e5 * q5[ci]
                       + e6 * q6[ci] + e7 * q7[ci] + e8 * q8[ci] + e9 * q9[ci] + e10 * q10[ci]
                       + e11 * q11[ci] + e12 * q12[ci] + e13 * q13[ci] + e14 * q14[ci] + e15 * q15[ci])


@numba.njit(cache=True, fastmath={"contract"})
def _splat_columns(rows, s, h, height, first, s0, s1, c0, c1, out):
    """out[i, c0:c1 + 1] = sum_j s_j rows[reflect(h (first + i) + j)] for i in s0..s1."""
    reach = (s.size - 1) // 2
    nc = c1 - c0 + 1
    at = np.zeros(4, np.int64)
    taps = np.zeros(4, np.float32)
    for i in range(s0, s1 + 1):
        row = out[i, c0:c1 + 1]
        for ci in range(nc):
            row[ci] = 0.0
        for j in range(-reach, reach + 1, 4):
            for t in range(4):
                inside = j + t <= reach
                taps[t] = s[j + t + reach] if inside else 0.0
                at[t] = _reflect(h * (first + i) + (j + t if inside else j), height)
            q0, q1 = rows[at[0], c0:c1 + 1], rows[at[1], c0:c1 + 1]
            q2, q3 = rows[at[2], c0:c1 + 1], rows[at[3], c0:c1 + 1]
            e0, e1, e2, e3 = taps[0], taps[1], taps[2], taps[3]
            for ci in range(nc):
                row[ci] += e0 * q0[ci] + e1 * q1[ci] + e2 * q2[ci] + e3 * q3[ci]


@numba.njit(cache=True, fastmath={"contract"})
def _convolve(src, kernel, r0, r1, c0, c1, along_rows, out):
    """out[r, c] = sum_t kernel[t] src[r + t, c] (along_rows) or src[r, c + t], for r0..r1, c0..c1;
    `kernel` is padded with zeros to a multiple of 4 taps."""
    nc = c1 - c0 + 1
    for r in range(r0, r1 + 1):
        row = out[r, c0:c1 + 1]
        for ci in range(nc):
            row[ci] = 0.0
        for t in range(0, kernel.size, 4):
            if along_rows:
                q0, q1 = src[r + t, c0:c1 + 1], src[r + t + 1, c0:c1 + 1]
                q2, q3 = src[r + t + 2, c0:c1 + 1], src[r + t + 3, c0:c1 + 1]
            else:
                q0, q1 = src[r, c0 + t:c1 + t + 1], src[r, c0 + t + 1:c1 + t + 2]
                q2, q3 = src[r, c0 + t + 2:c1 + t + 3], src[r, c0 + t + 3:c1 + t + 4]
            e0, e1, e2, e3 = kernel[t], kernel[t + 1], kernel[t + 2], kernel[t + 3]
            for ci in range(nc):
                row[ci] += e0 * q0[ci] + e1 * q1[ci] + e2 * q2[ci] + e3 * q3[ci]


@numba.njit(cache=True)
def _blur_layers(values, weights, boxes, s, kernel, h, half, node0, coarse, scratch, splat, grid):
    """Each active layer's blurred products on the coarse grid: coarse[slot] (node rows and columns
    from `node0`). boxes[k] = (first row, last row, first column, last column, slot) of the pixels
    that read layer k (slot -1: none)."""
    height = values.shape[0]
    reach = (s.size - 1) // 2
    for k in range(boxes.shape[0]):
        slot = boxes[k, 4]
        if slot < 0:
            continue
        z0, z1 = boxes[k, 0] // h, boxes[k, 1] // h + 3         # the coarse nodes the slice reads
        y0, y1 = boxes[k, 2] // h, boxes[k, 3] // h + 3
        r_lo, r_hi = height, -1                                 # the image rows the splat reads
        for rv in range(h * (node0 - half + z0) - reach, h * (node0 + half + z1) + reach + 1):
            r = _reflect(rv, height)
            r_lo, r_hi = min(r_lo, r), max(r_hi, r)
        _splat_rows(values, weights[slot], s, h, r_lo, r_hi, y0, y1 + 2 * half, scratch, splat)
        _splat_columns(splat, s, h, height, node0 - half, z0, z1 + 2 * half, y0, y1 + 2 * half, grid[0])
        _convolve(grid[0], kernel, z0, z1, y0, y1 + 2 * half, True, grid[1])
        _convolve(grid[1], kernel, z0, z1, y0, y1, False, coarse[slot])


_SKIP = 65535        # slots[r, c, 0] of a pixel outside `at`: its value is kept


@numba.njit(cache=True, fastmath={"contract"})
def _coarse_rows(coarse, r, h, wt, rows):
    """rows[k] = layer k's coarse grid sliced to image row r (the cubic B-spline along the rows)."""
    phase, base = r % h, r // h
    e0, e1, e2, e3 = wt[phase, 0], wt[phase, 1], wt[phase, 2], wt[phase, 3]
    for k in range(coarse.shape[0]):
        row = rows[k]
        q0, q1, q2, q3 = coarse[k, base], coarse[k, base + 1], coarse[k, base + 2], coarse[k, base + 3]
        for yi in range(row.size):
            row[yi] = e0 * q0[yi] + e1 * q1[yi] + e2 * q2[yi] + e3 * q3[yi]


@numba.njit(cache=True, fastmath={"contract"})
def _slice_layers(coarse, slots, coefficients, values, h, wt, raise_, out, columns, deinterleaved, scale,
                  rows):
    """Per pixel: a_lo n_lo + a_hi n_hi + a_v value, n the cubic B-spline slice of its two layers
    (coefficients[r, c] = a_lo, a_hi, a_v; slots[r, c] = the layers' slots, _SKIP: the value kept).
    raise_: values[r, c] = max(value, that) in place, the largest rise returned, and `deinterleaved`
    refreshed (values * scale at the splat's columns); else written to `out`."""
    height, width = values.shape
    stride = np.uint64(rows.shape[1])
    one, two, three = np.uint64(1), np.uint64(2), np.uint64(3)
    flat = rows.ravel()
    change = np.float32(0.0)
    for r in range(height):
        _coarse_rows(coarse, r, h, wt, rows)
        vrow, orow = values[r], out[r]
        srow, crow = slots[r].ravel(), coefficients[r].ravel()
        for phase in range(h):                                  # pixel c = h group + phase
            f0, f1, f2, f3 = wt[phase, 0], wt[phase, 1], wt[phase, 2], wt[phase, 3]
            for group in range((width - phase + h - 1) // h):
                c = h * group + phase
                v = vrow[c]
                if srow[2 * c] == _SKIP:
                    if not raise_:
                        orow[c] = v
                    continue
                lo = np.uint64(srow[2 * c]) * stride + np.uint64(group)     # unsigned: no wraparound test
                hi = np.uint64(srow[2 * c + 1]) * stride + np.uint64(group)
                n_lo = f0 * flat[lo] + f1 * flat[lo + one] + f2 * flat[lo + two] + f3 * flat[lo + three]
                n_hi = f0 * flat[hi] + f1 * flat[hi + one] + f2 * flat[hi + two] + f3 * flat[hi + three]
                f = crow[3 * c] * n_lo + crow[3 * c + 1] * n_hi + crow[3 * c + 2] * v
                if raise_:
                    raised = max(v, f)
                    change = max(change, raised - v)
                    vrow[c] = raised
                else:
                    orow[c] = f
        if raise_:
            for b in range(columns.shape[0]):
                dst, src = deinterleaved[r, b], columns[b]
                for m in range(src.size):
                    dst[m] = vrow[src[m]] * scale
    return change


@numba.njit(cache=True, fastmath={"contract"})
def _slice_pair(coarse, slots, h, wt, rows, out):
    """out[0], out[1] = the slices of each pixel's two layers (0 outside `at`)."""
    height, width = slots.shape[:2]
    for r in range(height):
        _coarse_rows(coarse, r, h, wt, rows)
        for group in range(-(-width // h)):                   # pixel c = h group + phase
            for phase in range(min(h, width - h * group)):
                c = h * group + phase
                if slots[r, c, 0] == _SKIP:
                    out[0, r, c] = out[1, r, c] = 0.0
                    continue
                f0, f1, f2, f3 = wt[phase, 0], wt[phase, 1], wt[phase, 2], wt[phase, 3]
                for i in range(2):
                    row = rows[slots[r, c, i]]
                    out[i, r, c] = (f0 * row[group] + f1 * row[group + 1] + f2 * row[group + 2]
                                    + f3 * row[group + 3])


@numba.njit(cache=True)
def _layer_boxes(lower, alpha, at, n):
    """(n, 4): the bounding box (first/last row, first/last column) of the `at` pixels that read each
    layer with a coefficient above 0 (1 - alpha for layer `lower`, alpha for the next; first row =
    height, last row = -1 where none)."""
    height, width = lower.shape
    box = np.empty((n, 4), np.int64)
    box[:, 0], box[:, 1], box[:, 2], box[:, 3] = height, -1, width, -1
    for r in range(height):
        for c in range(width):
            if not at[r, c]:
                continue
            a = alpha[r, c]
            for k, coefficient in ((lower[r, c], np.float32(1) - a), (lower[r, c] + 1, a)):
                if coefficient > 0:
                    box[k, 0], box[k, 1] = min(box[k, 0], r), max(box[k, 1], r)
                    box[k, 2], box[k, 3] = min(box[k, 2], c), max(box[k, 3], c)
    return box


@numba.njit(cache=True)
def _range_weights(guide, weight, lo, step, sigma_r, slot, scale, out):
    """out[slot[k]] = scale weight exp(-d^2 / 2) rounded, d = (guide - lo - k step) / sigma_r, for the
    levels k with a slot (uint16; `out` comes zeroed and is left 0 where d^2 / 2 > 12, which rounds to
    0). Along k the weights follow w_(k+1) = w_k exp(d_k delta - delta^2 / 2), delta = step / sigma_r:
    two exponentials a pixel."""
    height, phases, groups = guide.shape
    delta = step / sigma_r
    q = np.exp(-delta * delta)
    band = np.sqrt(24.0)
    for r in range(height):
        for b in range(phases):
            for m in range(groups):
                w = weight[r, b, m]
                if w == 0:
                    continue
                d0 = (np.float64(guide[r, b, m]) - lo) / sigma_r
                k0 = max(0, int(np.ceil((d0 - band) / delta)))
                k1 = min(slot.size - 1, int(np.floor((d0 + band) / delta)))
                d = d0 - k0 * delta
                wk = np.exp(-0.5 * d * d) * w * scale
                ratio = np.exp(d * delta - 0.5 * delta * delta)
                for k in range(k0, k1 + 1):
                    if slot[k] >= 0:
                        out[slot[k], r, b, m] = np.uint16(wk + 0.5)
                    wk *= ratio
                    ratio *= q


@numba.njit(cache=True)
def _pixel_coefficients(alpha, at, den, out):
    """out[r, c] = (a_lo, a_hi, a_v): (1 - alpha) / den_lo, alpha / den_hi, and a_v the coefficients of
    layers with no weight near (den <= 1e-8: the value is kept there)."""
    height, width = alpha.shape
    tiny = np.float32(1e-8)
    for r in range(height):
        for c in range(width):
            a = alpha[r, c]
            weights = (np.float32(1) - a, a)
            out[r, c, 2] = 0.0 if at[r, c] else 1.0
            for i in range(2):
                w = weights[i] if at[r, c] else np.float32(0)
                if den[i, r, c] <= tiny:
                    out[r, c, i] = 0.0
                    out[r, c, 2] += w
                else:
                    out[r, c, i] = w / den[i, r, c]


_WEIGHT_SCALE = 65535.0      # the layers' range weights are stored as uint16 (w * 65535, rounded)


class _JointBilateral:
    """`joint_bilateral` for one guide and weight: what does not depend on the values (the layers,
    their range weights, their blurred sums at each pixel, the slice weights), computed once.

    `at` restricts the output to those pixels (the others get their values back); the layers are read
    at those pixels only. Memory: the range weights as uint16, 2 bytes a pixel and layer (a 1280x720
    frame with 16 layers: 32 MB).
    """

    def __init__(self, guide: np.ndarray, *, sigma_s_px: float, sigma_r: float,
                 weight: np.ndarray | None = None, at: np.ndarray | None = None):
        guide = np.asarray(guide, np.float32)
        weight = np.ones(guide.shape, np.float32) if weight is None else np.asarray(weight, np.float32)
        at = np.ones(guide.shape, bool) if at is None else np.asarray(at, bool)
        used = guide[weight > 0]
        self.empty = used.size == 0 or not at.any()
        self.shape, self._raised = guide.shape, None
        if self.empty:
            return
        # the layers span the guide's 0.5-99.5th percentiles (noise makes a few outliers that would
        # double the layer count); the pixels beyond use the end layers
        lo, hi = (float(v) for v in np.percentile(used, [0.5, 99.5]))
        n = max(2, int(np.ceil((hi - lo) / sigma_r)) + 1)
        levels = np.linspace(lo, hi if hi > lo else lo + sigma_r, n).astype(np.float32)
        step = levels[1] - levels[0]
        position = np.clip((guide - lo) / step, 0, n - 1)
        lower = np.minimum(np.floor(position).astype(np.int64), n - 2)
        alpha = (position - lower).astype(np.float32)            # each pixel reads layers lower, lower + 1
        box = _layer_boxes(lower, alpha, at, n)
        active = np.flatnonzero(box[:, 1] >= 0)
        slot = np.full(n, -1, np.int64)
        slot[active] = np.arange(active.size)
        self.boxes = np.concatenate([box, slot[:, None]], axis=1)
        height, width = guide.shape
        h, s, kernel = _spatial_design(float(sigma_s_px))
        reach, half = (s.size - 1) // 2, (kernel.size - 1) // 2
        self.h, self.s, self.half = h, s, half
        self.kernel = np.zeros(-(-kernel.size // 4) * 4, np.float32)
        self.kernel[:kernel.size] = kernel
        self.node0 = -(reach // h)                               # the first coarse node (-1, or 0 at h = 1)
        self.wt = np.zeros((h, 4), np.float32)                   # slice weights by phase, 4 nodes from node0
        for phase in range(h):
            for t in range(4):
                d = phase - h * (self.node0 + t)
                self.wt[phase, t] = s[d + reach] if abs(d) <= reach else 0.0
        n_rows, n_cols = (height - 1) // h + 4, (width - 1) // h + 4
        lead = -(-reach // h)
        first = h * (self.node0 - half - lead)
        groups = n_cols + 2 * half + lead + reach // h + 4
        self.columns = np.array([[_reflect_index(first + h * m + b, width) for m in range(groups)]
                                 for b in range(h)], np.int64)
        self.weights = np.zeros((active.size, height, h, groups), np.uint16)
        _range_weights(guide[:, self.columns], weight[:, self.columns], lo,
                       ((hi if hi > lo else lo + sigma_r) - lo) / (n - 1), sigma_r, slot, _WEIGHT_SCALE,
                       self.weights)
        self.coarse = np.zeros((active.size, n_rows + 4, n_cols + 4), np.float32)
        self.scratch = np.zeros((h, groups), np.float32)
        self.splat = np.zeros((height, n_cols + 2 * half + 4), np.float32)
        self.grid = np.zeros((2, n_rows + 2 * half + 4, n_cols + 2 * half + 4), np.float32)
        self.rows = np.zeros((active.size, n_cols + 4), np.float32)
        self.slots = np.empty(guide.shape + (2,), np.uint16)
        self.slots[..., 0] = np.where(at, np.maximum(slot[lower], 0), _SKIP)
        self.slots[..., 1] = np.maximum(slot[lower + 1], 0)
        # the denominators: the blurred range weights at each pixel's two layers
        self._blur(np.ones(guide.shape, np.float32))
        den = np.empty((2,) + guide.shape, np.float32)
        _slice_pair(self.coarse, self.slots, h, self.wt, self.rows, den)
        self.coefficients = np.empty(guide.shape + (3,), np.float32)
        _pixel_coefficients(alpha, at, den, self.coefficients)

    def _deinterleave(self, values: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(values[:, self.columns]) * np.float32(1 / _WEIGHT_SCALE)

    def _blur(self, values: np.ndarray, deinterleaved: np.ndarray | None = None) -> None:
        if deinterleaved is None:
            deinterleaved = self._deinterleave(values)
        _blur_layers(deinterleaved, self.weights, self.boxes, self.s, self.kernel, self.h, self.half,
                     self.node0, self.coarse, self.scratch, self.splat, self.grid)

    def filter(self, values: np.ndarray) -> np.ndarray:
        """The filtered `values` ((h, w) float32)."""
        values = np.asarray(values, np.float32)
        if self.empty:
            return values.copy()
        self._blur(values)
        out = np.empty_like(values)
        _slice_layers(self.coarse, self.slots, self.coefficients, values, self.h, self.wt, False, out,
                      self.columns, self.scratch[None], np.float32(1), self.rows)
        return out

    def raise_to(self, values: np.ndarray) -> float:
        """``values = max(values, filter(values))`` in place; the largest rise.

        `values` is (h, w) float32, C-contiguous, and changed only by these calls between two of them
        (the filter keeps a copy of it in the splat's column order, refreshed as it raises).
        """
        if values.dtype != np.float32 or not values.flags.c_contiguous or values.shape != self.shape:
            raise InputError(f"joint bilateral raise: values are {values.dtype} {values.shape}; expected "
                             f"a C-contiguous float32 array of shape {self.shape}")
        if self.empty:
            return 0.0
        if self._raised is not values:         # the slice keeps the deinterleaved copy of its output
            self._raised, self._deinterleaved = values, self._deinterleave(values)
        self._blur(values, self._deinterleaved)
        return float(_slice_layers(self.coarse, self.slots, self.coefficients, values, self.h, self.wt,
                                   True, values, self.columns, self._deinterleaved,
                                   np.float32(1 / _WEIGHT_SCALE), self.rows))


def joint_bilateral(values: np.ndarray, guide: np.ndarray, *, sigma_s_px: float, sigma_r: float,
                    weight: np.ndarray | None = None) -> np.ndarray:
    """Joint bilateral filter of `values` with range weights from `guide` (piecewise-linear).

    The range axis is cut into layers `sigma_r` apart (over the guide's 0.5-99.5th percentiles); each
    layer is ``blur(w_k values) / blur(w_k)`` with ``w_k = weight * exp(-(guide - level_k)^2 /
    (2 sigma_r^2))``, and each pixel takes the linear interpolation of the two layers around its guide
    value (Durand & Dorsey 2002). ``blur`` is OpenCV's Gaussian of `sigma_s_px` (reflected borders), as
    the B-spline scheme of `_spatial_design` computes it: exact below sigma 4, within 7e-4 of the
    kernel's peak above (the weights are stored to 1/65535).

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
    # the chromaticities' smallest and largest: min_c(I_c / t) = min_c(I_c) / t exactly (the rounded
    # division is monotonic), without the 3-channel division
    s_min, s_max = channel_min(rgb) / np.maximum(total, _EPS), channel_max(rgb) / np.maximum(total, _EPS)
    # lambda_max: specular-invariant approximation of the diffuse maximum chromaticity
    lam = np.where(1 - 3 * s_min > _EPS, (s_max - s_min) / np.maximum(1 - 3 * s_min, _EPS), 0.0)
    lam = lam.astype(np.float32)
    weight = valid.astype(np.float32)
    s_max = np.where(valid, s_max, 1 / 3).astype(np.float32)
    iterations = 0
    bilateral = _JointBilateral(lam, sigma_s_px=sigma_s_px, sigma_r=sigma_r, weight=weight, at=valid)
    for iterations in range(1, int(max_iter) + 1):
        change = bilateral.raise_to(s_max)       # s_max = max(s_max, filter(s_max)) on the valid pixels
        if change < tol:
            break
    denom = 3 * s_max - 1          # > 0: Lambda_max lies in [1/3, 1]
    spec = np.where(valid & (denom > 1e-3),
                    (s_max * total - channel_max(rgb)) / np.maximum(denom, 1e-3), 0.0)
    spec = np.clip(spec, 0.0, channel_min(rgb))   # D >= 0: never remove more than the smallest channel
    diffuse = rgb - spec[..., None]
    return finish(prep, diffuse, spec, "yang2010-enamel", {**params, "iterations": iterations},
                  detect_share=detect_share)
