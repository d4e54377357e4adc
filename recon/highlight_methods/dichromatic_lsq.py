"""Per-pixel dichromatic least squares over k-means body colours (``dichromatic-lsq``; not Shen 2008).

Each pixel is modelled as ``I = m_d * Lambda + m_s * Gamma`` with ``Gamma = (1, 1, 1) / 3`` the
(white) illumination chromaticity and ``Lambda`` a body (diffuse) chromaticity. Given a set of
candidate body chromaticities, the method solves the two-unknown non-negative least-squares problem
for every candidate at every pixel and keeps the candidate with the smallest residual: the separation
is per pixel, with no segmentation and no interaction between neighbours. The diffuse estimate is
``D = I - m_s * Gamma`` (the fit ``m_d * Lambda`` where the model holds exactly).

This was listed as ``shen2008`` until it was compared with the reference (SIHR's ``Shen2008.m``,
the authors' script): it borrows Shen et al.'s per-pixel dichromatic least squares but not their
method (now ``shen2008``, `recon.highlight_methods.shen2008`). What differs from the paper: the
candidate body colours are found by k-means (k = `n_colours`) on the chromaticity of the
specular-free image ``I - I_min`` (specular-invariant), each the mean chromaticity of its cluster's
most saturated pixels (maximum chromaticity at or above the cluster's `saturated_percentile`), where
the paper picks body colours one at a time from the brightest unprocessed diffuse pixel; every pixel
tries every body colour (the paper: only pixels within a chromaticity threshold of it); the
coefficients are non-negative (the paper fits ``m_s`` freely for combined pixels); the diffuse part
keeps the pixel's texture (``I - m_s Gamma``, the paper writes the fit ``m_d * body colour``); and
pixels of range ``I_max - I_min`` below `min_range` are left unchanged.

Limits: where the body colour is near white (enamel) ``Lambda`` and ``Gamma`` are nearly parallel, the
2x2 system is ill-conditioned and ``m_s`` is poorly determined (see `recon.highlight_methods`).

References
----------
Shen HL, Zhang HG, Shao SJ, Xin JH. Chromaticity-based separation of reflection components in a
single image. Pattern Recognition 2008, 41(8):2461-2469 (its per-pixel least squares, borrowed
here).
"""

from __future__ import annotations

import numpy as np

from recon.highlight_methods._common import finish, kmeans_labels, prepare
from recon.highlight_methods.registry import HighlightResult, register_highlight_method
from recon.highlight_methods.shen2013 import pseudo_chromaticity
from synth.core.errors import InputError

__all__ = ["dichromatic_lsq", "body_colours", "dichromatic_least_squares"]

_GAMMA = np.full(3, 1 / 3, np.float32)


def body_colours(rgb: np.ndarray, *, n_colours: int, saturated_percentile: float = 90.0,
                 seed: int = 0) -> np.ndarray:
    """Candidate body chromaticities of the pixels `rgb`.

    Parameters
    ----------
    rgb : (n, 3) float
        Linear RGB of the (chromatic) pixels to draw from.
    n_colours : int
    saturated_percentile : float
        Within each cluster, pixels with maximum chromaticity at or above this percentile give its
        colour.
    seed : int

    Returns
    -------
    (k, 3) float32
        Chromaticities (rows sum to 1), k <= n_colours.
    """
    total = rgb.sum(-1, keepdims=True)
    chroma = rgb / np.maximum(total, 1e-6)
    labels, _ = kmeans_labels(pseudo_chromaticity(rgb), n_colours, seed=seed)
    colours = []
    for k in range(labels.max() + 1):
        members = chroma[labels == k]
        if len(members) == 0:
            continue
        peak = members.max(-1)
        top = members[peak >= np.percentile(peak, saturated_percentile)]
        colour = top.mean(0)
        colours.append(colour / colour.sum())
    return np.asarray(colours, np.float32)


