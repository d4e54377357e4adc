"""Akashi & Okatani 2016: separation of reflection components by sparse non-negative matrix factorisation.

The image, as a (3, N) matrix ``V`` of pixel colours (scaled to [0, 255]), is factorised as
``V ~ W H`` with ``W = [i_s, W_d]``: ``i_s = (1, 1, 1) / sqrt(3)`` the (white) illumination colour,
fixed, and ``W_d`` the ``R - 1`` body colours (unit columns); ``H >= 0`` holds each pixel's specular
amount (row 0) and its body-colour weights. The objective ``1/2 ||V - W H||_F^2 + lambda * sum(H)``
(``lambda`` = 3) makes the weights sparse: a pixel is explained by few body colours. The updates are
multiplicative (sparse NMF with normalised basis columns), ``W_d``'s from the diffuse residual
``V_l = max(0, V - i_s H_0)``::

    H   <- H * (W'V) / (W'W H + lambda)                     (W with unit columns)
    W_d <- W_d * (V_l H_d' + W_d * (1 W_d H_d H_d')) / (W_d H_d H_d' + W_d * (1 V_l H_d'))

(``1`` the 3x3 matrix of ones), until the objective changes by less than ``exp(-15)`` of itself or
after `max_iter` (10000) updates; the diffuse estimate is ``W_d H_d / 255``, not clipped.

The initial ``H`` and ``W_d`` are uniform in [1, 255) (the paper's random start; `seed` makes it
repeatable, `init` supplies it). SIHR's ``Akashi2016.m`` line 56 measures the objective with the
Frobenius norm itself, not its square; the norm only decides when to stop, and `squared_norm` picks
the paper's (default) or SIHR's. The paper's repeated trials with different starts are not run
(nor are they in SIHR).

Cost: the updates are compiled (numba) and each makes one pass over the pixels, in blocks of 1024
pixels run in parallel (from 8 blocks on; smaller images on one thread): a block's H update
(``W'W H`` taken as ``W'(W H)``), its ``V_l`` and its sums ``H H'``, ``V H'``, ``V_l H_d'`` and
``sum(H)``, from which the ``W_d`` update and the objective
(``||V - W H||^2 = ||V||^2 - 2 <W, V H'> + <W'W, H H'>``) follow without forming ``W H``. The
blocks' sums are added in block order, so the result does not depend on the number of threads; it
differs from the same updates done one numpy array operation at a time by float rounding only
(3.5e-14 of the largest value after the 7,959 updates of the benchmark's tooth crop, which stops at
the same update). Still slow, by the paper's design: thousands of updates, each about 0.5 ms on
one thread for that 168x210 crop and 17 ms for a whole 1280x720 frame (README, highlight table).

References
----------
Akashi Y, Okatani T. Separation of reflection components by sparse non-negative matrix
factorization. Computer Vision and Image Understanding 2016, 146:77-85 (the model with a fixed
illumination column, the sparse objective and its multiplicative updates).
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
    column_pixels,
    from_columns,
    run_separation,
)
from recon.highlight_methods.registry import HighlightResult, register_highlight_method
from synth.core.errors import InputError

__all__ = ["akashi2016", "akashi2016_separate"]


def _unit_columns(matrix: np.ndarray) -> np.ndarray:
    norm = np.sqrt((matrix ** 2).sum(0))
    return np.divide(matrix, norm, out=np.zeros_like(matrix), where=norm != 0)


# The compiled factorisation: pixels in blocks of _BLOCK (the block sums fix the order of every sum
# over pixels, whatever the number of threads)
_BLOCK = 1024
_PARALLEL_BLOCKS = 8                # fewer blocks run on one thread


@numba.njit(cache=True, error_model="numpy")
def _block_update(v, h, m, unit, lam, s, w_h, v_l):
    """The H update of a block's first `m` pixels, in place (v: (3, B), h: (R, B)), then its V_l.

    ``W'W H`` is taken as ``W'(W H)``: first ``w_h = W H`` (3, B), four rows of H a pass (a missing
    fourth row weighs 0 and adds +0.0, which changes nothing), then
    ``h_k <- h_k (w_k' v) / (w_k' w_h + lam)``. Every operation in the order written (no
    reassociation); the loops over pixels vectorise as they are."""
    rank = h.shape[0]
    for j in range(3):
        y = w_h[j]
        for q in range(0, rank, 4):
            q1, q2, q3 = min(q + 1, rank - 1), min(q + 2, rank - 1), min(q + 3, rank - 1)
            u0 = unit[j, q]
            u1 = unit[j, q1] if q + 1 < rank else 0.0
            u2 = unit[j, q2] if q + 2 < rank else 0.0
            u3 = unit[j, q3] if q + 3 < rank else 0.0
            h0, h1, h2, h3 = h[q], h[q1], h[q2], h[q3]
            if q == 0:
                for i in range(m):
                    y[i] = u0 * h0[i] + u1 * h1[i] + u2 * h2[i] + u3 * h3[i]
            else:
                for i in range(m):
                    y[i] = y[i] + u0 * h0[i] + u1 * h1[i] + u2 * h2[i] + u3 * h3[i]
    v0, v1, v2 = v[0], v[1], v[2]
    y0, y1, y2 = w_h[0], w_h[1], w_h[2]
    for k in range(rank):
        u0, u1, u2 = unit[0, k], unit[1, k], unit[2, k]
        hk = h[k]
        for i in range(m):
            w_v = u0 * v0[i] + u1 * v1[i] + u2 * v2[i]
            hk[i] = hk[i] * w_v / (u0 * y0[i] + u1 * y1[i] + u2 * y2[i] + lam)
    h0 = h[0]
    for j in range(3):
        vj, lj = v[j], v_l[j]
        for i in range(m):
            x = vj[i] - s * h0[i]
            lj[i] = 0.0 if x < 0.0 else x                               # np.maximum(x, 0), NaN kept


@numba.njit(cache=True, error_model="numpy", fastmath={"reassoc"})
def _dots(x0, x1, y0, y1, y2, y3, m, out, o0, o1, b0, b1, b2, b3):
    """``out[o + b] = sum_i x[i] y_b[i]`` for two x rows and four y rows at once.

    The sums may be reassociated so that they vectorise (as a BLAS's do): the order in which a dot
    product adds its terms, which then depends on the CPU's vector width, and nothing else."""
    s00 = s01 = s02 = s03 = s10 = s11 = s12 = s13 = 0.0
    for i in range(m):
        a, c, p, q, t, u = x0[i], x1[i], y0[i], y1[i], y2[i], y3[i]
        s00 += a * p
        s01 += a * q
        s02 += a * t
        s03 += a * u
        s10 += c * p
        s11 += c * q
        s12 += c * t
        s13 += c * u
    out[o0 + b0] = s00
    out[o0 + b1] = s01
    out[o0 + b2] = s02
    out[o0 + b3] = s03
    out[o1 + b0] = s10
    out[o1 + b1] = s11
    out[o1 + b2] = s12
    out[o1 + b3] = s13


@numba.njit(cache=True, error_model="numpy")
def _row(h, v, v_l, ones, a):
    rank = h.shape[0]
    if a < rank:
        return h[a]
    if a < rank + 3:
        return v[a - rank]
    if a < rank + 6:
        return v_l[a - rank - 3]
    return ones


@numba.njit(cache=True, error_model="numpy")
def _block_sums(h, v, v_l, ones, m, out):
    """``out[a R + b] = <X_a, h_b>`` over the block for the rows X = (H, V, V_l, 1): H H' (b >= a, the
    rest by symmetry), V H', V_l H' and the row sums of H, two X rows by four H rows a pass."""
    rank = h.shape[0]
    n_x = rank + 7
    for a in range(0, n_x, 2):
        a1 = min(a + 1, n_x - 1)
        start = (a // 4) * 4 if a1 < rank else 0                        # H H' above the diagonal only
        x0, x1 = _row(h, v, v_l, ones, a), _row(h, v, v_l, ones, a1)
        for q in range(start, rank, 4):
            b1, b2, b3 = min(q + 1, rank - 1), min(q + 2, rank - 1), min(q + 3, rank - 1)
            _dots(x0, x1, h[q], h[b1], h[b2], h[b3], m, out, a * rank, a1 * rank, q, b1, b2, b3)


@numba.njit(cache=True, error_model="numpy", parallel=True)
def _pass(v, h, n, unit, lam, s, partial):
    """The H update of every pixel and the pixel sums of each block (`partial`), blocks in parallel."""
    n_blocks, rank, size = h.shape
    for c in numba.prange(n_blocks):
        m = min(size, n - c * size)
        w_h, v_l, ones = np.empty((3, size)), np.empty((3, size)), np.ones(size)
        _block_update(v[c], h[c], m, unit, lam, s, w_h, v_l)
        _block_sums(h[c], v[c], v_l, ones, m, partial[c])


@numba.njit(cache=True, error_model="numpy")
def _pass_serial(v, h, n, unit, lam, s, partial):
    """`_pass` on the calling thread (small images: starting threads would cost more than it saves)."""
    n_blocks, rank, size = h.shape
    w_h, v_l, ones = np.empty((3, size)), np.empty((3, size)), np.ones(size)
    for c in range(n_blocks):
        m = min(size, n - c * size)
        _block_update(v[c], h[c], m, unit, lam, s, w_h, v_l)
        _block_sums(h[c], v[c], v_l, ones, m, partial[c])


@numba.njit(cache=True, error_model="numpy")
def _unit(matrix):
    out = np.zeros_like(matrix)
    for k in range(matrix.shape[1]):
        norm = np.sqrt(matrix[0, k] ** 2 + matrix[1, k] ** 2 + matrix[2, k] ** 2)
        if norm != 0:
            for j in range(3):
                out[j, k] = matrix[j, k] / norm
    return out


@numba.njit(cache=True, error_model="numpy")
def _factorise(v, h, n, basis, lam, tol, max_iter, squared_norm, v_norm, s, parallel):
    """The update loop of `akashi2016_separate` on the blocked V (n_blocks, 3, B) and H (n_blocks, R, B)
    (H updated in place); returns (iterations, objective, basis)."""
    rank = h.shape[1]
    n_x = rank + 7
    partial = np.zeros((h.shape[0], n_x * rank))
    total = np.empty(n_x * rank)
    hh = np.empty((rank, rank))
    v_h = np.empty((3, rank))
    v_l_h = np.empty((3, rank - 1))
    previous, objective, iterations = np.inf, np.inf, 0
    while True:
        unit = _unit(basis)
        if parallel:
            _pass(v, h, n, unit, lam, s, partial)
        else:
            _pass_serial(v, h, n, unit, lam, s, partial)
        total[:] = 0.0
        for c in range(partial.shape[0]):
            for t in range(n_x * rank):
                total[t] += partial[c, t]
        for a in range(rank):
            for b in range(a, rank):
                hh[a, b] = total[a * rank + b]
                hh[b, a] = hh[a, b]
        for j in range(3):
            for b in range(rank):
                v_h[j, b] = total[(rank + j) * rank + b]
            for b in range(1, rank):
                v_l_h[j, b - 1] = total[(rank + 3 + j) * rank + b]
        h_sum = 0.0
        for b in range(rank):
            h_sum += total[(rank + 6) * rank + b]
        # W_d <- W_d * (V_l H_d' + W_d * (1 W_d H_d H_d')) / (W_d H_d H_d' + W_d * (1 V_l H_d'))
        w_bar = unit[:, 1:]
        col_w = w_bar[0] + w_bar[1] + w_bar[2]                          # 1 W_d (each row)
        col_l = v_l_h[0] + v_l_h[1] + v_l_h[2]                          # 1 V_l H_d'
        new = np.empty((3, rank))
        new[:, 0] = basis[:, 0]
        for k in range(rank - 1):
            one_w_g = 0.0
            for q in range(rank - 1):
                one_w_g += col_w[q] * hh[1 + q, 1 + k]
            for j in range(3):
                w_g = 0.0
                for q in range(rank - 1):
                    w_g += w_bar[j, q] * hh[1 + q, 1 + k]
                w = w_bar[j, k]
                den = w_g + w * col_l[k]
                # a body colour no pixel uses any more (0 / 0) keeps its direction
                new[j, 1 + k] = w * (v_l_h[j, k] + w * one_w_g) / den if den > 0 else w
        basis = new
        # ||V - W H||^2 = ||V||^2 - 2 <W, V H'> + <W'W, H H'>
        cross, quad = 0.0, 0.0
        for j in range(3):
            for b in range(rank):
                cross += basis[j, b] * v_h[j, b]
        for a in range(rank):
            for b in range(rank):
                w_w = basis[0, a] * basis[0, b] + basis[1, a] * basis[1, b] + basis[2, a] * basis[2, b]
                quad += w_w * hh[a, b]
        squared = max(v_norm - 2 * cross + quad, 0.0)
        objective = 0.5 * (squared if squared_norm else np.sqrt(squared)) + lam * h_sum
        if abs(objective - previous) < tol * abs(objective) or iterations >= max_iter:
            break
        previous = objective
        iterations += 1
    return iterations, objective, basis


def _blocks(matrix: np.ndarray) -> np.ndarray:
    """(k, N) -> (n_blocks, k, _BLOCK), zero-padded."""
    k, n = matrix.shape
    n_blocks = -(-n // _BLOCK)
    out = np.zeros((k, n_blocks * _BLOCK))
    out[:, :n] = matrix
    return np.ascontiguousarray(out.reshape(k, n_blocks, _BLOCK).transpose(1, 0, 2))


def _unblocks(blocks: np.ndarray, n: int) -> np.ndarray:
    return blocks.transpose(1, 0, 2).reshape(blocks.shape[1], -1)[:, :n]


def akashi2016_separate(rgb: np.ndarray, *, n_colours: int = 6, lam: float = 3.0,
                        tol: float = float(np.exp(-15)), max_iter: int = 10000, seed: int = 0,
                        init: tuple[np.ndarray, np.ndarray] | None = None,
                        squared_norm: bool = True) -> Separation:
    """Akashi & Okatani 2016 on a float image (module docstring), the reference's parameters as defaults.

    Parameters
    ----------
    rgb : (h, w, 3) float
        Linear RGB in [0, 1], white (or white-balanced) light.
    n_colours : int
        Body colours ``R - 1`` (SIHR's 6, R = 7).
    lam : float
        Sparsity weight on the 0-255 scale (3).
    tol : float
        Stop when the objective changes by less than this share of itself (exp(-15)).
    max_iter : int
        Update cap (10000).
    seed : int
        Seed of the random start (numpy's default generator), when `init` is None.
    init : (H, W_d), optional
        The start: H (n_colours + 1, h, w) (row 0 the specular amounts), W_d (3, n_colours); both
        positive (they are uniform in [1, 255) by default).
    squared_norm : bool
        Stop on the paper's objective (True) or SIHR's, with the Frobenius norm unsquared (False).

    Returns
    -------
    Separation
        `info`: ``iterations``, ``objective``, ``seed`` (None when `init` was given).

    Raises
    ------
    InputError
        If `rgb` is not an (h, w, 3) image in [0, 1], `init` has the wrong shapes or an option is out
        of range.

    References
    ----------
    Akashi & Okatani, CVIU 2016 (module docstring).
    """
    rgb = check_rgb(rgb, method="akashi2016")
    if int(n_colours) < 1:
        raise InputError(f"highlight method 'akashi2016': n_colours={n_colours!r}; expected at least 1")
    if int(max_iter) < 0:
        raise InputError(f"highlight method 'akashi2016': max_iter={max_iter!r}; expected at least 0")
    check_positive("tol", tol, method="akashi2016")
    if not lam >= 0:
        raise InputError(f"highlight method 'akashi2016': lam={lam!r}; expected a number >= 0 (3)")
    h, w, _ = rgb.shape
    rank = int(n_colours) + 1
    if init is None:
        rng = np.random.default_rng(seed)
        h0 = rng.uniform(1, 255, (rank, h * w))
        w_d = rng.uniform(1, 255, (3, rank - 1))
    else:
        h0, w_d = (np.asarray(a, np.float64) for a in init)
        if h0.shape != (rank, h, w) or w_d.shape != (3, rank - 1):
            raise InputError(f"highlight method 'akashi2016': init shapes {h0.shape}, {w_d.shape}; expected "
                             f"H {(rank, h, w)} and W_d {(3, rank - 1)} (n_colours={n_colours})")
        if not (h0 > 0).all() or not (w_d > 0).all():
            raise InputError("highlight method 'akashi2016': init holds values <= 0; multiplicative "
                             "updates need a positive start, e.g. uniform in [1, 255)")
        h0 = column_pixels(h0.transpose(1, 2, 0)).T                    # (rank, N), column-major
        seed = None
    v = 255 * column_pixels(rgb).T                                      # (3, N)
    n = v.shape[1]
    s = float(1 / np.sqrt(3))                                           # i_s = (s, s, s)
    basis = np.ascontiguousarray(np.hstack([np.full((3, 1), s), _unit_columns(w_d)]))
    v_norm = float(np.einsum("ij,ij->", v, v))
    if v_norm == 0:         # a black image: nothing to factorise, and its diffuse part is black
        return Separation(np.zeros_like(rgb, dtype=np.float64), {"iterations": 0, "objective": 0.0,
                                                                 "seed": seed})
    h_blocks = _blocks(np.asarray(h0, np.float64))
    iterations, objective, basis = _factorise(_blocks(v), h_blocks, n, basis, float(lam), float(tol),
                                              min(int(max_iter), 2 ** 62), bool(squared_norm), v_norm, s,
                                              len(h_blocks) >= _PARALLEL_BLOCKS)
    hh = _unblocks(h_blocks, n)
    diffuse = (basis[:, 1:] @ hh[1:]).T / 255
    return Separation(from_columns(diffuse, (h, w)), {"iterations": iterations, "objective": float(objective),
                                                      "seed": seed})


@register_highlight_method("akashi2016")
def akashi2016(image: np.ndarray, mask: np.ndarray | None = None, *, n_colours: int = 6,
               lam: float = 3.0, tol: float = float(np.exp(-15)), max_iter: int = 10000, seed: int = 0,
               squared_norm: bool = True, linear: bool = True, detect_share: float = 0.2
               ) -> HighlightResult:
    """Akashi & Okatani 2016 on the mask's bounding box (`akashi2016_separate`, the paper's parameters).

    Parameters
    ----------
    image : (H, W, 3) uint8
        sRGB image; decoded to linear RGB when `linear`.
    mask : (H, W) bool, optional
        Tooth pixels (default: the whole image); the method factorises their bounding box, the result
        replaces the mask's pixels only.
    n_colours, lam, tol, max_iter, seed, squared_norm
        See `akashi2016_separate`.
    linear : bool
    detect_share : float
        `detected`: removed specular luminance above this share of the pixel's luminance.

    Returns
    -------
    HighlightResult
        `params` holds the options, ``iterations`` and ``objective``.

    Raises
    ------
    InputError
        On a bad image or mask, or options out of range.

    References
    ----------
    Akashi & Okatani, CVIU 2016 (module docstring).
    """
    options = {"n_colours": n_colours, "lam": lam, "tol": tol, "max_iter": max_iter, "seed": seed,
               "squared_norm": squared_norm}
    return run_separation(image, mask, akashi2016_separate, "akashi2016", options, linear=linear,
                          detect_share=detect_share)
