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
mechanism left unchanged. Unlike the reference, a black pixel (or one moved towards a maximum
chromaticity of 1/3) is left unchanged too: the reference divides by zero there and writes NaN
(``Tan2005/zSpecular2Diffuse.m``; met on a render's black background next to the tooth). Matches
SIHR's ``Tan2005.m`` on tests/recon/data/sihr to >= 40 dB (README, highlight table).

Difference from the paper, kept as the reference has it: ``Tan2005/zInit.m`` lines 5-12 take the
logarithm of the difference of neighbouring totals, ``log|I(x+1) - I(x)|``, where the paper's
logarithmic differentiation is the difference of their logarithms, ``log I(x+1) - log I(x)``. With
the paper's, the scale factor between a diffuse pixel and its specular-free version cancels and
``Delta`` is 0 between diffuse pixels of one colour; with the reference's it is ``|log a|``, ``a``
that factor (about 0.1 for near-white enamel), so most pixels are labelled specular at every
``epsilon`` and the mechanism, not the labelling, decides (it leaves pairs of equal chromaticity
alone as noise). ``log_difference=False`` runs the paper's.

The pass is sequential: a pixel moved by its left or upper neighbour is read again, as moved, when
its own turn comes. It runs as the reference's loop does, in raster order, compiled (numba), over
the list of the pixels labelled specular; what a pixel's pair does (a boundary, noise or a move) and
the maximum chromaticity a pixel is moved to are those of the pass's start. After a pass the totals,
chromaticities and ``Delta`` are computed again at the pixels it changed and for the pairs that hold
them, and only the pixels it touched (both of each pair it moved, the pairs computed again) are
labelled again: any other pixel keeps the label a labelling of the whole image would give it (a
boundary, noise, dark, or diffuse with the ``Delta`` it was labelled with). The result is that of
the whole-image labelling and raster pass to the bit (tests/recon/test_tan2005_speed.py holds a
plain implementation). Cost: a few hundred passes, each over the labelled pixels only, and one
labelling of the whole image per ``epsilon`` (on the 1280x720 benchmark frame, 660 passes over 10
million labelled pixels in all; README, highlight table). The compiled functions are cached in
``__pycache__``; with none there, the first call compiles them (about 8 s).

References
----------
Tan RT, Ikeuchi K. Separating reflection components of textured surfaces using a single image. IEEE
TPAMI 2005, 27(2):178-193 (the specular-free image; intensity logarithmic differentiation; the
specular-to-diffuse mechanism; color discontinuity and noise).
Ramos V. SIHR: a MATLAB/GNU Octave toolbox for single image highlight removal. J Open Source
Software 2020, 5(45):1822 (the reference implementation compared with: tests/recon/data/sihr).
"""

from __future__ import annotations

import numba
import numpy as np

from recon.highlight_methods._common import (
    Separation,
    check_positive,
    check_rgb,
    run_separation,
)
from recon.highlight_methods.registry import HighlightResult, register_highlight_method
from synth.core.errors import InputError

__all__ = ["tan2005", "tan2005_separate", "specular_free"]

# pixel labels of the iteration
_SPECULAR_X, _SPECULAR_Y, _DIFFUSE, _BOUNDARY, _NOISE, _DARK = 1, 2, 3, 4, 5, 6
_MOVE, _EDGE, _FLAT = 0, 1, 2          # what a labelled pixel's pair does (`_pair_at`)
# what the iteration keeps of each pixel, one row of 8 (one cache line): its total, red and green
# chromaticities, maximum chromaticity, |Delta| of its pairs along x and y, and the specular-free
# image's logarithmic differences along x and y
_TOTAL, _RED, _GREEN, _MAX_CHROMA, _DELTA, _FREE_DLOG = 0, 1, 2, 3, 4, 6
_DIGIT_BITS = 10                        # the digits of `_sort`


# The compiled part: the iteration on the padded image, its pixels by flat index p = y * width + x
# (the pair of p along x is p + 1, along y p + width; the pixels off the last row and column are
# the ones labelled). IEEE arithmetic as numpy's (error_model="numpy"): a division by zero gives an
# infinity or NaN, not an exception.

@numba.njit(cache=True, error_model="numpy")
def _specular_free_at(r, g, b, lambda_):
    """One pixel of the specular-free image (`specular_free`)."""
    total = r + g + b
    largest = max(max(r, g), b)
    c = largest / total if total != 0 else 0.0
    shift = (total - largest * (3 * c - 1) / (c * (3 * lambda_ - 1))) / 3
    return _clip_255(r - shift), _clip_255(g - shift), _clip_255(b - shift)


@numba.njit(cache=True, error_model="numpy")
def _clip_255(value):
    """`value` clipped to [0, 255], NaN (from a black pixel) to 0."""
    return 0.0 if np.isnan(value) else min(max(value, 0.0), 255.0)


@numba.njit(cache=True, error_model="numpy")
def _specular_free_image(rgb, out, lambda_):
    """`specular_free` of (n, 3) pixels into `out`."""
    for p in range(len(rgb)):
        out[p, 0], out[p, 1], out[p, 2] = _specular_free_at(rgb[p, 0], rgb[p, 1], rgb[p, 2], lambda_)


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
    rgb = np.ascontiguousarray(rgb, np.float64)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InputError(f"tan2005 specular_free: rgb is {rgb.shape}; expected (h, w, 3)")
    out = np.empty_like(rgb)
    _specular_free_image(rgb.reshape(-1, 3), out.reshape(-1, 3), float(lambda_))
    return out


@numba.njit(cache=True, error_model="numpy")
def _chromaticities_at(work, p, state):
    """Total, red and green chromaticities and maximum chromaticity of pixel p (0 where black)."""
    r, g, b = work[p, 0], work[p, 1], work[p, 2]
    t = r + g + b
    state[p, _TOTAL] = t
    if t != 0:
        state[p, _RED], state[p, _GREEN], state[p, _MAX_CHROMA] = r / t, g / t, max(max(r, g), b) / t
    else:
        state[p, _RED], state[p, _GREEN], state[p, _MAX_CHROMA] = 0.0, 0.0, 0.0


@numba.njit(cache=True, error_model="numpy")
def _pair_at(p, axis, width, state, kinds, log_difference, threshold_r, threshold_g, noise):
    """``|Delta|`` and the kind of the pair of pixel p with its right (axis 0) or lower (axis 1)
    neighbour: a colour boundary (both chromaticity steps above the thresholds), noise (maximum
    chromaticities within `noise`) or a move."""
    q = p + 1 if axis == 0 else p + width
    if log_difference:
        step = np.log(np.abs(state[q, _TOTAL] - state[p, _TOTAL]))
    else:
        step = np.log(state[q, _TOTAL]) - np.log(state[p, _TOTAL])
    state[p, _DELTA + axis] = np.abs(step - state[p, _FREE_DLOG + axis])
    edge = ((np.abs(state[q, _RED] - state[p, _RED]) > threshold_r)
            & (np.abs(state[q, _GREEN] - state[p, _GREEN]) > threshold_g))
    flat = np.abs(state[p, _MAX_CHROMA] - state[q, _MAX_CHROMA]) < noise
    kinds[p, axis] = _EDGE if edge else (_FLAT if flat else _MOVE)


@numba.njit(cache=True, error_model="numpy")
def _label_at(p, labels, state, epsilon, first):
    """Label pixel p specular along x, along y or diffuse unless it is dark or (after the `first`
    labelling at an epsilon) a boundary or noise; whether it is now specular. (Without branches:
    the labels of neighbours vary at random.)"""
    label = labels[p]
    free = (label != _DARK) & (first | ((label != _BOUNDARY) & (label != _NOISE)))
    along_x, along_y = state[p, _DELTA] > epsilon, state[p, _DELTA + 1] > epsilon
    new = _SPECULAR_X if along_x else (_SPECULAR_Y if along_y else _DIFFUSE)
    labels[p] = new if free else label
    return free & (along_x | along_y)


@numba.njit(cache=True, error_model="numpy")
def _to_diffuse(work, p, target):
    """The mechanism on pixel p towards maximum chromaticity `target`, in place; whether it changed
    the pixel. A pixel it would turn negative is left unchanged, and so is one it cannot move
    (black, or towards 1/3: a division by zero; the reference writes NaN or infinity there)."""
    r, g, b = work[p, 0], work[p, 1], work[p, 2]
    total = r + g + b
    largest = max(max(r, g), b)
    c = largest / total if total != 0 else 0.0
    diffuse = largest * (3 * c - 1) / (c * (3 * target - 1))
    shift = (total - diffuse) / 3
    r, g, b = r - shift, g - shift, b - shift
    if r > 0 and g > 0 and b > 0 and np.isfinite(r) and np.isfinite(g) and np.isfinite(b):
        work[p, 0], work[p, 1], work[p, 2] = r, g, b
        return True
    return False


@numba.njit(cache=True, error_model="numpy")
def _iterate(work, height, width, lambda_, dark, epsilons, log_difference, threshold_r, threshold_g,
             noise):
    """The iteration (module docstring) on the padded image, in place; the number of passes.

    Parameters
    ----------
    work : (height * width, 3) float64
        The padded image on the 0-255 scale, changed in place.
    lambda_ : float
    dark : float
        The camera-dark level, on the 0-255 scale.
    epsilons : (k,) float64
    log_difference : bool
    threshold_r, threshold_g, noise : float
    """
    n = height * width
    labelled = np.zeros(n, np.bool_)            # off the last row and column
    for y in range(height - 1):
        labelled[y * width:(y + 1) * width - 1] = True
    labels = np.zeros(n, np.uint8)
    # per pixel: the columns _TOTAL ... _FREE_DLOG + 1, a row a cache line (aligned to 64 bytes)
    memory = np.zeros(8 * n + 8)
    start = (-memory.ctypes.data % 64) // 8
    state = memory[start:start + 8 * n].reshape((n, 8))
    kinds = np.zeros((n, 2), np.uint8)          # the kinds of the pairs along x and y
    free_total = np.empty(n)                    # the specular-free image's
    for p in range(n):
        r, g, b = work[p, 0], work[p, 1], work[p, 2]
        if r < dark and g < dark and b < dark:
            labels[p] = _DARK
        _chromaticities_at(work, p, state)
        r, g, b = _specular_free_at(r, g, b, lambda_)
        free_total[p] = r + g + b
    for p in range(n):
        if labelled[p]:
            for axis in range(2):
                # the specular-free image's log|dI| (the reference's) or d log I (the paper's)
                q = p + 1 if axis == 0 else p + width
                if log_difference:
                    state[p, _FREE_DLOG + axis] = np.log(np.abs(free_total[q] - free_total[p]))
                else:
                    state[p, _FREE_DLOG + axis] = np.log(free_total[q]) - np.log(free_total[p])
                _pair_at(p, axis, width, state, kinds, log_difference, threshold_r, threshold_g, noise)
    specular = np.empty(n, np.int64)            # the specular pixels in raster order: specular[:count]
    moved = np.empty(n, np.int64)               # the pixels a pass changed (a few twice)
    touched = np.empty(n, np.int64)             # the pixels to label again after a pass
    touched_in = np.zeros(n, np.int32)          # the pass that put a pixel in `touched`
    scratch, buckets = np.empty(n, np.int64), np.empty((1 << _DIGIT_BITS) + 1, np.int64)  # `_sort`'s
    passes = 0
    for epsilon in epsilons:
        count = 0
        for p in range(n):
            if labelled[p] and labels[p] != _DARK:  # (most of a render's background is dark)
                specular[count] = p
                count += _label_at(p, labels, state, epsilon, True)
        while True:
            passes += 1
            n_moved = n_touched = 0
            # the pass, in raster order, with the kinds and maximum chromaticities of its start
            for k in range(count):
                p = specular[k]
                label = labels[p]
                if label != _SPECULAR_X and label != _SPECULAR_Y:   # made diffuse by an earlier pair
                    continue
                axis = 0 if label == _SPECULAR_X else 1
                q, kind = p + 1 + axis * (width - 1), kinds[p, axis]
                if kind != _MOVE:
                    labels[p] = _BOUNDARY if kind == _EDGE else _NOISE
                    continue
                if state[p, _MAX_CHROMA] < state[q, _MAX_CHROMA]:
                    target, towards = p, state[q, _MAX_CHROMA]
                else:
                    target, towards = q, state[p, _MAX_CHROMA]
                if _to_diffuse(work, target, towards):
                    moved[n_moved] = target
                    n_moved += 1
                labels[p] = labels[q] = _DIFFUSE
                n_touched = _touch(p, labelled, touched, touched_in, n_touched, passes)
                n_touched = _touch(q, labelled, touched, touched_in, n_touched, passes)
            # the changed pixels' values, then the pairs that hold them: both of their own, their
            # left neighbour's along x, the upper one's along y
            for k in range(n_moved):
                _chromaticities_at(work, moved[k], state)
            for k in range(n_moved):
                p = moved[k]
                for c, axis in ((p, 0), (p, 1), (p - 1, 0), (p - width, 1)):
                    if c >= 0 and labelled[c]:
                        _pair_at(c, axis, width, state, kinds, log_difference, threshold_r, threshold_g,
                                 noise)
                        n_touched = _touch(c, labelled, touched, touched_in, n_touched, passes)
            # the labelling: only a touched pixel can change; the others keep their label (a
            # boundary, noise, dark, or diffuse with the Deltas it was labelled with)
            previous, count = count, 0
            for k in range(n_touched):
                specular[count] = touched[k]
                count += _label_at(touched[k], labels, state, epsilon, False)
            if previous <= count:
                break
            _sort(specular, count, n, scratch, buckets)
    return passes


@numba.njit(cache=True, error_model="numpy")
def _sort(values, count, n, scratch, buckets):
    """Sort `values[:count]`, integers in [0, n), in place: a radix sort, the lowest digit first."""
    shift, mask = 0, (1 << _DIGIT_BITS) - 1
    while (n - 1) >> shift:
        buckets[:] = 0
        for k in range(count):
            buckets[((values[k] >> shift) & mask) + 1] += 1
        for digit in range(mask + 1):
            buckets[digit + 1] += buckets[digit]
        for k in range(count):
            digit = (values[k] >> shift) & mask
            scratch[buckets[digit]] = values[k]
            buckets[digit] += 1
        values[:count] = scratch[:count]
        shift += _DIGIT_BITS


@numba.njit(cache=True, error_model="numpy")
def _touch(p, labelled, touched, touched_in, n_touched, passes):
    """Add labelled pixel p to `touched[:n_touched]` unless this pass did; the new length."""
    if labelled[p] and touched_in[p] != passes:
        touched_in[p] = passes
        touched[n_touched] = p
        n_touched += 1
    return n_touched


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
    work = np.ascontiguousarray(np.concatenate([work, work[:, -1:]], 1))
    epsilons = [epsilon_start]
    epsilon = epsilon_start
    while epsilon >= 0:
        epsilons.append(epsilon)
        epsilon = epsilon - epsilon_step
    height, width = work.shape[:2]
    passes = _iterate(work.reshape(-1, 3), height, width, float(lambda_), float(255 * dark),
                      np.array(epsilons, np.float64), bool(log_difference), float(threshold_r),
                      float(threshold_g), float(noise))
    return Separation(work[:-1, :-1] / 255, {"passes": int(passes)})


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
