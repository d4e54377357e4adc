"""Mitsuba passes of one sample: image and diffuse (path tracer), geometry (ray casts), and the
distortion resampling, with one Mitsuba scene kept loaded per worker and updated in place.

Passes
------
- image: `path` integrator on the undistorted canvas (`synth.canvas.undistorted_canvas`), then
  resampled bilinearly into the distorted OV9734 image (`distortion_maps`).
- diffuse: the same scene, sampler seed and spp (unless render.diffuse_spp differs) with every
  principled `specular` and `clearcoat` weight set to 0 (see `synth.materials`): every path of
  the diffuse pass has the throughput it has in the image pass, so diffuse <= image in expectation.
  The shared seed correlates the noise of the two passes only partly (lobe choices differ), so per
  pixel they differ by Monte Carlo noise; diffuse.png's noise is that of diffuse_spp samples.
- wet target (`synth.wet`, scene `[wetness]`): the tooth slot holds the rendered (wet) surface, not
  tooth.ply's enamel, in every pass including the geometry rays; its film weight is per vertex (a
  'vertex_clearcoat' attribute read by a `mesh_attribute` clearcoat texture, full coverage on drops
  and pools), and the diffuse pass sets that texture's scale to 0. Scenes that cannot wet keep the
  uniform weight.
- one pass (scene `render.one_pass`; by default on for the 'fast' preset with diffuse_spp = spp, so
  the two passes above are the 'sss' preset's and `render.one_pass = false`'s): image and diffuse
  from one render with the `synth.one_pass` integrator, which traces each path once with the full
  BSDFs and reweights it with a specular-off copy of each slot's BSDF (f_diffuse / pdf); both
  outputs unbiased, the image the `path` integrator's. bench/one_pass.py compares it with the two
  passes at equal noise (0.60x the Mitsuba seconds per sample, default scene, quiet 2-core machine).
- geometry (depth, normals, labels, mask): instead of an `aov` render on the canvas (box filter,
  1 spp, jittered inside each pixel) followed by a nearest-neighbour remap (up to half a canvas pixel
  off), one ray is cast per *distorted output pixel centre*, along the exact direction
  `Camera.undistort_pixels` gives (the same directions `distortion_maps` uses), with
  `Scene.ray_intersect`. Depth = t * (ray direction's camera z) (camera z, not ray length);
  normals = shading normals rotated into the camera frame; labels from the hit shape, looked up by
  its internal id (`dr.reinterpret_array(UInt32, ShapePtr)`). These maps need no resampling.
- preset 'sss' (see `synth.materials`): `volpath` (render.max_depth, render.rr_depth); the enamel
  slots get a boundary BSDF (render.sss_boundary: 'matched', the index-matched
  `matched_boundary`, or 'dielectric', a `tooth_boundary` rough dielectric) with a homogeneous
  medium inside and a diffuse dentin core ('<slot>_core': the sample's `dentin_cores`, the surface
  moved inwards by enamel_thickness_mm, `synth.scene.dentin_core`); the diffuse pass sets the
  boundaries' `external_reflection` to 0 (and the gingiva's principled lobes to 0). A translucent
  gingiva (materials.<gingiva>.translucent, procedural kind) gets a `matched_boundary` and a
  homogeneous medium inside, and a second slot 'gingiva_base' (the sample's `gingiva_base`,
  `synth.scene.gingiva_base`: walls and a bottom that close the open height field into a slab)
  with the same boundary and medium; the diffuse pass sets both boundaries'
  `external_reflection` to 0. Where the ridge ends in view, the camera sees the slab's walls
  (under 1% of the default sss view's pixels): the geometry pass labels them gingiva, with their
  depth and normals, so every map describes the surface the image shows; elsewhere the maps are
  those of an opaque gingiva.
  render.denoise = 'oidn': the canvases are denoised with Intel Open Image Denoise (pyoidn, HDR,
  quality 'high'; render.denoise_clean_aux says which calls get the guides as clean) before the
  distortion resampling, guided by an `aov` pass (albedo, shading normal; render.aov_spp); the
  geometry maps are never denoised. render.denoise_split (default): diffuse = D(diffuse) and
  image = D(diffuse) + D(s+) + s-, s = image - diffuse, instead of D(image). On the 'sss' preset
  the two passes trace the same paths sample by sample (same seed and spp; the boundaries'
  sampling does not depend on `external_reflection`), so s is exactly the light of the paths with
  an external reflection: it is >= 0 everywhere (s- = 0), and image >= diffuse holds pixel by
  pixel after denoising too. Where a principled surface (an opaque gingiva) changes its lobe
  choices between the passes, s has a negative part, added back raw so that nothing is clipped.
  Denoising the sharp specular light apart from the noisy subsurface light keeps the denoiser
  from blurring the highlights. bench/sss_noise.py measures the noise,
  bias and timings of the transport options.
- highlight: on the distorted linear images, with Rec. 709 luminance Y smoothed within each surface
  (a Gaussian of sigma 1.5 px, normalised over the pixels of the same label, so surfaces do not
  bleed into each other; it suppresses the Monte Carlo noise of the two passes, whose difference
  would otherwise mark isolated pixels everywhere):
  ``highlight = (Y_img - Y_dif) / Y_img > render.highlight_threshold`` and
  ``Y_img > render.highlight_min_luminance * p95(Y_dif over the tooth mask)``.
  A share, not a peak: it also marks the grazing rim along the outline, where the Fresnel factor
  rises as the diffuse light falls, and misses much of the mirror highlight, where the diffuse light
  is brightest too (bench/highlight_map.py measures both).

Light sampling
--------------
Mitsuba's next-event estimation picks one emitter per light sample. Picked uniformly, half of the
samples would go to the ambient light, which gives a few % of the light: half of the samples of a
lit pixel would see no LED (a 0 or 2x coin flip per sample). The emitters' `sampling_weight`
draws light.ambient_sampling (default 0.02) of the samples from the ambient light and the rest
from the LED; the path tracer's BSDF samples still reach the ambient light (multiple importance
sampling), so the estimate stays unbiased for any share.

Parameter updates
-----------------
The scene (integrator, two emitters, one sensor, and mesh slots 'tooth', 'nb0', 'nb1', 'gingiva',
plus 'gingiva_base' for a translucent gingiva) is built once per worker. The renderer only
converts: every mesh (the dentin cores and the gingiva's slab included) comes from scene sampling
(`synth.scene.sample_scene`), and the sample's drawn parameters are validated back into their
models (`LightConfig`, `WetEnamel`, `Gingiva`). Each slot's material kind is one class with build,
update and specular-off (the diffuse pass): principled (`_PrincipledSlot`), the wet target's
per-vertex film (`_FilmSlot`), the 'sss' enamel with its dentin core (`_EnamelSlot`) and the
translucent gingiva (`_TranslucentGingivaSlot`). Each sample writes its meshes into the slots
through `mi.traverse` (vertex_positions, vertex_normals, faces and the 'vertex_color' attribute;
Mitsuba resizes a mesh whose buffers change size), its BSDF and medium parameters, sensor and LED
poses and light intensities, then calls `params.update()`: no scene reload, and the kernels traced
for the first sample are reused. An absent neighbour is a single degenerate triangle far behind
the camera. Every triangle is written with its largest angle first (`largest_angle_first`):
Mitsuba's float32 vertex-attribute interpolation returns NaN on needle triangles written tip
first, the source of non-finite pixels.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from synth.canvas import distortion_maps, mitsuba_sensor, pixel_rays, remap, undistorted_canvas
from synth.core.camera import Camera
from synth.materials import (
    SPECULAR_KEYS,
    gingiva_boundary_alpha,
    gingiva_boundary_dict,
    gingiva_medium_dict,
    gingiva_medium_params,
    principled_dict,
    principled_params,
    register_matched_boundary,
    register_tooth_boundary,
    sss_boundary_alpha,
    sss_boundary_dict,
    sss_medium_dict,
    sss_medium_params,
)
from synth.mitsuba_env import choose_variant
from synth.one_pass import diffuse_copy_dict, register_one_pass, render_one_pass, sync_diffuse_copy
from synth.scene import SampledScene
from synth.scene_config import Gingiva, LightConfig, SceneConfig, WetEnamel
from synth.sensor import apply_sensor, luminance

__all__ = ["Passes", "RenderWorker", "highlight_map", "largest_angle_first", "release_memory",
           "zero_nonfinite"]

_SLOTS = ("tooth", "nb0", "nb1", "gingiva")
_ENAMEL_SLOTS = ("tooth", "nb0", "nb1")  # 'sss': a medium inside, a dentin core '<slot>_core'
_GUM_SLOTS = ("gingiva", "gingiva_base")  # 'sss' translucent gingiva: surface, and walls + bottom


def release_memory() -> None:
    """Free the previous sample's memory before the next: a full `gc.collect()`, Dr.Jit's
    allocation cache, and glibc's free heap pages (`malloc_trim`).

    Why: trimesh meshes and the sampled scenes form reference cycles, which Python's cyclic
    collector frees only after enough *object* allocations, however large the arrays they hold, so
    RSS grows from sample to sample. Dr.Jit keeps freed buffers in a per-size cache, and meshes
    change size every sample. bench/render.py measures the memory per sample.
    """
    import ctypes
    import gc

    gc.collect()
    if "drjit" in sys.modules:
        sys.modules["drjit"].flush_malloc_cache()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


def largest_angle_first(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """`faces` with each triangle's indices rotated (orientation kept) so that its first vertex is
    the one at its largest angle (opposite its longest edge).

    Why: Mitsuba evaluates a vertex attribute (our 'vertex_color' and 'vertex_clearcoat'
    textures) with barycentrics it recomputes in float32 from the edges at the first vertex,
    dividing by their Gram determinant ``|e1|^2 |e2|^2 - (e1 . e2)^2``. For a needle triangle whose
    first vertex is at its sharp tip (angle below ~3e-4 rad) that difference cancels to 0 or
    below, the texture returns NaN (or a huge value), and so does every path through the
    triangle: the non-finite pixels `zero_nonfinite` counts. Marching cubes makes such needles
    (where the field is near zero at a grid node). From the largest angle (at least 60 degrees) the
    determinant is well conditioned; only a cap whose three vertices are collinear to float32
    precision stays degenerate.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int

    Returns
    -------
    (m, 3) int64
    """
    faces = np.asarray(faces, np.int64)
    p = np.asarray(vertices, np.float64)[faces]
    edge2 = np.stack([((p[:, (k + 1) % 3] - p[:, (k + 2) % 3]) ** 2).sum(1) for k in range(3)], axis=1)
    first = edge2.argmax(1)
    return np.take_along_axis(faces, (first[:, None] + np.arange(3)) % 3, axis=1)


_JIT_ALIGN = 64  # bytes; the alignment Dr.Jit's LLVM backend assumes of its own buffers


def _jit_input(values: np.ndarray, dtype: type = np.float32) -> np.ndarray:
    """A C-contiguous copy of `values` (any shape) as `dtype`, its data starting on a 64-byte boundary.

    Why: Dr.Jit's LLVM backend reads a NumPy array given to `mi.Float` in place and compiles the
    kernel that loads it for that pointer's alignment (``align 64`` if it is 64-byte aligned, else
    ``align 1``). NumPy only guarantees 16 bytes, so arrays built per sample would give a new kernel
    whenever the alignments of a kernel's inputs changed (up to 2^6 variants of each geometry
    kernel for the six ray arrays), each compiled or read from the disk cache and kept in memory
    for the life of the process, so RSS would grow per sample. Arrays from this helper always give
    the ``align 64`` kernel.
    """
    values = np.asarray(values, dtype)
    raw = np.empty(values.nbytes + _JIT_ALIGN, np.uint8)
    start = -raw.ctypes.data % _JIT_ALIGN
    out = raw[start:start + values.nbytes].view(dtype).reshape(values.shape)
    out[...] = values
    return out


def _rows_times(rows: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``rows @ M`` for (n, 3) float64 `rows` and a 3x3 `M`, column by column without BLAS.

    Why: OpenBLAS's threads compete with Dr.Jit's for the cores, which makes a (921600, 3) @ (3, 3)
    product between renders slow; and this result does not depend on BLAS's build or thread count.
    """
    return np.stack([rows[:, 0] * M[0, j] + rows[:, 1] * M[1, j] + rows[:, 2] * M[2, j]
                     for j in range(3)], axis=1)


