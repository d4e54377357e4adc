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

Cost: the neighbourhood grows with the specular area (hundreds of pixels a side on a 1280x720 frame),
and each error pixel searches all of it (README, highlight table: seconds per image).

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
import numpy as np

from recon.highlight_methods._common import Separation, check_positive, check_rgb, run_separation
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
    return np.clip(cv2.filter2D(image, cv2.CV_64F, kernel, borderType=cv2.BORDER_REFLECT), 0.0, 1.0)


def _most_similar(rgb: np.ndarray, consistency: np.ndarray, rows: np.ndarray, cols: np.ndarray, *,
                  half: int, omega: float) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel (rows, cols): the pixel of its (2 half + 1)^2 window minimising the similarity.

    The window is scanned in column-major order with strict improvement, so the first minimiser wins
    (MATLAB's min). The planes are padded by `half` with an infinite cost outside the image, which
    keeps the windows of border pixels to the image.
    """
    h, w, _ = rgb.shape
    width = w + 2 * half
    planes = [np.pad(rgb[..., i], half).ravel() for i in range(3)]
    cost = np.pad(consistency, half, constant_values=np.inf).ravel()
    at = (rows + half) * width + cols + half
    centre = [plane[at] for plane in planes]
    best = np.full(at.size, np.inf)
    best_at = at.copy()
    phi, step = np.empty(at.size), np.empty(at.size)
    for dc in range(-half, half + 1):
        for dr in range(-half, half + 1):
            q = at + (dr * width + dc)
            np.subtract(centre[0], planes[0][q], out=step)
            np.multiply(step, step, out=phi)
            for i in (1, 2):
                np.subtract(centre[i], planes[i][q], out=step)
                phi += step * step
            phi *= omega
            phi += cost[q]
            better = phi < best
            np.copyto(best, phi, where=better)
            np.copyto(best_at, q, where=better)
    return best_at // width - half, best_at % width - half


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
    current, previous = diffuse.copy(), diffuse.copy()
    specular = np.clip(rgb - current, 0.0, 1.0)
    iterations, window, corrected = 0, 0, 0
    while True:
        up_d = _emphasise(current, kernel)
        up = np.clip(up_d + _emphasise(specular, kernel), 0.0, 1.0)
        errors = (up_d > theta).all(-1)
        n_specular = int(((specular @ _GREY) > otsu_level(specular[..., 0])).sum())
        if n_specular == 0:
            break
        window = 2 * int(np.ceil(np.sqrt(n_specular) / 2)) + 1
        half = (window + 1) // 2 - 1
        rows, cols = np.nonzero(errors)
        consistency = (1 - omega) * ((theta - up) ** 2).sum(-1)        # (h, w): the second term
        best_r, best_c = _most_similar(rgb, consistency, rows, cols, half=half, omega=omega)
        current[rows, cols] = previous[best_r, best_c]
        corrected += int(rows.size)
        iterations += 1
        specular = np.clip(rgb - current, 0.0, 1.0)
        if np.sqrt(np.mean((current - previous) ** 2)) < epsilon or iterations >= int(max_iter):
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
