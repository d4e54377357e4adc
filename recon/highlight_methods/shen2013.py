"""Shen & Zheng 2013: real-time highlight removal with the intensity ratio.

The modified specular-free (MSF) image ``I - I_min + offset`` removes the white specular component
(the minimum channel carries it) but keeps each body colour's chromaticity, so pixels of one body
colour cluster together in the pseudo-chromaticity of ``I - I_min`` whatever their specular amount.
Within a cluster the intensity ratio of diffuse pixels, ``Q = I_max / (I_max - I_min)``, is
constant, while specular light raises it; the cluster's diffuse ratio is estimated robustly as the
median (`ratio_percentile`) of the ratios of its pixels, and each pixel's specular amount is::

    s = I_max - Q_cluster * (I_max - I_min),      D = I - s

Followed here: the MSF image and its pseudo-chromaticity clustering, the intensity-ratio estimate per
cluster and the separation formula. Simplified: the clustering is k-means (k = `n_clusters`) on the
pseudo-chromaticity of the specular-free image, where the paper uses its own threshold-based
clustering in the (min, max) pseudo-chromaticity plane; pixels whose range ``I_max - I_min`` is below
`min_range` (achromatic: no chromaticity to cluster on) are left unchanged.

Limits: on enamel the range ``I_max - I_min`` is a small fraction of the intensity, so ``Q`` is large
and noisy, and errors in ``Q`` multiply the range into ``s``; achromatic highlights are left alone.

References
----------
Shen HL, Zheng ZH. Real-time highlight removal using intensity ratio. Applied Optics 2013,
52(19):4483-4493.
Shen HL, Cai QY. Simple and efficient method for specularity removal in an image. Applied Optics
2009, 48(14):2711-2719 (the modified specular-free image).
"""

from __future__ import annotations

import numpy as np

from recon.highlight_methods._common import check_positive, finish, kmeans_labels, prepare
from recon.highlight_methods.registry import HighlightResult, register_highlight_method
from synth.core.errors import InputError

__all__ = ["shen2013", "pseudo_chromaticity"]


def pseudo_chromaticity(rgb: np.ndarray) -> np.ndarray:
    """Chromaticity of the specular-free image ``I - I_min``.

    Parameters
    ----------
    rgb : (..., 3) float
        Linear RGB.

    Returns
    -------
    (..., 3) float32
        ``(I - I_min) / sum(I - I_min)``; 0 where the pixel is achromatic.
    """
    free = rgb - rgb.min(-1, keepdims=True)
    total = free.sum(-1, keepdims=True)
    return np.where(total > 1e-6, free / np.maximum(total, 1e-6), 0.0).astype(np.float32)


@register_highlight_method("shen2013")
def shen2013(image: np.ndarray, mask: np.ndarray | None = None, *, n_clusters: int = 3,
             ratio_percentile: float = 50.0, min_range: float = 0.004, linear: bool = True,
             detect_share: float = 0.2, seed: int = 0) -> HighlightResult:
    """Remove highlights with per-cluster intensity ratios (module docstring).

    Parameters
    ----------
    image : (H, W, 3) uint8
        sRGB image.
    mask : (H, W) bool, optional
        Tooth pixels (default: the whole image).
    n_clusters : int
        Body-colour clusters (k-means on the pseudo-chromaticity).
    ratio_percentile : float
        Percentile of a cluster's intensity ratios taken as its diffuse ratio (the paper's median:
        it holds while highlights cover less than half of each cluster).
    min_range : float
        Pixels with ``I_max - I_min`` below this (linear units) are achromatic and left unchanged.
    linear : bool
        Decode sRGB to linear RGB first.
    detect_share : float
        `detected`: removed specular luminance above this share of the pixel's luminance.
    seed : int
        k-means seed.

    Returns
    -------
    HighlightResult
        `params` holds the options and the per-cluster `ratios`.

    Raises
    ------
    InputError
        On a bad image or mask, or options out of range.

    References
    ----------
    Shen & Zheng, Applied Optics 2013 (module docstring).
    """
    if int(n_clusters) < 1:
        raise InputError(f"highlight method 'shen2013': n_clusters={n_clusters!r}; expected at least 1")
    if not 0 < ratio_percentile < 100:
        raise InputError(f"highlight method 'shen2013': ratio_percentile={ratio_percentile!r}; "
                         "expected a percentile in (0, 100), e.g. 50 (the paper's median)")
    check_positive("min_range", min_range, method="shen2013")
    prep = prepare(image, mask, linear=linear)
    params = {"n_clusters": n_clusters, "ratio_percentile": ratio_percentile, "min_range": min_range,
              "seed": seed}
    rgb = prep.rgb
    i_max, i_min = rgb.max(-1), rgb.min(-1)
    i_range = i_max - i_min
    use = prep.inside & (i_range > min_range)
    spec = np.zeros(rgb.shape[:2], np.float32)
    ratios: list[float] = []
    if use.any():
        labels, _ = kmeans_labels(pseudo_chromaticity(rgb[use]), int(n_clusters), seed=seed)
        ratio = i_max[use] / i_range[use]
        q = np.zeros_like(ratio)
        for k in range(labels.max() + 1):
            members = labels == k
            if members.any():
                ratios.append(float(np.percentile(ratio[members], ratio_percentile)))
                q[members] = ratios[-1]
        s = np.clip(i_max[use] - q * i_range[use], 0.0, i_min[use])
        spec[use] = s
    diffuse = rgb - spec[..., None]
    return finish(prep, diffuse, spec, "shen2013", {**params, "ratios": ratios},
                  detect_share=detect_share)
