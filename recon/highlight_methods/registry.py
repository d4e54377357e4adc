"""The highlight-removal method registry: methods by name, their result type, their input check.

A method is ``fn(image, mask, **options) -> HighlightResult`` registered with
``@register_highlight_method("name")``; `recon.highlight.remove_highlights` runs one by name. The
methods themselves live in `recon.highlight` (the built-in ones) and `recon.highlight_methods` (the
published ones and the external command); importing `recon.highlight` registers them all.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from synth.core.errors import InputError

__all__ = ["HighlightResult", "HIGHLIGHT_METHODS", "register_highlight_method", "available_highlight_methods",
           "highlight_method", "check_image_mask"]


@dataclass(frozen=True)
class HighlightResult:
    """A highlight-free estimate of an image.

    Attributes
    ----------
    image : (H, W, 3) uint8
        The estimate of the diffuse image.
    detected : (H, W) bool
        Pixels the method treated as highlights (all False for methods without a detection step).
    method : str
    params : dict
    """

    image: np.ndarray
    detected: np.ndarray
    method: str
    params: dict[str, Any] = field(default_factory=dict)


HIGHLIGHT_METHODS: dict[str, Callable[..., HighlightResult]] = {}


def register_highlight_method(name: str) -> Callable:
    """Decorator: register `fn(image, mask, **options) -> HighlightResult` under `name`.

    Raises
    ------
    ValueError
        If a method of that name is already registered.
    """
    def wrap(fn: Callable[..., HighlightResult]) -> Callable[..., HighlightResult]:
        if name in HIGHLIGHT_METHODS:
            raise ValueError(f"highlight method {name!r} is already registered")
        HIGHLIGHT_METHODS[name] = fn
        return fn
    return wrap


def available_highlight_methods() -> list[str]:
    """Names of the registered highlight-removal methods, sorted."""
    return sorted(HIGHLIGHT_METHODS)


def highlight_method(name: str) -> Callable[..., HighlightResult]:
    """The registered highlight-removal method `name`.

    Raises
    ------
    InputError
        If no method of that name is registered.
    """
    if name not in HIGHLIGHT_METHODS:
        raise InputError(f"highlight-removal method {name!r} not known; expected one of "
                         f"{available_highlight_methods()}")
    return HIGHLIGHT_METHODS[name]


def check_image_mask(image: np.ndarray, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The input check every highlight method makes.

    Parameters
    ----------
    image : (H, W, 3) uint8
        RGB image.
    mask : (H, W) bool or uint8, optional
        Tooth mask; None for the whole image.

    Returns
    -------
    image : (H, W, 3) uint8
    mask : (H, W) bool
        All True when `mask` is None.

    Raises
    ------
    InputError
        If the image is not (H, W, 3) uint8 or the mask's size differs from the image's.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(f"image is {image.shape} {image.dtype}; expected (H, W, 3) uint8 RGB")
    if mask is None:
        return image, np.ones(image.shape[:2], bool)
    mask = np.asarray(mask) > 0
    if mask.shape != image.shape[:2]:
        raise InputError(f"mask is {mask.shape}, expected {image.shape[:2]} to match the image")
    return image, mask
