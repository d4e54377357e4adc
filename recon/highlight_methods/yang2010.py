"""Yang et al. 2010: real-time highlight removal by bilateral filtering of the maximum chromaticity.

With chromaticity ``sigma_c = I_c / sum(I)`` the diffuse pixels of one body colour share their
maximum chromaticity ``Lambda_max``; specular light (white) lowers ``sigma_max`` towards 1/3. The
approximate diffuse chromaticity ``lambda_c = (sigma_c - sigma_min) / (1 - 3 sigma_min)`` does not
depend on the specular amount, so a joint bilateral filter of ``sigma_max`` guided by ``lambda_max``
only averages pixels of the same body colour. Iterating ``sigma_max <- max(sigma_max,
JBF(sigma_max; lambda_max))`` spreads each colour's diffuse maximum chromaticity into its highlights
until no pixel changes by more than `tol` (the paper: 0.03; default here 0.003). The specular
amount then follows from the dichromatic model::

    s = (Lambda_max * sum(I) - max_c I_c) / (3 Lambda_max - 1),     D = I - s

The joint bilateral filter is the piecewise-linear approximation of Durand & Dorsey (2002), as in the
O(1) filter of Yang, Tan & Ahuja (2009) that the paper uses: Gaussian-blurred range layers every
`sigma_r` of the guide, interpolated at each pixel's guide value.

Limits (measured in tests/recon/test_highlight_methods.py): where the body colour is near white
(enamel), ``3 Lambda_max - 1`` is small, so small chromaticity errors (noise, 8-bit coding) become
large errors in ``s``: the method is ill-posed there (see `recon.highlight_methods`).

References
----------
Yang Q, Wang S, Ahuja N. Real-time specular highlight removal using bilateral filtering. ECCV 2010,
LNCS 6314, 87-100.
Yang Q, Tan KH, Ahuja N. Real-time O(1) bilateral filtering. CVPR 2009.
Durand F, Dorsey J. Fast bilateral filtering for the display of high-dynamic-range images.
SIGGRAPH 2002.
"""

from __future__ import annotations

import cv2
import numpy as np

from recon.highlight_methods._common import check_positive, finish, prepare
from recon.highlight_methods.registry import HighlightResult, register_highlight_method
from synth.core.errors import InputError

__all__ = ["yang2010", "joint_bilateral"]

_EPS = 1e-6


def joint_bilateral(values: np.ndarray, guide: np.ndarray, *, sigma_s_px: float, sigma_r: float,
                    weight: np.ndarray | None = None) -> np.ndarray:
    """Joint bilateral filter of `values` with range weights from `guide` (piecewise-linear).

    Parameters
    ----------
    values, guide : (h, w) float32
    sigma_s_px : float
        Spatial Gaussian sigma, pixels.
    sigma_r : float
        Range Gaussian sigma, in guide units; the layers are `sigma_r` apart.
    weight : (h, w) float32, optional
        Per-pixel weight (0 excludes a pixel: outside the tooth).

    Returns
    -------
    (h, w) float32
    """
    values = values.astype(np.float32)
    guide = guide.astype(np.float32)
    weight = np.ones_like(values) if weight is None else weight.astype(np.float32)
    used = guide[weight > 0]
    if used.size == 0:
        return values.copy()
    # the layers span the guide's 0.5-99.5th percentiles (noise makes a few outliers that would
    # double the layer count); the pixels beyond use the end layers
    lo, hi = (float(v) for v in np.percentile(used, [0.5, 99.5]))
    n = max(2, int(np.ceil((hi - lo) / sigma_r)) + 1)
    levels = np.linspace(lo, hi if hi > lo else lo + sigma_r, n).astype(np.float32)
    step = levels[1] - levels[0]
    out = np.zeros_like(values)
    position = np.clip((guide - lo) / step, 0, n - 1)
    for k, level in enumerate(levels):
        # only pixels whose guide lies next to this level use it: skip layers nobody interpolates
        near = np.abs(position - k) < 1
        if not near.any():
            continue
        w = weight * np.exp(-0.5 * ((guide - level) / sigma_r) ** 2)
        num = cv2.GaussianBlur(w * values, (0, 0), sigma_s_px, borderType=cv2.BORDER_REFLECT)
        den = cv2.GaussianBlur(w, (0, 0), sigma_s_px, borderType=cv2.BORDER_REFLECT)
        layer = np.where(den > 1e-8, num / np.maximum(den, 1e-8), values)
        alpha = 1.0 - np.abs(position - k)
        out += np.where(near, alpha, 0.0).astype(np.float32) * layer
    return out


