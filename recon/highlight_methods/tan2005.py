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

The pass is sequential (a pixel moved by its left or upper neighbour is read again); it runs here in
dependency levels with the result of the raster scan. Whether a labelled pixel's pair is a boundary,
noise or a move follows from the chromaticities of the pass's start, and boundaries and noise change
only their own label, so a moving pixel waits only for the moving pixels before it in raster order
whose pairs share a pixel with its own (left, above, above right); the pixels of one level move at
once. After a pass the totals, chromaticities and ``Delta`` are computed again only where it moved
pixels. Cost: a few hundred passes over the labelled pixels, each with a few operations over the
whole image (on the 1280x720 benchmark frame, 760 passes: README, highlight table).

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
    active = along_x | along_y
    cells = np.flatnonzero(active)
    if len(cells) < active.size // 64:
        return _sparse_levels(along_x, along_y, cells)
    levels = np.where(active, 0, -1).astype(np.int64)
    # links: (y, x) after its left neighbour, after the one above, after the one above right
    after_left = np.zeros((h, w), bool)
    after_left[:, 1:] = active[:, 1:] & along_x[:, :-1]
    after_above = np.zeros((h, w), bool)
    after_above[1:] = active[1:] & along_y[:-1]
    after_diagonal = np.zeros((h, w), bool)
    after_diagonal[1:, :-1] = along_x[1:, :-1] & along_y[:-1, 1:]
    # longest paths by closures: along each run of left links (rows) and of above links (columns)
    # the level is a running maximum of (level - position) + position; repeated with the diagonal
    # links until nothing changes (as many rounds as a path changes direction)
    while True:
        before = levels.copy()
        levels = _chain_closure(levels, after_left)
        levels = _chain_closure(levels.T, after_above.T).T
        step = np.full((h, w), -1, np.int64)
        step[1:, :-1] = levels[:-1, 1:] + 1
        levels = np.where(after_diagonal, np.maximum(levels, step), levels)
        if np.array_equal(levels, before):
            return np.ascontiguousarray(levels)


