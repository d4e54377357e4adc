"""Highlight-removal scores: image fidelity against diffuse.png, detection against highlight.png.

All fidelity scores are taken inside the tooth mask (mask.png), against the exact highlight-free
ground truth diffuse.png (README, "Datasets"):

- PSNR (dB) of the 8-bit RGB values of the mask's pixels (MSE over pixels and channels, peak 255),
  capped at `PSNR_CAP_DB` (identical images give the cap, not infinity, so means stay finite).
- Highlight-pixel PSNR: the same over highlight.png's pixels on the tooth alone (highlight and mask),
  where the removal happens; NaN when the tooth has none. highlight.png is a share map (README,
  "Datasets"): most of its pixels lie on the grazing rim, and it holds under half of the mirror
  highlights, so this score, the detection scores and the energy left are mostly about the rim.
- Exposure-invariant PSNR: the PSNR of ``g * output`` with ``g`` the least-squares gain over the
  mask's 8-bit values, ``g = sum(output * truth) / sum(output ** 2)``; a method that gets the shading
  right but the overall level wrong (a global darkening, an exposure shift) scores high here and low
  in the plain PSNR. The gain is reported beside it.
- SSIM with the Gaussian window of Wang et al. (sigma 1.5 px, 11x11, K1 0.01, K2 0.03, population
  covariances; `skimage.metrics.structural_similarity` with ``gaussian_weights=True,
  use_sample_covariance=False``, data range 255, per RGB channel), computed on the mask's bounding
  box grown by the window's radius (5 px) and averaged over the mask. The output's pixels outside the
  mask are replaced by the truth's first: a window at the tooth's rim sees the same background in
  both images, so neither a method's changes nor the input's highlights outside the tooth count
  (as for PSNR).
- CIEDE2000 (`skimage.color.deltaE_ciede2000` on `skimage.color.rgb2lab` of the sRGB values, D65):
  the mean over the mask.
- Highlight detection precision, recall and F1 of the method's `detected` against highlight.png,
  counted inside the mask. Undefined ratios (0/0: no detections, or no highlights) are NaN.
- Highlight energy left: over the highlight pixels in the mask, the sum of max(0, Y_out - Y_diffuse)
  divided by the sum of max(0, Y_in - Y_diffuse), with Y the linear luminance (Rec. 709 weights of
  the sRGB-decoded values). 1 for the untouched input, 0 when every highlight is brought down to the
  diffuse level or below (darkening is not rewarded: it shows in PSNR/SSIM/CIEDE2000). NaN when the
  input holds no highlight energy.

References
----------
Wang Z, Bovik AC, Sheikh HR, Simoncelli EP. Image quality assessment: from error visibility to
structural similarity. IEEE TIP 2004 (SSIM).
Sharma G, Wu W, Dalal EN. The CIEDE2000 color-difference formula: implementation notes,
supplementary test data, and mathematical observations. Color Res Appl 2005.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from synth.core.color import srgb_decode_curve
from synth.core.dataset import SampleFile
from synth.core.errors import InputError

__all__ = ["PSNR_CAP_DB", "SSIM_OPTIONS", "HighlightScores", "crop_box", "psnr_in_mask", "gain_in_mask",
           "psnr_gain_in_mask", "psnr_on_highlights", "ssim_in_mask", "ciede2000_in_mask", "detection_scores",
           "highlight_energy_left", "score_highlight_removal"]

PSNR_CAP_DB = 100.0
# Wang et al. 2004, section III-C: 11x11 circular-symmetric Gaussian, sigma 1.5, K1 0.01, K2 0.03
# (skimage's window side is 2 * int(truncate * sigma + 0.5) + 1 = 11 with its truncate 3.5)
SSIM_OPTIONS = {"gaussian_weights": True, "sigma": 1.5, "use_sample_covariance": False, "K1": 0.01,
                "K2": 0.03}
_SSIM_RADIUS_PX = 5
_LUMA = np.array([0.2126, 0.7152, 0.0722])


@dataclass(frozen=True)
class HighlightScores:
    """Scores of one highlight-free estimate (module docstring for each)."""

    psnr_db: float
    ssim: float
    ciede2000: float
    precision: float
    recall: float
    f1: float
    energy_left: float
    psnr_highlight_db: float
    psnr_gain_db: float
    gain: float
    n_mask_px: int
    n_highlight_px: int
    n_detected_px: int

    def as_dict(self) -> dict:
        return asdict(self)


def _rgb(name: str, array: np.ndarray, shape: tuple | None = None) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim != 3 or array.shape[2] != 3 or array.dtype != np.uint8:
        raise InputError(f"{name} is {array.shape} {array.dtype}; expected (H, W, 3) uint8 RGB")
    if shape is not None and array.shape[:2] != shape:
        raise InputError(f"{name} is {array.shape[:2]}, expected {shape} to match the ground truth")
    return array


def _mask(name: str, mask: np.ndarray, shape: tuple) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.shape != shape:
        raise InputError(f"{name} is {mask.shape}, expected {shape} to match the ground truth")
    return mask > 0


def _scored(name: str, output: np.ndarray, truth: np.ndarray, mask: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`output` and `truth` checked as RGB images of one size, and `mask` as bool of that size."""
    truth = _rgb("truth", truth)
    return _rgb(name, output, truth.shape[:2]), truth, _mask("mask", mask, truth.shape[:2])


