"""Sensor model: linear radiance (distorted image geometry) -> the 8-bit sRGB image the camera delivers.

Steps, in order (every parameter in the scene's [sensor] table, seeded per sample):

1. Exposure (shared by image.png and diffuse.png): ``k = exposure_target / p95 * 2**exposure_ev``,
   where p95 is the 95th percentile of the *diffuse* pass's Rec. 709 luminance over the target-tooth
   mask (over every surface pixel when the tooth is not visible). Computing it on the diffuse pass
   keeps the exposure free of render noise and equal for both images. 1.0 = full well.
2. Natural vignetting (shared): ``cos(theta)**(4 * vignetting)``, theta the angle of the pixel's ray
   to the optical axis (the renderer outputs radiance, which has no fall-off). The LED's angular
   fall-off is not here: it is in the render (the spot light's beam profile, inverse-square law).
3. Poisson-Gaussian noise (image.png only): per channel, ``e ~ Poisson(k * L * full_well_e)``,
   plus ``N(0, read_noise_e^2)``, divided by full_well_e; clipped to [0, 1].
4. sRGB encoding (IEC 61966-2-1 piecewise curve, `synth.core.color`) and rounding to 8 bits.
5. Optional JPEG round trip at `jpeg_quality` (image.png only; 0 = none).

diffuse.png gets steps 1, 2, 4 (no noise, no JPEG), so the two images differ only by the specular
light and the sensor noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from synth.core.color import srgb_decode_curve

__all__ = ["LUMINANCE", "luminance", "srgb_encode8", "exposure_scale", "SensorOutput",
           "apply_sensor"]

LUMINANCE = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)  # Rec. 709 / sRGB primaries


def luminance(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) linear RGB -> (H, W) float32 Rec. 709 luminance."""
    return np.asarray(rgb, np.float32) @ LUMINANCE


_LUT_BINS = 1 << 16
_LUT: tuple[np.ndarray, np.ndarray] | None = None


def _srgb8_tables() -> tuple[np.ndarray, np.ndarray]:
    """Tables of `srgb_encode8`: for each of 2^16 equal bins of [0, 1], the 8-bit code at its
    start, and the one code threshold inside it (+inf where there is none). The thresholds are
    the linear values where round(255 sRGB(x)) steps, from the exact inverse curve in float64;
    they lie at least 3e-4 apart, 20 bins, so no bin holds two."""
    global _LUT
    if _LUT is None:
        thresholds = srgb_decode_curve((np.arange(255) + 0.5) / 255).astype(np.float32)
        start = np.arange(_LUT_BINS, dtype=np.float32) / np.float32(_LUT_BINS - 1)
        code = np.searchsorted(thresholds, start, side="right")  # also the next threshold's index
        end = np.r_[start[1:], np.float32(np.inf)]
        nxt = thresholds[np.minimum(code, 254)]
        inside = (code < 255) & (nxt < end)
        _LUT = (code.astype(np.uint8), np.where(inside, nxt, np.float32(np.inf)).astype(np.float32))
    return _LUT


def srgb_encode8(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> 8-bit sRGB codes, round(255 * sRGB(x)) with the curve evaluated exactly
    (two table look-ups per value instead of a power; equal to a binary search over the code
    thresholds, tested)."""
    code, threshold = _srgb8_tables()
    x = np.clip(np.asarray(linear, np.float32), 0, 1)
    i = (x * np.float32(_LUT_BINS - 1)).astype(np.int32)
    return (code[i] + (x >= threshold[i])).astype(np.uint8)


def exposure_scale(diffuse: np.ndarray, mask: np.ndarray, surface: np.ndarray, *,
                   exposure_target: float, exposure_ev: float) -> float:
    """The exposure factor of step 1.

    Parameters
    ----------
    diffuse : (H, W, 3) float32
        Linear diffuse radiance.
    mask, surface : (H, W) bool
        Target-tooth pixels; pixels with any surface.

    Returns
    -------
    float
    """
    Y = luminance(diffuse)
    region = Y[mask] if mask.any() else Y[surface] if surface.any() else Y.ravel()
    p95 = float(np.percentile(region, 95)) if region.size else 0.0
    return float(exposure_target / max(p95, 1e-12) * 2.0 ** exposure_ev)


@dataclass
class SensorOutput:
    """The two delivered images and what made them.

    Attributes
    ----------
    image : (H, W, 3) uint8
        sRGB, with noise (and JPEG when asked).
    diffuse : (H, W, 3) uint8
        sRGB, noise-free.
    exposure : float
        The exposure factor k.
    image_linear, diffuse_linear : (H, W, 3) float32
        Exposed and vignetted linear values before noise (1.0 = full well).
    """

    image: np.ndarray
    diffuse: np.ndarray
    exposure: float
    image_linear: np.ndarray
    diffuse_linear: np.ndarray


def apply_sensor(image: np.ndarray, diffuse: np.ndarray, *, ray_cos: np.ndarray, mask: np.ndarray,
                 surface: np.ndarray, params: dict[str, Any], rng: np.random.Generator) -> SensorOutput:
    """Apply the sensor model of the module docstring.

    Parameters
    ----------
    image, diffuse : (H, W, 3) float32
        Linear radiance of the image and diffuse passes, distorted geometry.
    ray_cos : (H, W) float32
        cos(theta) of each pixel's ray to the optical axis.
    mask, surface : (H, W) bool
    params : dict
        Resolved [sensor] table.
    rng : np.random.Generator
        The sample's sensor generator (noise).

    Returns
    -------
    SensorOutput
    """
    k = exposure_scale(diffuse, mask, surface, exposure_target=params["exposure_target"],
                       exposure_ev=params["exposure_ev"])
    v = (np.asarray(ray_cos, np.float32) ** (4.0 * params["vignetting"]))[..., None]
    img = np.asarray(image, np.float32) * (k * v)
    dif = np.asarray(diffuse, np.float32) * (k * v)
    well = float(params["full_well_e"])
    electrons = rng.poisson(np.clip(img, 0, 4) * well).astype(np.float32)
    electrons += np.float32(params["read_noise_e"]) * rng.standard_normal(img.shape, dtype=np.float32)
    noisy = np.clip(electrons / np.float32(well), 0, 1)
    out = srgb_encode8(noisy)
    quality = int(params["jpeg_quality"])
    if quality > 0:
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
    dif8 = srgb_encode8(dif)
    return SensorOutput(out, dif8, k, img, dif)
