"""Yoon, Choi & Kweon 2006: reflection components by a specularity-invariant image representation.

Subtracting each pixel's smallest channel removes a white specular component: the specular-free
(two-band) image ``I_sf = I - min_c I_c`` depends on the body colour and the shading only. Of two
neighbouring pixels of one body colour, the ratio of their totals in ``I_sf`` is therefore the ratio
of their diffuse totals, ``r_d = sum(I_sf(x1)) / sum(I_sf(x2))``; the ratio ``r_ds`` of the input's
totals exceeds it where ``x1`` carries more specular light and falls short where ``x2`` does. The
brighter pixel's specular part is removed, spread evenly over the channels::

    r_ds > r_d:  I(x1) -= m / 3,  m = sum(I(x1)) - r_d sum(I(x2))
    r_ds < r_d:  I(x2) -= m / 3,  m = sum(I(x2)) - sum(I(x1)) / r_d

and the passes repeat until no pixel changes by ``m >= 1e-3`` (at most 1001 passes).

The neighbourhood and thresholds are the SIHR toolbox's (``Yoon2006/Yoon2006.m``; the paper does
not fix them): the pixels in column-major order, each paired with the next one down its column; a
pair is skipped where either pixel is grey in ``I_sf`` (total 0), across a colour discontinuity (the
red or green chromaticity of ``I_sf`` differs by more than 0.05), where the first pixel is dark (its
smallest channel below 12/255), and across the end of a column (the last pixel of a column and the
first of the next are not neighbours). ``r_ds`` is taken at the start of each pass.

Differences from the reference:

- ``Yoon2006.m`` line 58 skips the pairs at the pixel indices ``(1:n_row-1) * n_col``, which are
  the ends of the rows of the image read row by row, while its pairs run down the columns: the pairs
  across the ends of the columns, ``(1:n_col-1) * n_row``, are not skipped and others are. Ours skips
  the column ends (``column_ends=True``, the default; held to SIHR with that line corrected:
  ``yoon2006fixed`` in tests/recon/data/sihr) or the reference's indices (``column_ends=False``).
- A pass is computed at once rather than pixel by pixel: a pixel lowered by the pair before it is
  read lowered by its own pair, as in the raster scan, but along a run of such pairs each takes the
  smaller of its total and the one passed on, also where the reference skips a decrease below
  ``1e-3``. Matches SIHR on tests/recon/data/sihr to >= 40 dB (README, highlight table).

The pixels' totals carry the passes (each lowering spreads evenly over the channels), and a pass
computes only the runs of consecutive pairs (a column between skipped pairs) in which the last pass
changed a pixel: the others would do what they did then, nothing.

References
----------
Yoon KJ, Choi Y, Kweon IS. Fast separation of reflection components using a specularity-invariant
image representation. ICIP 2006, 973-976 (the specular-free two-band image; the ratio of
neighbouring pixels; the iterative reduction of the specular component).
Ramos V. SIHR: a MATLAB/GNU Octave toolbox for single image highlight removal. J Open Source
Software 2020, 5(45):1822 (the reference implementation compared with: tests/recon/data/sihr).
"""

from __future__ import annotations

import numpy as np

from recon.highlight_methods._common import (
    Separation,
    channel_min,
    channel_sum,
    check_positive,
    check_rgb,
    column_pixels,
    from_columns,
    run_separation,
)
from recon.highlight_methods.registry import HighlightResult, register_highlight_method
from synth.core.errors import InputError

__all__ = ["yoon2006", "yoon2006_separate"]