def _smooth_within_labels(values: np.ndarray, labels: np.ndarray, sigma_px: float = 1.5, *,
                          skip: tuple[int, ...] = ()) -> np.ndarray:
    """Gaussian smoothing of `values` (H, W) or (H, W, C) that averages only over pixels of the
    same label; 0 on the labels in `skip`.

    Each label is blurred on its bounding box plus a margin beyond the kernel's reach (OpenCV's
    float kernel ends at 4 sigma), so pixels outside the box contribute zero exactly as on the full
    image, and the C maps and the label's indicator are blurred as one multi-channel image.
    """
    import cv2  # noqa: PLC0415

    values = np.asarray(values, np.float32)
    flat = values.ndim == 2
    stack = values[..., None] if flat else values
    C = stack.shape[2]
    out = np.zeros_like(stack)
    H, W = labels.shape
    margin = int(np.ceil(4 * sigma_px)) + 1
    for label in np.unique(labels):
        if label in skip:
            continue
        where = labels == label
        rows, cols = np.flatnonzero(where.any(1)), np.flatnonzero(where.any(0))
        y0, y1 = max(rows[0] - margin, 0), min(rows[-1] + margin + 1, H)
        x0, x1 = max(cols[0] - margin, 0), min(cols[-1] + margin + 1, W)
        inside = where[y0:y1, x0:x1]
        weight = inside.astype(np.float32)[..., None]
        block = np.concatenate([stack[y0:y1, x0:x1] * weight, weight], axis=2)
        blurred = cv2.GaussianBlur(block, (0, 0), sigma_px).reshape(inside.shape + (C + 1,))
        out[y0:y1, x0:x1][inside] = blurred[inside][:, :C] / np.maximum(blurred[inside][:, C:], 1e-6)
    return out[..., 0] if flat else out


