"""Analysis by synthesis of the shading: how well a shape at a pose explains the image's shading.

Beyond the seed paper. The paper reads the crown's pose and shape from its outline alone, and a
molar crown's outline cannot tell poses tens of degrees apart: on a validation split the
silhouette alignment's best-IoU pose was 66-78 degrees from the truth in 5 of 10 molar cases, while
another of its polished candidates lay within 13 degrees, and the lowest shading energy found it in
all 10 (a mean error of 7.9 degrees against 41.7; bench/FINDINGS.md, "Choosing the pose by the
shading"). The shading tells them apart: the endoscope's LED sits a few millimetres beside the
lens, so the image's brightness falls off with the angle between the surface and the viewing ray.

The model (`ShadingTarget`): a Lambertian surface of one albedo, lit by a point light at `led_mm` in
the camera frame and seen through the pinhole K of the undistorted image. A pixel's ray meets the
surface first at p, with the interpolated vertex normal n there; its predicted linear luminance is

    a * max(0, n . l) / |led - p|^2,     l = (led - p) / |led - p|,

with one factor a (albedo, LED power, exposure) fitted in closed form per shape and pose. The
image's luminance is its sRGB-decoded Rec. 709 luminance divided by the natural vignetting
cos(theta)^(4 vignetting) (theta the pixel's ray angle to the optical axis, as the sensor model
applies it, `synth.sensor`). Pixels: every `step`-th pixel in x and y inside the mask eroded by
`erode_px` (the outline is the silhouette's business), less the brightest `exclude_brightest` of
them (the specular highlights: a wet crown's are small and saturated). The energy is the RMS of the
residual over those pixels relative to their mean luminance; a pixel whose ray misses the shape
predicts 0.

What the model leaves out: the albedo's variation (stained fissures, dentin near the cervical
line), interreflection, the enamel's non-Lambertian diffuse lobe and the LED's beam profile (the
crown lies well inside the beam). With the ground-truth mesh at its true pose the energy is
0.16-0.19 on the validation renders' ground-truth diffuse images, against 0.34 for the aligned mean
66-70 degrees off.

References
----------
Horn BKP. Obtaining shape from shading information. In: The Psychology of Computer Vision, 1975
(image irradiance of a Lambertian surface under a point source).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from recon.ssm.model import SSM
from recon.subdivision import subdivide
from synth.core.color import srgb_decode
from synth.core.errors import InputError
from synth.core.surface import Surface
from synth.core.transform import Similarity

__all__ = ["ShadingTarget", "shape_vertices", "shading_energies", "tilt", "tilt_about",
           "shading_tilt_estimate"]

_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


class ShadingTarget:
    """An undistorted image's shading inside the tooth mask, and the energy of a shape against it
    (module docstring).

    Parameters
    ----------
    image : (H, W, 3) uint8
        The undistorted (pinhole) sRGB image.
    mask : (H, W) bool
        The tooth mask in the same geometry.
    K : (3, 3) float
        The pinhole intrinsics.
    led_mm : (3,) float
        The LED's position in the camera frame (x right, y down, z forward), mm.
    vignetting : float
        Exponent factor v of the natural vignetting cos^(4 v) the camera applies (1: natural).
    step : int
        Pixel stride of the sampled pixels, in x and y.
    erode_px : int
        The mask is eroded by this before sampling.
    exclude_brightest : float
        Fraction of the sampled pixels, the brightest, left out (highlights), in [0, 0.5).

    Raises
    ------
    InputError
        If the shapes disagree, an option is out of range, or fewer than 50 pixels remain.
    """

    def __init__(self, image: np.ndarray, mask: np.ndarray, K: np.ndarray, *,
                 led_mm: Sequence[float] = (3.0, 0.0, 0.0), vignetting: float = 1.0, step: int = 2,
                 erode_px: int = 4, exclude_brightest: float = 0.1) -> None:
        image = np.asarray(image)
        mask = np.asarray(mask) > 0
        if image.ndim != 3 or image.shape[2] != 3 or image.shape[:2] != mask.shape:
            raise InputError(f"shading: the image is {image.shape} and the mask {mask.shape}; expected "
                             "(H, W, 3) and (H, W)")
        if step < 1 or erode_px < 0 or not 0 <= exclude_brightest < 0.5:
            raise InputError(f"shading: step {step} (>= 1), erode_px {erode_px} (>= 0), exclude_brightest "
                             f"{exclude_brightest} (in [0, 0.5)) out of range")
        self.led = np.asarray(led_mm, dtype=np.float64).reshape(3)
        inner = mask
        if erode_px:
            kernel = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
            inner = cv2.erode(mask.astype(np.uint8), kernel) > 0
        ys, xs = np.nonzero(inner)
        keep = (ys % step == 0) & (xs % step == 0)
        ys, xs = ys[keep], xs[keep]
        rays = np.linalg.solve(np.asarray(K, dtype=np.float64), np.c_[xs, ys, np.ones(len(xs))].T).T
        cos = 1.0 / np.linalg.norm(rays, axis=1)
        luminance = srgb_decode(image[ys, xs]).astype(np.float64) @ _LUMINANCE
        luminance /= cos ** (4.0 * vignetting)
        if exclude_brightest > 0 and len(luminance):
            kept = luminance <= np.quantile(luminance, 1.0 - exclude_brightest)
            rays, cos, luminance = rays[kept], cos[kept], luminance[kept]
        if len(luminance) < 50 or not luminance.mean() > 0:
            raise InputError(f"shading: {len(luminance)} usable pixels inside the mask (eroded by {erode_px} "
                             "px); the tooth is too small or too dark for a shading term")
        self.directions = rays * cos[:, None]
        self.luminance = luminance

    def render(self, vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's shading of each sampled pixel (up to the factor a) and whether its ray hit
        the surface (`vertices` in the camera frame, mm)."""
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        normals = np.asarray(trimesh.Trimesh(vertices, faces, process=False).vertex_normals)
        t, face, weights = Surface(vertices, faces).hits(np.zeros_like(self.directions), self.directions)
        hit = face >= 0
        n = np.einsum("ij,ijk->ik", weights[hit], normals[faces[face[hit]]])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        to_led = self.led - self.directions[hit] * t[hit, None]
        r2 = np.sum(to_led ** 2, axis=1)
        shading = np.zeros(len(t))
        shading[hit] = np.maximum(np.sum(n * to_led, axis=1), 0.0) / (np.sqrt(r2) * r2)
        return shading, hit

    def energy(self, vertices: np.ndarray, faces: np.ndarray) -> float:
        """The relative RMS residual of the best-scaled model shading (module docstring)."""
        shading, _ = self.render(vertices, faces)
        scale = float(self.luminance @ shading) / max(float(shading @ shading), 1e-300)
        residual = self.luminance - scale * shading
        return float(np.sqrt(np.mean(residual ** 2)) / np.mean(self.luminance))