def _segmented_cummin(values: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Running minimum of `values` restarted at each True of `starts` (starts[0] must be True)."""
    segment = np.cumsum(starts)
    span = float(values.max() - values.min()) + 1.0
    shifted = values - segment * span            # later segments lie wholly below earlier ones
    return np.minimum.accumulate(shifted) + segment * span


def yoon2006_separate(rgb: np.ndarray, *, threshold_r: float = 0.05, threshold_g: float = 0.05,
                      dark: float = 12 / 255, min_step: float = 1e-3, max_passes: int = 1001,
                      column_ends: bool = True) -> Separation:
    """Yoon, Choi & Kweon 2006 on a float image (module docstring), the reference's parameters as
    defaults.

    Parameters
    ----------
    rgb : (h, w, 3) float
        Linear RGB in [0, 1], white (or white-balanced) light.
    threshold_r, threshold_g : float
        Colour discontinuity: the red or the green chromaticity of ``I_sf`` differs by more (0.05).
    dark : float
        Pairs whose first pixel's smallest channel is below this are skipped (12/255).
    min_step : float
        A decrease of a pixel's total below this is not made, and passes stop when none is (1e-3).
    max_passes : int
        At most this many passes (the reference's 1001).
    column_ends : bool
        Skip the pairs across the end of a column (True) or, as ``Yoon2006.m`` line 58, those at the
        row ends of the image read row by row (False).

    Returns
    -------
    Separation
        `diffuse` is not clipped; `info`: ``passes``.

    Raises
    ------
    InputError
        If `rgb` is not an (h, w, 3) image in [0, 1] or an option is out of range.

    References
    ----------
    Yoon, Choi & Kweon, ICIP 2006 (module docstring).
    """
    rgb = check_rgb(rgb, method="yoon2006")
    for name, value in (("threshold_r", threshold_r), ("threshold_g", threshold_g), ("dark", dark)):
        if not value >= 0:
            raise InputError(f"highlight method 'yoon2006': {name}={value!r}; expected a number >= 0")
    check_positive("min_step", min_step, method="yoon2006")
    if int(max_passes) < 1:
        raise InputError(f"highlight method 'yoon2006': max_passes={max_passes!r}; expected at least 1")
    h, w = rgb.shape[:2]
    pixels = column_pixels(rgb)
    lowest = channel_min(pixels)
    free = pixels - lowest[:, None]
    free_sum = channel_sum(free)
    with np.errstate(invalid="ignore", divide="ignore"):
        chroma = np.where(free_sum[:, None] != 0, free[:, :2] / free_sum[:, None], 0.0)
    step = np.abs(np.diff(chroma, axis=0))
    skip = (free_sum[:-1] == 0) | (free_sum[1:] == 0)
    skip |= (step[:, 0] > threshold_r) | (step[:, 1] > threshold_g)
    ends = np.arange(1, w) * h if column_ends else np.arange(1, h) * w
    skip[ends[ends <= len(skip)] - 1] = True
    skip |= lowest[:-1] < dark
    pairs = np.flatnonzero(~skip)
    if not len(pairs):      # no neighbours to compare (a dark or flat image): nothing is specular
        return Separation(rgb.astype(np.float64, copy=True), {"passes": 0})
    first, second = pairs, pairs + 1
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = free_sum[first] / free_sum[second]
    log_ratio = np.log(ratio)
    live = np.ones(len(pairs), bool)
    # runs of consecutive pairs share pixels, different runs none: a run none of whose pixels changed
    # in a pass changes nothing in the next, so only the runs that changed are computed again
    run = np.cumsum(np.concatenate(([True], np.diff(first) != 1))) - 1
    changed = np.ones(int(run[-1]) + 1 if len(run) else 0, bool)
    start = channel_sum(pixels)
    total = start.copy()
    passes = 0
    for passes in range(1, int(max_passes) + 1):
        sel = np.flatnonzero(changed[run])
        f, g, r, log_r = first[sel], second[sel], ratio[sel], log_ratio[sel]
        s1, s2 = total[f], total[g]
        live[sel] &= (s1 != 0) & (s2 != 0)
        on = live[sel]
        with np.errstate(invalid="ignore", divide="ignore"):
            observed = s1 / s2
        lower_first = on & (observed > r)
        lower_second = on & (observed < r)
        # a pixel lowered by the pair before it enters its own pair lowered: along consecutive
        # pairs that lower the second pixel, total(x2) = min(total(x2), total(x1) / r_d)
        entering = s1.copy()
        index = np.flatnonzero(lower_second)
        if index.size:
            chain_start = np.ones(index.size, bool)
            chain_start[1:] = np.diff(f[index]) != 1
            # in logarithms, log total(x2) + sum of log r_d: a running minimum along the chain
            offset = np.cumsum(log_r[index])
            own = np.log(s2[index]) + offset
            head = np.log(s1[index]) + offset - log_r[index]
            best = _segmented_cummin(np.where(chain_start, np.minimum(own, head), own), chain_start)
            lowered = np.exp(best - offset)
            made = s2[index] - lowered >= min_step
            index, lowered = index[made], lowered[made]
            following = index + 1                         # the pair whose first pixel was lowered
            inside = following < len(sel)
            following, moved = following[inside], lowered[inside]
            joined = f[following] == g[index[inside]]
            entering[following[joined]] = moved[joined]
        m = entering - r * s2
        made_first = np.flatnonzero(lower_first & (m >= min_step))
        total[g[index]] = lowered
        total[f[made_first]] = r[made_first] * s2[made_first]
        changed[:] = False
        changed[run[sel[index]]] = True
        changed[run[sel[made_first]]] = True
        if index.size + made_first.size == 0:
            break
    pixels = pixels - ((start - total) / 3)[:, None]
    return Separation(from_columns(pixels, (h, w)), {"passes": passes})


@register_highlight_method("yoon2006")
def yoon2006(image: np.ndarray, mask: np.ndarray | None = None, *, threshold_r: float = 0.05,
             threshold_g: float = 0.05, dark: float = 12 / 255, min_step: float = 1e-3,
             max_passes: int = 1001, column_ends: bool = True, linear: bool = True,
             detect_share: float = 0.2) -> HighlightResult:
    """Yoon, Choi & Kweon 2006 on the mask's bounding box (`yoon2006_separate`, the reference's
    parameters; its column-end skip corrected, see the module docstring).

    Parameters
    ----------
    image : (H, W, 3) uint8
        sRGB image; decoded to linear RGB when `linear`.
    mask : (H, W) bool, optional
        Tooth pixels (default: the whole image); the method runs on their bounding box, the result
        replaces the mask's pixels only.
    threshold_r, threshold_g, dark, min_step, max_passes, column_ends
        See `yoon2006_separate`.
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
    Yoon, Choi & Kweon, ICIP 2006 (module docstring).
    """
    options = {"threshold_r": threshold_r, "threshold_g": threshold_g, "dark": dark,
               "min_step": min_step, "max_passes": max_passes, "column_ends": column_ends}
    return run_separation(image, mask, yoon2006_separate, "yoon2006", options, linear=linear,
                          detect_share=detect_share)