def zero_nonfinite(*images: np.ndarray) -> int:
    """Set pixels that are NaN or inf in ANY of the (H, W, 3) images to 0 in all of them, in place.

    Returns
    -------
    int
        The number of such pixels.
    """
    if all(np.isfinite(image.sum(dtype=np.float64)) for image in images):
        return 0  # the usual case, one pass each (a sum of finite float32 cannot overflow float64)
    bad = np.zeros(images[0].shape[:2], bool)
    for image in images:
        bad |= ~np.isfinite(image).all(-1)
    for image in images:
        image[bad] = 0.0
    return int(bad.sum())


def highlight_map(image: np.ndarray, diffuse: np.ndarray, labels: np.ndarray, tooth: np.ndarray, *,
                  threshold: float, min_luminance: float, sigma_px: float = 1.5) -> np.ndarray:
    """Pixels where specular light is a meaningful share of the image (see the module docstring).

    Parameters
    ----------
    image, diffuse : (H, W, 3) float32
        Linear radiance with and without the specular lobes.
    labels : (H, W) int
        Surface labels; smoothing stays within each.
    tooth : (H, W) bool
        The target tooth, whose diffuse 95th percentile sets the luminance floor.
    threshold : float
        Minimum specular share (Y_img - Y_dif) / Y_img.
    min_luminance : float
        Minimum Y_img as a fraction of that 95th percentile.

    Returns
    -------
    (H, W) bool
    """
    # background pixels are never marked, and hold no light (hidden emitters): left unsmoothed (0)
    smooth = _smooth_within_labels(np.stack([luminance(image), luminance(diffuse)], axis=2), labels,
                                   sigma_px, skip=(0,))
    Yi, Yd = smooth[..., 0], smooth[..., 1]
    ref = float(np.percentile(Yd[tooth], 95)) if tooth.any() else float(Yd.max())
    share = (Yi - Yd) / np.maximum(Yi, 1e-12)
    return (share > threshold) & (Yi > min_luminance * ref) & (labels > 0)


@dataclass
class Passes:
    """Every map of one sample, in the distorted image geometry.

    Attributes
    ----------
    image, diffuse : (H, W, 3) uint8
        sRGB after the sensor model (noise on image only).
    highlight, mask : (H, W) uint8, 0/255
    labels : (H, W) uint16
        0 background, FDI number per tooth, 1 gingiva.
    depth : (H, W) float32
        Camera-frame z, mm; 0 where no surface.
    normals : (H, W, 3) float32
        Camera-frame unit normals; 0 where no surface.
    image_linear, diffuse_linear : (H, W, 3) float32
        Linear radiance of the two passes before the sensor model.
    exposure : float
    timings : dict[str, float]
        Seconds: 'mitsuba' (render and ray-cast calls), 'update' (parameter writes, including
        'update_accel': Mitsuba's `params.update()`, which rebuilds the BVH), 'post'
        (resampling, highlight map, sensor model), 'denoise', 'total'.
    nonfinite_pixels : int
        Canvas pixels of either pass whose Monte Carlo estimate was NaN or inf; they are set to 0
        before resampling, and the count is recorded. The known cause, needle triangles whose
        vertex-colour texture Mitsuba evaluates as NaN, is removed by `largest_angle_first`; the
        zeroing stays as a guard.
    """

    image: np.ndarray
    diffuse: np.ndarray
    highlight: np.ndarray
    mask: np.ndarray
    labels: np.ndarray
    depth: np.ndarray
    normals: np.ndarray
    image_linear: np.ndarray
    diffuse_linear: np.ndarray
    exposure: float
    timings: dict[str, float] = field(default_factory=dict)
    nonfinite_pixels: int = 0