def shape_vertices(ssm: SSM, b: np.ndarray, pose: Similarity, *,
                   levels: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The SSM shape b (the mean for an empty b) at `pose`, Loop-subdivided `levels` times (smooth
    normals): vertices in the pose's frame and faces."""
    vertices = ssm.shape(b) if len(b) else ssm.mean.copy()
    faces = ssm.faces
    for _ in range(levels):
        vertices, faces = subdivide(vertices, faces)
    return pose.apply(vertices), faces


def shading_energies(target: ShadingTarget, ssm: SSM, poses: Sequence[Similarity], *,
                     b: np.ndarray | None = None, levels: int = 2) -> np.ndarray:
    """The shading energy of the shape `b` (default: the mean) at each of `poses`."""
    b = np.zeros(0) if b is None else np.asarray(b, dtype=np.float64)
    return np.array([target.energy(*shape_vertices(ssm, b, pose, levels=levels)) for pose in poses])


def tilt(x_deg: float, y_deg: float) -> np.ndarray:
    """The rotation by `x_deg` about the camera's x axis, then `y_deg` about its y axis (3x3)."""
    return Rotation.from_euler("xy", [x_deg, y_deg], degrees=True).as_matrix()


def tilt_about(vertices: np.ndarray, x_deg: float, y_deg: float) -> tuple[np.ndarray, Similarity]:
    """`vertices` (camera frame) tilted by `tilt` about their centroid, and that motion."""
    vertices = np.asarray(vertices, dtype=np.float64)
    centre = vertices.mean(axis=0)
    rotation = tilt(x_deg, y_deg)
    motion = Similarity(1.0, rotation, centre - rotation @ centre)
    return motion.apply(vertices), motion


def shading_tilt_estimate(target: ShadingTarget, vertices: np.ndarray, faces: np.ndarray, *,
                          step_deg: float,
                          others: Sequence[tuple[ShadingTarget, np.ndarray]] = ()) -> tuple[float, float]:
    """Where the shading energy of a surface (camera frame) is lowest against a tilt about its
    centroid: the energies on the 3 x 3 grid of tilts (-step, 0, step) about the camera's x and y
    axes (`tilt`), a quadratic in the two angles fitted to them by least squares, and its minimum
    (x_deg, y_deg). Where the quadratic has no minimum, or its minimum lies more than 3 steps out,
    the grid's lowest tilt instead.

    With `others` (each another view's target and the 4x4 motion from this camera's frame to that
    view's), the energy at each tilt is the mean of this view's and every other view's, each seeing
    the tilted surface through its motion; the tilt stays about this camera's axes."""
    if not step_deg > 0:
        raise InputError(f"tilt step {step_deg!r} deg: expected a number above 0")
    motions = [np.asarray(m, dtype=np.float64) for _, m in others]
    for m in motions:
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise InputError(f"tilt estimate: another view's motion of shape {m.shape}; expected a finite "
                             "4x4 matrix (this camera's frame to that view's)")

    def energy(tilted: np.ndarray) -> float:
        views = [target.energy(tilted, faces)]
        views += [t.energy(tilted @ m[:3, :3].T + m[:3, 3], faces) for (t, _), m in zip(others, motions)]
        return float(np.mean(views))

    grid = np.array([-step_deg, 0.0, step_deg])
    x, y = (a.ravel() for a in np.meshgrid(grid, grid, indexing="ij"))
    energies = np.array([energy(tilt_about(vertices, ax, ay)[0]) for ax, ay in zip(x, y)])
    design = np.stack([np.ones_like(x), x, y, x * x, y * y, x * y], axis=1)
    c = np.linalg.lstsq(design, energies, rcond=None)[0]
    hessian = np.array([[2.0 * c[3], c[5]], [c[5], 2.0 * c[4]]])
    lowest = int(np.argmin(energies))
    if np.all(np.linalg.eigvalsh(hessian) > 0):
        minimum = -np.linalg.solve(hessian, c[1:3])
        if np.all(np.abs(minimum) <= 3.0 * step_deg):
            return float(minimum[0]), float(minimum[1])
    return float(x[lowest]), float(y[lowest])