def dichromatic_least_squares(rgb: np.ndarray, colour: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                             np.ndarray]:
    """Non-negative least squares of ``rgb = m_d * colour + m_s * Gamma`` for each pixel.

    Parameters
    ----------
    rgb : (n, 3) float32
    colour : (3,) float32
        Body chromaticity.

    Returns
    -------
    m_d, m_s, residual : (n,) float32
        The coefficients and the squared residual norm.
    """
    rgb = np.asarray(rgb, np.float32)
    colour = np.asarray(colour, np.float32)
    # projections on the two model colours, written out per channel (numpy's (n, 3) @ (3, 2) with
    # tiny inner dimensions is several times slower than this on 400k pixels)
    p_d = rgb[:, 0] * colour[0] + rgb[:, 1] * colour[1] + rgb[:, 2] * colour[2]
    p_s = (rgb[:, 0] + rgb[:, 1] + rgb[:, 2]) / 3
    g_dd, g_ds, g_ss = float(colour @ colour), float(colour.sum() / 3), 1 / 3
    det = g_dd * g_ss - g_ds * g_ds
    if det > 1e-10:                   # unconstrained solution of the 2x2 normal equations
        m_d = (g_ss * p_d - g_ds * p_s) / det
        m_s = (g_dd * p_s - g_ds * p_d) / det
    else:                             # colour ~ white: diffuse only
        m_d, m_s = p_d / g_dd, np.zeros_like(p_d)
    # active sets of the 2-variable NNLS: one coefficient clamped at 0, the other re-fitted
    only_s = m_d < 0
    m_d, m_s = np.where(only_s, 0.0, m_d), np.where(only_s, np.maximum(p_s / g_ss, 0), m_s)
    only_d = m_s < 0
    m_d, m_s = np.where(only_d, np.maximum(p_d / g_dd, 0), m_d), np.where(only_d, 0.0, m_s)
    fit = m_d[:, None] * colour[None] + (m_s / 3)[:, None]
    residual = ((rgb - fit) ** 2).sum(-1)
    coef = np.stack([m_d, m_s], 1)
    return coef[:, 0].astype(np.float32), coef[:, 1].astype(np.float32), residual.astype(np.float32)


@register_highlight_method("dichromatic-lsq")
def dichromatic_lsq(image: np.ndarray, mask: np.ndarray | None = None, *, n_colours: int = 3,
                    saturated_percentile: float = 90.0, min_range: float = 0.004, linear: bool = True,
                    detect_share: float = 0.2, seed: int = 0) -> HighlightResult:
    """Separate reflection components per pixel by least squares (module docstring).

    Parameters
    ----------
    image : (H, W, 3) uint8
        sRGB image.
    mask : (H, W) bool, optional
        Tooth pixels (default: the whole image).
    n_colours : int
        Candidate body colours.
    saturated_percentile : float
        See `body_colours`.
    min_range : float
        Pixels with ``I_max - I_min`` below this (linear) give no body colour and are left unchanged.
    linear : bool
        Decode sRGB to linear RGB first.
    detect_share : float
        `detected`: removed specular luminance above this share of the pixel's luminance.
    seed : int
        k-means seed.

    Returns
    -------
    HighlightResult
        `params` holds the options and the `colours` used.

    Raises
    ------
    InputError
        On a bad image or mask, or options out of range.

    References
    ----------
    Shen, Zhang, Shao & Xin, Pattern Recognition 2008 (module docstring).
    """
    if int(n_colours) < 1:
        raise InputError(f"highlight method 'dichromatic-lsq': n_colours={n_colours!r}; expected at least 1")
    if not 0 <= saturated_percentile < 100:
        raise InputError(f"highlight method 'dichromatic-lsq': saturated_percentile={saturated_percentile!r};"
                         " expected a percentile in [0, 100)")
    prep = prepare(image, mask, linear=linear)
    params = {"n_colours": n_colours, "saturated_percentile": saturated_percentile,
              "min_range": min_range, "seed": seed}
    rgb = prep.rgb
    spec = np.zeros(rgb.shape[:2], np.float32)
    diffuse = rgb.copy()
    use = prep.inside & (rgb.max(-1) - rgb.min(-1) > min_range)
    colours = np.zeros((0, 3), np.float32)
    if use.any():
        pixels = rgb[use]
        colours = body_colours(pixels, n_colours=int(n_colours),
                               saturated_percentile=saturated_percentile, seed=seed)
        best = np.full(len(pixels), np.inf, np.float32)
        best_s = np.zeros(len(pixels), np.float32)
        for colour in colours:
            m_d, m_s, residual = dichromatic_least_squares(pixels, colour)
            better = residual < best
            best = np.where(better, residual, best)
            best_s = np.where(better, m_s / 3, best_s)   # per-channel specular: m_s * Gamma_c
        # D = I - m_s Gamma rather than the fit m_d Lambda: equal where the model holds, and it keeps
        # the pixel's texture and noise instead of replacing them by the fit
        best_s = np.clip(best_s, 0.0, pixels.min(-1))
        diffuse[use] = pixels - best_s[:, None]
        spec[use] = best_s
    return finish(prep, diffuse, spec, "dichromatic-lsq", {**params, "colours": colours.tolist()},
                  detect_share=detect_share)