def crop_box(mask: np.ndarray, *, margin_px: int = 0) -> tuple[slice, slice]:
    """The bounding box of `mask` grown by `margin_px` on every side, clamped to the image.

    Parameters
    ----------
    mask : (H, W) bool
    margin_px : int

    Returns
    -------
    (slice, slice)
        Rows and columns; the whole image for an empty mask.

    Raises
    ------
    InputError
        If `margin_px` is negative or `mask` is not 2-D.
    """
    mask = np.asarray(mask) > 0
    if mask.ndim != 2:
        raise InputError(f"mask is {mask.shape}; expected (H, W)")
    if margin_px < 0:
        raise InputError(f"margin_px {margin_px} is negative; give 0 or more pixels")
    if not mask.any():
        return slice(0, mask.shape[0]), slice(0, mask.shape[1])
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return (slice(max(0, rows[0] - margin_px), min(mask.shape[0], rows[-1] + 1 + margin_px)),
            slice(max(0, cols[0] - margin_px), min(mask.shape[1], cols[-1] + 1 + margin_px)))


def _psnr(mse: float, cap_db: float) -> float:
    if mse == 0:
        return float(cap_db)
    return float(min(cap_db, 10 * np.log10(255.0 ** 2 / mse)))


def psnr_in_mask(output: np.ndarray, truth: np.ndarray, mask: np.ndarray, *,
                 cap_db: float = PSNR_CAP_DB) -> float:
    """PSNR (dB) of `output` against `truth` over the mask's pixels, peak 255, capped at `cap_db`.

    Parameters
    ----------
    output, truth : (H, W, 3) uint8
    mask : (H, W) bool

    Returns
    -------
    float
        NaN for an empty mask.

    Raises
    ------
    InputError
        On mismatched shapes or types.
    """
    output, truth, mask = _scored("output", output, truth, mask)
    if not mask.any():
        return float("nan")
    return _psnr(float(np.mean((output[mask].astype(np.float64) - truth[mask]) ** 2)), cap_db)


def psnr_on_highlights(output: np.ndarray, truth: np.ndarray, highlight: np.ndarray,
                       mask: np.ndarray | None = None, *, cap_db: float = PSNR_CAP_DB) -> float:
    """PSNR (dB) over highlight.png's pixels (those inside `mask` when given), peak 255, capped.

    Parameters
    ----------
    output, truth : (H, W, 3) uint8
    highlight : (H, W) bool or uint8 0/255
    mask : (H, W) bool, optional

    Returns
    -------
    float
        NaN when no highlight pixel is left.

    Raises
    ------
    InputError
        On mismatched shapes or types.
    """
    truth = _rgb("truth", truth)
    where = _mask("highlight", highlight, truth.shape[:2])
    if mask is not None:
        where = where & _mask("mask", mask, truth.shape[:2])
    return psnr_in_mask(output, truth, where, cap_db=cap_db)


