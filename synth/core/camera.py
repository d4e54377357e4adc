"""The calibrated endoscope camera: OpenCV model, `camera.json`, the paper's views, and the recipe that
makes a Mitsuba render match OpenCV's projection (undistorted canvas + distortion remap).

Frames: world = the target tooth's local frame (+Z occlusal), mm. Camera frame = OpenCV (x right, y
down, z forward); `T_cam_world` maps world points into it. Pixel centres are at integer coordinates.

References
----------
Seed paper, Table 1 (intrinsics and distortion of the OV9734) and "Generalization validation"
(view 1 at [0, 20, 35] mm; view 2 after rotating the stage clockwise by 5 degrees about X, Z and Y).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from synth.core.errors import InputError
from synth.core.io import atomic_write

__all__ = [
    "OV9734_SIZE", "OV9734_K", "OV9734_DIST", "PAPER_STAGE_DEG", "Camera", "look_at", "paper_view",
    "view2_rotation", "random_view",
]

OV9734_SIZE = (1280, 720)
OV9734_K = np.array([[719.35, 0.0, 621.85], [0.0, 718.53, 355.05], [0.0, 0.0, 1.0]])
OV9734_DIST = np.array([-0.1965, -0.0352, 0.0023, -0.0039, 0.0324])  # k1, k2, p1, p2, k3
PAPER_VIEW1_EYE_MM = (0.0, 20.0, 35.0)
#: The paper's view-2 stage turn about each of X, Z and Y, degrees (`view2_rotation`).
PAPER_STAGE_DEG = 5.0

# cv2.undistortPoints' default 5 iterations leave 1.5 px in the corners with these coefficients.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)


def _matrix(value: Any, shape: tuple[int, ...], field: str, source: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{source}: '{field}' is not numeric; expected a {shape} array") from None
    if array.shape != shape:
        raise InputError(f"{source}: '{field}' has shape {array.shape}, expected {shape}")
    if not np.isfinite(array).all():
        raise InputError(f"{source}: '{field}' holds NaN or inf")
    return array


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with OpenCV's 5-coefficient distortion and a world-to-camera pose.

    Attributes
    ----------
    width, height : int
        Image size, px.
    K : (3, 3) float64
        Intrinsics (fx, fy, cx, cy in px; zero skew).
    dist : (5,) float64
        k1, k2, p1, p2, k3.
    T_cam_world : (4, 4) float64
        World-to-camera rigid transform, mm.
    """

    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    T_cam_world: np.ndarray

    @classmethod
    def ov9734(cls, T_cam_world: np.ndarray) -> Camera:
        """The paper's calibrated OV9734 (1280x720) at pose `T_cam_world`."""
        return cls(*OV9734_SIZE, OV9734_K.copy(), OV9734_DIST.copy(), np.asarray(T_cam_world, float))

    # -- camera.json ------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The `camera.json` object (its fields: README, "Datasets")."""
        return {"width": self.width, "height": self.height, "K": self.K.tolist(),
                "dist": self.dist.tolist(), "T_cam_world": self.T_cam_world.tolist(),
                "units": "mm", "model": "opencv"}

    @classmethod
    def from_dict(cls, data: Any, *, source: str = "camera.json") -> Camera:
        """Parse and check a `camera.json` object.

        Raises
        ------
        InputError
            Naming the field that is missing or wrong and what was expected.
        """
        if not isinstance(data, dict):
            raise InputError(f"{source}: expected a JSON object, got {type(data).__name__}")
        missing = [k for k in ("width", "height", "K", "dist", "T_cam_world") if k not in data]
        if missing:
            raise InputError(f"{source}: missing field(s) {missing}")
        if data.get("model", "opencv") != "opencv":
            raise InputError(f"{source}: model {data['model']!r} not supported; expected 'opencv'")
        if data.get("units", "mm") != "mm":
            raise InputError(f"{source}: units {data['units']!r}; expected 'mm'")
        for key in ("width", "height"):
            if not isinstance(data[key], int) or isinstance(data[key], bool) or data[key] < 1:
                raise InputError(f"{source}: '{key}' is {data[key]!r}, expected a positive integer")
        K = _matrix(data["K"], (3, 3), "K", source)
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[0, 1] != 0 or not np.allclose(K[2], [0, 0, 1]):
            raise InputError(f"{source}: 'K' must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with "
                             f"fx, fy > 0; got {K.tolist()}")
        dist = _matrix(data["dist"], (5,), "dist", source)
        T = _matrix(data["T_cam_world"], (4, 4), "T_cam_world", source)
        R = T[:3, :3]
        if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) \
                or np.linalg.det(R) < 0:
            raise InputError(f"{source}: 'T_cam_world' must be a rigid transform (rotation with "
                             "det +1, last row [0, 0, 0, 1])")
        return cls(int(data["width"]), int(data["height"]), K, dist, T)

    def save(self, path: str | os.PathLike) -> None:
        """Write `camera.json` atomically."""
        atomic_write(path, json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | os.PathLike) -> Camera:
        """Read and check a `camera.json`.

        Raises
        ------
        InputError
            If the file is missing, not JSON, or a field is wrong.
        """
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise InputError(f"{path} does not exist") from None
        except OSError as error:  # a folder in its place, no permission, ...
            raise InputError(f"{path} cannot be read ({error.strerror or error}); expected a "
                             "camera.json file") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise InputError(f"{path} is not valid JSON: {error}") from None
        return cls.from_dict(data, source=str(path))

    # -- geometry ---------------------------------------------------------------------------------
    @property
    def position(self) -> np.ndarray:
        """(3,) camera centre in the world frame, mm."""
        R, t = self.T_cam_world[:3, :3], self.T_cam_world[:3, 3]
        return -R.T @ t

    def world_to_camera(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) world points -> (n, 3) camera-frame points, mm."""
        points = np.asarray(points, dtype=np.float64)
        return points @ self.T_cam_world[:3, :3].T + self.T_cam_world[:3, 3]

    def project(self, points: np.ndarray, *, distort: bool = True) -> np.ndarray:
        """Pixel coordinates of world points through `cv2.projectPoints`.

        Parameters
        ----------
        points : (n, 3) float
            World points, mm (in front of the camera).
        distort : bool
            Apply the lens distortion (the geometry of `image.png`); False gives the ideal pinhole.

        Returns
        -------
        (n, 2) float64
        """
        rvec, _ = cv2.Rodrigues(self.T_cam_world[:3, :3])
        pts, _ = cv2.projectPoints(np.asarray(points, np.float64).reshape(-1, 1, 3), rvec,
                                   self.T_cam_world[:3, 3], self.K, self.dist if distort else None)
        return pts.reshape(-1, 2)

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Normalised undistorted image coordinates (x/z, y/z) of distorted pixel positions.

        Parameters
        ----------
        pixels : (n, 2) float

        Returns
        -------
        (n, 2) float64
        """
        pts = np.asarray(pixels, np.float64).reshape(-1, 1, 2)
        out = cv2.undistortPointsIter(pts, self.K, self.dist, None, None, _UNDISTORT_CRITERIA)
        return out.reshape(-1, 2)


