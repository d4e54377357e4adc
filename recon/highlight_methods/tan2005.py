"""Tan & Ikeuchi 2005: reflection components of textured surfaces by the specular-to-diffuse mechanism.

Under a white light the maximum chromaticity ``c = max_c I_c / sum(I)`` of a pixel is its body
colour's where it is diffuse and lower where specular light is added. The specular-free image
replaces every chromaticity by one constant ``Lambda`` (0.6): its pixel ``I - s`` with
``s = (sum(I) - d) / 3`` and ``d = max_c I_c (3 c - 1) / (c (3 Lambda - 1))`` has the diffuse
geometry of the input but not its colours. Logarithmic differentiation compares the two images at
each pair of neighbours (right and below): where both pixels are diffuse the two differences agree,
where one is specular they do not (``|Delta| > epsilon``). The specular-to-diffuse mechanism then
moves the pixel of the pair with the lower maximum chromaticity to the other's (the formula above
with ``Lambda`` the neighbour's ``c``), unless the pair crosses a colour boundary (both the red and
green chromaticity differences above 0.1) or the two chromaticities are already within 0.01 (noise).
The iteration repeats while it labels fewer pixels specular, for ``epsilon`` from 0.5 down to 0 in
steps of 0.01.

The parameters and choices are those of the authors' C++ code as the SIHR toolbox transcribes it
(``Tan2005/``): values on the 0-255 scale, the image padded by a copy of its last row and column,
pixels below 20 in every channel ("camera dark") left alone, ``Delta = |log|dI| - log|dI_sf||``
with ``dI`` the difference of the pixel totals, one pass of the mechanism in raster
order per iteration with the chromaticities of the pass's start, and a pixel turned negative by the
mechanism left unchanged. Matches SIHR's ``Tan2005.m`` on tests/recon/data/sihr to >= 40 dB
(README, highlight table).

Difference from the paper, kept as the reference has it: ``Tan2005/zInit.m`` lines 5-12 take the
logarithm of the difference of neighbouring totals, ``log|I(x+1) - I(x)|``, where the paper's
logarithmic differentiation is the difference of their logarithms, ``log I(x+1) - log I(x)``. With
the paper's, the scale factor between a diffuse pixel and its specular-free version cancels and
``Delta`` is 0 between diffuse pixels of one colour; with the reference's it is ``|log a|``, ``a``
that factor (about 0.1 for near-white enamel), so most pixels are labelled specular at every
``epsilon`` and the mechanism, not the labelling, decides (it leaves pairs of equal chromaticity
alone as noise). ``log_difference=False`` runs the paper's.

The pass is sequential (a pixel moved by its left or upper neighbour is read again); it runs here in
dependency levels: a specular-labelled pixel waits only for the labelled pixels whose pairs share a
pixel with its own and come before it in raster order (left, above, above right), so the pixels of
one level are moved at once and the result is that of the raster scan.

References
----------
Tan RT, Ikeuchi K. Separating reflection components of textured surfaces using a single image. IEEE
TPAMI 2005, 27(2):178-193 (the specular-free image; intensity logarithmic differentiation; the
specular-to-diffuse mechanism; color discontinuity and noise).
Ramos V. SIHR: a MATLAB/GNU Octave toolbox for single image highlight removal. J Open Source
Software 2020, 5(45):1822 (the reference implementation compared with: tests/recon/data/sihr).
"""

from __future__ import annotations

import numpy as np

from recon.highlight_methods._common import (
    Separation,
    channel_max,
    channel_sum,
    check_positive,
    check_rgb,
    run_separation,
)
from recon.highlight_methods.registry import HighlightResult, register_highlight_method
from synth.core.errors import InputError

__all__ = ["tan2005", "tan2005_separate", "specular_free", "raster_levels"]

# pixel labels of the iteration
_SPECULAR_X, _SPECULAR_Y, _DIFFUSE, _BOUNDARY, _NOISE, _DARK = 1, 2, 3, 4, 5, 6


def _max_chroma(rgb: np.ndarray) -> np.ndarray:
    total = channel_sum(rgb)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total != 0, channel_max(rgb) / total, 0.0)