def gain_in_mask(output: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """The least-squares gain g minimising sum((g * output - truth) ** 2) over the mask's values.

    Returns
    -------
    float
        NaN for an empty mask; 1 where `output` is black there (no gain can help).

    Raises
    ------
    InputError
        On mismatched shapes or types.
    """
    output, truth, mask = _scored("output", output, truth, mask)
    if not mask.any():
        return float("nan")
    o, t = output[mask].astype(np.float64).ravel(), truth[mask].astype(np.float64).ravel()
    energy = float(o @ o)
    return float(o @ t / energy) if energy > 0 else 1.0


def psnr_gain_in_mask(output: np.ndarray, truth: np.ndarray, mask: np.ndarray, *,
                      cap_db: float = PSNR_CAP_DB) -> float:
    """Exposure-invariant PSNR (dB): of ``gain_in_mask(...) * output`` (unrounded) over the mask.

    Returns
    -------
    float
        NaN for an empty mask.

    Raises
    ------
    InputError
        On mismatched shapes or types.
    """
    output, truth, mask = _scored("output", output, truth, mask)
    gain = gain_in_mask(output, truth, mask)
    if np.isnan(gain):
        return float("nan")
    diff = gain * output[mask].astype(np.float64) - truth[mask]
    return _psnr(float(np.mean(diff ** 2)), cap_db)


def ssim_in_mask(output: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """Mean Gaussian-window SSIM (Wang 2004; `SSIM_OPTIONS`, RGB, data range 255) over the mask.

    Computed on the mask's bounding box grown by the window's radius, with the output's pixels
    outside the mask replaced by the truth's (module docstring): the same value as skimage's full
    map of the whole image, read inside the mask, and independent of how much background a crop holds.

    Parameters
    ----------
    output, truth : (H, W, 3) uint8
    mask : (H, W) bool

    Returns
    -------
    float
        NaN for an empty mask.

    Raises
    ------
    InputError
        On mismatched shapes or types.

    References
    ----------
    Wang Z, Bovik AC, Sheikh HR, Simoncelli EP. Image quality assessment: from error visibility to
    structural similarity. IEEE TIP 2004, section III-C.
    """
    from skimage.metrics import structural_similarity

    output, truth, mask = _scored("output", output, truth, mask)
    if not mask.any():
        return float("nan")
    box = crop_box(mask, margin_px=_SSIM_RADIUS_PX)
    inside = mask[box]
    out = np.where(inside[..., None], output[box], truth[box])
    _, ssim_map = structural_similarity(out, truth[box], channel_axis=-1, data_range=255, full=True,
                                        **SSIM_OPTIONS)
    return float(ssim_map.mean(-1)[inside].mean())


def ciede2000_in_mask(output: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """Mean CIEDE2000 colour difference (sRGB -> Lab, D65) over the mask; NaN for an empty mask.

    Raises
    ------
    InputError
        On mismatched shapes or types.
    """
    from skimage.color import deltaE_ciede2000, rgb2lab

    output, truth, mask = _scored("output", output, truth, mask)
    if not mask.any():
        return float("nan")
    lab_out = rgb2lab(output[mask][None].astype(np.float64) / 255.0)
    lab_true = rgb2lab(truth[mask][None].astype(np.float64) / 255.0)
    return float(deltaE_ciede2000(lab_out, lab_true).mean())


def detection_scores(detected: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None
                     ) -> tuple[float, float, float]:
    """Precision, recall and F1 of `detected` against `truth` (highlight.png), inside `mask`.

    Parameters
    ----------
    detected, truth : (H, W) bool or uint8 0/255
    mask : (H, W) bool, optional

    Returns
    -------
    precision, recall, f1 : float
        NaN where undefined (no detections: precision; no true highlights: recall; F1 when either is
        NaN). F1 is 0 when precision and recall are both 0.

    Raises
    ------
    InputError
        On mismatched shapes.
    """
    truth = np.asarray(truth) > 0
    detected = _mask("detected", detected, truth.shape)
    mask = np.ones(truth.shape, bool) if mask is None else _mask("mask", mask, truth.shape)
    tp = int((detected & truth & mask).sum())
    n_det, n_true = int((detected & mask).sum()), int((truth & mask).sum())
    precision = tp / n_det if n_det else float("nan")
    recall = tp / n_true if n_true else float("nan")
    if np.isnan(precision) or np.isnan(recall):
        f1 = float("nan")
    else:
        f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return float(precision), float(recall), float(f1)


def _linear_luminance(image: np.ndarray) -> np.ndarray:
    c = image.astype(np.float64) / 255.0
    linear = srgb_decode_curve(c)
    return linear @ _LUMA


def highlight_energy_left(image: np.ndarray, output: np.ndarray, truth: np.ndarray,
                          highlight: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Share of the input's highlight energy still in `output` (module docstring).

    Parameters
    ----------
    image, output, truth : (H, W, 3) uint8
        The input, the method's estimate, diffuse.png.
    highlight : (H, W) bool or uint8 0/255
    mask : (H, W) bool, optional

    Returns
    -------
    float
        NaN when the input holds no highlight energy there.

    Raises
    ------
    InputError
        On mismatched shapes or types.
    """
    truth = _rgb("truth", truth)
    image = _rgb("image", image, truth.shape[:2])
    output = _rgb("output", output, truth.shape[:2])
    where = _mask("highlight", highlight, truth.shape[:2])
    if mask is not None:
        where &= _mask("mask", mask, truth.shape[:2])
    y_true = _linear_luminance(truth[where])
    before = np.maximum(0.0, _linear_luminance(image[where]) - y_true).sum()
    after = np.maximum(0.0, _linear_luminance(output[where]) - y_true).sum()
    return float(after / before) if before > 0 else float("nan")


def score_highlight_removal(output: np.ndarray, truth: np.ndarray, mask: np.ndarray, *,
                            image: np.ndarray, highlight: np.ndarray,
                            detected: np.ndarray | None = None) -> HighlightScores:
    """Every score of one estimate.

    Parameters
    ----------
    output : (H, W, 3) uint8
        The method's highlight-free estimate.
    truth : (H, W, 3) uint8
        diffuse.png.
    mask : (H, W) bool or uint8
        mask.png (the tooth).
    image : (H, W, 3) uint8
        image.png (the input), for the energy left.
    highlight : (H, W) bool or uint8
        highlight.png.
    detected : (H, W) bool, optional
        The method's detections; without them precision, recall and F1 are NaN.

    Returns
    -------
    HighlightScores

    Raises
    ------
    InputError
        On mismatched shapes or types.
    """
    truth = _rgb(SampleFile.DIFFUSE, truth)
    m = _mask(SampleFile.MASK, mask, truth.shape[:2])
    hl = _mask(SampleFile.HIGHLIGHT, highlight, truth.shape[:2])
    if detected is None:
        p = r = f = float("nan")
        n_det = 0
    else:
        p, r, f = detection_scores(detected, hl, m)
        n_det = int((np.asarray(detected) & m).sum())
    return HighlightScores(
        psnr_db=psnr_in_mask(output, truth, m), ssim=ssim_in_mask(output, truth, m),
        ciede2000=ciede2000_in_mask(output, truth, m), precision=p, recall=r, f1=f,
        energy_left=highlight_energy_left(image, output, truth, hl, m),
        psnr_highlight_db=psnr_on_highlights(output, truth, hl, m),
        psnr_gain_db=psnr_gain_in_mask(output, truth, m), gain=gain_in_mask(output, truth, m),
        n_mask_px=int(m.sum()), n_highlight_px=int((hl & m).sum()), n_detected_px=n_det)