@register_highlight_method("yang2010")
def yang2010(image: np.ndarray, mask: np.ndarray | None = None, *, sigma_s_px: float = 8.0,
             sigma_r: float = 0.04, tol: float = 0.003, max_iter: int = 50, linear: bool = True,
             detect_share: float = 0.2) -> HighlightResult:
    """Remove highlights by iterated joint bilateral filtering of the maximum chromaticity.

    Parameters
    ----------
    image : (H, W, 3) uint8
        sRGB image.
    mask : (H, W) bool, optional
        Tooth pixels (default: the whole image); the filter uses only these.
    sigma_s_px : float
        Spatial sigma of the bilateral filter, pixels (the paper leaves it to the user).
    sigma_r : float
        Range sigma on ``lambda_max`` (the paper's 0.04).
    tol : float
        Stop when no pixel's ``sigma_max`` rises by more than this. The paper stops at 0.03; on the
        synthetic test images that leaves 4.4/255 mean error in the highlights against 0.85/255 at
        0.003 (the default here).
    max_iter : int
        Iteration cap.
    linear : bool
        Decode sRGB to linear RGB first (the dichromatic model is linear).
    detect_share : float
        `detected`: removed specular luminance above this share of the pixel's luminance.

    Returns
    -------
    HighlightResult
        `params` holds the options and `iterations`.

    Raises
    ------
    InputError
        On a bad image or mask, or options out of range.

    References
    ----------
    Yang, Wang & Ahuja, ECCV 2010 (module docstring).
    """
    for name, value in (("sigma_s_px", sigma_s_px), ("sigma_r", sigma_r), ("tol", tol)):
        check_positive(name, value, method="yang2010")
    if int(max_iter) < 1:
        raise InputError(f"highlight method 'yang2010': max_iter={max_iter!r}; expected at least 1")
    prep = prepare(image, mask, linear=linear)
    params = {"sigma_s_px": sigma_s_px, "sigma_r": sigma_r, "tol": tol, "max_iter": max_iter}
    rgb, inside = prep.rgb, prep.inside
    if not inside.any():
        return finish(prep, rgb, np.zeros(rgb.shape[:2]), "yang2010", {**params, "iterations": 0},
                      detect_share=detect_share)
    total = rgb.sum(-1)
    valid = inside & (total > 3 * _EPS)
    sigma = rgb / np.maximum(total, _EPS)[..., None]
    s_min, s_max = sigma.min(-1), sigma.max(-1)
    # lambda_max: specular-invariant approximation of the diffuse maximum chromaticity
    lam = np.where(1 - 3 * s_min > _EPS, (s_max - s_min) / np.maximum(1 - 3 * s_min, _EPS), 0.0)
    lam = lam.astype(np.float32)
    weight = valid.astype(np.float32)
    s_max = np.where(valid, s_max, 1 / 3).astype(np.float32)
    iterations = 0
    for iterations in range(1, int(max_iter) + 1):
        filtered = joint_bilateral(s_max, lam, sigma_s_px=sigma_s_px, sigma_r=sigma_r, weight=weight)
        raised = np.where(valid, np.maximum(s_max, filtered), s_max)
        change = float((raised - s_max).max())
        s_max = raised
        if change < tol:
            break
    denom = 3 * s_max - 1          # > 0: Lambda_max lies in [1/3, 1]
    spec = np.where(valid & (denom > 1e-3),
                    (s_max * total - rgb.max(-1)) / np.maximum(denom, 1e-3), 0.0)
    spec = np.clip(spec, 0.0, rgb.min(-1))   # D >= 0: never remove more than the smallest channel
    diffuse = rgb - spec[..., None]
    return finish(prep, diffuse, spec, "yang2010", {**params, "iterations": iterations},
                  detect_share=detect_share)