def specular_free(rgb: np.ndarray, *, lambda_: float = 0.6) -> np.ndarray:
    """The specular-free image: every pixel moved to maximum chromaticity `lambda_`, clipped to [0, 255].

    Parameters
    ----------
    rgb : (h, w, 3) float64
        Values on the 0-255 scale.
    lambda_ : float
        The common maximum chromaticity, in (1/3, 1).

    Returns
    -------
    (h, w, 3) float64
        Black where the pixel is black.
    """
    c = _max_chroma(rgb)
    with np.errstate(invalid="ignore", divide="ignore"):
        diffuse = channel_max(rgb) * (3 * c - 1) / (c * (3 * lambda_ - 1))
        out = np.clip(rgb - ((channel_sum(rgb) - diffuse) / 3)[..., None], 0, 255)
    return np.nan_to_num(out, nan=0.0)


def _log_differences(total: np.ndarray, log_difference: bool) -> tuple[np.ndarray, np.ndarray]:
    """Along x and y: ``log|dI|`` (the reference's) or ``d log I`` (the paper's), (h - 1, w - 1) each."""
    with np.errstate(divide="ignore", invalid="ignore"):
        if log_difference:
            return (np.log(np.abs(total[:-1, 1:] - total[:-1, :-1])),
                    np.log(np.abs(total[1:, :-1] - total[:-1, :-1])))
        log = np.log(total)
        return log[:-1, 1:] - log[:-1, :-1], log[1:, :-1] - log[:-1, :-1]


def raster_levels(along_x: np.ndarray, along_y: np.ndarray) -> np.ndarray:
    """Dependency level of each labelled pixel in one raster pass of the mechanism.

    A pixel labelled along x changes itself and its right neighbour, one labelled along y itself and
    the one below; a pixel waits for the earlier pixels that change one of its two: the left one if
    labelled along x, the one above if along y, and, if it is labelled along x, the one above right
    if along y. ``level = 1 + max(level of those)``, 0 without any; pixels of one level share no
    pixel, so they can be moved at once in any order.

    Parameters
    ----------
    along_x, along_y : (h, w) bool
        Disjoint; the last row and column of the image the pass runs on are neither.

    Returns
    -------
    (h, w) int
        -1 where neither.
    """
    h, w = along_x.shape
    cells = np.flatnonzero((along_x | along_y).ravel())
    n = len(cells)
    levels = np.full(h * w, -1, np.int64)
    if not n:
        return levels.reshape(h, w)
    # position of each pixel among the labelled ones; n (level -1) for the others and off the image
    pos = np.full(h * w + w + 1, n, np.int64)
    pos[cells] = np.arange(n)
    x_cell = np.append(along_x.ravel()[cells], False)
    y_cell = np.append(along_y.ravel()[cells], False)
    shifted = cells + w + 1                            # pos[shifted + d]: pixel cell + d, d >= -w - 1
    pos = np.concatenate([np.full(w + 1, n, np.int64), pos])
    first_col = cells % w == 0
    left = np.where(first_col, n, pos[shifted - 1])
    left = np.where(x_cell[left], left, n)
    up = pos[shifted - w]
    up = np.where(y_cell[up], up, n)
    up_right = np.where(cells % w == w - 1, n, pos[shifted - w + 1])
    up_right = np.where(x_cell[:n] & y_cell[up_right], up_right, n)
    level = np.zeros(n + 1, np.int64)
    level[n] = -1
    while True:
        new = np.maximum(np.maximum(level[left], level[up]), level[up_right]) + 1
        if np.array_equal(new, level[:n]):
            break
        level[:n] = new
    levels[cells] = level[:n]
    return levels.reshape(h, w)


def _label(labels: np.ndarray, total: np.ndarray, sf_dlog: tuple, epsilon: float,
           log_difference: bool) -> int:
    """Relabel the free pixels specular in x, in y or diffuse; return how many are specular."""
    dx, dy = _log_differences(total, log_difference)
    with np.errstate(invalid="ignore"):
        ex = np.abs(dx - sf_dlog[0]) > epsilon
        ey = np.abs(dy - sf_dlog[1]) > epsilon
    inner = labels[:-1, :-1]
    free = (inner != _BOUNDARY) & (inner != _NOISE) & (inner != _DARK)
    spec_x = free & ex
    spec_y = free & ~ex & ey
    inner[free] = _DIFFUSE
    inner[spec_x] = _SPECULAR_X
    inner[spec_y] = _SPECULAR_Y
    return int(spec_x.sum() + spec_y.sum())


