"""Specular-highlight detection and removal: a registry of single-image methods.

Shared by the reconstruction (its "highlight removal" step) and the highlight stress tests. Each
method takes an RGB uint8 image and an optional tooth mask and returns a `HighlightResult`; new
methods register with `@register_highlight_method("name")` (both in `recon.highlight_methods.registry`).

Built in:

- ``none``: the image unchanged (the ablation).
- ``telea``, ``ns``: detect highlights (`detect_highlights`), then fill them with OpenCV's
  inpainting (Telea's fast marching method, or Navier-Stokes).
- ``onnx`` (``method="onnx:MODEL.onnx"``) and ``toothbench-cnn``: learned removers run by
  onnxruntime (`recon.highlight_methods.onnx_method`).
- ``command`` (``method="command:python my.py {in} {out}"``): an external program.

Detection does not rely on chromaticity (on enamel under a white LED, diffuse and specular colours
nearly coincide; see `recon.highlight_methods`): a pixel is a highlight when its luminance exceeds
`ratio` times the local background luminance (a median over `window_px`, taken inside the mask) and
is among the brightest of the tooth; the detections are grown by `dilate_px` to cover the
highlights' soft rims.

References
----------
Telea A. An image inpainting technique based on the fast marching method. J Graph Tools 2004.
Bertalmio M, Bertozzi AL, Sapiro G. Navier-Stokes, fluid dynamics, and image and video inpainting.
CVPR 2001.
"""

from __future__ import annotations

import cv2
import numpy as np

import recon.highlight_methods  # noqa: F401  (registers the published methods and the external command)
from recon.highlight_methods.onnx_method import parse_onnx_spec  # (also registers onnx, toothbench-cnn)
from recon.highlight_methods.registry import (
    HighlightResult,
    check_image_mask,
    highlight_method,
    register_highlight_method,
)
from synth.core.errors import InputError

__all__ = ["detect_highlights", "remove_highlights", "parse_highlight_method"]


def _luminance(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)


def detect_highlights(image: np.ndarray, mask: np.ndarray | None = None, *, ratio: float = 1.3,
                      window_px: int = 31, top_percentile: float = 80.0,
                      dilate_px: int = 2) -> np.ndarray:
    """Pixels much brighter than their surroundings on the tooth (see the module docstring).

    Parameters
    ----------
    image : (H, W, 3) uint8
    mask : (H, W) bool, optional
        Where to look (default everywhere).
    ratio : float
        Luminance over local background luminance that marks a highlight.
    window_px : int
        Side of the median window of the background (odd).
    top_percentile : float
        Only pixels brighter than this percentile of the masked luminance qualify.
    dilate_px : int
        Growth of the detections.

    Returns
    -------
    (H, W) bool

    Raises
    ------
    InputError
        On a bad image or mask, ratio <= 1 or an even window.
    """
    image, mask = check_image_mask(image, mask)
    if ratio <= 1:
        raise InputError(f"ratio {ratio} should exceed 1 (a highlight is brighter than its surroundings)")
    if window_px < 3 or window_px % 2 == 0:
        raise InputError(f"window_px {window_px} should be an odd number of at least 3")
    if not mask.any():
        return np.zeros(mask.shape, bool)
    y = _luminance(image)
    # background: the median of the masked pixels only (outside pixels filled with the tooth's median)
    filled = np.where(mask, y, np.median(y[mask])).astype(np.uint8)
    background = cv2.medianBlur(filled, window_px).astype(np.float32)
    floor = np.percentile(y[mask], top_percentile)
    found = mask & (y > ratio * np.maximum(background, 1.0)) & (y >= floor)
    if dilate_px > 0 and found.any():
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
        found = cv2.dilate(found.astype(np.uint8), disk).astype(bool) & mask
    return found


@register_highlight_method("none")
def _none(image: np.ndarray, mask: np.ndarray | None = None) -> HighlightResult:
    image, mask = check_image_mask(image, mask)
    return HighlightResult(image.copy(), np.zeros(mask.shape, bool), "none")


def _inpaint(image, mask, flag, name, *, radius_px: float = 5.0, **detect) -> HighlightResult:
    image, mask = check_image_mask(image, mask)
    found = detect_highlights(image, mask, **detect)
    out = cv2.inpaint(image, found.astype(np.uint8), radius_px, flag) if found.any() else image.copy()
    return HighlightResult(out, found, name, {"radius_px": radius_px, **detect})


@register_highlight_method("telea")
def _telea(image: np.ndarray, mask: np.ndarray | None = None, **options) -> HighlightResult:
    return _inpaint(image, mask, cv2.INPAINT_TELEA, "telea", **options)


@register_highlight_method("ns")
def _ns(image: np.ndarray, mask: np.ndarray | None = None, **options) -> HighlightResult:
    return _inpaint(image, mask, cv2.INPAINT_NS, "ns", **options)


def parse_highlight_method(spec: str) -> tuple[str, dict]:
    """A method written as text -> (registered name, options).

    ``"command:TEMPLATE"`` is the external-command method with that template; ``"onnx:MODEL.onnx
    [KEY=VALUE ...]"`` the onnx method on that model, with options split like a shell would (values
    read as JSON where they parse, else as text: ``onnx:m.onnx layout=nhwc range=0-255``); any
    other text is a registered method's name, without options.

    Raises
    ------
    InputError
        On an ``onnx:`` spec without a model or with an option not written KEY=VALUE.
    """
    if spec.startswith("command:"):
        return "command", {"template": spec[len("command:"):].strip()}
    if spec.startswith("onnx:"):
        return "onnx", parse_onnx_spec(spec[len("onnx:"):])
    return spec, {}


def remove_highlights(image: np.ndarray, mask: np.ndarray | None = None, *, method: str = "telea",
                      **options) -> HighlightResult:
    """Run the highlight-removal `method` on `image`.

    `method` is a registered name or a spec that `parse_highlight_method` reads
    (``"onnx:model.onnx"``, ``"command:python my.py {in} {out}"``); `options` override the spec's.

    Raises
    ------
    InputError
        If the method is not registered, or as the method raises.
    """
    name, spec_options = parse_highlight_method(method)
    run = highlight_method(name)
    try:
        return run(image, mask, **{**spec_options, **options})
    except TypeError as error:
        raise InputError(f"highlight-removal method {method!r}: {error}") from None
