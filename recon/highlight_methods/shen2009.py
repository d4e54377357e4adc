"""Shen & Cai 2009: specularity removal with the modified specular-free image and one scale factor.

The smallest channel of each pixel carries its (white) specular component. With the threshold
``T_v = mean(I_min) + nu * std(I_min)`` (``nu`` = 0.5), pixels whose minimum exceeds ``T_v`` are
taken as specular and ``beta_s = max(I_min - T_v, 0)`` as a pseudo specular component (the
modified specular-free image is ``I - beta_s``). The true specular component is ``k * beta_s`` for
one image-wide ``k``, found where highlight and diffuse surroundings meet: the largest connected
highlight region (``beta_s`` above 10% of its maximum, 8-connected) and its surrounding ring (the
region dilated by a 5x5 square, less the region) share a body colour, so their mean colours differ by
``k`` times their mean ``beta_s`` difference::

    k_c = (mean_dom(I_c) - mean_sur(I_c)) / (mean_dom(beta_s) - mean_sur(beta_s)),
    D = I - min_c(k_c) * beta_s

``D`` is not clipped (the reference does not clip; the registered method clips when coding the
result). An image without a highlight region, or whose region has no ring, is returned unchanged
(the reference returns NaN there). Matches SIHR's ``Shen2009.m`` on tests/recon/data/sihr to >= 40 dB
(README, highlight table).

References
----------
Shen HL, Cai QY. Simple and efficient method for specularity removal in an image. Applied Optics
2009, 48(14):2711-2719 (the modified specular-free image; the scale factor from
the dominant highlight region and its surroundings).
Ramos V. SIHR: a MATLAB/GNU Octave toolbox for single image highlight removal. J Open Source
Software 2020, 5(45):1822 (the reference implementation compared with: tests/recon/data/sihr).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from recon.highlight_methods._common import Separation, check_positive, check_rgb, run_separation
from recon.highlight_methods.registry import HighlightResult, register_highlight_method
from synth.core.errors import InputError

__all__ = ["shen2009", "shen2009_separate", "largest_region"]


def largest_region(found: np.ndarray) -> np.ndarray:
    """The largest 8-connected region of `found` (ties: the one met first scanning down the columns).

    Parameters
    ----------
    found : (h, w) bool

    Returns
    -------
    (h, w) bool
    """
    # labelling the transpose numbers the regions in column-major order, the reference's tie order
    labels, n = ndimage.label(found.T, structure=np.ones((3, 3), bool))
    if n == 0:
        return np.zeros_like(found, bool)
    sizes = np.bincount(labels.ravel())[1:]
    return (labels == int(np.argmax(sizes)) + 1).T


def shen2009_separate(rgb: np.ndarray, *, nu: float = 0.5, region_share: float = 0.1,
                      ring_px: int = 2) -> Separation:
    """Shen & Cai 2009 on a float image (module docstring), the reference's parameters as defaults.

    Parameters
    ----------
    rgb : (h, w, 3) float
        Linear RGB in [0, 1], white (or white-balanced) light.
    nu : float
        ``T_v = mean(I_min) + nu * std(I_min)`` (the paper's 0.5; the sample standard deviation).
    region_share : float
        Highlight region: ``beta_s`` above this share of its maximum (SIHR's 0.1).
    ring_px : int
        Half side of the square that dilates the region into its surroundings (2: a 5x5 square).

    Returns
    -------
    Separation
        `info`: ``t_v``, ``k`` (the scale factor used; 0 where the image was left unchanged),
        ``region_px``.

    Raises
    ------
    InputError
        If `rgb` is not an (h, w, 3) image in [0, 1] or an option is out of range.

    References
    ----------
    Shen & Cai, Applied Optics 2009 (module docstring).
    """
    rgb = check_rgb(rgb, method="shen2009")
    if not nu >= 0:
        raise InputError(f"highlight method 'shen2009': nu={nu!r}; expected a number >= 0 (the paper's 0.5)")
    check_positive("region_share", region_share, method="shen2009", upper=1.0)
    if int(ring_px) < 1:
        raise InputError(f"highlight method 'shen2009': ring_px={ring_px!r}; expected at least 1")
    i_min = rgb.min(-1)
    t_v = float(i_min.mean() + nu * i_min.std(ddof=1))
    beta = np.where(i_min > t_v, i_min - t_v, 0.0)
    peak = beta.max()
    unchanged = Separation(rgb.copy(), {"t_v": t_v, "k": 0.0, "region_px": 0})
    if not peak > 0:
        return unchanged
    # the reference's mat2gray (beta's minimum is 0) and im2bw: beta / max > share
    region = largest_region((1 / peak) * beta > region_share)
    side = 2 * int(ring_px) + 1
    ring = ndimage.binary_dilation(region, np.ones((side, side), bool)) & ~region
    if not ring.any():
        return unchanged
    step = beta[region].mean() - beta[ring].mean()
    if not step != 0:
        return unchanged
    k = float(((rgb[region].mean(0) - rgb[ring].mean(0)) / step).min())
    return Separation(rgb - k * beta[..., None], {"t_v": t_v, "k": k, "region_px": int(region.sum())})


@register_highlight_method("shen2009")
def shen2009(image: np.ndarray, mask: np.ndarray | None = None, *, nu: float = 0.5,
             region_share: float = 0.1, ring_px: int = 2, linear: bool = True,
             detect_share: float = 0.2) -> HighlightResult:
    """Shen & Cai 2009 on the mask's bounding box (`shen2009_separate`, the paper's parameters).

    Parameters
    ----------
    image : (H, W, 3) uint8
        sRGB image; decoded to linear RGB when `linear`.
    mask : (H, W) bool, optional
        Tooth pixels (default: the whole image); the method runs on their bounding box (whose
        statistics set ``T_v``), the result replaces the mask's pixels only.
    nu, region_share, ring_px
        See `shen2009_separate`.
    linear : bool
    detect_share : float
        `detected`: removed specular luminance above this share of the pixel's luminance.

    Returns
    -------
    HighlightResult
        `params` holds the options, ``t_v``, ``k`` and ``region_px``.

    Raises
    ------
    InputError
        On a bad image or mask, or options out of range.

    References
    ----------
    Shen & Cai, Applied Optics 2009 (module docstring).
    """
    options = {"nu": nu, "region_share": region_share, "ring_px": ring_px}
    return run_separation(image, mask, shen2009_separate, "shen2009", options, linear=linear,
                          detect_share=detect_share)
