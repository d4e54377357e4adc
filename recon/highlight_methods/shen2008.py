"""Shen, Zhang, Shao & Xin 2008: chromaticity-based separation of reflection components.

A pixel is ``I = m_d * B + m_s * (1, 1, 1)``: ``B`` a body colour, white light. The modified
specular-free image ``I_ss = I - I_min + mean(I_min)`` keeps each body colour's chromaticity whatever
the specular amount, so pixels are matched by the L1 distance of their ``I_ss`` chromaticities.
With ``u = mean(I_min)``, pixels with ``I_min > 2u`` are "combined" (diffuse plus specular), those
with ``I_min < 2u`` and ``I_max > 20/255`` "diffuse"; the rest are left alone. Then, body colour by
body colour:

1. while diffuse pixels remain unprocessed, the brightest of them (largest ``I_max``) is a body colour
   ``B``; every unprocessed pixel within `threshold_chroma` (0.03) of its chromaticity is fitted by
   least squares as ``m_d B + m_s (1, 1, 1)`` (``m_d B`` alone where ``m_s`` comes out negative), and
   its diffuse part is ``m_d B``;
2. then each unprocessed combined pixel, in scan order, takes as body colour the diffuse estimate of
   the diffuse pixel of nearest chromaticity (distance ``Y``); every unprocessed pixel within
   ``Y + 0.1 * threshold_chroma`` of that pixel's chromaticity is fitted the same way (no sign test)
   and gets ``m_d B``.

Scan order and ties follow the authors' script as SIHR runs it (column-major; the first pixel wins a
tie). Nothing is clipped (``m_d B`` may exceed 1 slightly; the registered method clips when coding).
Matches SIHR's ``Shen2008.m`` (the authors' script, adapted) on tests/recon/data/sihr to >= 40 dB
(README, highlight table). The per-pixel method that was listed as ``shen2008`` before is
``dichromatic-lsq`` (`recon.highlight_methods.dichromatic_lsq`).

References
----------
Shen HL, Zhang HG, Shao SJ, Xin JH. Chromaticity-based separation of reflection components in a
single image. Pattern Recognition 2008, 41(8):2461-2469 (the modified specular-free image, the
selection of body colours and the least-squares separation).
Ramos V. SIHR: a MATLAB/GNU Octave toolbox for single image highlight removal. J Open Source
Software 2020, 5(45):1822 (the reference implementation compared with: tests/recon/data/sihr).
"""

from __future__ import annotations

import numpy as np

from recon.highlight_methods._common import (
    Separation,
    channel_max,
    channel_min,
    channel_sum,
    check_positive,
    check_rgb,
    column_pixels,
    from_columns,
    run_separation,
)
from recon.highlight_methods.registry import HighlightResult, register_highlight_method

__all__ = ["shen2008", "shen2008_separate"]

_WHITE = np.ones(3)


def _fit(pixels: np.ndarray, body: np.ndarray, *, sign_test: bool) -> np.ndarray:
    """Diffuse part ``m_d * body`` of the least-squares fit ``pixels ~ m_d body + m_s (1, 1, 1)``.

    pixels : (n, 3); body : (3,). With `sign_test`, pixels whose ``m_s`` comes out negative are
    refitted as ``m_d body`` alone. Returns (n, 3).
    """
    solve = np.linalg.pinv(np.stack([body, _WHITE], 1))                  # (2, 3)
    r, g, b = pixels[:, 0], pixels[:, 1], pixels[:, 2]
    # written out per channel: numpy's (n, 3) @ (3, 2) is several times slower on 1e5-1e6 pixels
    m_d = r * solve[0, 0] + g * solve[0, 1] + b * solve[0, 2]
    if sign_test:
        negative = r * solve[1, 0] + g * solve[1, 1] + b * solve[1, 2] < 0
        if negative.any():
            norm = body @ body
            alone = (r * body[0] + g * body[1] + b * body[2]) / norm if norm > 0 else 0.0
            m_d = np.where(negative, alone, m_d)
    return m_d[:, None] * body[None]


class _Chroma:
    """Chromaticities as three contiguous channels, for fast L1 distances to one colour."""

    def __init__(self, chroma: np.ndarray):
        self.channels = [np.ascontiguousarray(chroma[:, i]) for i in range(3)]

    def distance(self, index: np.ndarray, colour: np.ndarray) -> np.ndarray:
        c0, c1, c2 = self.channels
        return np.abs(c0[index] - colour[0]) + np.abs(c1[index] - colour[1]) + np.abs(c2[index] - colour[2])


