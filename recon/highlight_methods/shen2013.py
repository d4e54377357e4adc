"""Shen & Zheng 2013: real-time highlight removal with the intensity ratio.

Pixels whose smallest channel exceeds the image's mean smallest channel ``u`` are the candidates
(the others are taken as diffuse and left alone). Their modified specular-free (MSF) image
``I - I_min + u`` removes the white specular component (the minimum channel carries it) but keeps
each body colour's chromaticity, so pixels of one body colour share the pseudo-chromaticity
``(min_c, max_c)`` of the MSF image whatever their specular amount; the candidates are clustered
there. Within a cluster the intensity ratio of diffuse pixels, ``Q = I_max / (I_max - I_min)``, is
constant while specular light raises it; the cluster's ratio is the median of the ratios of its
pixels whose range ``I_max - I_min`` exceeds ``u`` (chromatic enough to trust), and each candidate's
specular amount is::

    s = max(I_max - Q_cluster * (I_max - I_min), 0),      D = clip(I - s, 0, 1)

Two methods:

- ``shen2013`` (`shen2013_separate`): the paper, as the authors' C++ (``sp_removal.cpp``) and SIHR's
  ``Shen2013.m`` do it. The clustering is the authors' own: scan the candidates in order (column-major,
  the order of the reference code), each one not yet clustered seeds a cluster holding every
  unclustered candidate within L1 distance `th_chroma` (0.3) of it; then every candidate moves to its
  nearest cluster mean (unless more than 100 clusters were found). The median is the sorted ratio at
  0-based index round(n / 2). SIHR's ``Shen2013.m`` line 158 starts the nearest-mean search from
  cluster 2's mean instead of cluster 1's (the first cluster's distance is never computed, and the
  pixels nearest to cluster 2 join cluster 1); this follows the paper (cluster 1's mean), and matches
  SIHR with that line corrected (tests/recon/data/sihr). A cluster none of whose pixels has a range
  above ``u`` gets no ratio; the reference code leaves its ratio at 0 (the pixels become black), here
  its pixels are left unchanged.
- ``shen2013-enamel`` (`shen2013_enamel`): tuned for enamel crops, not the paper. Changed: the
  candidates are the tooth's pixels whose range exceeds `min_range` (not those whose minimum exceeds
  the mean); the clusters are k-means (k = `n_clusters`) on the chromaticity of ``I - I_min`` without
  the offset; every clustered pixel (not only those of range above ``u``) sets its cluster's ratio, at
  the `ratio_percentile`; and ``s`` is clipped to [0, I_min] (``D >= 0`` without per-channel clipping).

Limits: on enamel the range ``I_max - I_min`` is a small fraction of the intensity, so ``Q`` is large
and noisy, and errors in ``Q`` multiply the range into ``s``; achromatic highlights are left alone.

References
----------
Shen HL, Zheng ZH. Real-time highlight removal using intensity ratio. Applied Optics 2013,
52(19):4483-4493 (the MSF image, the pixel clustering, the intensity ratio, the
separation).
Shen HL, Cai QY. Simple and efficient method for specularity removal in an image. Applied Optics
2009, 48(14):2711-2719 (the modified specular-free image).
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
    finish,
    from_columns,
    kmeans_labels,
    prepare,
    run_separation,
)
from recon.highlight_methods.registry import HighlightResult, register_highlight_method
from synth.core.errors import InputError

__all__ = ["shen2013", "shen2013_separate", "shen2013_enamel", "cluster_pseudo_chromaticity",
           "pseudo_chromaticity"]


def cluster_pseudo_chromaticity(points: np.ndarray, *, th_chroma: float = 0.3,
                                max_clusters: int = 100) -> np.ndarray:
    """Shen & Zheng's clustering of pseudo-chromaticities (module docstring), in the given order.

    Parameters
    ----------
    points : (n, 2) float
        Pseudo-chromaticities (min, max) of the candidates, in scan order.
    th_chroma : float
        L1 radius of a cluster around its seed.
    max_clusters : int
        Above this many clusters the seeds' clusters are kept as they are (no reassignment).

    Returns
    -------
    (n,) int
        Cluster of each point, 0-based in order of the seeds.
    """
    labels = np.full(len(points), -1)
    left = np.arange(len(points))
    k = 0
    while left.size:
        near = np.abs(points[left] - points[left[0]]).sum(1) < th_chroma
        labels[left[near]] = k
        left = left[~near]
        k += 1
    if k <= max_clusters:
        counts = np.bincount(labels, minlength=k)
        means = np.stack([np.bincount(labels, weights=points[:, i], minlength=k) for i in range(2)], 1)
        means /= counts[:, None]
        # nearest mean in L1, the first one on ties (strict improvement, cluster by cluster)
        best = np.full(len(points), np.inf)
        for cluster, mean in enumerate(means):
            distance = np.abs(points[:, 0] - mean[0]) + np.abs(points[:, 1] - mean[1])
            closer = distance < best
            best[closer], labels[closer] = distance[closer], cluster
    return labels


def shen2013_separate(rgb: np.ndarray, *, th_chroma: float = 0.3, th_percent: float = 0.5,
                      max_clusters: int = 100) -> Separation:
    """Shen & Zheng 2013 on a float image (module docstring), the reference's parameters as defaults.

    Parameters
    ----------
    rgb : (h, w, 3) float
        Linear RGB in [0, 1], white (or white-balanced) light.
    th_chroma : float
        L1 radius of a pseudo-chromaticity cluster (the authors' 0.3).
    th_percent : float
        Rank of a cluster's diffuse ratio among its sorted ratios, as a share (0.5: the median).
    max_clusters : int
        See `cluster_pseudo_chromaticity` (the authors' 100).

    Returns
    -------
    Separation
        `info`: ``clusters`` (how many), ``ratios`` (per cluster; NaN where none), ``candidates``.

    Raises
    ------
    InputError
        If `rgb` is not an (h, w, 3) image in [0, 1] or an option is out of range.

    References
    ----------
    Shen & Zheng, Applied Optics 2013 (module docstring).
    """
    rgb = check_rgb(rgb, method="shen2013")
    check_positive("th_chroma", th_chroma, method="shen2013")
    if not 0 <= th_percent < 1:
        raise InputError(f"highlight method 'shen2013': th_percent={th_percent!r}; expected a share in "
                         "[0, 1), e.g. 0.5 (the median)")
    pixels = column_pixels(rgb)
    i_min, i_max = channel_min(pixels), channel_max(pixels)
    i_range = i_max - i_min
    u = i_min.mean()
    candidate = i_min > u
    diffuse = pixels.copy()
    ratios: list[float] = []
    n_clusters = 0
    if candidate.any():
        msf = pixels[candidate] - i_min[candidate, None] + u
        chroma = msf / channel_sum(msf)[:, None]
        labels = cluster_pseudo_chromaticity(np.stack([channel_min(chroma), channel_max(chroma)], 1),
                                             th_chroma=th_chroma, max_clusters=int(max_clusters))
        n_clusters = int(labels.max()) + 1
        ratio = i_max[candidate] / (i_range[candidate] + 1e-10)
        chromatic = i_range[candidate] > u
        q = np.full(len(labels), np.nan)
        for k in range(n_clusters):
            member = labels == k
            own = np.sort(ratio[member & chromatic])
            # rank round(n * th_percent), 0-based (MATLAB's round: half away from zero)
            estimate = own[min(int(np.floor(own.size * th_percent + 0.5)), own.size - 1)] if own.size \
                else np.nan
            q[member] = estimate
            ratios.append(float(estimate))
        known = ~np.isnan(q)
        spec = np.maximum(i_max[candidate][known] - q[known] * i_range[candidate][known], 0.0)
        rows = np.flatnonzero(candidate)[known]
        diffuse[rows] = np.clip(pixels[rows] - spec[:, None], 0.0, 1.0)
    return Separation(from_columns(diffuse, rgb.shape[:2]),
                      {"clusters": n_clusters, "ratios": ratios, "candidates": int(candidate.sum())})


@register_highlight_method("shen2013")
def shen2013(image: np.ndarray, mask: np.ndarray | None = None, *, th_chroma: float = 0.3,
             th_percent: float = 0.5, max_clusters: int = 100, linear: bool = True,
             detect_share: float = 0.2) -> HighlightResult:
    """Shen & Zheng 2013 on the mask's bounding box (`shen2013_separate`, the paper's parameters).

    Parameters
    ----------
    image : (H, W, 3) uint8
        sRGB image; decoded to linear RGB when `linear`.
    mask : (H, W) bool, optional
        Tooth pixels (default: the whole image); the method runs on their bounding box (its mean
        smallest channel sets the candidates), the result replaces the mask's pixels only.
    th_chroma, th_percent, max_clusters
        See `shen2013_separate`.
    linear : bool
    detect_share : float
        `detected`: removed specular luminance above this share of the pixel's luminance.

    Returns
    -------
    HighlightResult
        `params` holds the options, ``clusters``, ``ratios`` and ``candidates``.

    Raises
    ------
    InputError
        On a bad image or mask, or options out of range.

    References
    ----------
    Shen & Zheng, Applied Optics 2013 (module docstring).
    """
    options = {"th_chroma": th_chroma, "th_percent": th_percent, "max_clusters": max_clusters}
    return run_separation(image, mask, shen2013_separate, "shen2013", options, linear=linear,
                          detect_share=detect_share)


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
    free = rgb - channel_min(rgb)[..., None]
    total = channel_sum(free)[..., None]
    return np.where(total > 1e-6, free / np.maximum(total, 1e-6), 0.0).astype(np.float32)


@register_highlight_method("shen2013-enamel")
def shen2013_enamel(image: np.ndarray, mask: np.ndarray | None = None, *, n_clusters: int = 3,
                    ratio_percentile: float = 50.0, min_range: float = 0.004, linear: bool = True,
                    detect_share: float = 0.2, seed: int = 0) -> HighlightResult:
    """Shen & Zheng's intensity ratio tuned for enamel crops (module docstring: what changed).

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
        raise InputError(f"highlight method 'shen2013-enamel': n_clusters={n_clusters!r}; expected at "
                         "least 1")
    if not 0 < ratio_percentile < 100:
        raise InputError(f"highlight method 'shen2013-enamel': ratio_percentile={ratio_percentile!r}; "
                         "expected a percentile in (0, 100), e.g. 50 (the paper's median)")
    check_positive("min_range", min_range, method="shen2013-enamel")
    prep = prepare(image, mask, linear=linear)
    params = {"n_clusters": n_clusters, "ratio_percentile": ratio_percentile, "min_range": min_range,
              "seed": seed}
    rgb = prep.rgb
    i_max, i_min = channel_max(rgb), channel_min(rgb)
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
    return finish(prep, diffuse, spec, "shen2013-enamel", {**params, "ratios": ratios},
                  detect_share=detect_share)
