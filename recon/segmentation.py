"""Target-tooth segmentation from one prompt point (the seed paper's "Surgical tooth segmentation").

Backends:

- ``oracle``: the dataset's `mask.png` (ablations); ``degrade_px`` > 0 dilates and < 0 erodes it,
  standing in for a weaker segmenter (the paper's UNet-ASPP ablation).
- ``classical`` (the default): OpenCV's GrabCut seeded from the prompt point: a disk around the point
  is sure foreground, the image border sure background, and everything else probable background,
  inside a window about the point; the result is the connected component that holds the point, with
  its holes filled.
- ``sam``: the paper's Segment Anything, through onnxruntime from the user's ONNX exports
  (`recon.sam`): among SAM's candidate masks that contain the prompt point, the one of highest
  predicted IoU (`recon.sam.select_candidate`), binarised at sigmoid(logit) > tau.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from recon.sam import SamSegmenter
from synth.core.errors import InputError

__all__ = ["SEGMENTERS", "Segmentation", "mask_centroid_prompt", "degrade_mask", "segment"]

SEGMENTERS = ("classical", "oracle", "sam")


@dataclass(frozen=True)
class Segmentation:
    """A binary tooth mask and how it was made.

    Attributes
    ----------
    mask : (H, W) bool
    prompt : (2,) float
        The prompt point (x, y), px.
    method : str
    degrade_px : int
    score : float or None
        The segmenter's predicted IoU of the mask ('sam'), else None.
    """

    mask: np.ndarray
    prompt: tuple[float, float]
    method: str
    degrade_px: int = 0
    score: float | None = None


def mask_centroid_prompt(mask: np.ndarray) -> tuple[float, float]:
    """A prompt point inside the mask: its centroid when that lies inside, else the mask pixel
    farthest from the mask's boundary (the benchmarks' prompt).

    Raises
    ------
    InputError
        If the mask is empty.
    """
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        raise InputError("the mask is empty: there is no tooth to prompt")
    ys, xs = np.nonzero(mask)
    cx, cy = float(xs.mean()), float(ys.mean())
    if mask[int(round(cy)), int(round(cx))]:
        return cx, cy
    distance = ndimage.distance_transform_edt(mask)
    y, x = np.unravel_index(int(np.argmax(distance)), mask.shape)
    return float(x), float(y)


def degrade_mask(mask: np.ndarray, px: int) -> np.ndarray:
    """Dilate (px > 0) or erode (px < 0) a mask by |px| pixels with a disk.

    Returns
    -------
    (H, W) bool
    """
    mask = np.asarray(mask, dtype=bool)
    if px == 0:
        return mask.copy()
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(px) + 1, 2 * abs(px) + 1))
    op = cv2.dilate if px > 0 else cv2.erode
    return op(mask.astype(np.uint8), disk).astype(bool)


def _classical(image: np.ndarray, prompt: tuple[float, float], *, window_px: int,
               seed_radius_px: int, iterations: int) -> np.ndarray:
    h, w = image.shape[:2]
    x, y = int(round(prompt[0])), int(round(prompt[1]))
    labels = np.full((h, w), cv2.GC_BGD, np.uint8)
    x0, x1 = max(0, x - window_px), min(w, x + window_px + 1)
    y0, y1 = max(0, y - window_px), min(h, y + window_px + 1)
    labels[y0:y1, x0:x1] = cv2.GC_PR_BGD
    cv2.circle(labels, (x, y), seed_radius_px * 3, int(cv2.GC_PR_FGD), -1)
    cv2.circle(labels, (x, y), seed_radius_px, int(cv2.GC_FGD), -1)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    bgr = np.ascontiguousarray(image[..., ::-1])
    cv2.setRNGSeed(0)  # GrabCut's GMM initialisation uses OpenCV's RNG: make it repeatable
    cv2.grabCut(bgr, labels, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    fg = ndimage.binary_fill_holes((labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD))
    components, _ = ndimage.label(fg)
    if not components[y, x]:
        return fg
    fg = components == components[y, x]
    return _split_touching(fg, (x, y), min_separation_px=seed_radius_px * 2)


def _split_touching(fg: np.ndarray, point: tuple[int, int], *, min_separation_px: int) -> np.ndarray:
    """Neighbouring crowns touch at their contacts, and colour alone does not separate them: cut the
    foreground at its necks (a watershed of the distance to the background, one basin per
    distance peak) and keep the basin that holds the prompt point."""
    from skimage.feature import peak_local_max
    from skimage.segmentation import watershed

    distance = ndimage.distance_transform_edt(fg)
    peaks = peak_local_max(distance, min_distance=min_separation_px, threshold_rel=0.5,
                           labels=fg.astype(np.int32), exclude_border=False)
    if len(peaks) <= 1:
        return fg
    markers = np.zeros(fg.shape, np.int32)
    markers[tuple(peaks.T)] = np.arange(1, len(peaks) + 1)
    basins = watershed(-distance, markers, mask=fg)
    x, y = point
    return basins == basins[y, x]


def segment(image: np.ndarray, *, method: str = "classical", prompt: tuple[float, float] | None = None,
            oracle_mask: np.ndarray | None = None, degrade_px: int = 0, window_px: int = 220,
            seed_radius_px: int = 12, iterations: int = 5, sam: SamSegmenter | None = None,
            sam_tau: float | None = None) -> Segmentation:
    """Segment the target tooth.

    Parameters
    ----------
    image : (H, W, 3) uint8
        RGB image (undistorted or not: the mask is in the image's own geometry).
    method : {'classical', 'oracle', 'sam'}
    prompt : (x, y), optional
        A point inside the target crown, px; default the oracle mask's centroid (benchmarks), and
        required for 'classical' and 'sam' without an oracle mask.
    oracle_mask : (H, W) bool or uint8, optional
        The dataset's mask.png; required for 'oracle'.
    degrade_px : int
        Dilate (> 0) or erode (< 0) the result by this many pixels (ablations).
    window_px, seed_radius_px, iterations
        GrabCut's working window half-size about the prompt, sure-foreground disk radius and
        iterations ('classical').
    sam : SamSegmenter, optional
        The loaded SAM model (`recon.sam.load_segmenter`); required for 'sam'.
    sam_tau : float, optional
        SAM's binarisation threshold on the mask probability; default the segmenter's own.

    Returns
    -------
    Segmentation

    Raises
    ------
    InputError
        If the method is unknown, the image or mask has the wrong shape, a prompt is missing or
        outside the image, 'sam' is asked for without a model, or no SAM candidate holds the prompt.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(f"image is {image.shape} {image.dtype}; expected (H, W, 3) uint8 RGB")
    if method not in SEGMENTERS:
        raise InputError(f"segmenter {method!r} not known; expected one of {list(SEGMENTERS)}")
    if oracle_mask is not None:
        oracle_mask = np.asarray(oracle_mask) > 0
        if oracle_mask.shape != image.shape[:2]:
            raise InputError(f"mask is {oracle_mask.shape}, expected {image.shape[:2]} to match the image")
    if prompt is None:
        if oracle_mask is None:
            if method == "oracle":
                raise InputError("the oracle segmenter needs the dataset's mask.png")
            raise InputError(f"the {method} segmenter needs a prompt point inside the crown "
                             "(--prompt X,Y)")
        prompt = mask_centroid_prompt(oracle_mask)
    x, y = prompt
    if not (0 <= x < image.shape[1] and 0 <= y < image.shape[0]):
        raise InputError(f"prompt ({x}, {y}) lies outside the {image.shape[1]}x{image.shape[0]} image")
    if method == "oracle":
        if oracle_mask is None:
            raise InputError("the oracle segmenter needs the dataset's mask.png")
        mask = oracle_mask
    elif method == "sam":
        if sam is None:
            raise InputError("the sam segmenter needs a SAM model: pass sam=recon.sam.load_segmenter("
                             "ENCODER, DECODER) (options sam_encoder and sam_decoder)")
        found = sam.predict(image, (x, y), tau=sam_tau)
        return Segmentation(degrade_mask(found.mask, degrade_px), (float(x), float(y)), method,
                            int(degrade_px), found.score)
    else:
        mask = _classical(image, prompt, window_px=window_px, seed_radius_px=seed_radius_px,
                          iterations=iterations)
    return Segmentation(degrade_mask(mask, degrade_px), (float(x), float(y)), method, int(degrade_px))
