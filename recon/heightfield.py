"""Image feature enhancement and the pseudo-height field (the seed paper's "Image feature enhancement
and height field").

Steps, each inside the tooth mask:

1. Illumination normalisation (`normalize_illumination`): the luminance divided by its own
   large-scale trend (a Gaussian of `sigma_px` averaged over the mask only, so the dark background
   does not leak in). The LED's fall-off and the crown's shading are slow; fissures and cusp ridges
   are fast, so the ratio keeps the detail and removes the illumination. 'none' keeps the luminance
   (scaled to a mean of 1), for the ablation.
2. Fissure intensity V (`fissure_map`): contrast enhancement (CLAHE) then a multi-scale valley
   (dark-ridge) operator, the Sato tubeness filter for dark ridges at `sigmas_px`; it responds
   positively in valleys (fissures, grooves) and not on bright cusp ridges, which is the paper's
   "semantic consistency": valleys positive.
3. Robust normalisation: I_norm = clip((V - p_lo) / (p_hi - p_lo), 0, 1) with the `percentiles` of V
   inside the mask.
4. The bounded pseudo-height H = d_max * tanh(alpha * I_norm), alpha = 1.5, d_max = 0.60 mm
   (Table 2), zero outside the mask. H is a depth offset: large in fissures; the detail injection
   moves vertices INTO the surface by H (along the inward normal).

References
----------
Seed paper, "Image feature enhancement and height field" and Table 2 (alpha, d_max).
Sato Y et al. Three-dimensional multi-scale line filter for segmentation and visualization of
curvilinear structures in medical images. Med Image Anal 1998.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from synth.core.errors import InputError

__all__ = ["ILLUMINATION_METHODS", "HeightField", "normalize_illumination", "fissure_map", "height_field"]

ILLUMINATION_METHODS = ("flatfield", "none")


@dataclass(frozen=True)
class HeightField:
    """The pseudo-height field of one image and the maps it came from.

    Attributes
    ----------
    height_mm : (H, W) float32
        H = d_max tanh(alpha I_norm) inside the mask, 0 outside; a depth offset, mm.
    intensity : (H, W) float32
        I_norm in [0, 1] inside the mask.
    fissure : (H, W) float32
        The raw fissure response V.
    illumination : (H, W) float32
        The illumination-normalised luminance.
    mask : (H, W) bool
    params : dict
        Every option used.
    """

    height_mm: np.ndarray
    intensity: np.ndarray
    fissure: np.ndarray
    illumination: np.ndarray
    mask: np.ndarray
    params: dict[str, Any] = field(default_factory=dict)


def _check(image: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image.astype(np.uint8) if image.dtype == np.uint8 else image.astype(np.float32),
                             cv2.COLOR_RGB2GRAY)
    if image.ndim != 2:
        raise InputError(f"image is {image.shape}; expected (H, W, 3) RGB or (H, W) luminance")
    mask = np.asarray(mask) > 0
    if mask.shape != image.shape:
        raise InputError(f"mask is {mask.shape}, expected {image.shape} to match the image")
    if mask.sum() < 25:
        raise InputError(f"the mask holds {int(mask.sum())} pixels; a height field needs a tooth of "
                         "at least 25 pixels")
    return image.astype(np.float32), mask


def _masked_blur(values: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    m = mask.astype(np.float32)
    num = cv2.GaussianBlur(values * m, (0, 0), sigma)
    den = cv2.GaussianBlur(m, (0, 0), sigma)
    return num / np.maximum(den, 1e-6)


def normalize_illumination(image: np.ndarray, mask: np.ndarray, *, method: str = "flatfield",
                           sigma_px: float = 20.0) -> np.ndarray:
    """Luminance with the slow illumination removed (see the module docstring).

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB or (H, W) float
    mask : (H, W) bool
    method : {'flatfield', 'none'}
    sigma_px : float
        Scale of the illumination trend.

    Returns
    -------
    (H, W) float32
        About 1 on average inside the mask; 0 outside.

    Raises
    ------
    InputError
        On a bad image, mask or method.
    """
    y, mask = _check(image, mask)
    if method not in ILLUMINATION_METHODS:
        raise InputError(f"illumination normalisation {method!r} not known; expected one of "
                         f"{list(ILLUMINATION_METHODS)}")
    if method == "none":
        out = y / max(float(y[mask].mean()), 1e-6)
    else:
        out = y / np.maximum(_masked_blur(y, mask, sigma_px), 1e-6)
    return np.where(mask, out, 0.0).astype(np.float32)


def fissure_map(illumination: np.ndarray, mask: np.ndarray, *, sigmas_px: tuple[float, ...] = (1.0, 2.0, 3.0),
                clahe_clip: float = 2.0) -> np.ndarray:
    """Multi-scale valley response V, positive in fissures and grooves (see the module docstring).

    Returns
    -------
    (H, W) float32
        0 outside the mask.
    """
    from skimage.filters import sato

    y, mask = _check(illumination, mask)
    lo, hi = np.percentile(y[mask], [1, 99])
    scaled = np.clip((y - lo) / max(hi - lo, 1e-6), 0, 1)
    # outside the mask: the tooth's median, so the silhouette does not read as a valley
    scaled = np.where(mask, scaled, float(np.median(scaled[mask])))
    clahe = cv2.createCLAHE(clipLimit=clahe_clip, tileGridSize=(8, 8))
    enhanced = clahe.apply((scaled * 255).astype(np.uint8)).astype(np.float32) / 255.0
    response = sato(enhanced, sigmas=sigmas_px, black_ridges=True)
    # the mask's rim is a step, not a valley: ignore responses within the largest scale of it
    inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8),
                      iterations=int(np.ceil(2 * max(sigmas_px)))).astype(bool)
    return np.where(inner, response, 0.0).astype(np.float32)


def height_field(image: np.ndarray, mask: np.ndarray, *, d_max_mm: float = 0.60, alpha: float = 1.5,
                 illumination: str = "flatfield", sigma_px: float = 20.0,
                 sigmas_px: tuple[float, ...] = (1.0, 2.0, 3.0),
                 percentiles: tuple[float, float] = (50.0, 99.0)) -> HeightField:
    """The paper's bounded pseudo-height field of a (highlight-removed) image.

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB
        The undistorted, highlight-removed image.
    mask : (H, W) bool
        The tooth mask.
    d_max_mm, alpha : float
        H = d_max tanh(alpha I_norm) (Table 2: 0.60 mm, 1.5).
    illumination : {'flatfield', 'none'}
    sigma_px : float
        Illumination trend scale.
    sigmas_px : tuple of float
        Scales of the valley operator.
    percentiles : (float, float)
        Robust normalisation range of V inside the mask.

    Returns
    -------
    HeightField

    Raises
    ------
    InputError
        On bad inputs or options.
    """
    if not d_max_mm > 0 or not alpha > 0:
        raise InputError(f"d_max_mm {d_max_mm} and alpha {alpha} should be positive")
    lo_p, hi_p = percentiles
    if not 0 <= lo_p < hi_p <= 100:
        raise InputError(f"percentiles {percentiles} should satisfy 0 <= low < high <= 100")
    _, full_mask = _check(image, mask)
    # every step is local: work on the mask's bounding box plus the filters' reach (8x faster on
    # a 1280x720 frame); the CLAHE tiles then cover the tooth, not the whole frame
    margin = int(np.ceil(3 * max(sigma_px, *sigmas_px))) + 2
    ys, xs = np.nonzero(full_mask)
    y0, x0 = max(ys.min() - margin, 0), max(xs.min() - margin, 0)
    box = (slice(y0, ys.max() + margin + 1), slice(x0, xs.max() + margin + 1))
    crop = full_mask[box]
    flat = normalize_illumination(np.asarray(image)[box], crop, method=illumination, sigma_px=sigma_px)
    v = fissure_map(flat, crop, sigmas_px=sigmas_px)
    lo, hi = np.percentile(v[crop], [lo_p, hi_p])
    intensity = np.where(crop, np.clip((v - lo) / max(hi - lo, 1e-12), 0, 1), 0.0)

    def _full(values: np.ndarray) -> np.ndarray:
        out = np.zeros(full_mask.shape, np.float32)
        out[box] = values
        return out

    params = {"d_max_mm": d_max_mm, "alpha": alpha, "illumination": illumination, "sigma_px": sigma_px,
              "sigmas_px": list(sigmas_px), "percentiles": list(percentiles),
              "box": [int(y0), int(x0), *map(int, crop.shape)]}
    return HeightField(_full(d_max_mm * np.tanh(alpha * intensity)), _full(intensity), _full(v), _full(flat),
                       full_mask, params)