def _to_diffuse(pixels: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The mechanism on (k, 3) pixels towards maximum chromaticities (k,); negative results unchanged."""
    c = _max_chroma(pixels)
    with np.errstate(invalid="ignore", divide="ignore"):
        diffuse = channel_max(pixels) * (3 * c - 1) / (c * (3 * target - 1))
    moved = pixels - ((channel_sum(pixels) - diffuse) / 3)[:, None]
    return np.where((moved <= 0).any(1, keepdims=True), pixels, moved)


def _pass(rgb: np.ndarray, labels: np.ndarray, threshold_r: float, threshold_g: float,
          noise: float) -> None:
    """One raster pass of the mechanism over the specular-labelled pixels, in place."""
    inner = labels[:-1, :-1]
    along_x, along_y = inner == _SPECULAR_X, inner == _SPECULAR_Y
    if not (along_x.any() or along_y.any()):
        return
    width = labels.shape[1]
    flat_rgb, flat_labels = rgb.reshape(-1, 3), labels.reshape(-1)
    total = channel_sum(flat_rgb)
    with np.errstate(invalid="ignore", divide="ignore"):
        chroma = np.where(total[:, None] != 0, flat_rgb[:, :2] / total[:, None], 0.0)
        max_chroma = np.where(total != 0, channel_max(flat_rgb) / total, 0.0)
    levels = raster_levels(along_x, along_y)
    ys, xs = np.nonzero(levels >= 0)
    level = levels[ys, xs]
    order = np.argsort(level, kind="stable")
    cells = (ys * width + xs)[order]
    bounds = np.flatnonzero(np.diff(level[order])) + 1
    for cell in np.split(cells, bounds):
        label = flat_labels[cell]
        x_step = label == _SPECULAR_X
        keep = x_step | (label == _SPECULAR_Y)
        if not keep.all():                                # turned diffuse by an earlier pair
            cell, x_step = cell[keep], x_step[keep]
            if not len(cell):
                continue
        other = cell + np.where(x_step, 1, width)
        step = np.abs(chroma[other] - chroma[cell])
        boundary = (step[:, 0] > threshold_r) & (step[:, 1] > threshold_g)
        here, there = max_chroma[cell], max_chroma[other]
        flat = ~boundary & (np.abs(here - there) < noise)
        flat_labels[cell[boundary]] = _BOUNDARY
        flat_labels[cell[flat]] = _NOISE
        move = ~(boundary | flat)
        cell, other, here, there = cell[move], other[move], here[move], there[move]
        lower = here < there
        target = np.where(lower, cell, other)
        flat_rgb[target] = _to_diffuse(flat_rgb[target], np.where(lower, there, here))
        flat_labels[cell] = _DIFFUSE
        flat_labels[other] = _DIFFUSE


def tan2005_separate(rgb: np.ndarray, *, lambda_: float = 0.6, dark: float = 20 / 255,
                     epsilon_start: float = 0.5, epsilon_step: float = 0.01, threshold_r: float = 0.1,
                     threshold_g: float = 0.1, noise: float = 0.01, log_difference: bool = True
                     ) -> Separation:
    """Tan & Ikeuchi 2005 on a float image (module docstring), the reference's parameters as defaults.

    Parameters
    ----------
    rgb : (h, w, 3) float
        Linear RGB in [0, 1], white (or white-balanced) light.
    lambda_ : float
        Maximum chromaticity of the specular-free image, in (1/3, 1) (0.6).
    dark : float
        "Camera dark": pixels below this in every channel are not labelled (20/255).
    epsilon_start, epsilon_step : float
        The threshold of the logarithmic differentiation falls from `epsilon_start` to 0 by
        `epsilon_step` (by repeated subtraction, as the reference; 0.5 runs twice).
    threshold_r, threshold_g : float
        A pair whose red and green chromaticities both differ by more is a colour boundary (0.1).
    noise : float
        A pair whose maximum chromaticities differ by less is left as noise (0.01).
    log_difference : bool
        ``Delta`` from the logarithm of the differences (True, the reference's) or the difference of
        the logarithms (False, the paper's); module docstring.

    Returns
    -------
    Separation
        `info`: ``passes`` (passes of the mechanism over the image).

    Raises
    ------
    InputError
        If `rgb` is not an (h, w, 3) image in [0, 1] or an option is out of range.

    References
    ----------
    Tan & Ikeuchi, TPAMI 2005 (module docstring).
    """
    rgb = check_rgb(rgb, method="tan2005")
    if not 1 / 3 < lambda_ < 1:
        raise InputError(f"highlight method 'tan2005': lambda_={lambda_!r}; expected a maximum "
                         "chromaticity in (1/3, 1) (the reference's 0.6)")
    check_positive("epsilon_start", epsilon_start, method="tan2005")
    check_positive("epsilon_step", epsilon_step, method="tan2005")
    for name, value in (("dark", dark), ("threshold_r", threshold_r), ("threshold_g", threshold_g),
                        ("noise", noise)):
        if not value >= 0:
            raise InputError(f"highlight method 'tan2005': {name}={value!r}; expected a number >= 0")
    work = 255 * np.concatenate([rgb, rgb[-1:]], 0)
    work = np.concatenate([work, work[:, -1:]], 1)
    labels = np.zeros(work.shape[:2], np.uint8)
    labels[(work < 255 * dark).all(-1)] = _DARK
    sf_dlog = _log_differences(channel_sum(specular_free(work, lambda_=lambda_)), log_difference)
    epsilons = [epsilon_start]
    epsilon = epsilon_start
    while epsilon >= 0:
        epsilons.append(epsilon)
        epsilon = epsilon - epsilon_step
    passes = 0
    for epsilon in epsilons:
        count = _label(labels, channel_sum(work), sf_dlog, epsilon, log_difference)
        while True:
            _pass(work, labels, threshold_r, threshold_g, noise)
            passes += 1
            previous, count = count, _label(labels, channel_sum(work), sf_dlog, epsilon, log_difference)
            if previous <= count:
                break
        labels[labels != _DARK] = 0
    return Separation(work[:-1, :-1] / 255, {"passes": passes})


@register_highlight_method("tan2005")
def tan2005(image: np.ndarray, mask: np.ndarray | None = None, *, lambda_: float = 0.6,
            dark: float = 20 / 255, epsilon_start: float = 0.5, epsilon_step: float = 0.01,
            threshold_r: float = 0.1, threshold_g: float = 0.1, noise: float = 0.01,
            log_difference: bool = True, linear: bool = True, detect_share: float = 0.2) -> HighlightResult:
    """Tan & Ikeuchi 2005 on the mask's bounding box (`tan2005_separate`, the reference's parameters;
    ``Delta`` as the reference computes it, not as the paper writes it: module docstring).

    Parameters
    ----------
    image : (H, W, 3) uint8
        sRGB image; decoded to linear RGB when `linear`.
    mask : (H, W) bool, optional
        Tooth pixels (default: the whole image); the method runs on their bounding box, the result
        replaces the mask's pixels only.
    lambda_, dark, epsilon_start, epsilon_step, threshold_r, threshold_g, noise, log_difference
        See `tan2005_separate`.
    linear : bool
    detect_share : float
        `detected`: removed specular luminance above this share of the pixel's luminance.

    Returns
    -------
    HighlightResult
        `params` holds the options and ``passes``.

    Raises
    ------
    InputError
        On a bad image or mask, or options out of range.

    References
    ----------
    Tan & Ikeuchi, TPAMI 2005 (module docstring).
    """
    options = {"lambda_": lambda_, "dark": dark, "epsilon_start": epsilon_start,
               "epsilon_step": epsilon_step, "threshold_r": threshold_r, "threshold_g": threshold_g,
               "noise": noise, "log_difference": log_difference}
    return run_separation(image, mask, tan2005_separate, "tan2005", options, linear=linear,
                          detect_share=detect_share)
