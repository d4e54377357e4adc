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
(nor are they in SIHR). Slow: every update touches every pixel, and it takes thousands of updates
(README, highlight table: seconds per image).

References
----------
Akashi Y, Okatani T. Separation of reflection components by sparse non-negative matrix
factorization. Computer Vision and Image Understanding 2016, 146:77-85 (the model with a fixed
illumination column, the sparse objective and its multiplicative updates).
Ramos V. SIHR: a MATLAB/GNU Octave toolbox for single image highlight removal. J Open Source
Software 2020, 5(45):1822 (the reference implementation compared with: tests/recon/data/sihr).
"""

from __future__ import annotations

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
    i_s = np.full((3, 1), 1 / np.sqrt(3))
    ones = np.ones((3, 3))
    hh = np.ascontiguousarray(h0, np.float64)
    basis = np.hstack([i_s, _unit_columns(w_d)])
    v_norm = float(np.einsum("ij,ij->", v, v))
    # work arrays reused by every update (allocating arrays of every pixel each time costs more
    # than the arithmetic)
    numerator, denominator, v_l = np.empty_like(hh), np.empty_like(hh), np.empty_like(v)
    previous, objective, iterations = np.inf, np.inf, 0
    while True:
        unit = _unit_columns(basis)
        np.matmul(unit.T, v, out=numerator)
        np.matmul(unit.T @ unit, hh, out=denominator)
        denominator += lam
        np.multiply(hh, numerator, out=numerator)
        np.divide(numerator, denominator, out=hh)
        np.subtract(v, i_s * hh[0], out=v_l)                           # V - i_s H_0
        np.maximum(v_l, 0.0, out=v_l)
        # H H' (its lower block is H_d H_d') and V H' give the W update's sums and, with ||V||^2,
        # the residual ||V - W H||^2 = ||V||^2 - 2 <W, V H'> + <W'W, H H'> without forming V - W H
        hh_hh = hh @ hh.T
        v_hh = v @ hh.T
        h_d = hh[1:]
        w_bar = unit[:, 1:]
        gram = hh_hh[1:, 1:]
        v_l_h = v_l @ h_d.T
        w_d = w_bar * (v_l_h + w_bar * (ones @ w_bar @ gram)) / (w_bar @ gram + w_bar * (ones @ v_l_h))
        basis = np.hstack([i_s, w_d])
        squared = v_norm - 2 * float((basis * v_hh).sum()) + float(((basis.T @ basis) * hh_hh).sum())
        squared = max(squared, 0.0)
        objective = 0.5 * (squared if squared_norm else np.sqrt(squared)) + lam * float(hh.sum())
        if abs(objective - previous) < tol * abs(objective) or iterations >= int(max_iter):
            break
        previous = objective
        iterations += 1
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
