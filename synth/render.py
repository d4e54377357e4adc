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
  medium inside and a diffuse dentin core ('<slot>_core', the surface moved inwards by
  enamel_thickness_mm); the diffuse pass sets the boundaries' `external_reflection` to 0 (and
  the gingiva's principled lobes to 0). A translucent gingiva (materials.<gingiva>.translucent,
  procedural kind) gets a `matched_boundary` and a homogeneous medium inside, and a second slot
  'gingiva_base' (`synth.scene.gingiva_base`: walls and a bottom that close the open height field
  into a slab) with the same boundary and medium; the diffuse pass sets both boundaries'
  `external_reflection` to 0. Where the ridge ends in view, the camera sees the slab's walls
  (under 1% of the default sss view's pixels): the geometry pass labels them gingiva, with their
  depth and normals, so every map describes the surface the image shows; elsewhere the maps are
  those of an opaque gingiva.
  render.denoise = 'oidn': the canvases are denoised with Intel Open Image Denoise (pyoidn, HDR,
  quality 'high'; render.denoise_clean_aux says which calls get the guides as clean) before the distortion
  resampling, guided by an `aov` pass (albedo, shading normal; render.aov_spp); the geometry maps
  are never denoised. render.denoise_split (default): diffuse = D(diffuse) and image =
  D(diffuse) + D(s+) + s-, s = image - diffuse, instead of D(image). On the 'sss' preset the two
  passes trace the same paths sample by sample (same seed and spp; the boundaries' sampling does
  not depend on `external_reflection`), so s is exactly the light of the paths with an external
  reflection: it is >= 0 everywhere (s- = 0; measured: min 0.0 over a 1280x720 canvas), and image
  >= diffuse holds pixel by pixel after denoising too. Where a principled surface (an opaque
  gingiva) changes its lobe choices between the passes, s has a negative part, added back raw so
  that nothing is clipped. Denoising the sharp specular light apart from the noisy subsurface
  light keeps the denoiser from blurring the highlights (which held half of the denoised image's
  structural error). Measured noise, bias and timings of the transport options:
  bench/sss_noise.py (findings in `synth.materials`).
- highlight: on the distorted linear images, with Rec. 709 luminance Y smoothed within each surface
  (a Gaussian of sigma 1.5 px, normalised over the pixels of the same label, so surfaces do not
  bleed into each other; it suppresses the Monte Carlo noise of the two passes, whose difference
  would otherwise mark isolated pixels everywhere):
  ``highlight = (Y_img - Y_dif) / Y_img > render.highlight_threshold`` and
  ``Y_img > render.highlight_min_luminance * p95(Y_dif over the tooth mask)``.

Light sampling
--------------
Mitsuba's next-event estimation picks one emitter per light sample. Picked uniformly, half of the
samples went to the ambient light, which gives a few % of the light: half of the samples of a lit
pixel saw no LED (a 0 or 2x coin flip per sample), the largest part of the `fast` preset's noise.
The emitters' `sampling_weight` now draws light.ambient_sampling (default 0.02) of the samples
from the ambient light and the rest from the LED; the path tracer's BSDF samples still reach the
ambient light (multiple importance sampling), so the estimate stays unbiased for any share.
Default scene, 640x360, 32 spp, seed-to-seed relative noise of the canvas: 0.210 (uniform) ->
0.105 (share 0.1) -> 0.093 (0.05) -> 0.086 (0.02) -> 0.084 (0.01), the mean unchanged to 0.2 %.
The `sss` preset's raw noise, dominated by its heavy-tailed volumetric paths, fell by 8 % (4 spp).

Parameter updates
-----------------
The scene (integrator, two emitters, one sensor, and mesh slots 'tooth', 'nb0', 'nb1', 'gingiva', plus
'gingiva_base' for a translucent gingiva) is built once per worker. Each sample writes its meshes into the slots through `mi.traverse`
(vertex_positions, vertex_normals, faces and the 'vertex_color' attribute; Mitsuba resizes a mesh
whose buffers change size), its BSDF weights, sensor and LED poses and light intensities, then calls
`params.update()`: no scene reload, and the kernels traced for the first sample are reused. An absent
neighbour is a single degenerate triangle far behind the camera. Every triangle is written with its
largest angle first (`largest_angle_first`): Mitsuba's float32 vertex-attribute interpolation
returned NaN on needle triangles written tip first, the source of the non-finite pixels.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from synth.canvas import distortion_maps, mitsuba_sensor, remap, undistorted_canvas
from synth.core.camera import Camera
from synth.materials import (SPECULAR_KEYS, gingiva_boundary_alpha, gingiva_boundary_dict,
                             gingiva_medium_dict, gingiva_medium_params, principled_dict, principled_params,
                             register_matched_boundary, sss_boundary_alpha, sss_boundary_dict,
                             sss_medium_dict, sss_medium_params)
from synth.mitsuba_env import choose_variant
from synth.scene import SampledScene, SceneConfig, gingiva_base
from synth.sensor import apply_sensor, luminance

__all__ = ["Passes", "RenderWorker", "highlight_map", "largest_angle_first", "release_memory", "zero_nonfinite"]

_SLOTS = ("tooth", "nb0", "nb1", "gingiva")
_ENAMEL_SLOTS = ("tooth", "nb0", "nb1")  # 'sss': a medium inside, a dentin core '<slot>_core'
_GUM_SLOTS = ("gingiva", "gingiva_base")  # 'sss' translucent gingiva: surface, and walls + bottom


def _register_boundary(mi, dr) -> None:
    """Register the `tooth_boundary` BSDF (once per process).

    It wraps a BSDF (the enamel's rough dielectric) and multiplies the weight of every *external*
    reflection (incident and outgoing directions both on the outside, cos_theta(wi) > 0 and
    cos_theta(wo) > 0 in the shading frame) by its parameter `external_reflection` (1: unchanged,
    0: the diffuse pass). Sampling and pdfs are the inner BSDF's, so the random decisions of a
    path are identical in both passes. `eval_diffuse_reflectance` returns its `albedo` texture (the
    denoiser's albedo guide; a dielectric has no diffuse albedo of its own).
    """
    if "tooth_boundary" in _REGISTERED:
        return

    class ToothBoundary(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.inner = props["inner"]
            self.albedo = props["albedo"]
            self.external_reflection = mi.Float(props.get("external_reflection", 1.0))
            self.m_components = [self.inner.flags(i) for i in range(self.inner.component_count())]
            self.m_flags = self.inner.flags()

        def _factor(self, si, wo):
            outside = mi.Frame3f.cos_theta(si.wi) > 0
            reflected = mi.Frame3f.cos_theta(si.wi) * mi.Frame3f.cos_theta(wo) > 0
            return dr.select(outside & reflected, self.external_reflection, 1.0)

        def sample(self, ctx, si, sample1, sample2, active=True):
            bs, weight = self.inner.sample(ctx, si, sample1, sample2, active)
            return bs, weight * self._factor(si, bs.wo)

        def eval(self, ctx, si, wo, active=True):
            return self.inner.eval(ctx, si, wo, active) * self._factor(si, wo)

        def pdf(self, ctx, si, wo, active=True):
            return self.inner.pdf(ctx, si, wo, active)

        def eval_pdf(self, ctx, si, wo, active=True):
            value, pdf = self.inner.eval_pdf(ctx, si, wo, active)
            return value * self._factor(si, wo), pdf

        def eval_diffuse_reflectance(self, si, active=True):
            return self.albedo.eval(si, active)

        def traverse(self, callback):
            callback.put("external_reflection", self.external_reflection,
                         mi.ParamFlags.NonDifferentiable)

        def parameters_changed(self, keys):
            pass

        def to_string(self):
            return f"ToothBoundary[inner={self.inner}]"

    mi.register_bsdf("tooth_boundary", lambda props: ToothBoundary(props))
    _REGISTERED.add("tooth_boundary")


_REGISTERED: set[str] = set()


def release_memory() -> None:
    """Free the previous sample's memory before the next: a full `gc.collect()`, Dr.Jit's
    allocation cache, and glibc's free heap pages (`malloc_trim`).

    Why: trimesh meshes and the sampled scenes form reference cycles, which Python's cyclic
    collector frees only after enough *object* allocations, however large the arrays they hold;
    sampling alone grew RSS from 242 to 687 MiB over 10 default-scene samples. Dr.Jit keeps freed
    buffers in a per-size cache, and meshes change size every sample. Measured with
    bench/render.py (see its docstring).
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
    triangle: the non-finite pixels `zero_nonfinite` counted. Marching cubes makes a few dozen
    such needles per procedural crown (where the field is near zero at a grid node); the scanned
    crown checked (sjtu patient0, 26) had none. From the largest angle (at least 60 degrees) the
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
    ``align 1``). NumPy only guarantees 16 bytes, so arrays built per sample gave a new kernel
    whenever the alignments of a kernel's inputs changed (up to 2^6 variants of each geometry
    kernel for the six ray arrays), each compiled or read from the disk cache and kept in memory
    for the life of the process: RSS grew ~0.17 MiB per 320x180 sample (bench/render.py). Arrays
    from this helper always give the ``align 64`` kernel.
    """
    values = np.asarray(values, dtype)
    raw = np.empty(values.nbytes + _JIT_ALIGN, np.uint8)
    start = -raw.ctypes.data % _JIT_ALIGN
    out = raw[start:start + values.nbytes].view(dtype).reshape(values.shape)
    out[...] = values
    return out


def _rows_times(rows: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``rows @ M`` for (n, 3) float64 `rows` and a 3x3 `M`, column by column without BLAS.

    Why: OpenBLAS's threads compete with Dr.Jit's for the cores; a (921600, 3) @ (3, 3) product
    took 0.35 s here between renders (0.01 s this way), and its result does not depend on BLAS's
    build or thread count.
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
        before resampling, and the count is recorded. The cause seen so far (1 pixel in each of 5
        of 205 samples of earlier 1280x720 runs, in both passes; the two reproduced hit a needle
        of a procedural crown, the target in one and a neighbour of a scanned target in the
        other): needle triangles whose vertex-colour texture Mitsuba evaluated as NaN, removed
        by `largest_angle_first`; the zeroing stays as a guard.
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
    """

    def __init__(self, config: SceneConfig, *, spp: int | None = None, variant: str = "llvm_ad_rgb",
                 threads: int | None = None):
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
        # wet target (synth.wet): its film lobe's weight per vertex (full coverage on drops and
        # pools) through a 'vertex_clearcoat' attribute; only where wetness can be on, so dry
        # scenes keep the uniform weight and render exactly as before
        self._film_slots = ("tooth",) if config.preset == "fast" and config.wetness.can_wet() else ()
        # 'sss' translucent gingiva: a medium inside the procedural surface closed by a
        # 'gingiva_base' slot (walls and bottom), labelled gingiva in the geometry pass
        gum = config.materials[config.gingiva.material]
        self._gum_medium = (config.preset == "sss" and config.gingiva.enabled
                            and bool(getattr(gum, "translucent", False)))
        self._slots = _SLOTS + (("gingiva_base",) if self._gum_medium else ())

    # -- scene construction ----------------------------------------------------------------------
    def _mesh(self, name: str, mesh: trimesh.Trimesh, colors: np.ndarray, bsdf: dict, **media):
        mi = self._mi
        props = mi.Properties()
        props["bsdf"] = mi.load_dict(bsdf)
        for key, medium in media.items():
            props[key] = medium
        m = mi.Mesh(name, len(mesh.vertices), len(mesh.faces), props, has_vertex_normals=True)
        m.add_attribute("vertex_color", 3, np.zeros(3 * len(mesh.vertices), np.float32))
        if name in self._film_slots:
            m.add_attribute("vertex_clearcoat", 1, np.zeros(len(mesh.vertices), np.float32))
        p = mi.traverse(m)
        self._write_mesh(p, "", mesh, colors)
        p.update()
        return m

    def _write_mesh(self, p, prefix: str, mesh: trimesh.Trimesh, colors: np.ndarray) -> None:
        mi = self._mi
        p[prefix + "vertex_positions"] = mi.Float(np.asarray(mesh.vertices, np.float32).ravel())
        p[prefix + "vertex_normals"] = mi.Float(np.asarray(mesh.vertex_normals, np.float32).ravel())
        faces = largest_angle_first(mesh.vertices, mesh.faces)
        p[prefix + "faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
        p[prefix + "vertex_color"] = mi.Float(np.asarray(colors, np.float32).ravel())

    def _write_medium(self, p, slot: str, medium: dict) -> None:
        """The homogeneous medium inside `slot` (`synth.materials` params: sigma_t, albedo)."""
        mi = self._mi
        p[f"{slot}.interior_medium.sigma_t.value.value"] = mi.Color3f(*medium["sigma_t_rgb"])
        p[f"{slot}.interior_medium.scale"] = medium["scale"]
        p[f"{slot}.interior_medium.albedo.value.value"] = mi.Color3f(*medium["albedo"])

    def _film_weight(self, sample: SampledScene, material: dict) -> np.ndarray:
        """(n,) float32 film (clearcoat) weight per vertex of the rendered target: the material's
        weight for ``saliva_coverage + (1 - saliva_coverage) * liquid`` (`synth.wet`)."""
        mesh, _ = sample.rendered_tooth()
        liquid = sample.surface.liquid if sample.surface is not None else np.zeros(len(mesh.vertices))
        coverage = material["saliva_coverage"] + (1 - material["saliva_coverage"]) * liquid
        weight = principled_params({**material, "saliva_coverage": 1.0})["clearcoat"]
        return np.minimum(coverage * weight, 1.0).astype(np.float32)

    def _slot_content(self, sample: SampledScene) -> dict[str, tuple[trimesh.Trimesh, np.ndarray, dict, int]]:
        """slot -> (mesh, colours, material, label)."""
        mats = sample.params["materials"]
        content = {"tooth": (*sample.rendered_tooth(), mats[sample.params["tooth"]["material"]],
                             sample.fdi)}
        nb_items = list(sample.neighbours.items())
        for k, slot in enumerate(("nb0", "nb1")):
            if k < len(nb_items):
                fdi, mesh = nb_items[k]
                content[slot] = (mesh, sample.neighbour_colors[fdi],
                                 mats[sample.params["neighbours"]["material"]], fdi)
            else:
                content[slot] = (_placeholder(), np.ones((3, 3), np.float32),
                                 mats[sample.params["neighbours"]["material"]], 0)
        g = sample.gingiva
        gmat = mats[sample.params["gingiva"]["material"]]
        if g is None:
            content["gingiva"] = (_placeholder(), np.ones((3, 3), np.float32), gmat, 0)
        else:
            col = np.tile(np.float32(gmat["color"]), (len(g.vertices), 1))
            content["gingiva"] = (g, col, gmat, 1)
        if self._gum_medium:
            base = _placeholder() if g is None else gingiva_base(
                g, depth_mm=sample.params["gingiva"]["slab_depth_mm"])
            content["gingiva_base"] = (base, np.tile(np.float32(gmat["color"]), (len(base.vertices), 1)),
                                       gmat, 0)
        return content

    def _build(self, sample: SampledScene) -> None:
        mi = self._mi
        cam = sample.camera
        self._canvas = undistorted_canvas(cam)
        self._maps = distortion_maps(cam, self._canvas)
        v, u = np.mgrid[0:cam.height, 0:cam.width]
        xy = cam.undistort_pixels(np.c_[u.ravel(), v.ravel()].astype(np.float64))
        d = np.c_[xy, np.ones(len(xy))]
        self._dirs_cam = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float64)
        self._camera_key = (cam.width, cam.height, cam.K.tobytes(), cam.dist.tobytes())
        sensor = mitsuba_sensor(self._canvas, cam.T_cam_world)
        light = sample.params["light"]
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
        if light["kind"] == "spot":
            desc["led"] = {"type": "spot", "to_world": mi.ScalarTransform4f(self._led_to_world(sample)),
                           "intensity": {"type": "rgb", "value": 1.0},
                           "cutoff_angle": float(light["cutoff_deg"]),
                           "beam_width": float(light["beam_width_deg"]), "sampling_weight": 1 - share}
        else:
            desc["led"] = {"type": "disk", "to_world": mi.ScalarTransform4f(self._led_to_world(sample)),
                           "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0},
                                       "sampling_weight": 1 - share}}
        self._light_kind = light["kind"]
        self._sss = self.config.preset == "sss"
        if self._sss:
            _register_boundary(mi, self._dr)
            register_matched_boundary(mi, self._dr)
        for slot in self._slots:
            mesh, colors, material, _ = content[slot]
            if self._gum_medium and slot in _GUM_SLOTS:
                # one medium per slot (same coefficients): a path's medium is the interior of the
                # last boundary it entered, and no path crosses from one slot's inside to the other's
                desc[slot] = self._mesh(slot, mesh, colors, gingiva_boundary_dict(material),
                                        interior=mi.load_dict(gingiva_medium_dict(material)))
            elif self._sss and slot in _ENAMEL_SLOTS:
                medium = mi.load_dict(sss_medium_dict(material, similarity=self.config.render.sss_similarity))
                desc[slot] = self._mesh(slot, mesh, colors, sss_boundary_dict(
                    material, boundary=self.config.render.sss_boundary), interior=medium)
                core, core_colors = self._core(mesh, colors, material)
                desc[slot + "_core"] = self._mesh(
                    slot + "_core", core, core_colors,
                    {"type": "diffuse", "reflectance": {"type": "mesh_attribute", "name": "vertex_color"}},
                    exterior=medium)
            else:
                bsdf = principled_dict(material)
                if slot in self._film_slots:
                    bsdf["clearcoat"] = {"type": "mesh_attribute", "name": "vertex_clearcoat"}
                desc[slot] = self._mesh(slot, mesh, colors, bsdf)
        self._scene = mi.load_dict(desc)
        self._inner_params = {}
        if self._sss:
            for shape in self._scene.shapes():
                if shape.id() in _ENAMEL_SLOTS or (self._gum_medium and shape.id() in _GUM_SLOTS):
                    self._inner_params[shape.id()] = mi.traverse(shape.bsdf().inner)
        self._params = mi.traverse(self._scene)
        self._shape_ids = {}
        dr = self._dr
        for shape in self._scene.shapes():
            sid = int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))[0])
            self._shape_ids[shape.id()] = sid

    def _integrator_dict(self) -> dict[str, Any]:
        r = self.config.render
        if self.config.preset == "sss":
            return {"type": "volpath", "max_depth": r.max_depth, "rr_depth": r.rr_depth,
                    "hide_emitters": True}
        return {"type": "path", "max_depth": r.max_depth, "hide_emitters": True}

    def _core(self, mesh: trimesh.Trimesh, colors: np.ndarray,
              material: dict) -> tuple[trimesh.Trimesh, np.ndarray]:
        """The dentin core of an enamel mesh: its vertices moved `enamel_thickness_mm` inwards,
        coloured with the surface tones times dentin_color / enamel_color (so the dentin tone and
        fissure staining of `shade_tooth` show through the enamel)."""
        if len(mesh.faces) == 1:  # an absent neighbour's placeholder
            return mesh, np.ones((3, 3), np.float32)
        t = float(material["enamel_thickness_mm"])
        core = trimesh.Trimesh(np.asarray(mesh.vertices) - t * np.asarray(mesh.vertex_normals),
                               mesh.faces, process=False)
        ratio = np.asarray(material["dentin_color"]) / np.maximum(material["enamel_color"], 1e-3)
        return core, np.clip(np.asarray(colors) * ratio, 0, 1).astype(np.float32)

    def _led_to_world(self, sample: SampledScene) -> np.ndarray:
        light = sample.params["light"]
        T = np.eye(4)
        T[:3, 3] = light["offset_mm"]
        M = np.linalg.inv(sample.camera.T_cam_world) @ T  # OpenCV camera axes: +z forward
        if light["kind"] == "area":
            M = M @ np.diag([light["radius_mm"], light["radius_mm"], 1.0, 1.0])
        return M

    # -- per-sample updates ----------------------------------------------------------------------
    def _update(self, sample: SampledScene) -> None:
        mi, p = self._mi, self._params
        light = sample.params["light"]
        if light["kind"] != self._light_kind:
            raise ValueError("light.kind changed between samples; it must be a constant")
        content = self._slot_content(sample)
        for slot in self._slots:
            mesh, colors, material, _ = content[slot]
            self._write_mesh(p, f"{slot}.", mesh, colors)
            if self._gum_medium and slot in _GUM_SLOTS:
                self._write_medium(p, slot, gingiva_medium_params(material))
                inner = self._inner_params[slot]
                inner["alpha.value"] = gingiva_boundary_alpha(material)
                inner.update()
                continue
            if self._sss and slot in _ENAMEL_SLOTS:
                core, core_colors = self._core(mesh, colors, material)
                self._write_mesh(p, f"{slot}_core.", core, core_colors)
                medium = sss_medium_params(material, similarity=self.config.render.sss_similarity)
                self._write_medium(p, slot, medium)
                p[f"{slot}.interior_medium.phase_function.g"] = medium["g"]
                inner = self._inner_params[slot]
                inner["alpha.value"] = sss_boundary_alpha(material)
                inner.update()
                continue
            if slot in self._film_slots:
                p[f"{slot}.vertex_clearcoat"] = mi.Float(self._film_weight(sample, material))
            for key, value in principled_params(material).items():
                if key == "clearcoat" and slot in self._film_slots:
                    continue  # per vertex, above
                name = f"{slot}.bsdf.{key}" if key == "specular" else f"{slot}.bsdf.{key}.value"
                p[name] = value
        sensor = mitsuba_sensor(self._canvas, sample.camera.T_cam_world)
        p["sensor.to_world"] = mi.ScalarTransform4f(sensor["to_world"])
        p["led.to_world"] = mi.ScalarTransform4f(self._led_to_world(sample))
        p["ambient.radiance.value"] = mi.Color3f(float(light["ambient"]))
        if self._light_kind == "spot":
            p["led.intensity.value"] = mi.Color3f(float(light["intensity"]))
        else:
            # same radiant intensity on axis as a spot of `intensity`: I = L * pi r^2
            r = float(light["radius_mm"])
            p["led.emitter.radiance.value"] = mi.Color3f(float(light["intensity"]) / (np.pi * r * r))
        ta = time.perf_counter()
        p.update()  # Mitsuba rebuilds the scene's BVH here (Embree, spatial splits)
        self._accel_s = time.perf_counter() - ta
        self._labels_of = {self._shape_ids[slot]: content[slot][3] for slot in _SLOTS}
        if self._gum_medium:  # the slab's walls are seen where the ridge ends: they are gingiva
            self._labels_of[self._shape_ids["gingiva_base"]] = content["gingiva"][3]

    def _render(self, spp: int, seed: int) -> np.ndarray:
        img = self._mi.render(self._scene, spp=spp, seed=seed)
        return np.array(img, dtype=np.float32)[..., :3]

    def _denoise(self, image: np.ndarray, diffuse: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """OIDN (HDR, 'high' quality) guided by albedo and normal AOVs rendered at render.aov_spp
        (the enamel's albedo guide is its vertex tone, see `_register_boundary`): (image, diffuse).

        diffuse = D(diffuse). With render.denoise_split, image = D(diffuse) + D(s+) + s-, where
        s = image - diffuse and s+, s- its positive and negative parts; else image = D(image)."""
        try:
            import pyoidn
        except ImportError as error:
            raise ImportError("render.denoise = 'oidn' needs the pyoidn package (Intel Open Image "
                              "Denoise): pip install 'pyoidn>=2.5,<3'") from error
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
        # one kernel for all outputs: converting each lazy output alone re-traced every ray per
        # output (six kernels; 1.0 s instead of 0.1 s per 1280x720 sample, bench/render.py)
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
            (`synth.generate` starts sampling the next scene there).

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
        image_c = self._render(self.spp, seed)
        p = self._params
        saved = {}
        for slot in self._slots:
            if (self._sss and slot in _ENAMEL_SLOTS) or (self._gum_medium and slot in _GUM_SLOTS):
                saved[f"{slot}.bsdf.external_reflection"] = 1.0
                p[f"{slot}.bsdf.external_reflection"] = 0.0
                continue
            for key_ in SPECULAR_KEYS:
                if key_ == "clearcoat.value" and slot in self._film_slots:
                    key_ = "clearcoat.scale"  # the per-vertex weight's texture scale
                name = f"{slot}.bsdf.{key_}"
                saved[name] = float(p[name][0]) if hasattr(p[name], "__getitem__") else float(p[name])
                p[name] = 0.0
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
        # cache would grow without bound (measured: ~40 MiB per 1280x720 sample). Release it.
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
