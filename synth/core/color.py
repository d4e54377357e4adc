"""The sRGB transfer curve (IEC 61966-2-1): linear light <-> sRGB-encoded values.

The one definition of the curve for the whole project: the sensor model codes its images with it,
the highlight-removal methods decode and re-encode through it, and the highlight scores measure
energy in the linear values it gives back.

References
----------
IEC 61966-2-1:1999, Multimedia systems and equipment - Colour measurement and management - Part 2-1:
Default RGB colour space - sRGB.
"""

from __future__ import annotations

import numpy as np

__all__ = ["srgb_encode", "srgb_decode", "srgb_decode_curve"]


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB-encoded [0, 1] (IEC 61966-2-1), float32.

    Parameters
    ----------
    linear : array of float
        Linear values, clipped to [0, 1] first.

    Returns
    -------
    float32 array of the same shape
    """
    x = np.clip(np.asarray(linear, np.float32), 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def srgb_decode_curve(x: np.ndarray) -> np.ndarray:
    """The inverse sRGB curve (IEC 61966-2-1) in x's own precision.

    Parameters
    ----------
    x : array of float
        sRGB-encoded values in [0, 1] (float32 stays float32, float64 stays float64).

    Returns
    -------
    array of x's shape and precision
        Linear values.
    """
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] (or uint8) -> linear [0, 1], float32.

    Parameters
    ----------
    encoded : array of uint8 (0-255) or float ([0, 1])

    Returns
    -------
    float32 array of the same shape
    """
    x = np.asarray(encoded)
    x = x.astype(np.float32) / 255.0 if x.dtype == np.uint8 else x.astype(np.float32)
    return srgb_decode_curve(x).astype(np.float32)
