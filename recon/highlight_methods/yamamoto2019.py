"""Yamamoto & Nakazawa 2019: improving a separation with a high-emphasis filter and a similarity function.

A post-process of another method's diffuse estimate ``D`` (by default ``shen2013``), with ``S =
clip(I - D, 0, 1)``. The high-emphasis filter ``F = (1 + k) delta - k * box3`` (``k`` = 10, ``box3``
the 3x3 mean; symmetric padding, results clipped to [0, 1]) sharpens texture: where the separation
was right, ``F(D) + F(S)`` reproduces ``F(I)``. Pixels with ``F(D) > F(I)`` in all three channels are
errors of the separation; each takes the diffuse colour of the pixel ``q`` of its neighbourhood that
minimises the similarity function::

    Phi(q) = omega * ||I(p) - I(q)||^2 + (1 - omega) * ||F(I)(q) - (F(D) + F(S))(q)||^2

(``omega`` = 0.3): a pixel of similar colour whose separation is consistent. The neighbourhood is a
square of odd side ``2 ceil(sqrt(n_s) / 2) + 1``, ``n_s`` the number of specular pixels (``S``'s
grey level above Otsu's threshold of its red channel's 256-bin histogram). Repeated until the RMS
change of ``D`` falls below `epsilon` (0.2) or `max_iter` (5) passes (the paper's Table 1).

Followed as SIHR's ``Yamamoto2019.m`` runs it under GNU Octave's image package: Otsu's threshold is
that package's (``graythresh``: the level one bin below the first bin of the upper class, /255), the
grey level is Octave's ``rgb2gray`` (0.298936, 0.587043, 0.114021), ties in ``Phi`` go to the first
pixel in column-major order. The paper's second part (the specular component by SVD) is skipped, as
in SIHR: the diffuse estimate does not depend on it. Matches SIHR's ``Yamamoto2019(I, @Shen2013)``
on tests/recon/data/sihr to >= 40 dB with ``Shen2013.m`` line 158 corrected (see
`recon.highlight_methods.shen2013`).

Cost: the neighbourhood grows with the specular area (55 px a side on the 1280x720 benchmark frame,
where 73,000 pixels are errors), and each error pixel searches all of it: (2 half + 1)^2 evaluations
of ``Phi`` a pixel, compiled (`_search`, about 1 ns each: 0.2 s on that frame).

References
----------
Yamamoto T, Nakazawa A. General improvement method of specular component separation using
high-emphasis filter and similarity function. ITE Transactions on Media Technology and Applications
2019, 7(2):92-102 (the high-emphasis filter, the error pixels, the similarity function, Table 1).
Otsu N. A threshold selection method from gray-level histograms. IEEE Trans SMC 1979, 9(1):62-66.
Ramos V. SIHR: a MATLAB/GNU Octave toolbox for single image highlight removal. J Open Source
Software 2020, 5(45):1822 (the reference implementation compared with: tests/recon/data/sihr).
"""

from __future__ import annotations

import cv2
import numba
import numpy as np

from recon.highlight_methods._common import Separation, channel_sum, check_positive, check_rgb, run_separation
from recon.highlight_methods.registry import HighlightResult, register_highlight_method
from recon.highlight_methods.shen2008 import shen2008_separate
from recon.highlight_methods.shen2009 import shen2009_separate
from recon.highlight_methods.shen2013 import shen2013_separate
from recon.highlight_methods.yang2010 import yang2010_separate
from synth.core.errors import InputError

__all__ = ["yamamoto2019", "yamamoto2019_refine", "BASES", "otsu_level"]

BASES = {"shen2013": shen2013_separate, "yang2010": yang2010_separate, "shen2009": shen2009_separate,
         "shen2008": shen2008_separate}
"""The float functions `yamamoto2019` can refine, by registered name."""

_GREY = np.array([0.298936, 0.587043, 0.114021])     # GNU Octave's rgb2gray


def otsu_level(values: np.ndarray) -> float:
    """Otsu's threshold of `values` in [0, 1] from a 256-bin histogram, as GNU Octave's image package.

    The bins are centred on k/255 (a value goes to bin round(255 x)); the level is (t - 1) / 255 with t
    the first bin of the upper class of the largest between-class variance (the mean of the maximisers
    on ties), so that ``values > level`` keeps bin t and above.

    Parameters
    ----------
    values : (...) float

    Returns
    -------
    float
    """
    bins = np.clip(np.floor(np.clip(values.ravel(), 0, 1) * 255 + 0.5), 0, 255).astype(int)
    hist = np.bincount(bins, minlength=256).astype(np.float64)
    total = hist.sum()
    if total == 0:
        return 0.0
    level = np.arange(256.0)
    below = np.concatenate([[0.0], np.cumsum(hist[:-1])])             # pixels under each split t
    above = total - below
    with np.errstate(divide="ignore", invalid="ignore"):
        mean_below = np.concatenate([[0.0], np.cumsum(level[:-1] * hist[:-1])]) / below
        mean_above = np.cumsum((level * hist)[::-1])[::-1] / above
        between = (below / total) * (above / total) * (mean_below - mean_above) ** 2
    if np.isnan(between).all():
        return 0.0
    best = np.flatnonzero(between == np.nanmax(between))
    return float((best.mean() - 1) / 255)       # Octave: mean(find(...)) - 2 with 1-based indices


