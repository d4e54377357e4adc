"""Appearance statistics of a sample inside its tooth mask, the same for a photo and a render.

Per sample (`appearance`), from image.png (8-bit sRGB), mask.png and labels.png:

- enamel colour: CIELAB (D65, `skimage.color.rgb2lab`) mean and standard deviation of L*, a*, b*
  over the mask's pixels that are not highlight;
- highlights: a pixel of the mask whose brightest channel is at least `highlight_value` (0.92 of
  full scale) and whose saturation (max - min) / max is at most `highlight_saturation` (0.25): near
  white and bright, the look of a specular reflection of a white light on a wet surface. Reported:
  the share of mask pixels, the number of blobs (8-connected) per 10,000 mask pixels, and the blob
  areas as a share of the mask (median and 90th percentile), so that the figures do not depend on
  the image's resolution. The same detector runs on photos and renders (a render's exact
  highlight.png is not used, so both sides are measured alike);
- fissures: the valley response of the reconstruction (`recon.heightfield.fissure_map` on
  `normalize_illumination`), its mean over the mask, and the contrast across fissures
  ``1 - median(I_norm over the valleys) / median(I_norm over the mask)``, the valleys being the
  mask's 5 % of pixels with the strongest response (highlights excluded): how much darker fissures
  are than the tooth around them;
- gingiva colour: CIELAB mean over a ring 8-30 px around all labelled teeth (labels.png > 1, or
  the mask without labels) that are not teeth and not dark (L* >= 20: not background or shadow).

`summarize_appearance` gives the mean of each statistic over samples.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np
from skimage.color import rgb2lab

from recon.heightfield import fissure_map, normalize_illumination
from synth.core.dataset import SampleFile, decode, read_manifest
from synth.core.errors import InputError

__all__ = ["appearance", "dataset_appearance", "summarize_appearance", "APPEARANCE_KEYS"]

APPEARANCE_KEYS = ("enamel_L", "enamel_a", "enamel_b", "enamel_L_std", "enamel_a_std", "enamel_b_std",
                   "highlight_share", "highlight_blobs_per_10k", "highlight_blob_median_share",
                   "highlight_blob_p90_share", "valley_mean", "fissure_contrast", "gingiva_L", "gingiva_a",
                   "gingiva_b")


def appearance(sample: str | os.PathLike, *, highlight_value: float = 0.92,
               highlight_saturation: float = 0.25) -> dict[str, float]:
    """The statistics of one sample folder (module docstring).

    Raises
    ------
    InputError
        If image.png or mask.png is missing or the mask is empty.
    """
    sample = Path(sample)
    image = decode(sample / SampleFile.IMAGE)
    mask = decode(sample / SampleFile.MASK) > 0
    if image.ndim != 3 or mask.shape != image.shape[:2] or not mask.any():
        raise InputError(f"{sample}: expected an RGB image.png and a non-empty mask.png of its size")
    rgb = image.astype(np.float64) / 255.0
    lab = rgb2lab(rgb)
    top, bottom = rgb.max(axis=2), rgb.min(axis=2)
    saturation = (top - bottom) / np.maximum(top, 1e-6)
    highlight = mask & (top >= highlight_value) & (saturation <= highlight_saturation)
    enamel = mask & ~highlight
    n_mask = int(mask.sum())
    out: dict[str, float] = {}
    for i, name in enumerate("Lab"):
        values = lab[..., i][enamel]
        out[f"enamel_{name}"] = float(values.mean())
        out[f"enamel_{name}_std"] = float(values.std())
    n_blobs, blobs, blob_stats, _ = cv2.connectedComponentsWithStats(highlight.astype(np.uint8),
                                                                     connectivity=8)
    areas = blob_stats[1:, cv2.CC_STAT_AREA].astype(float) / n_mask
    out["highlight_share"] = float(highlight.sum() / n_mask)
    out["highlight_blobs_per_10k"] = float((n_blobs - 1) * 1e4 / n_mask)
    out["highlight_blob_median_share"] = float(np.median(areas)) if len(areas) else 0.0
    out["highlight_blob_p90_share"] = float(np.percentile(areas, 90)) if len(areas) else 0.0
    illumination = normalize_illumination(image, mask)
    valleys = fissure_map(illumination, mask)
    inside = enamel & (valleys > 0)
    out["valley_mean"] = float(valleys[mask].mean())
    if inside.sum() >= 20:
        strong = inside & (valleys >= np.percentile(valleys[inside], 95))
        out["fissure_contrast"] = float(1 - np.median(illumination[strong]) / np.median(illumination[enamel]))
    else:
        out["fissure_contrast"] = float("nan")
    labels_file = sample / SampleFile.LABELS
    teeth = mask
    if labels_file.is_file():
        labels = decode(labels_file)
        teeth = (labels > 1) | mask
    near = cv2.dilate(teeth.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (61, 61))) > 0
    close = cv2.dilate(teeth.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (17, 17))) > 0
    ring = near & ~close & (lab[..., 0] >= 20)
    for i, name in enumerate("Lab"):
        out[f"gingiva_{name}"] = float(lab[..., i][ring].mean()) if ring.any() else float("nan")
    return out


def dataset_appearance(root: str | os.PathLike, **options) -> dict[str, dict[str, float]]:
    """`appearance` of every sample of a dataset, by sample id."""
    root = Path(root)
    return {r["id"]: appearance(root / "samples" / r["id"], **options) for r in read_manifest(root)}


def summarize_appearance(per_sample: Iterable[dict[str, float]]) -> dict[str, float]:
    """Mean of each statistic over samples (NaN-aware)."""
    rows = list(per_sample)
    return {k: float(np.nanmean([r[k] for r in rows])) if rows else float("nan") for k in APPEARANCE_KEYS}