def _sparse_levels(along_x: np.ndarray, along_y: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """`raster_levels` for few labelled pixels (flat indices `cells`): the recurrence relaxed over
    them alone, as many rounds as the longest path."""
    h, w = along_x.shape
    n = len(cells)
    levels = np.full(h * w, -1, np.int64)
    if not n:
        return levels.reshape(h, w)
    # position of each pixel among the labelled ones; n (level -1) for the others and off the image
    pos = np.full(h * w + 2 * w + 2, n, np.int64)
    pos[cells + w + 1] = np.arange(n)                 # pos[p + w + 1]: pixel p, p >= -w - 1
    x_cell = np.append(along_x.ravel()[cells], False)
    y_cell = np.append(along_y.ravel()[cells], False)
    at = cells + w + 1
    column = cells % w
    left = np.where(column == 0, n, pos[at - 1])
    left = np.where(x_cell[left], left, n)
    up = pos[at - w]
    up = np.where(y_cell[up], up, n)
    up_right = np.where(column == w - 1, n, pos[at - w + 1])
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


def _chain_closure(levels: np.ndarray, linked: np.ndarray) -> np.ndarray:
    """``level(x) = max(level(x), level(x - 1) + 1)`` along each row where `linked` (x after x - 1)."""
    shape = levels.shape
    flat = np.ascontiguousarray(levels).ravel()
    start = ~np.ascontiguousarray(linked).ravel()
    segment = np.cumsum(start)
    position = np.arange(flat.size)
    big = 4 * (flat.size + 2)
    value = flat - position + segment * big
    return (np.maximum.accumulate(value) - segment * big + position).reshape(shape)


def _label(labels: np.ndarray, deltas: tuple, epsilon: float) -> int:
    """Relabel the free pixels specular in x, in y or diffuse; return how many are specular."""
    with np.errstate(invalid="ignore"):
        ex = deltas[0] > epsilon
        ey = deltas[1] > epsilon
    inner = labels[:-1, :-1]
    free = (inner != _BOUNDARY) & (inner != _NOISE) & (inner != _DARK)
    spec_x = free & ex
    spec_y = free & ~ex & ey
    inner[free] = _DIFFUSE
    inner[spec_x] = _SPECULAR_X
    inner[spec_y] = _SPECULAR_Y
    return int(np.count_nonzero(spec_x) + np.count_nonzero(spec_y))


def _to_diffuse(pixels: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The mechanism on (k, 3) pixels towards maximum chromaticities (k,); negative results unchanged,
    and so are pixels it cannot move (black, or towards 1/3: a division by zero; the reference
    writes NaN or infinity there)."""
    c = _max_chroma(pixels)
    with np.errstate(invalid="ignore", divide="ignore"):
        diffuse = channel_max(pixels) * (3 * c - 1) / (c * (3 * target - 1))
    moved = pixels - ((channel_sum(pixels) - diffuse) / 3)[:, None]
    keep = (moved <= 0).any(1, keepdims=True) | ~np.isfinite(moved).all(1, keepdims=True)
    return np.where(keep, pixels, moved)


_MOVE, _EDGE, _FLAT = 0, 1, 2          # what a labelled pixel's pair does (`_Pairs`)


class _Pairs:
    """What the labelling and a pass read of each pixel's pairs with its right and lower neighbours,
    (h - 1, w - 1) each: ``|Delta|`` (`deltas`) and whether the pair is a colour boundary (both
    chromaticity steps above the thresholds), noise (maximum chromaticities within `noise`) or a
    move (`classes`); with the per-pixel totals, chromaticities and maximum chromaticities, (h, w).
    After a pass they are computed again at the moved pixels and the pairs that hold them."""

    def __init__(self, rgb: np.ndarray, sf_dlog: tuple, *, log_difference: bool, threshold_r: float,
                 threshold_g: float, noise: float):
        self.sf_dlog, self.log_difference = sf_dlog, log_difference
        self.thresholds = (threshold_r, threshold_g, noise)
        self.total = channel_sum(rgb)
        self.chroma, self.max_chroma = self._chromaticities(rgb, self.total)
        h, w = self.total.shape
        ys, xs = np.mgrid[:h - 1, :w - 1]
        self.deltas = [np.empty((h - 1, w - 1)), np.empty((h - 1, w - 1))]
        self.classes = [np.empty((h - 1, w - 1), np.uint8), np.empty((h - 1, w - 1), np.uint8)]
        self._pairs(ys.ravel(), xs.ravel())

    @staticmethod
    def _chromaticities(pixels: np.ndarray, total: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(invalid="ignore", divide="ignore"):
            chroma = np.where(total[..., None] != 0, pixels[..., :2] / total[..., None], 0.0)
            return chroma, np.where(total != 0, channel_max(pixels) / total, 0.0)

    def _pairs(self, ys: np.ndarray, xs: np.ndarray) -> None:
        threshold_r, threshold_g, noise = self.thresholds
        for axis, (py, px) in enumerate(((ys, xs + 1), (ys + 1, xs))):
            here_t, there_t = self.total[ys, xs], self.total[py, px]
            with np.errstate(divide="ignore", invalid="ignore"):
                step = (np.log(np.abs(there_t - here_t)) if self.log_difference
                        else np.log(there_t) - np.log(here_t))
                self.deltas[axis][ys, xs] = np.abs(step - self.sf_dlog[axis][ys, xs])
            chroma_step = np.abs(self.chroma[py, px] - self.chroma[ys, xs])
            edge = (chroma_step[:, 0] > threshold_r) & (chroma_step[:, 1] > threshold_g)
            flat = ~edge & (np.abs(self.max_chroma[ys, xs] - self.max_chroma[py, px]) < noise)
            self.classes[axis][ys, xs] = np.where(edge, _EDGE, np.where(flat, _FLAT, _MOVE))

    def update(self, rgb: np.ndarray, moved: np.ndarray) -> None:
        """Recompute at the moved pixels (flat indices into (h, w)) and the pairs holding them."""
        h, w = self.total.shape
        moved = np.unique(moved)
        ys, xs = np.divmod(moved, w)
        pixels = rgb[ys, xs]
        total = channel_sum(pixels)
        self.total[ys, xs] = total
        self.chroma[ys, xs], self.max_chroma[ys, xs] = self._chromaticities(pixels, total)
        # pairs holding a moved pixel: its own, its left neighbour's (along x), the upper one's (y)
        cy, cx = np.concatenate([ys, ys, ys - 1]), np.concatenate([xs, xs - 1, xs])
        keep = (cy >= 0) & (cx >= 0) & (cy < h - 1) & (cx < w - 1)
        cells = np.unique(cy[keep] * w + cx[keep])
        self._pairs(*np.divmod(cells, w))


def _pass(rgb: np.ndarray, labels: np.ndarray, pairs: _Pairs) -> np.ndarray:
    """One raster pass of the mechanism over the specular-labelled pixels, in place; the flat indices
    of the pixels it moved.

    What a labelled pixel does (boundary, noise or move) follows from the chromaticities of the
    pass's start (`pairs`); boundaries and noise change only their own label,
    so only the moving pixels wait for each other (`raster_levels`); the others are labelled after,
    unless a moving pixel before them made them diffuse.
    """
    (class_x, class_y), max_chroma = pairs.classes, pairs.max_chroma
    inner = labels[:-1, :-1]
    along_x, along_y = inner == _SPECULAR_X, inner == _SPECULAR_Y
    moving_x, moving_y = along_x & (class_x == _MOVE), along_y & (class_y == _MOVE)
    moved = []
    if moving_x.any() or moving_y.any():
        width = labels.shape[1]
        flat_rgb, flat_labels, flat_chroma = rgb.reshape(-1, 3), labels.reshape(-1), max_chroma.reshape(-1)
        levels = raster_levels(moving_x, moving_y)
        ys, xs = np.nonzero(levels >= 0)
        level = levels[ys, xs]
        order = np.argsort(level, kind="stable")
        cells = (ys * width + xs)[order]
        bounds = np.flatnonzero(np.diff(level[order])) + 1
        for group in np.split(cells, bounds):
            label = flat_labels[group]
            along = label == _SPECULAR_X
            keep = along | (label == _SPECULAR_Y)
            if not keep.all():                            # turned diffuse by an earlier pair
                group, along = group[keep], along[keep]
                if not len(group):
                    continue
            partner = group + np.where(along, 1, width)
            here, there = flat_chroma[group], flat_chroma[partner]
            lower = here < there
            target = np.where(lower, group, partner)
            flat_rgb[target] = _to_diffuse(flat_rgb[target], np.where(lower, there, here))
            moved.append(target)
            flat_labels[group] = _DIFFUSE
            flat_labels[partner] = _DIFFUSE
    # the boundaries and noise that no moving pixel before them made diffuse
    kind = np.where(inner == _SPECULAR_X, class_x, np.where(inner == _SPECULAR_Y, class_y, _MOVE))
    inner[kind == _EDGE] = _BOUNDARY
    inner[kind == _FLAT] = _NOISE
    return np.concatenate(moved) if moved else np.zeros(0, np.int64)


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
    pairs = _Pairs(work, sf_dlog, log_difference=log_difference, threshold_r=threshold_r,
                   threshold_g=threshold_g, noise=noise)
    for epsilon in epsilons:
        count = _label(labels, pairs.deltas, epsilon)
        while True:
            moved = _pass(work, labels, pairs)
            if moved.size:
                pairs.update(work, moved)
            passes += 1
            previous, count = count, _label(labels, pairs.deltas, epsilon)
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