def _emphasise(image: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    out = cv2.filter2D(image, cv2.CV_64F, kernel, borderType=cv2.BORDER_REFLECT)
    return np.clip(out, 0.0, 1.0, out=out)


@numba.njit(cache=True, error_model="numpy")
def _search(planes, consistency, rows, cols, half, omega):
    """`_most_similar` on column-major planes: planes (3, w, h) and consistency (w, h), so that each
    window column is contiguous. Per window column, Phi of its pixels first (vectorised, the same
    operations in the same order as the reference, no fused multiply-add), then the strict
    improvements in order, top to bottom: the same scan. It stops at Phi = 0 (no Phi is below)."""
    _, w, h = planes.shape
    best_rows, best_cols = np.empty(rows.size, np.int64), np.empty(rows.size, np.int64)
    phi = np.empty(2 * half + 1)
    for k in range(rows.size):
        r, c = rows[k], cols[k]
        x0, x1, x2 = planes[0, c, r], planes[1, c, r], planes[2, c, r]
        r0, r1 = max(0, r - half), min(h - 1, r + half)
        n = r1 - r0 + 1
        best, best_r, best_c = np.inf, r, c
        for qc in range(max(0, c - half), min(w - 1, c + half) + 1):
            p0, p1, p2 = planes[0, qc, r0:r1 + 1], planes[1, qc, r0:r1 + 1], planes[2, qc, r0:r1 + 1]
            cost = consistency[qc, r0:r1 + 1]
            below = 0
            for i in range(n):
                d = x0 - p0[i]
                s = d * d
                d = x1 - p1[i]
                s = s + d * d
                d = x2 - p2[i]
                s = s + d * d
                phi[i] = s * omega + cost[i]
                below += phi[i] < best
            if below:
                for i in range(n):
                    if phi[i] < best:
                        best, best_r, best_c = phi[i], r0 + i, qc
                if best == 0.0:                 # Phi >= 0: nothing later improves on it
                    break
        best_rows[k], best_cols[k] = best_r, best_c
    return best_rows, best_cols


def _most_similar(planes: np.ndarray, consistency: np.ndarray, rows: np.ndarray, cols: np.ndarray, *,
                  half: int, omega: float) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel (rows, cols): the pixel of its (2 half + 1)^2 window minimising the similarity.

    The window, cut to the image, is scanned in column-major order with strict improvement, so the
    first minimiser wins (MATLAB's min). `planes` is the image as (3, w, h) (column-major planes),
    `consistency` the (h, w) second term. Cost: (2 half + 1)^2 evaluations of Phi per pixel (compiled,
    about 1 ns each).
    """
    return _search(planes, np.ascontiguousarray(consistency.T), rows.astype(np.int64), cols.astype(np.int64),
                   int(half), float(omega))


def yamamoto2019_refine(rgb: np.ndarray, diffuse: np.ndarray, *, omega: float = 0.3, k: float = 10.0,
                        epsilon: float = 0.2, max_iter: int = 5) -> Separation:
    """Correct the error pixels of the diffuse estimate `diffuse` of `rgb` (module docstring).

    Parameters
    ----------
    rgb : (h, w, 3) float
        The image, in [0, 1] (linear RGB, as the base method had it).
    diffuse : (h, w, 3) float
        A method's diffuse estimate of `rgb`.
    omega : float
        Weight of the colour term of the similarity function (the paper's 0.3).
    k : float
        Gain of the high-emphasis filter (10).
    epsilon : float
        Stop when the RMS change of the estimate falls below this (0.2).
    max_iter : int
        Pass cap (5).

    Returns
    -------
    Separation
        `info`: ``iterations``, ``window_px`` (the last neighbourhood side), ``corrected`` (error pixels
        replaced, all passes).

    Raises
    ------
    InputError
        If `rgb` is not an (h, w, 3) image in [0, 1], `diffuse` differs in shape, or an option is out
        of range.

    References
    ----------
    Yamamoto & Nakazawa, ITE Trans MTA 2019 (module docstring).
    """
    rgb = check_rgb(rgb, method="yamamoto2019")
    diffuse = np.asarray(diffuse, np.float64)
    if diffuse.shape != rgb.shape:
        raise InputError(f"highlight method 'yamamoto2019': diffuse is {diffuse.shape}, expected "
                         f"{rgb.shape} to match rgb")
    if not 0 <= omega <= 1:
        raise InputError(f"highlight method 'yamamoto2019': omega={omega!r}; expected a weight in [0, 1]")
    check_positive("k", k, method="yamamoto2019")
    check_positive("epsilon", epsilon, method="yamamoto2019")
    if int(max_iter) < 1:
        raise InputError(f"highlight method 'yamamoto2019': max_iter={max_iter!r}; expected at least 1")
    h, w, _ = rgb.shape
    kernel = np.full((3, 3), -k / 9)
    kernel[1, 1] = 1 + k - k / 9
    theta = _emphasise(rgb, kernel)
    planes = np.ascontiguousarray(rgb.transpose(2, 1, 0))           # (3, w, h): window columns contiguous
    # (whole-image temporaries are reused: on a frame each new one costs its page faults)
    current, previous = diffuse.copy(), diffuse                      # previous is only read
    specular = np.subtract(rgb, current)
    np.clip(specular, 0.0, 1.0, out=specular)
    iterations, window, corrected = 0, 0, 0
    while True:
        up_d = _emphasise(current, kernel)
        up = _emphasise(specular, kernel)
        np.add(up_d, up, out=up)
        np.clip(up, 0.0, 1.0, out=up)
        errors = ((up_d[..., 0] > theta[..., 0]) & (up_d[..., 1] > theta[..., 1])
                  & (up_d[..., 2] > theta[..., 2]))                  # (up_d > theta).all(-1)
        n_specular = int(((specular @ _GREY) > otsu_level(specular[..., 0])).sum())
        if n_specular == 0:
            break
        window = 2 * int(np.ceil(np.sqrt(n_specular) / 2)) + 1
        half = (window + 1) // 2 - 1
        rows, cols = np.nonzero(errors)
        np.subtract(theta, up, out=up)
        np.multiply(up, up, out=up)
        consistency = (1 - omega) * channel_sum(up)                    # (h, w): the second term
        best_r, best_c = _most_similar(planes, consistency, rows, cols, half=half, omega=omega)
        current[rows, cols] = previous[best_r, best_c]
        corrected += int(rows.size)
        iterations += 1
        np.subtract(rgb, current, out=specular)
        np.clip(specular, 0.0, 1.0, out=specular)
        change = np.subtract(current, previous, out=up)
        np.multiply(change, change, out=change)
        if np.sqrt(np.mean(change)) < epsilon or iterations >= int(max_iter):
            break
        previous = current.copy()
    return Separation(current, {"iterations": iterations, "window_px": window, "corrected": corrected})


@register_highlight_method("yamamoto2019")
def yamamoto2019(image: np.ndarray, mask: np.ndarray | None = None, *, base: str = "shen2013",
                 omega: float = 0.3, k: float = 10.0, epsilon: float = 0.2, max_iter: int = 5,
                 linear: bool = True, detect_share: float = 0.2) -> HighlightResult:
    """`base`'s separation of the mask's bounding box, improved by Yamamoto & Nakazawa 2019.

    Parameters
    ----------
    image : (H, W, 3) uint8
        sRGB image; decoded to linear RGB when `linear`.
    mask : (H, W) bool, optional
        Tooth pixels (default: the whole image); both methods run on their bounding box, the result
        replaces the mask's pixels only.
    base : str
        The method refined, with its default parameters: one of `BASES` (SIHR's default: shen2013).
    omega, k, epsilon, max_iter
        See `yamamoto2019_refine`.
    linear : bool
    detect_share : float
        `detected`: removed specular luminance above this share of the pixel's luminance.

    Returns
    -------
    HighlightResult
        `params` holds the options, ``iterations``, ``window_px`` and ``corrected``.

    Raises
    ------
    InputError
        On a bad image or mask, an unknown `base` or options out of range.

    References
    ----------
    Yamamoto & Nakazawa, ITE Trans MTA 2019 (module docstring).
    """
    if base not in BASES:
        raise InputError(f"highlight method 'yamamoto2019': base={base!r}; expected one of {sorted(BASES)}")

    def separate(rgb: np.ndarray, **options) -> Separation:
        first = BASES[base](rgb)
        return yamamoto2019_refine(rgb, first.diffuse, **options)

    options = {"omega": omega, "k": k, "epsilon": epsilon, "max_iter": max_iter}
    result = run_separation(image, mask, separate, "yamamoto2019", options, linear=linear,
                            detect_share=detect_share)
    result.params["base"] = base
    return result