def _placeholder() -> trimesh.Trimesh:
    return trimesh.Trimesh(np.array([[0, 0, -1e4], [1e-3, 0, -1e4], [0, 1e-3, -1e4]]),
                           np.array([[0, 1, 2]]), process=False)


def _write_mesh(mi, p, prefix: str, mesh: trimesh.Trimesh, colors: np.ndarray) -> None:
    """Write `mesh` (faces largest angle first) and its (n, 3) vertex colours into the parameters
    of `p` named `prefix` + vertex_positions, vertex_normals, faces, vertex_color."""
    p[prefix + "vertex_positions"] = mi.Float(np.asarray(mesh.vertices, np.float32).ravel())
    p[prefix + "vertex_normals"] = mi.Float(np.asarray(mesh.vertex_normals, np.float32).ravel())
    faces = largest_angle_first(mesh.vertices, mesh.faces)
    p[prefix + "faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
    p[prefix + "vertex_color"] = mi.Float(np.asarray(colors, np.float32).ravel())


def _mesh(mi, name: str, mesh: trimesh.Trimesh, colors: np.ndarray, bsdf: dict[str, Any], *,
          film: bool = False, **media):
    """A Mitsuba mesh `name` holding `mesh`, its 'vertex_color' attribute (and with `film` a
    'vertex_clearcoat' one, 0 until written) and the BSDF `bsdf` describes; `media`: loaded media
    by property ('interior', 'exterior')."""
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    for key, medium in media.items():
        props[key] = medium
    m = mi.Mesh(name, len(mesh.vertices), len(mesh.faces), props, has_vertex_normals=True)
    m.add_attribute("vertex_color", 3, np.zeros(3 * len(mesh.vertices), np.float32))
    if film:
        m.add_attribute("vertex_clearcoat", 1, np.zeros(len(mesh.vertices), np.float32))
    p = mi.traverse(m)
    _write_mesh(mi, p, "", mesh, colors)
    p.update()
    return m


def _write_medium(mi, p, slot: str, medium: dict[str, Any]) -> None:
    """The homogeneous medium inside `slot` (`synth.materials` params: sigma_t, albedo)."""
    p[f"{slot}.interior_medium.sigma_t.value.value"] = mi.Color3f(*medium["sigma_t_rgb"])
    p[f"{slot}.interior_medium.scale"] = medium["scale"]
    p[f"{slot}.interior_medium.albedo.value.value"] = mi.Color3f(*medium["albedo"])


@dataclass
class _Content:
    """What one sample puts into a mesh slot.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        World frame, mm; a single triangle far behind the camera where the sample has nothing.
    colors : (n, 3) float32
        Linear vertex albedo.
    material : WetEnamel or Gingiva
        The resolved material.
    label : int
        The geometry pass's label of the slot's hits: FDI number, 1 gingiva, 0 none.
    core : (trimesh.Trimesh, (k, 3) float32) or None
        'sss' enamel: the dentin core inside it and its vertex albedo (`synth.scene.dentin_core`).
    liquid : (n,) float or None
        The wet target: liquid fraction per vertex (`synth.wet`); None: dry.
    """

    mesh: trimesh.Trimesh
    colors: np.ndarray
    material: WetEnamel | Gingiva
    label: int
    core: tuple[trimesh.Trimesh, np.ndarray] | None = None
    liquid: np.ndarray | None = None


def _absent(material: WetEnamel | Gingiva) -> _Content:
    """The content of a slot the sample leaves empty (no neighbour, no gingiva)."""
    mesh = _placeholder()
    return _Content(mesh, np.ones((3, 3), np.float32), material, 0, core=(mesh, np.ones((3, 3), np.float32)))


class _PrincipledSlot:
    """A principled surface over the vertex colours (`synth.materials.principled_dict`): the
    `fast` preset's teeth and gingiva, and an opaque gingiva in `sss`. Diffuse pass: its specular
    and clearcoat weights at 0 (`synth.materials.SPECULAR_KEYS`)."""

    film = False  # a 'vertex_clearcoat' attribute
    specular_keys = SPECULAR_KEYS

    def __init__(self, mi, name: str):
        self.mi, self.name = mi, name

    def _bsdf(self, material: WetEnamel | Gingiva) -> dict[str, Any]:
        return principled_dict(material)

    def build(self, content: _Content) -> dict[str, Any]:
        """This slot's entries of the scene description: Mitsuba meshes by shape id."""
        return {self.name: _mesh(self.mi, self.name, content.mesh, content.colors,
                                 self._bsdf(content.material), film=self.film)}

    def bind(self, scene) -> None:
        """Keep what `update` needs of the loaded `scene`."""

    def update(self, p, content: _Content) -> None:
        """Write the sample's mesh and material into `p`, the scene's parameters."""
        _write_mesh(self.mi, p, f"{self.name}.", content.mesh, content.colors)
        self._write_weights(p, content.material)

    def _write_weights(self, p, material: WetEnamel | Gingiva, *, skip: tuple[str, ...] = ()) -> None:
        for key, value in principled_params(material).items():
            if key in skip:
                continue
            p[f"{self.name}.bsdf.{key}" if key == "specular" else f"{self.name}.bsdf.{key}.value"] = value

    def specular_off(self, p) -> dict[str, float]:
        """Set what the diffuse pass drops to 0 in `p`; returns the values to restore after it."""
        saved = {}
        for key in self.specular_keys:
            name = f"{self.name}.bsdf.{key}"
            saved[name] = float(p[name][0]) if hasattr(p[name], "__getitem__") else float(p[name])
            p[name] = 0.0
        return saved


class _FilmSlot(_PrincipledSlot):
    """The wet target of `fast` (`synth.wet`): principled, with its film (clearcoat) weight per
    vertex through a `mesh_attribute` texture, the material's weight for ``saliva_coverage +
    (1 - saliva_coverage) * liquid`` (full coverage on drops and pools). Diffuse pass: that
    texture's scale at 0."""

    film = True
    specular_keys = tuple("clearcoat.scale" if key == "clearcoat.value" else key for key in SPECULAR_KEYS)

    def _bsdf(self, material: WetEnamel | Gingiva) -> dict[str, Any]:
        bsdf = principled_dict(material)
        bsdf["clearcoat"] = {"type": "mesh_attribute", "name": "vertex_clearcoat"}
        return bsdf

    def update(self, p, content: _Content) -> None:
        _write_mesh(self.mi, p, f"{self.name}.", content.mesh, content.colors)
        m = content.material
        liquid = content.liquid if content.liquid is not None else np.zeros(len(content.mesh.vertices))
        coverage = m.saliva_coverage + (1 - m.saliva_coverage) * liquid
        weight = principled_params(m.model_copy(update={"saliva_coverage": 1.0}))["clearcoat"]
        weights = np.minimum(coverage * weight, 1.0).astype(np.float32)
        p[f"{self.name}.vertex_clearcoat"] = self.mi.Float(weights)
        self._write_weights(p, m, skip=("clearcoat",))  # per vertex, above


class _BoundarySlot:
    """A boundary BSDF (`synth.materials`: an `external_reflection` parameter, a GGX `inner` lobe)
    around a homogeneous medium. Diffuse pass: external reflection at 0."""

    def __init__(self, mi, name: str):
        self.mi, self.name = mi, name
        self._inner = None

    def bind(self, scene) -> None:
        for shape in scene.shapes():
            if shape.id() == self.name:
                self._inner = self.mi.traverse(shape.bsdf().inner)

    def _write_alpha(self, alpha: float) -> None:
        self._inner["alpha.value"] = alpha
        self._inner.update()

    def specular_off(self, p) -> dict[str, float]:
        name = f"{self.name}.bsdf.external_reflection"
        p[name] = 0.0
        return {name: 1.0}


class _EnamelSlot(_BoundarySlot):
    """'sss' enamel: the boundary render.sss_boundary names (`synth.materials.sss_boundary_dict`)
    around the enamel's medium, and a diffuse dentin core inside it, shape '<slot>_core'."""

    def __init__(self, mi, name: str, *, boundary: str, similarity: bool):
        super().__init__(mi, name)
        self.boundary, self.similarity = boundary, similarity

    def _core(self, content: _Content) -> tuple[trimesh.Trimesh, np.ndarray]:
        if content.core is None:
            raise ValueError(f"mesh slot {self.name!r} has no dentin core: preset 'sss' renders samples "
                             "of synth.scene.sample_scene, which makes one for every enamel surface")
        return content.core

    def build(self, content: _Content) -> dict[str, Any]:
        mi, m = self.mi, content.material
        core, core_colors = self._core(content)
        medium = mi.load_dict(sss_medium_dict(m, similarity=self.similarity))
        shapes = {self.name: _mesh(mi, self.name, content.mesh, content.colors,
                                   sss_boundary_dict(m, boundary=self.boundary), interior=medium)}
        shapes[self.name + "_core"] = _mesh(
            mi, self.name + "_core", core, core_colors,
            {"type": "diffuse", "reflectance": {"type": "mesh_attribute", "name": "vertex_color"}},
            exterior=medium)
        return shapes

    def update(self, p, content: _Content) -> None:
        mi, m = self.mi, content.material
        _write_mesh(mi, p, f"{self.name}.", content.mesh, content.colors)
        _write_mesh(mi, p, f"{self.name}_core.", *self._core(content))
        medium = sss_medium_params(m, similarity=self.similarity)
        _write_medium(mi, p, self.name, medium)
        p[f"{self.name}.interior_medium.phase_function.g"] = medium["g"]
        self._write_alpha(sss_boundary_alpha(m))


class _TranslucentGingivaSlot(_BoundarySlot):
    """'sss' translucent gingiva, the open surface 'gingiva' and the walls and bottom
    'gingiva_base' that close it: a `matched_boundary` (`synth.materials.gingiva_boundary_dict`)
    around the tissue's medium. One medium per slot (same coefficients): a path's medium is the
    interior of the last boundary it entered, and no path crosses from one slot's inside to the
    other's."""

    def build(self, content: _Content) -> dict[str, Any]:
        mi, m = self.mi, content.material
        bsdf = gingiva_boundary_dict(m)
        medium = mi.load_dict(gingiva_medium_dict(m))
        return {self.name: _mesh(mi, self.name, content.mesh, content.colors, bsdf, interior=medium)}

    def update(self, p, content: _Content) -> None:
        _write_mesh(self.mi, p, f"{self.name}.", content.mesh, content.colors)
        _write_medium(self.mi, p, self.name, gingiva_medium_params(content.material))
        self._write_alpha(gingiva_boundary_alpha(content.material))


def _light(sample: SampledScene) -> LightConfig:
    """The sample's light, its drawn values validated into `LightConfig`."""
    return LightConfig.model_validate(sample.params["light"])


def _led_to_world(camera: Camera, light: LightConfig) -> np.ndarray:
    """(4, 4) world pose of the LED: `light.offset_mm` in the camera frame (OpenCV axes, +z
    forward); an area LED's unit disk scaled to `light.radius_mm`."""
    T = np.eye(4)
    T[:3, 3] = light.offset_mm
    M = np.linalg.inv(camera.T_cam_world) @ T
    if light.kind == "area":
        M = M @ np.diag([light.radius_mm, light.radius_mm, 1.0, 1.0])
    return M


class RenderWorker:
    """Renders samples of one scene, keeping one Mitsuba scene loaded.

    Parameters
    ----------
    config : SceneConfig
    spp : int, optional
        Overrides render.spp (and diffuse_spp when that is unset).
    variant : str
        Preferred Mitsuba variant (`synth.mitsuba_env.choose_variant`).
    threads : int or None
        Dr.Jit worker threads (None: all cores).
    one_pass : bool or None
        Render image and diffuse in one path-traced pass (`synth.one_pass`: each path traced once,
        two unbiased estimates) instead of two; 'fast' preset only, diffuse_spp = spp. None: the
        scene's `render.one_pass`, and when that is unset, on wherever it applies (the 'fast'
        preset with diffuse_spp = spp). bench/one_pass.py measures it against the two passes.

    Raises
    ------
    ValueError
        If `one_pass` is set with a preset other than 'fast' or a diffuse_spp other than spp.
    """

    def __init__(self, config: SceneConfig, *, spp: int | None = None, variant: str = "llvm_ad_rgb",
                 threads: int | None = None, one_pass: bool | None = None):
        self.variant = choose_variant(variant)
        import drjit as dr
        import mitsuba as mi

        self._mi, self._dr = mi, dr
        if threads:
            dr.set_thread_count(int(threads))
        self.config = config
        self.spp = int(spp or config.render.spp)
        self.diffuse_spp = int(config.render.diffuse_spp or self.spp) if spp is None else int(spp)
        self._scene = None
        self._camera_key = None
        if one_pass is None:
            one_pass = config.render.one_pass
        if one_pass is None:
            one_pass = config.preset == "fast" and self.diffuse_spp == self.spp
        self.one_pass = bool(one_pass)
        if self.one_pass and (config.preset != "fast" or self.diffuse_spp != self.spp):
            raise ValueError(f"one_pass renders preset 'fast' with diffuse_spp = spp, got preset "
                             f"{config.preset!r}, spp {self.spp}, diffuse_spp {self.diffuse_spp}: render "
                             "two passes (one_pass=False), or give spp= to set both")
        # 'sss' translucent gingiva: a medium inside the procedural surface closed by a
        # 'gingiva_base' slot (walls and bottom), labelled gingiva in the geometry pass
        gum = config.materials[config.gingiva.material]
        gum_medium = (config.preset == "sss" and config.gingiva.enabled
                      and bool(getattr(gum, "translucent", False)))
        self._slots = _SLOTS + (("gingiva_base",) if gum_medium else ())
        self._kinds = {slot: self._slot_kind(slot, gum_medium) for slot in self._slots}

    def _slot_kind(self, slot: str, gum_medium: bool):
        """The material slot class that renders `slot`."""
        mi, c = self._mi, self.config
        if gum_medium and slot in _GUM_SLOTS:
            return _TranslucentGingivaSlot(mi, slot)
        if c.preset == "sss" and slot in _ENAMEL_SLOTS:
            return _EnamelSlot(mi, slot, boundary=c.render.sss_boundary, similarity=c.render.sss_similarity)
        # wet target (synth.wet): only where wetness can be on, so dry scenes keep the uniform weight
        if slot == "tooth" and c.preset == "fast" and c.wetness.can_wet():
            return _FilmSlot(mi, slot)
        return _PrincipledSlot(mi, slot)

    # -- scene construction ----------------------------------------------------------------------
    def _material(self, sample: SampledScene, name: str) -> WetEnamel | Gingiva:
        """Material `name` of `sample`, its drawn values validated into the scene's model of it."""
        return type(self.config.materials[name]).model_validate(sample.params["materials"][name])

    def _slot_content(self, sample: SampledScene) -> dict[str, _Content]:
        """slot -> what `sample` puts there."""
        c = self.config
        enamel, nb_material, gum = (self._material(sample, name) for name in
                                    (c.tooth.material, c.neighbours.material, c.gingiva.material))
        mesh, colors = sample.rendered_tooth()
        content = {"tooth": _Content(mesh, colors, enamel, sample.fdi, sample.dentin_cores.get(sample.fdi),
                                     sample.surface.liquid if sample.surface is not None else None)}
        nb_items = list(sample.neighbours.items())
        for k, slot in enumerate(("nb0", "nb1")):
            if k < len(nb_items):
                fdi, nb = nb_items[k]
                content[slot] = _Content(nb, sample.neighbour_colors[fdi], nb_material, fdi,
                                         sample.dentin_cores.get(fdi))
            else:
                content[slot] = _absent(nb_material)
        g = sample.gingiva
        content["gingiva"] = _absent(gum) if g is None else _Content(
            g, np.tile(np.float32(gum.color), (len(g.vertices), 1)), gum, 1)
        if "gingiva_base" in self._kinds:
            if g is None:
                base = _placeholder()
            elif sample.gingiva_base is None:
                raise ValueError("a translucent gingiva needs the sample's gingiva_base (the walls and "
                                 "bottom that close it), which synth.scene.sample_scene makes")
            else:
                base = sample.gingiva_base
            # the slab's walls are seen where the ridge ends: they are gingiva
            content["gingiva_base"] = _Content(base, np.tile(np.float32(gum.color), (len(base.vertices), 1)),
                                               gum, content["gingiva"].label)
        return content

    def _build(self, sample: SampledScene) -> None:
        mi = self._mi
        cam = sample.camera
        self._canvas = undistorted_canvas(cam)
        self._maps = distortion_maps(cam, self._canvas)
        xy = pixel_rays(cam)
        d = np.c_[xy, np.ones(len(xy))]
        self._dirs_cam = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float64)
        self._camera_key = (cam.width, cam.height, cam.K.tobytes(), cam.dist.tobytes())
        sensor = mitsuba_sensor(self._canvas, cam.T_cam_world)
        light = _light(sample)
        share = float(self.config.light.ambient_sampling)  # of the emitter samples (module docstring)
        content = self._slot_content(sample)
        desc: dict[str, Any] = {
            "type": "scene",
            "integrator": self._integrator_dict(),
            "sensor": {"type": "perspective", "fov": sensor["fov"], "fov_axis": "x",
                       "principal_point_offset_x": sensor["principal_point_offset_x"],
                       "principal_point_offset_y": sensor["principal_point_offset_y"],
                       "to_world": mi.ScalarTransform4f(sensor["to_world"]),
                       "near_clip": 0.5, "far_clip": 1000.0,
                       "film": {"type": "hdrfilm", "width": self._canvas.width,
                                "height": self._canvas.height, "rfilter": {"type": "box"},
                                "pixel_format": "rgb"},
                       "sampler": {"type": "independent", "sample_count": self.spp}},
            "ambient": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0},
                        "sampling_weight": share},
        }
        led_to_world = mi.ScalarTransform4f(_led_to_world(cam, light))
        if light.kind == "spot":
            desc["led"] = {"type": "spot", "to_world": led_to_world,
                           "intensity": {"type": "rgb", "value": 1.0},
                           "cutoff_angle": float(light.cutoff_deg),
                           "beam_width": float(light.beam_width_deg), "sampling_weight": 1 - share}
        else:
            desc["led"] = {"type": "disk", "to_world": led_to_world,
                           "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0},
                                       "sampling_weight": 1 - share}}
        self._light_kind = light.kind
        if self.config.preset == "sss":
            register_tooth_boundary(mi, self._dr)
            register_matched_boundary(mi, self._dr)
        for slot in self._slots:
            desc.update(self._kinds[slot].build(content[slot]))
        self._scene = mi.load_dict(desc)
        for slot in self._slots:
            self._kinds[slot].bind(self._scene)
        self._params = mi.traverse(self._scene)
        self._shape_ids = {}
        dr = self._dr
        for shape in self._scene.shapes():
            sid = int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))[0])
            self._shape_ids[shape.id()] = sid
        if self.one_pass:
            self._build_one_pass(content)

    def _build_one_pass(self, content: dict[str, _Content]) -> None:
        """The `one_pass` integrator and a diffuse-only copy of each slot's principled BSDF."""
        mi, r = self._mi, self.config.render
        register_one_pass(mi, self._dr)
        self._one_pass = mi.load_dict({"type": "one_pass", "max_depth": r.max_depth, "hide_emitters": True})
        self._copies = {slot: mi.load_dict(diffuse_copy_dict(self._kinds[slot]._bsdf(content[slot].material)))
                        for slot in self._slots}
        shapes = {shape.id(): shape for shape in self._scene.shapes()}
        self._one_pass.set_diffuse([(shapes[slot], bsdf) for slot, bsdf in self._copies.items()])

    def _integrator_dict(self) -> dict[str, Any]:
        r = self.config.render
        if self.config.preset == "sss":
            return {"type": "volpath", "max_depth": r.max_depth, "rr_depth": r.rr_depth,
                    "hide_emitters": True}
        return {"type": "path", "max_depth": r.max_depth, "hide_emitters": True}

    # -- per-sample updates ----------------------------------------------------------------------
    def _update(self, sample: SampledScene) -> None:
        mi, p = self._mi, self._params
        light = _light(sample)
        if light.kind != self._light_kind:
            raise ValueError("light.kind changed between samples; it must be a constant")
        content = self._slot_content(sample)
        for slot in self._slots:
            self._kinds[slot].update(p, content[slot])
        sensor = mitsuba_sensor(self._canvas, sample.camera.T_cam_world)
        p["sensor.to_world"] = mi.ScalarTransform4f(sensor["to_world"])
        p["led.to_world"] = mi.ScalarTransform4f(_led_to_world(sample.camera, light))
        p["ambient.radiance.value"] = mi.Color3f(float(light.ambient))
        if self._light_kind == "spot":
            p["led.intensity.value"] = mi.Color3f(float(light.intensity))
        else:
            # same radiant intensity on axis as a spot of `intensity`: I = L * pi r^2
            r = float(light.radius_mm)
            p["led.emitter.radiance.value"] = mi.Color3f(float(light.intensity) / (np.pi * r * r))
        ta = time.perf_counter()
        p.update()  # Mitsuba rebuilds the scene's BVH here (Embree, spatial splits)
        self._accel_s = time.perf_counter() - ta
        self._labels_of = {self._shape_ids[slot]: content[slot].label for slot in self._slots}

    def _render(self, spp: int, seed: int) -> np.ndarray:
        img = self._mi.render(self._scene, spp=spp, seed=seed)
        return np.array(img, dtype=np.float32)[..., :3]

    def _denoise(self, image: np.ndarray, diffuse: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """OIDN (HDR, 'high' quality) guided by albedo and normal AOVs rendered at render.aov_spp
        (the enamel's albedo guide is its vertex tone, see `synth.materials.register_tooth_boundary`):
        (image, diffuse).

        diffuse = D(diffuse). With render.denoise_split, image = D(diffuse) + D(s+) + s-, where
        s = image - diffuse and s+, s- its positive and negative parts; else image = D(image)."""
        try:
            import pyoidn
        except ImportError as error:
            raise ImportError("render.denoise = 'oidn' needs the pyoidn package (Intel Open Image "
                              "Denoise), the sss extra: pip install 'toothbench[sss]'") from error
        mi, r = self._mi, self.config.render
        if getattr(self, "_aov", None) is None:
            self._aov = mi.load_dict({"type": "aov", "aovs": "albedo:albedo,nn:sh_normal"})
        aov = np.array(mi.render(self._scene, integrator=self._aov, spp=r.aov_spp, seed=seed),
                       dtype=np.float32)
        albedo = np.ascontiguousarray(np.clip(aov[..., 0:3], 0, 1))
        normal = np.ascontiguousarray(np.clip(aov[..., 3:6], -1, 1))

        def D(x: np.ndarray, clean: bool) -> np.ndarray:
            return pyoidn.denoise(np.ascontiguousarray(np.maximum(x, 0), dtype=np.float32), albedo,
                                  normal, hdr=True, quality="high", clean_aux=clean)

        everywhere = r.denoise_clean_aux == "all"
        diffuse_d = D(diffuse, everywhere)
        if not (r.denoise_split and self.diffuse_spp == self.spp):
            return D(image, everywhere), diffuse_d
        s = image - diffuse
        specular = D(s, r.denoise_clean_aux != "none")
        return diffuse_d + np.maximum(specular, 0) + np.minimum(s, 0), diffuse_d

    def _geometry(self, cam: Camera) -> tuple[np.ndarray, ...]:
        mi, dr = self._mi, self._dr
        R = cam.T_cam_world[:3, :3]
        dirs_world = _rows_times(self._dirs_cam, R)  # R^T d, row-wise
        o = cam.position
        n = len(dirs_world)
        # aligned copies: otherwise the kernels below depend on NumPy's alignment (`_jit_input`)
        ray = mi.Ray3f(mi.Point3f(*(_jit_input(np.full(n, o[i])) for i in range(3))),
                       mi.Vector3f(*(_jit_input(dirs_world[:, i]) for i in range(3))))
        si = self._scene.ray_intersect(ray)
        hit, shape, sh_n = si.is_valid(), dr.reinterpret_array(mi.UInt32, si.shape), si.sh_frame.n
        # one kernel for all outputs: converting each lazy output alone would re-trace every ray
        # per output (six kernels)
        dr.eval(hit, si.t, shape, sh_n)
        valid = np.array(hit, dtype=bool)
        t = np.array(si.t, dtype=np.float64)
        ids = np.array(shape, dtype=np.int64)
        normal = np.stack([np.array(c, dtype=np.float64) for c in sh_n], axis=1)
        H, W = cam.height, cam.width
        depth = np.where(valid, t * self._dirs_cam[:, 2], 0.0).astype(np.float32).reshape(H, W)
        n_cam = _rows_times(normal, R.T)
        n_cam /= np.maximum(np.sqrt(np.einsum("ij,ij->i", n_cam, n_cam)), 1e-12)[:, None]
        normals = np.where(valid[:, None], n_cam, 0.0).astype(np.float32).reshape(H, W, 3)
        labels = np.zeros(n, np.uint16)
        for sid, label in self._labels_of.items():
            labels[valid & (ids == sid)] = label
        return depth, normals, labels.reshape(H, W), valid.reshape(H, W)

    def render(self, sample: SampledScene, *, after_mitsuba: Callable[[], Any] | None = None) -> Passes:
        """All passes of one sample.

        Parameters
        ----------
        sample : SampledScene
            From `synth.scene.sample_scene` with geometry.
        after_mitsuba : callable, optional
            Called once the Mitsuba calls of this sample are done, before the post-processing
            (`synth.generation` starts sampling the next scene there).

        Returns
        -------
        Passes
        """
        t0 = time.perf_counter()
        cam = sample.camera
        key = (cam.width, cam.height, cam.K.tobytes(), cam.dist.tobytes())
        if self._scene is None or key != self._camera_key:
            self._build(sample)
        self._update(sample)
        t1 = time.perf_counter()
        seed = int(sample.params["seeds"]["render"]) % (2 ** 32)
        if self.one_pass:
            for slot, bsdf in self._copies.items():
                sync_diffuse_copy(self._params, f"{slot}.bsdf.", self._mi.traverse(bsdf))
            image_c, diffuse_c = render_one_pass(self._mi, self._scene, self._one_pass, spp=self.spp,
                                                 seed=seed)
        else:
            image_c = self._render(self.spp, seed)
            p = self._params
            saved = {}
            for slot in self._slots:
                saved.update(self._kinds[slot].specular_off(p))
            p.update()
            diffuse_c = self._render(self.diffuse_spp, seed)
            for name, value in saved.items():
                p[name] = value
            p.update()
        depth, normals, labels, valid = self._geometry(cam)
        t_mitsuba = time.perf_counter() - t1
        if after_mitsuba is not None:
            after_mitsuba()
        t2 = time.perf_counter()
        nonfinite = zero_nonfinite(image_c, diffuse_c)  # before the denoiser, which would spread them
        t_denoise = 0.0
        if self.config.render.denoise == "oidn":
            td = time.perf_counter()
            image_c, diffuse_c = self._denoise(image_c, diffuse_c, seed)
            t_denoise = time.perf_counter() - td
        image = remap(image_c, self._maps)
        diffuse = remap(diffuse_c, self._maps)
        tooth = labels == sample.fdi
        highlight = highlight_map(image, diffuse, labels, tooth,
                                  threshold=self.config.render.highlight_threshold,
                                  min_luminance=self.config.render.highlight_min_luminance)
        out = apply_sensor(image, diffuse, ray_cos=self._dirs_cam[:, 2].reshape(labels.shape),
                           mask=tooth, surface=valid, params=sample.params["sensor"],
                           rng=np.random.default_rng(sample.params["seeds"]["sensor"]))
        # Dr.Jit keeps freed buffers in a per-size cache; meshes change size every sample, so the
        # cache would grow without bound. Release it.
        self._dr.flush_malloc_cache()
        t3 = time.perf_counter()
        return Passes(image=out.image, diffuse=out.diffuse,
                      highlight=(highlight * 255).astype(np.uint8), mask=(tooth * 255).astype(np.uint8),
                      labels=labels, depth=depth, normals=normals, image_linear=image,
                      diffuse_linear=diffuse, exposure=out.exposure,
                      timings={"update": t1 - t0, "update_accel": self._accel_s,
                               "mitsuba": t_mitsuba, "denoise": t_denoise,
                               "post": t3 - t2 - t_denoise, "total": t3 - t0},
                      nonfinite_pixels=nonfinite)
