"""Shared pieces of the dichromatic highlight-removal methods: sRGB coding, cropping, results.

Every dichromatic method here models a pixel as ``I = D + s * (1, 1, 1)`` in LINEAR RGB under a white
(or white-balanced) light: ``D`` the diffuse (body) colour, ``s >= 0`` the specular amount. They take
the 8-bit sRGB image of the dataset, decode it to linear RGB (``linear=True``, what the papers
assume), work on the tooth mask's bounding box only, and encode the diffuse estimate back; pixels
outside the mask are returned unchanged.

The methods named for a paper (``yang2010``, ``shen2013``, ...) split in two: a float function
(``yang2010_separate(rgb) -> Separation``) that runs the paper's algorithm on a whole (h, w, 3) float
image in [0, 1], as the SIHR toolbox's functions do (tests/recon/data/sihr holds its outputs), and the
registered method, which hands it the mask's bounding box (`run_separation`): image-wide statistics
of a paper (means, thresholds, clusters) are then those of the box.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from recon.highlight_methods.registry import HighlightResult, check_image_mask
from synth.core.color import srgb_decode_curve, srgb_encode
from synth.core.errors import InputError

__all__ = ["srgb_to_linear", "linear_to_srgb", "Prepared", "prepare", "finish", "kmeans_labels",
           "check_positive", "Separation", "check_rgb", "run_separation", "column_pixels", "from_columns",
           "channel_min", "channel_max", "channel_sum"]

_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


def srgb_to_linear(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 sRGB -> (H, W, 3) float32 linear RGB in [0, 1] (IEC 61966-2-1)."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return _DECODE_UINT8[image]                   # the same values, from the 256 possible ones
    c = np.asarray(image, np.float32) / 255.0
    return srgb_decode_curve(c).astype(np.float32)


_DECODE_UINT8 = srgb_decode_curve(np.arange(256, dtype=np.float32) / 255.0).astype(np.float32)


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """(H, W, 3) float linear RGB -> (H, W, 3) uint8 sRGB (clipped to [0, 1] first)."""
    return np.clip(np.rint(srgb_encode(linear) * 255.0), 0, 255).astype(np.uint8)


class Prepared:
    """The working crop of one call: linear (or plain [0, 1]) RGB on the mask's bounding box.

    Attributes
    ----------
    image : (H, W, 3) uint8
        The full input.
    mask : (H, W) bool
    box : tuple of slices
        The mask's bounding box.
    rgb : (h, w, 3) float32
        The crop, linear RGB in [0, 1] (or sRGB/255 when ``linear=False``).
    inside : (h, w) bool
        The mask inside the crop.
    linear : bool
    """

    def __init__(self, image, mask, box, rgb, inside, linear):
        self.image, self.mask, self.box, self.rgb, self.inside, self.linear = (
            image, mask, box, rgb, inside, linear)


def prepare(image: np.ndarray, mask: np.ndarray | None, *, linear: bool) -> Prepared:
    """Check the inputs and cut the working crop (see `Prepared`).

    Raises
    ------
    InputError
        On a bad image or mask (`recon.highlight_methods.registry.check_image_mask`).
    """
    image, mask = check_image_mask(image, mask)
    if mask.any():
        rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
        box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
    else:
        box = (slice(0, 0), slice(0, 0))
    crop = image[box]
    rgb = srgb_to_linear(crop) if linear else crop.astype(np.float32) / 255.0
    return Prepared(image, mask, box, rgb, mask[box], linear)


def finish(prep: Prepared, diffuse: np.ndarray, specular: np.ndarray, name: str, params: dict, *,
           detect_share: float) -> HighlightResult:
    """Paste the diffuse estimate of the crop back into the image and build the result.

    Parameters
    ----------
    prep : Prepared
    diffuse : (h, w, 3) float
        Diffuse estimate of the crop, in the crop's coding (linear or sRGB/255).
    specular : (h, w) float
        Specular amount per channel removed from each pixel (same coding as `diffuse`).
    name : str
    params : dict
    detect_share : float
        A pixel is reported as a highlight when the removed specular luminance exceeds this share of
        its luminance (the dataset's own definition of highlight.png, `render.highlight_threshold`).

    Returns
    -------
    HighlightResult
    """
    out = prep.image.copy()
    detected = np.zeros(prep.mask.shape, bool)
    if prep.inside.any():
        inside = diffuse[prep.inside]                 # only the mask's pixels are coded
        crop = out[prep.box]
        crop[prep.inside] = linear_to_srgb(inside) if prep.linear else np.clip(
            np.rint(inside * 255.0), 0, 255).astype(np.uint8)
        luminance = prep.rgb @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        share = np.asarray(specular, np.float32) / np.maximum(luminance, 1e-6)
        detected[prep.box] = prep.inside & (share > detect_share)
    return HighlightResult(out, detected, name, {**params, "linear": prep.linear,
                                                 "detect_share": detect_share})


def kmeans_labels(features: np.ndarray, k: int, *, seed: int = 0, max_fit: int = 20000
                  ) -> tuple[np.ndarray, np.ndarray]:
    """k-means clustering of (n, d) features (OpenCV, k-means++ seeding, fixed seed).

    The centres are fitted on at most `max_fit` evenly spaced features (speed: a 1280x720 tooth has
    ~400k pixels); every feature is then labelled by its nearest centre.

    Returns
    -------
    labels : (n,) int
    centres : (k', d) float32
        k' = min(k, n).
    """
    features = np.ascontiguousarray(features, np.float32)
    k = int(min(k, len(features)))
    if k <= 1:
        return np.zeros(len(features), int), features.mean(0, keepdims=True)
    import cv2

    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-5)
    fit = features[:: max(1, len(features) // max_fit)]
    _, _, centres = cv2.kmeans(fit, k, None, criteria, 2, cv2.KMEANS_PP_CENTERS)
    distance = ((features[:, None, :] - centres[None]) ** 2).sum(-1)
    return distance.argmin(1).astype(int), centres


def check_positive(name: str, value: float, *, method: str, upper: float | None = None) -> None:
    """Raise an InputError unless 0 < value (< upper)."""
    if not value > 0 or (upper is not None and not value < upper):
        bound = f"in (0, {upper})" if upper is not None else "above 0"
        raise InputError(f"highlight method {method!r}: {name}={value!r}; expected a number {bound}")


@dataclass(frozen=True)
class Separation:
    """The diffuse estimate of one float image by one paper's method.

    Attributes
    ----------
    diffuse : (h, w, 3) float64
        The diffuse estimate, as the method leaves it (some methods return values outside [0, 1]).
    info : dict
        What the run found (iterations, clusters, thresholds), recorded in `HighlightResult.params`.
    """

    diffuse: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)


def check_rgb(rgb: np.ndarray, *, method: str) -> np.ndarray:
    """The input check of the float functions: (h, w, 3) finite values in [0, 1], h, w >= 2.

    Returns
    -------
    (h, w, 3) float64

    Raises
    ------
    InputError
        If `rgb` is not (h, w, 3) with h, w >= 2, or holds values outside [0, 1] or NaN.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or min(rgb.shape[:2]) < 2:
        raise InputError(f"{method}: rgb is {rgb.shape}; expected (h, w, 3) with h, w >= 2 (an RGB image; "
                         "use the registered method for uint8 images)")
    rgb = rgb.astype(np.float64)
    low, high = rgb.min(), rgb.max()
    if not (low >= 0 and high <= 1):                                  # NaN fails both
        found = "NaN" if np.isnan(low) or np.isnan(high) else f"values in [{low:.3g}, {high:.3g}]"
        raise InputError(f"{method}: rgb holds {found}; expected floats in [0, 1]: divide 8-bit images "
                         "by 255 or decode them with srgb_to_linear")
    return rgb


def channel_min(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) -> (...): the smallest channel (numpy's reductions over a last axis of 3 are slow)."""
    return np.minimum(np.minimum(rgb[..., 0], rgb[..., 1]), rgb[..., 2])


def channel_max(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) -> (...): the largest channel."""
    return np.maximum(np.maximum(rgb[..., 0], rgb[..., 1]), rgb[..., 2])


def channel_sum(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) -> (...): ``(r + g) + b``, the order of numpy's and MATLAB's sum."""
    return rgb[..., 0] + rgb[..., 1] + rgb[..., 2]


def column_pixels(rgb: np.ndarray) -> np.ndarray:
    """(h, w, 3) -> (h * w, 3) in column-major pixel order (down each column, then the next column).

    The papers' image-wide scans (seeds of clusters, the order of ties) run in the order of the
    reference MATLAB code, which is column-major.
    """
    return np.ascontiguousarray(rgb.transpose(1, 0, 2).reshape(-1, rgb.shape[2]))


def from_columns(pixels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Inverse of `column_pixels`: (h * w, c) column-major -> (h, w, c)."""
    h, w = shape
    return pixels.reshape(w, h, -1).transpose(1, 0, 2)


def run_separation(image: np.ndarray, mask: np.ndarray | None, separate: Callable[..., Separation],
                   name: str, options: dict, *, linear: bool, detect_share: float) -> HighlightResult:
    """Run a float function on the mask's bounding box and build the registered method's result.

    Parameters
    ----------
    image : (H, W, 3) uint8
        sRGB image.
    mask : (H, W) bool, optional
    separate : callable
        ``separate(rgb, **options) -> Separation`` on the (h, w, 3) float crop.
    name : str
    options : dict
        Keyword options of `separate`, recorded in the result's params.
    linear : bool
        Decode sRGB to linear RGB first (what the papers assume) or pass sRGB / 255.
    detect_share : float
        See `finish`.

    Returns
    -------
    HighlightResult
        `params` holds `options`, the `Separation.info` and `linear`.

    Raises
    ------
    InputError
        On a bad image or mask.
    """
    prep = prepare(image, mask, linear=linear)
    rgb = prep.rgb.astype(np.float64)
    if min(rgb.shape[:2]) < 2 or not prep.inside.any():
        return finish(prep, rgb, np.zeros(rgb.shape[:2]), name, dict(options), detect_share=detect_share)
    result = separate(rgb, **options)
    diffuse = np.clip(result.diffuse, 0.0, 1.0)
    specular = np.clip((rgb - diffuse) @ _LUMINANCE, 0.0, None)
    return finish(prep, diffuse, specular, name, {**options, **result.info}, detect_share=detect_share)