def shen2008_separate(rgb: np.ndarray, *, threshold_chroma: float = 0.03,
                      dark: float = 20 / 255) -> Separation:
    """Shen et al. 2008 on a float image (module docstring), the reference's parameters as defaults.

    Parameters
    ----------
    rgb : (h, w, 3) float
        Linear RGB in [0, 1], white (or white-balanced) light.
    threshold_chroma : float
        L1 chromaticity distance that joins a pixel to a body colour (the authors' 0.03).
    dark : float
        Diffuse pixels must have ``I_max`` above this (the authors' 20/255).

    Returns
    -------
    Separation
        `info`: ``body_colours`` (how many were used), ``diffuse_px``, ``combined_px``.

    Raises
    ------
    InputError
        If `rgb` is not an (h, w, 3) image in [0, 1] or an option is out of range.

    References
    ----------
    Shen, Zhang, Shao & Xin, Pattern Recognition 2008 (module docstring).
    """
    rgb = check_rgb(rgb, method="shen2008")
    check_positive("threshold_chroma", threshold_chroma, method="shen2008")
    check_positive("dark", dark, method="shen2008", upper=1.0)
    pixels = column_pixels(rgb)
    i_min, i_max = channel_min(pixels), channel_max(pixels)
    u = i_min.mean()
    free = pixels - i_min[:, None] + u
    excess = pixels - free                               # I_min - u in every channel (up to rounding)
    combined = (excess[:, 0] > u) & (excess[:, 1] > u) & (excess[:, 2] > u)
    diffuse_px = (excess[:, 0] < u) & (excess[:, 1] < u) & (excess[:, 2] < u) & (i_max > dark)
    with np.errstate(divide="ignore", invalid="ignore"):
        chroma = free / channel_sum(free)[:, None]
    table = _Chroma(chroma)
    out = pixels.copy()
    todo = np.flatnonzero(combined | diffuse_px)         # unprocessed pixels, in scan order
    n_body = 0
    # 1. body colours from the brightest unprocessed diffuse pixels (stable order: first on ties)
    order = np.flatnonzero(diffuse_px)
    order = order[np.argsort(-i_max[order], kind="stable")]
    pending = np.zeros(len(pixels), bool)
    pending[todo] = True
    for seed in order:
        if not pending[seed]:
            continue
        near = table.distance(todo, chroma[seed]) < threshold_chroma
        near |= todo == seed                             # (a NaN chromaticity still ends its turn)
        selected = todo[near]
        out[selected] = _fit(pixels[selected], out[seed].copy(), sign_test=True)
        pending[selected] = False
        todo = todo[~near]
        n_body += 1
    # 2. each combined pixel left, in scan order: the diffuse pixel of nearest chromaticity
    references = np.flatnonzero(diffuse_px)
    while todo.size:
        seed = todo[0]
        if references.size:
            distance = table.distance(references, chroma[seed])
            best = int(np.argmin(distance))
            nearest, reach = references[best], distance[best]
        else:                                            # the script's fallback: the first pixel
            nearest, reach = 0, 999.0
        near = table.distance(todo, chroma[nearest]) < reach + 0.1 * threshold_chroma
        near[0] = True
        selected = todo[near]
        out[selected] = _fit(pixels[selected], out[nearest].copy(), sign_test=False)
        todo = todo[~near]
        n_body += 1
    info = {"body_colours": n_body, "diffuse_px": int(diffuse_px.sum()), "combined_px": int(combined.sum())}
    return Separation(from_columns(out, rgb.shape[:2]), info)


@register_highlight_method("shen2008")
def shen2008(image: np.ndarray, mask: np.ndarray | None = None, *, threshold_chroma: float = 0.03,
             dark: float = 20 / 255, linear: bool = True, detect_share: float = 0.2) -> HighlightResult:
    """Shen et al. 2008 on the mask's bounding box (`shen2008_separate`, the paper's parameters).

    Parameters
    ----------
    image : (H, W, 3) uint8
        sRGB image; decoded to linear RGB when `linear`.
    mask : (H, W) bool, optional
        Tooth pixels (default: the whole image); the method runs on their bounding box (whose mean
        smallest channel sets the classes), the result replaces the mask's pixels only.
    threshold_chroma, dark
        See `shen2008_separate`.
    linear : bool
    detect_share : float
        `detected`: removed specular luminance above this share of the pixel's luminance.

    Returns
    -------
    HighlightResult
        `params` holds the options, ``body_colours``, ``diffuse_px`` and ``combined_px``.

    Raises
    ------
    InputError
        On a bad image or mask, or options out of range.

    References
    ----------
    Shen, Zhang, Shao & Xin, Pattern Recognition 2008 (module docstring).
    """
    options = {"threshold_chroma": threshold_chroma, "dark": dark}
    return run_separation(image, mask, shen2008_separate, "shen2008", options, linear=linear,
                          detect_share=detect_share)