def look_at(eye: Any, target: Any = (0.0, 0.0, 0.0), *, up: Any = (0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera transform of a camera at `eye` looking at `target` (OpenCV axes).

    The image's up direction is the projection of `up` (image y points away from it).

    Returns
    -------
    (4, 4) float64

    Raises
    ------
    InputError
        If `eye` equals `target` or the view direction is parallel to `up`.
    """
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = target - eye
    if np.linalg.norm(forward) == 0:
        raise InputError("camera eye and target coincide; they must differ")
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise InputError(f"camera view direction {z.round(3).tolist()} is parallel to up "
                         f"{up.tolist()}; choose another up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


def view2_rotation(degrees: float = PAPER_STAGE_DEG) -> np.ndarray:
    """The paper's view-2 stage rotation: clockwise 5 degrees about X, then Z, then Y (fixed axes).

    Clockwise is read as seen from the positive axis, i.e. -5 degrees in the right-handed sense:
    R = Ry(-5) Rz(-5) Rx(-5). Applied to the view-1 camera centre [0, 20, 35] it gives
    [-0.892, 22.887, 33.172], and its entries have the magnitudes of the paper's printed matrix to
    1e-6 (the printed matrix lost its minus signs in extraction).

    Parameters
    ----------
    degrees : float
        The stage's turn about each axis (the paper's 5); another angle gives the same motion with
        a wider or narrower baseline between the views (a scene's `camera.stage_deg`).

    Returns
    -------
    (3, 3) float64
    """
    a = math.radians(-float(degrees))
    c, s = math.cos(a), math.sin(a)
    rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return ry @ rz @ rx


def paper_view(view: int, *, stage_deg: float = PAPER_STAGE_DEG) -> np.ndarray:
    """World-to-camera transform of the paper's view 1 or 2.

    View 1: the camera at [0, 20, 35] mm looking at the tooth's centroid (the world origin), image
    up towards +Z. View 2: the view-1 camera pose rotated by `view2_rotation` about the origin, the
    stage turned `stage_deg` about each axis (the paper's 5).

    Raises
    ------
    InputError
        If `view` is not 1 or 2.
    """
    T1 = look_at(PAPER_VIEW1_EYE_MM)
    if view == 1:
        return T1
    if view == 2:
        M = np.eye(4)
        M[:3, :3] = view2_rotation(stage_deg)
        return T1 @ np.linalg.inv(M)  # camera-to-world becomes M @ (camera-to-world of view 1)
    raise InputError(f"paper view {view!r} does not exist; expected 1 or 2")


def random_view(nominal: np.ndarray, *, rng: np.random.Generator, cone_deg: float,
                roll_deg: float = 0.0, distance_jitter: float = 0.0,
                target: Any = (0.0, 0.0, 0.0)) -> np.ndarray:
    """A camera pose drawn around a nominal one: its centre rotated about `target` by an angle
    uniform on the spherical cap of half-angle `cone_deg`, its distance scaled by
    1 + U(-distance_jitter, distance_jitter), looking at `target`, rolled by U(-roll_deg, roll_deg).

    Returns
    -------
    (4, 4) float64 world-to-camera

    Raises
    ------
    InputError
        If an angle is negative or over 90 degrees, or distance_jitter is not in [0, 1).
    """
    if not 0 <= cone_deg <= 90 or not 0 <= roll_deg <= 90:
        raise InputError(f"cone_deg {cone_deg} and roll_deg {roll_deg} should be in [0, 90]")
    if not 0 <= distance_jitter < 1:
        raise InputError(f"distance_jitter {distance_jitter} should be in [0, 1)")
    target = np.asarray(target, dtype=np.float64)
    R, t = nominal[:3, :3], nominal[:3, 3]
    eye = -R.T @ t
    offset = eye - target
    axis = offset / np.linalg.norm(offset)
    # uniform on the cap: cos(theta) uniform in [cos(cone), 1]
    cos_t = rng.uniform(math.cos(math.radians(cone_deg)), 1.0)
    phi = rng.uniform(0, 2 * math.pi)
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    sin_t = math.sqrt(max(0.0, 1 - cos_t * cos_t))
    direction = cos_t * axis + sin_t * (math.cos(phi) * u + math.sin(phi) * v)
    scale = 1.0 + rng.uniform(-distance_jitter, distance_jitter)
    up_world = R.T @ np.array([0.0, -1.0, 0.0])  # keep the nominal view's image-up
    T = look_at(target + direction * np.linalg.norm(offset) * scale, target, up=up_world)
    roll = math.radians(rng.uniform(-roll_deg, roll_deg))
    cr, sr = math.cos(roll), math.sin(roll)
    Rz = np.eye(4)
    Rz[:2, :2] = [[cr, -sr], [sr, cr]]
    return Rz @ T
