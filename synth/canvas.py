"""The render canvas: the undistorted pinhole image a Mitsuba render is made on, and the remap that
turns it into the distorted OV9734 image, so a render matches OpenCV's projection of the camera.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from synth.core.camera import Camera
from synth.core.errors import InputError

__all__ = ["Canvas", "undistorted_canvas", "pixel_rays", "distortion_maps", "remap", "mitsuba_sensor"]


@dataclass(frozen=True)
class Canvas:
    """An undistorted pinhole image with square pixels that covers every pixel of a distorted camera.

    Attributes
    ----------
    width, height : int
    focal_px : float
        One focal length (Mitsuba's perspective sensor has square pixels).
    cx, cy : float
        Principal point, px (pixel centres at integer coordinates).
    """

    width: int
    height: int
    focal_px: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.focal_px, 0, self.cx], [0, self.focal_px, self.cy], [0, 0, 1.0]])


def _border_pixels(camera: Camera, step: int = 4) -> np.ndarray:
    w, h = camera.width, camera.height
    xs = np.r_[np.arange(0, w, step), w - 1].astype(np.float64)
    ys = np.r_[np.arange(0, h, step), h - 1].astype(np.float64)
    return np.concatenate([np.c_[xs, np.zeros_like(xs)], np.c_[xs, np.full_like(xs, h - 1)],
                           np.c_[np.zeros_like(ys), ys], np.c_[np.full_like(ys, w - 1), ys]])


def undistorted_canvas(camera: Camera, *, margin_px: int = 3, supersample: float = 1.0) -> Canvas:
    """The smallest undistorted canvas (focal fx * supersample) holding every distorted pixel's ray.

    Raises
    ------
    InputError
        If `supersample` is not positive.
    """
    if not supersample > 0:
        raise InputError(f"supersample {supersample} should be positive")
    f = float(camera.K[0, 0]) * supersample
    normalised = camera.undistort_pixels(_border_pixels(camera))
    lo, hi = normalised.min(axis=0) * f, normalised.max(axis=0) * f
    left, top = math.ceil(-lo[0]) + margin_px, math.ceil(-lo[1]) + margin_px
    right, bottom = math.ceil(hi[0]) + margin_px, math.ceil(hi[1]) + margin_px
    return Canvas(width=left + right + 1, height=top + bottom + 1, focal_px=f, cx=float(left),
                  cy=float(top))


def pixel_rays(camera: Camera) -> np.ndarray:
    """The normalised undistorted coordinates (x/z, y/z) of every pixel centre of the camera's
    image, row by row (`Camera.undistort_pixels` of the pixel grid): computed once per intrinsics
    in a process (0.7 s for 1280x720; every dataset of a suite has the same camera).

    Returns
    -------
    (height * width, 2) float64, read-only
    """
    return _pixel_rays(camera.width, camera.height, np.asarray(camera.K, np.float64).tobytes(),
                       np.asarray(camera.dist, np.float64).tobytes())


@functools.lru_cache(maxsize=4)
def _pixel_rays(width: int, height: int, k: bytes, dist: bytes) -> np.ndarray:
    camera = Camera(width, height, np.frombuffer(k).reshape(3, 3).copy(), np.frombuffer(dist).copy(),
                    np.eye(4))
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = camera.undistort_pixels(np.c_[u.ravel(), v.ravel()])
    rays.flags.writeable = False
    return rays


def distortion_maps(camera: Camera, canvas: Canvas) -> tuple[np.ndarray, np.ndarray]:
    """`cv2.remap` maps from the canvas to the camera's distorted image.

    For every output pixel (u, v) of the camera, the canvas position of the ray it sees:
    ``canvas = f * undistort(u, v) + c``. This applies distortion, fx != fy and the exact principal
    point in one resampling.

    Returns
    -------
    map_x, map_y : (height, width) float32
    """
    normalised = pixel_rays(camera)
    shape = (camera.height, camera.width)
    map_x = (normalised[:, 0] * canvas.focal_px + canvas.cx).reshape(shape).astype(np.float32)
    map_y = (normalised[:, 1] * canvas.focal_px + canvas.cy).reshape(shape).astype(np.float32)
    return map_x, map_y


def remap(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray], *, nearest: bool = False) -> np.ndarray:
    """Resample a canvas image into the distorted camera image.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
        Rendered on the canvas.
    maps : from `distortion_maps`
    nearest : bool
        Nearest-neighbour (for integer maps: labels, masks) instead of bilinear.

    Returns
    -------
    (height, width[, C]) array of the input dtype
    """
    interpolation = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.remap(image, maps[0], maps[1], interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def mitsuba_sensor(canvas: Canvas, T_cam_world: np.ndarray) -> dict[str, Any]:
    """The Mitsuba `perspective` sensor parameters that render `canvas` from pose `T_cam_world`.

    Mitsuba's camera axes are x left, y up, z forward (OpenCV's turned 180 degrees about z), its pixel
    centres are at half-integers, and its principal point offsets are fractions of the film size.

    Returns
    -------
    dict
        fov (degrees), fov_axis 'x', principal_point_offset_x/y, and to_world (4x4 camera-to-world,
        Mitsuba axes) as a nested list; the caller wraps it in `mi.ScalarTransform4f`.
    """
    W, H = canvas.width, canvas.height
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    to_world = np.linalg.inv(np.asarray(T_cam_world, dtype=np.float64)) @ flip
    return {
        "type": "perspective",
        "fov": math.degrees(2 * math.atan(W / (2 * canvas.focal_px))),
        "fov_axis": "x",
        "principal_point_offset_x": (W / 2 - canvas.cx - 0.5) / W,
        "principal_point_offset_y": (H / 2 - canvas.cy - 0.5) / H,
        "to_world": to_world.tolist(),
        "width": W,
        "height": H,
    }
